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


@pytest.mark.parametrize("sigma_m", [0.003, 0.025])
def test_a_track_assumes_the_unverified_noise_until_it_has_measured_its_own(sigma_m):
    rng = np.random.default_rng(5)
    t = _irregular_times(rng, 60, 60.0)
    noise = TrackingNoise(floor_m=0.01, unverified_m=0.03)
    assert noise.noise_m == 0.03 and not noise.verified
    verdict = None
    for k in range(t.size):
        noise.observe(float(t[k]), np.array([1.0, 2.0, 1.0]) + rng.normal(0.0, sigma_m, 3))
        if noise.verified and verdict is None:
            verdict = k + 1
    assert verdict is not None and verdict <= 12
    if sigma_m < 0.01:
        assert noise.noise_m == 0.01  # cleaner than the floor: the floor, not the assumption
    else:
        assert noise.noise_m == pytest.approx(sigma_m, rel=0.25)


def _inflight_errors(unverified_m: float, noise_m: float, rate_hz: float
                     ) -> tuple[list[int], float, float]:
    """Balls first seen in flight (ascending and descending, both throws, 12 seeds):
    samples to the first projectile class, the share of samples after the sixth not
    projectile, and the 90th percentile of the error of the position predicted 0.5 s
    ahead after the sixth sample."""
    cfg = TrackerConfig(unverified_noise_m=unverified_m)
    first, other, after, errors = [], 0, 0, []
    for seed in range(12):
        for phase in ("ascending", "descending"):
            for v0 in syn.THROWS_V0:
                tr = syn.inflight_ball(seed, phase=phase, v0=v0, noise_m=noise_m,
                                       rate_hz=rate_hz, duration_s=0.6)
                trk = Tracker(cfg)
                classes = []
                for k, (t, p) in enumerate(zip(tr.t_s, tr.pos_m, strict=True)):
                    trk.update(Measurement(tr.obstacle_id, float(t), p))
                    track = trk.track(tr.obstacle_id)
                    classes.append(track.motion_class)
                    ahead = float(t) + 10 * cfg.ts_s
                    if k >= 6 and ahead <= tr.truth_t_s[-1]:
                        pred = track.predict(float(t)).pos_m[10]
                        errors.append(float(np.linalg.norm(pred - tr.truth_at(ahead))))
                first.append(classes.index(MotionClass.PROJECTILE) + 1
                             if MotionClass.PROJECTILE in classes else len(classes) + 1)
                other += sum(c is not MotionClass.PROJECTILE for c in classes[6:])
                after += len(classes[6:])
    return first, other / after, float(np.percentile(errors, 90))


def test_a_noisy_tracker_predicts_a_ball_first_seen_in_flight():
    """At 2.5 cm and 30 Hz, a track assuming the 1 cm floor from its first sample reads its
    noise as motion onsets (each restarts the window and re-opens the velocity) and
    predicts metres off; assuming the unverified noise until measured it does not."""
    _, _, err_floor = _inflight_errors(0.0, 0.025, 30.0)
    first, other, err = _inflight_errors(0.03, 0.025, 30.0)
    assert err_floor > 0.6
    assert err < 0.3 and other < 0.03 and max(first) <= 4


def test_a_clean_tracker_still_classifies_a_ball_in_flight_at_once():
    """The unverified noise does not slow a clean tracker (3 mm at 100 Hz): the samples'
    own scatter decides how significant the motion is until the track has measured it."""
    first, other, err = _inflight_errors(0.03, 0.003, 100.0)
    first_floor, other_floor, err_floor = _inflight_errors(0.0, 0.003, 100.0)
    assert max(first) <= 4 and first == first_floor
    assert other <= other_floor and err < 1.01 * err_floor


def _walker_projectile_share(unverified_m: float) -> float:
    cfg = TrackerConfig(unverified_noise_m=unverified_m)
    proj = total = 0
    for seed in range(20):
        tr = syn.pedestrian_midwalk(seed, noise_m=0.025, rate_hz=100.0, duration_s=1.5)
        trk = Tracker(cfg)
        for t, p in zip(tr.t_s, tr.pos_m, strict=True):
            trk.update(Measurement(tr.obstacle_id, float(t), p))
            proj += trk.track(tr.obstacle_id).motion_class is MotionClass.PROJECTILE
            total += 1
    return proj / total


def test_a_noisy_tracker_throws_fewer_walkers_first_seen_mid_walk():
    """The in-flight prior needs a speed significant against the noise: at the 1 cm floor
    a 2.5 cm tracker's walkers read as throws over their first half second (15 % of the
    samples); assuming the unverified noise, fewer than half as many (the window of 5
    samples at 100 Hz still cannot tell gravity from 2.5 cm of noise)."""
    floor, now = _walker_projectile_share(0.0), _walker_projectile_share(0.03)
    assert floor > 0.1
    assert now < 0.5 * floor


def test_an_early_median_does_not_drop_a_noisy_tracker_to_the_floor():
    """The floor is taken again only under the settled factor: the first medians of a
    2.5 cm tracker scatter enough to read under 1.8 cm, and used to send it to the floor."""
    dipped = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        t = _irregular_times(rng, 60, 100.0)
        noise = TrackingNoise(floor_m=0.01, unverified_m=0.03)
        for k in range(t.size):
            noise.observe(float(t[k]), np.array([1.0 * t[k], 0.0, 1.0])
                          + rng.normal(0.0, 0.025, 3))
            dipped += noise.verified and noise.noise_m == noise.floor_m
    assert dipped == 0


@pytest.mark.parametrize("noise_m, scaled", [(0.003, False), (0.025, True)])
def test_a_fresh_throws_margin_follows_the_noise_its_samples_show(noise_m, scaled):
    """While a track still assumes the unverified 3 cm, its projectile margin scales with
    its fresh fit's scatter: a clean tracker's ball first seen in flight keeps the floor's
    margin, a noisy one's grows by about its noise over the floor."""
    cfg = TrackerConfig()
    plain = TrackerConfig(cov_margin_noise_scaled=())
    ratios = []
    for seed in range(6):
        tr = syn.inflight_ball(seed, phase="ascending", noise_m=noise_m, rate_hz=100.0,
                               duration_s=0.12)
        a, b = Tracker(cfg), Tracker(plain)
        for t, p in zip(tr.t_s, tr.pos_m, strict=True):
            a.update(Measurement(tr.obstacle_id, float(t), p))
            b.update(Measurement(tr.obstacle_id, float(t), p))
            ta, tb = a.track(tr.obstacle_id), b.track(tr.obstacle_id)
            pa = ta.predict(float(t))
            if pa.motion_class is not MotionClass.PROJECTILE \
                    or pa.meas_noise_m != cfg.unverified_noise_m:  # measured by now
                continue
            ratios.append(pa.uncertainty_margin_m[4] / tb.predict(float(t)).uncertainty_margin_m[4])
    assert len(ratios) >= 12
    if scaled:
        assert 1.8 <= np.median(ratios) <= 3.0  # 2.5 cm over the 1 cm floor
    else:
        assert max(ratios) == pytest.approx(1.0)


@pytest.mark.parametrize("window", [30, 300])
def test_the_kept_median_is_the_median_of_the_window(window):
    """The sorted residuals follow the window as it fills and wraps: every verdict reads
    the median np.median gives over the window's residuals, bit for bit."""
    from perception.noise import GAUSS_MEDIAN_SQ, quadratic_weights
    rng = np.random.default_rng(7)
    t = _irregular_times(rng, 3 * window, 80.0)
    pos = np.stack([0.5 * t, -t, 1.0 + 2.0 * t - 0.5 * syn.G * t * t], axis=1)
    pos += rng.normal(0.0, 0.02, pos.shape)
    noise = TrackingNoise(floor_m=0.01, window=window)
    residuals: list[float] = []
    for k in range(t.size):
        noise.observe(float(t[k]), pos[k])
        if k >= 3:
            w0, w1, w3, f = quadratic_weights(*t[k - 3: k + 1])
            r = pos[k - 1] - w0 * pos[k - 3] - w1 * pos[k - 2] - w3 * pos[k]
            residuals += [float(v) for v in r * r / f]
        kept = residuals[-(3 * (window // 3)):]
        if noise.measured_m is not None:
            want = np.sqrt(np.median(kept) / GAUSS_MEDIAN_SQ)
            assert noise.measured_m == want, k


def test_samples_too_close_for_the_quadratic_measure_nothing():
    noise = TrackingNoise(floor_m=0.01)
    p = np.array([1.0, 2.0, 1.0])
    for k, t in enumerate([0.0, 0.01, 0.01 + 1e-300, 0.02, 0.03, 0.04]):
        noise.observe(t, p + 0.001 * k)
        m = noise.measured_m
        assert m is None or np.isfinite(m)
