"""Tracks first seen already moving: balls in flight, walkers mid-walk (100 Hz, noise)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from perception import Measurement, MotionClass, Tracker, TrackerConfig
from perception import synthetic as syn


def classes(tr: syn.SyntheticTrack) -> list[MotionClass]:
    trk = Tracker()
    out = []
    for t, p in zip(tr.t_s, tr.pos_m, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        out.append(trk.track(tr.obstacle_id).motion_class)
    return out


@pytest.mark.parametrize("phase", syn.INFLIGHT_PHASES)
@pytest.mark.parametrize("seed", range(4))
def test_ball_first_seen_in_flight_is_projectile_within_four_samples(phase, seed):
    tr = syn.inflight_ball(seed, phase=phase, v0=syn.THROWS_V0[0], rate_hz=100.0)
    cls = classes(tr)
    assert MotionClass.PROJECTILE in cls[:4], [c.value for c in cls[:8]]
    if phase != "pre_bounce":
        # first seen a sample or two before the floor, the fit cannot know the bounce is
        # coming: the rebound can still read as a motion onset and restart the window
        k = cls.index(MotionClass.PROJECTILE)
        assert all(c is MotionClass.PROJECTILE for c in cls[k:])  # no flip in flight


@pytest.mark.parametrize("rate_hz", [100.0, 30.0])
@pytest.mark.parametrize("seed", range(8))
def test_walker_first_seen_mid_walk_never_becomes_projectile(seed, rate_hz):
    cls = classes(syn.pedestrian_midwalk(seed, rate_hz=rate_hz))
    assert MotionClass.PROJECTILE not in cls
    late = cls[20:]
    assert sum(c is MotionClass.LINEAR for c in late) / len(late) >= 0.97


def test_first_seen_moving_starts_from_the_fit():
    tr = syn.pedestrian_midwalk(3, rate_hz=30.0)
    trk = Tracker()
    events = [trk.update(Measurement(tr.obstacle_id, float(t), p)).event
              for t, p in zip(tr.t_s[:12], tr.pos_m[:12], strict=True)]
    assert events.count("moving_start") == 1
    assert trk.stats.motion_onsets == 0


CFG = TrackerConfig()
# throws held to 4 samples: at least this fast at first sight, ~3.8 sigma above the
# fastest walker (1.8 m/s), sigma ~0.45 m/s the speed error of a 4-sample fit at 100 Hz
# and 1 cm noise (perception.fresh). Slower ones (the apex of a slow or steep throw) look like a
# fast walker over 30 ms at 1 cm noise and may take more samples.
SEPARABLE_SPEED_M_S = 3.5


def _throws():
    for speed in (3.0, 4.0, 5.5, 7.0):
        for angle_deg in (0.0, 20.0, 40.0, 60.0):
            a = math.radians(angle_deg)
            yield speed, angle_deg, (speed * math.cos(a), 0.2, speed * math.sin(a))
    for v0 in syn.THROWS_V0:
        yield round(math.hypot(*v0), 2), None, v0


@pytest.mark.parametrize("noise_m", [0.002, 0.005, 0.01])
@pytest.mark.parametrize("phase", syn.INFLIGHT_PHASES)
def test_every_separable_throw_is_projectile_within_four_samples(phase, noise_m):
    checked = 0
    for seed in range(2):
        for speed, angle, v0 in _throws():
            tr = syn.inflight_ball(seed, phase=phase, v0=v0, noise_m=noise_m)
            t0 = float(tr.t_s[0])
            v_first = float(np.linalg.norm(tr.truth_at(t0 + 0.03) - tr.truth_at(t0))) / 0.03
            if v_first < SEPARABLE_SPEED_M_S or any(t0 < b <= tr.t_s[3] for b in tr.bounce_s):
                continue  # too slow to tell from a walker, or a bounce inside the 4 samples
            checked += 1
            cls = classes(tr)
            assert MotionClass.PROJECTILE in cls[:4], (speed, angle, seed, v_first)
    assert checked >= 8  # the filter leaves a real grid in every phase


@pytest.mark.parametrize("noise_m", [0.005, 0.01])
@pytest.mark.parametrize("rate_hz", [100.0, 30.0])
def test_walkers_never_become_projectile_while_fresh(rate_hz, noise_m):
    """The in-flight prior acts on the first ``fresh_samples`` samples: over many walkers
    (0.8-1.8 m/s, any heading, step bob) it never fires; nor on static objects."""
    n = CFG.fresh_samples
    for seed in range(40):
        tr = syn.pedestrian_midwalk(seed, rate_hz=rate_hz, noise_m=noise_m)
        assert MotionClass.PROJECTILE not in classes(_head(tr, n)), seed
    for seed in range(10):
        for tr in (syn.static_object(seed, noise_m=noise_m), syn.pedestrian(seed, noise_m=noise_m)):
            assert MotionClass.PROJECTILE not in classes(_head(tr, 4 * n)), (tr.name, seed)


def _head(tr: syn.SyntheticTrack, n: int) -> syn.SyntheticTrack:
    return dataclasses.replace(tr, t_s=tr.t_s[:n], pos_m=tr.pos_m[:n], labels=tr.labels[:n])


@pytest.mark.parametrize("noise_m", [0.005, 0.01])
def test_a_ball_first_seen_as_it_reaches_the_floor_is_projectile_within_four_samples(noise_m):
    """Its fitted position sits on the bounce plane within the noise (often just under it):
    the throw is refused under the plane only beyond that noise."""
    checked = 0
    for seed in range(12):
        for v0 in syn.THROWS_V0:
            tr = syn.inflight_ball(seed, phase="pre_bounce", v0=v0, noise_m=noise_m)
            if not all(t < tr.bounce_s[0] for t in tr.t_s[:3]):
                continue  # fewer than three samples before the contact
            checked += 1
            cls = classes(tr)
            assert MotionClass.PROJECTILE in cls[:4], (seed, v0, [c.value for c in cls[:8]])
    assert checked >= 6
