"""Tracks first seen already moving: balls in flight, walkers mid-walk (100 Hz, noise)."""

from __future__ import annotations

import pytest

from perception import Measurement, MotionClass, Tracker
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
