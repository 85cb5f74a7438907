"""The tracking noise measured from the tracks, and a tracker that uses it."""

import numpy as np
import pytest

from perception import Measurement, MotionClass, Tracker, TrackerConfig
from perception import synthetic as syn
from perception.noise import RAISE_FACTOR, TrackingNoise


def _irregular_times(rng: np.random.Generator, n: int, rate_hz: float) -> np.ndarray:
    return np.cumsum(rng.uniform(0.5, 1.5, n) / rate_hz)


@pytest.mark.parametrize("sigma_m", [0.02, 0.03, 0.05])
def test_the_noise_of_a_ball_in_flight_and_one_at_rest_is_measured(sigma_m):
    rng = np.random.default_rng(4)
    t = _irregular_times(rng, 150, 60.0)
    flying = np.stack([2.0 - 3.0 * t, 0.5 * t, 1.0 + 4.0 * t - 0.5 * syn.G * t * t], axis=1)
    still = np.tile([3.0, -1.0, 1.2], (t.size, 1))
    for path in (flying, still):
        noise = TrackingNoise(floor_m=0.01)
        first = None  # samples until the floor was left
        for k in range(t.size):
            if noise.observe(float(t[k]), path[k] + rng.normal(0.0, sigma_m, 3)) \
                    and first is None:
                first = k + 1
        assert noise.noise_m == pytest.approx(sigma_m, rel=0.2)
        assert first is not None and first <= 12  # within a handful of samples


@pytest.mark.parametrize("seed", range(20))
def test_a_tracker_as_clean_as_configured_keeps_the_configured_noise(seed):
    rng = np.random.default_rng(seed)
    t = _irregular_times(rng, 300, 100.0)
    for sigma in (0.003, 0.01):  # cleaner than the floor, and at it
        noise = TrackingNoise(floor_m=0.01)
        for k in range(t.size):
            assert not noise.observe(float(t[k]),
                                     np.array([1.0, 2.0, 1.0]) + rng.normal(0.0, sigma, 3)), k
        assert noise.measured_m is not None and noise.measured_m < RAISE_FACTOR * 0.01
        assert noise.noise_m == 0.01


def test_a_bounce_is_an_outlier_the_median_ignores():
    truth = syn.thrown_ball(3, noise_m=0.02, bounce_once=True)
    noise = TrackingNoise(floor_m=0.005)
    for t, p in zip(truth.t_s, truth.pos_m, strict=True):
        noise.observe(float(t), p)
    assert truth.bounce_s
    assert noise.noise_m == pytest.approx(0.02, rel=0.25)


def _classes_and_error(adaptive: bool) -> tuple[list[MotionClass], float]:
    """A ball at rest seen by a 3 cm tracker at ~60 Hz: its classes after the first
    second and the largest error of the position predicted 1 s ahead."""
    tr = syn.static_object(18, duration_s=3.0, noise_m=0.03)
    trk = Tracker(TrackerConfig(adaptive_noise=adaptive))
    classes, worst = [], 0.0
    for t, p in zip(tr.t_s, tr.pos_m, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        if t > tr.t_s[0] + 1.0:
            track = trk.track(tr.obstacle_id)
            classes.append(track.motion_class)
            pred = track.predict(float(t) + 0.02)
            worst = max(worst, float(np.linalg.norm(pred.pos_m[20] - tr.truth_at(t))))
    return classes, worst


def test_a_flood_of_jittery_tracks_leaves_the_real_one_its_own_noise():
    """Each track measures its own noise: 20 ids jittering by 8 cm do not loosen the
    gates of a clean ball at rest beside them."""
    rng = np.random.default_rng(9)
    trk = Tracker(TrackerConfig(max_tracks=32))
    for t in np.arange(0.0, 1.0, 0.01):
        for oid in range(200, 220):
            trk.update(Measurement(oid, float(t), np.array([8.0, oid - 210.0, 1.0])
                                   + rng.normal(0.0, 0.08, 3)))
        trk.update(Measurement(7, float(t), np.array([2.0, 0.0, 1.2])
                               + rng.normal(0.0, 0.003, 3)))
    assert trk.track(7).meas_noise_m == TrackerConfig().meas_noise_m
    assert trk.track(205).meas_noise_m > 0.05


def test_a_noisy_tracker_no_longer_throws_a_ball_at_rest():
    adaptive, err_adaptive = _classes_and_error(True)
    fixed, err_fixed = _classes_and_error(False)
    assert MotionClass.PROJECTILE in fixed and err_fixed > 1.0  # the 1 cm assumption
    assert set(adaptive) == {MotionClass.STATIC}
    assert err_adaptive < 0.1
