"""Tracker behaviour on seeded synthetic tracks (quadratic-drag truth, irregular samples)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception import Measurement, MotionClass, Tracker, TrackerConfig
from perception import synthetic as syn

NO_MARGIN = {"static": 0.0, "linear": 0.0, "projectile": 0.0}


def feed(trk: Tracker, tr: syn.SyntheticTrack):
    """Yield (index, result, track) per sample."""
    for i, (t, p) in enumerate(zip(tr.t_s, tr.pos_m, strict=True)):
        res = trk.update(Measurement(tr.obstacle_id, float(t), p))
        yield i, res, trk.track(tr.obstacle_id)


@pytest.mark.parametrize("seed", range(5))
def test_static_object_stays_static_and_does_not_drift(seed):
    tr = syn.static_object(seed)
    trk = Tracker()
    for i, _, track in feed(trk, tr):
        if i >= 2:
            assert track.motion_class is MotionClass.STATIC, i
    pred = trk.predict(float(tr.t_s[-1]) + 0.02)[0]
    truth = tr.truth_at(tr.t_s[-1])
    assert np.linalg.norm(pred.pos_m - truth, axis=1).max() < 0.02
    assert not pred.vel_m_s.any()


@pytest.mark.parametrize("seed", range(5))
def test_pedestrian_is_linear_and_predicted_ahead(seed):
    tr = syn.pedestrian(seed)
    trk = Tracker()
    classes, errs = [], []
    for i, _, track in feed(trk, tr):
        classes.append(track.motion_class)
        t = float(tr.t_s[i])
        if i >= 20 and t + 1.0 <= tr.t_end_s:
            pred = trk.predict(t)[0]
            errs.append(np.linalg.norm(pred.pos_m[20] - tr.truth_at(t + 1.0)))
    late = classes[10:]
    assert sum(c is MotionClass.LINEAR for c in late) / len(late) >= 0.97
    assert classes[-1] is MotionClass.LINEAR
    assert np.median(errs) < 0.25  # 1 s ahead at 1.2 m/s with 1 cm noise


@pytest.mark.parametrize("seed", range(10))
def test_thrown_ball_is_projectile_within_three_samples_of_release(seed):
    tr = syn.thrown_ball(seed)
    trk = Tracker()
    after = []
    for i, _, track in feed(trk, tr):
        if tr.t_s[i] >= tr.release_s:
            after.append(track.motion_class)
        elif i >= 6:
            assert track.motion_class is MotionClass.STATIC
    assert MotionClass.PROJECTILE in after[:3], after[:5]
    k = after.index(MotionClass.PROJECTILE)
    assert all(c is MotionClass.PROJECTILE for c in after[k:])  # no flip in flight


@pytest.mark.parametrize("seed", range(4))
def test_prediction_follows_the_rebound(seed):
    """0.5 s-ahead error across and after the bounce: < 0.25 m (measured max ~0.16 m)."""
    tr = syn.thrown_ball(seed, oid=103, v0=(3.0, 0.3, 2.0), hold_s=0.5, bounce_once=True)
    t_b = tr.bounce_s[0]
    trk = Tracker()
    across, after = [], []
    for i, _, _ in feed(trk, tr):
        t = float(tr.t_s[i])
        if t + 0.5 > tr.t_end_s:
            continue
        pred = trk.predict(t)[0]
        err = np.linalg.norm(pred.pos_m[10] - tr.truth_at(t + 0.5))
        if t_b - 0.3 <= t < t_b:
            across.append(err)
            assert pred.motion_class is MotionClass.PROJECTILE
            assert pred.pos_m[:, 2].min() >= trk.config.bounce_plane_z_m(103) - 1e-9
        elif t >= t_b + 0.1:
            after.append(err)
    assert len(across) > 5 and len(after) > 5
    assert max(across) < 0.25
    assert max(after) < 0.25
    assert np.median(after) < 0.1


def test_single_jump_is_gated_and_persistent_jump_reinitialises():
    tr = syn.jump_track(0)
    k_out = int(np.searchsorted(tr.t_s, 1.5))
    k_jump = int(np.searchsorted(tr.t_s, 2.5))
    trk = Tracker()
    events = {}
    for i, res, track in feed(trk, tr):
        events[i] = (res.accepted, res.reason, res.event)
        if i == k_out:
            assert (res.accepted, res.reason) == (False, "gated")
        if i == k_out + 1:
            assert np.linalg.norm(track.x_cv[:3] - tr.truth_at(tr.t_s[i])) < 0.03
    reinit = [i for i, e in events.items() if e[2] == "reinitialised"]
    assert reinit and k_jump <= reinit[0] <= k_jump + trk.config.reinit_after
    assert all(events[i][1] == "gated" for i in range(k_jump, reinit[0]))
    pred = trk.predict(float(tr.t_s[-1]))[0]
    assert np.linalg.norm(pred.pos_m[0] - np.array([2.0, 2.0, 0.8])) < 0.03
    assert pred.motion_class is MotionClass.STATIC
    st = trk.stats
    assert st.gated == trk.config.reinit_after and st.reinitialised == 1


def test_stale_tracks_expire_and_come_back_as_new():
    trk = Tracker(TrackerConfig(track_timeout_s=0.3))
    for k in range(26):
        if k < 10:
            trk.update(Measurement(5, 0.02 * k, np.array([1.0, 0.0, 1.0])))
        trk.update(Measurement(6, 0.02 * k, np.array([0.0, 1.0, 1.0])))
    preds = trk.predict(0.55)
    assert [p.obstacle_id for p in preds] == [6]
    assert trk.stats.expired == 1 and trk.track_ids == (6,)
    res = trk.update(Measurement(5, 0.6, np.array([1.0, 0.0, 1.0])))
    assert res.accepted and res.event == "new_track"
    # a track silent for longer than the timeout restarts on its next sample
    res = trk.update(Measurement(6, 0.9, np.array([0.0, 1.0, 1.0])))
    assert res.accepted and res.event == "new_track" and trk.stats.expired == 2


def test_bad_measurements_are_refused_with_a_reason_and_tracking_goes_on():
    trk = Tracker()
    good = [Measurement(1, 0.02 * k, np.array([0.5 * 0.02 * k, 0.0, 1.0])) for k in range(30)]
    for m in good[:20]:
        assert trk.update(m).accepted
    bad = {
        "non_finite_position": Measurement(1, 0.41, np.array([np.nan, 0.0, 1.0])),
        "bad_shape": Measurement(1, 0.41, np.array([0.0, 1.0])),
        "non_finite_time": Measurement(1, math.inf, np.array([0.0, 0.0, 1.0])),
        "out_of_order": Measurement(1, 0.1, np.array([0.1, 0.0, 1.0])),
        "duplicate_timestamp": Measurement(1, good[19].t_s, np.array([0.19, 0.0, 1.0])),
        "bad_id": Measurement("one", 0.41, np.array([0.2, 0.0, 1.0])),  # type: ignore[arg-type]
        "bad_type": (1, 0.41, [0.2, 0.0, 1.0]),
    }
    inf_pos = Measurement(1, 0.41, np.array([np.inf, 0.0, 1.0]))
    for reason, m in bad.items():
        res = trk.update(m)  # type: ignore[arg-type]
        assert (res.accepted, res.reason) == (False, reason)
    assert trk.update(inf_pos).reason == "non_finite_position"
    assert trk.update(Measurement(1, 0.41, "abc")).reason == "bad_position_type"  # type: ignore[arg-type]
    for m in good[20:]:
        assert trk.update(m).accepted
    pred = trk.predict(good[-1].t_s)[0]
    assert np.linalg.norm(pred.pos_m[0] - good[-1].pos_m) < 0.02
    assert abs(pred.vel_m_s[0] - 0.5) < 0.15
    st = trk.stats
    assert st.rejected["non_finite_position"] == 2 and st.accepted == 30


def test_filter_uses_the_actual_sample_interval():
    """Irregular 30-100 Hz samples of a 2 m/s mover: velocity right to a few cm/s."""
    rng = np.random.default_rng(0)
    t = syn.sample_times(rng, 0.0, 2.0)
    trk = Tracker(TrackerConfig(meas_noise_m=0.002))
    for tt in t:
        pos = np.array([2.0 * tt, -1.0 * tt, 1.5]) + rng.normal(0, 0.002, 3)
        trk.update(Measurement(3, float(tt), pos))
    pred = trk.predict(float(t[-1]) + 0.037)[0]
    assert pred.motion_class is MotionClass.LINEAR
    np.testing.assert_allclose(pred.vel_m_s, [2.0, -1.0, 0.0], atol=0.06)
    # prediction starts at the requested time, not at the last sample
    np.testing.assert_allclose(pred.pos_m[0], [2.0 * (t[-1] + 0.037), -(t[-1] + 0.037), 1.5],
                               atol=0.01)


def test_prediction_record_clearance_covariance_and_radii():
    cfg = TrackerConfig(radius_by_id={9: 0.25}, radius_by_class={"linear": 0.6},
                        cov_inflation_k_sigma_by_class=NO_MARGIN)
    trk = Tracker(cfg)
    for k in range(40):
        t = 0.02 * k
        trk.update(Measurement(8, t, np.array([1.2 * t, 0.0, 1.0])))
        trk.update(Measurement(9, t, np.array([0.0, 1.2 * t, 1.0])))
    p8, p9 = trk.predict(0.8)
    n = cfg.horizon_steps
    assert p8.pos_m.shape == (n + 1, 3) and p8.pos_cov_m2.shape == (n + 1, 3, 3)
    assert p8.motion_class is MotionClass.LINEAR and p8.radius_m == 0.6
    assert p9.radius_m == 0.25
    np.testing.assert_allclose(p8.clearance_m, 0.6 + np.linspace(0.0, 0.2, n + 1))
    cov = p8.pos_cov_m2
    np.testing.assert_allclose(cov, cov.transpose(0, 2, 1), atol=1e-15)
    assert (np.linalg.eigvalsh(cov) > 0).all()
    assert np.all(np.diff(np.trace(cov, axis1=1, axis2=2)) > 0)  # uncertainty grows
    assert set(p8.class_errors) == {"static", "linear", "projectile"}
    with pytest.raises(ValueError):
        p8.pos_m[0, 0] = 1.0  # read-only record arrays
    assert not p8.uncertainty_margin_m.any()
    inflated = Tracker(TrackerConfig(radius_by_class={"linear": 0.6}, cov_margin_max_m=10.0,
                                     cov_inflation_k_sigma_by_class={
                                         "static": 0.0, "linear": 3.0, "projectile": 0.0}))
    for k in range(40):
        inflated.update(Measurement(8, 0.02 * k, np.array([1.2 * 0.02 * k, 0.0, 1.0])))
    q8 = inflated.predict(0.8)[0]
    sig = np.sqrt(np.linalg.eigvalsh(q8.pos_cov_m2)[:, -1])
    np.testing.assert_allclose(q8.uncertainty_margin_m, 3.0 * sig, rtol=1e-9)
    np.testing.assert_allclose(q8.clearance_m, p8.clearance_m + 3.0 * sig)


def test_radius_latched_at_first_classification():
    cfg = TrackerConfig(radius_by_class={"static": 0.3, "projectile": 0.5})
    tr = syn.thrown_ball(1)
    trk = Tracker(cfg)
    radii = set()
    for i, _, _ in feed(trk, tr):
        radii.add(trk.predict(float(tr.t_s[i]))[0].radius_m)
    assert radii == {0.3}


def test_predict_at_or_before_the_last_sample_and_bad_time():
    trk = Tracker()
    for k in range(30):
        trk.update(Measurement(2, 0.02 * k, np.array([1.0 * 0.02 * k, 0.0, 1.0])))
    t_last = 0.02 * 29
    p_now = trk.predict(t_last)[0]
    p_before = trk.predict(t_last - 0.01)[0]
    np.testing.assert_allclose(p_before.pos_m[0], p_now.pos_m[0] - [0.01 * 1.0, 0.0, 0.0],
                               atol=0.01)
    with pytest.raises(ValueError, match="t_s"):
        trk.predict(float("nan"))


_coord = st.one_of(st.floats(-50, 50), st.sampled_from([math.nan, math.inf, -math.inf, 1e30]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.floats(-1.0, 3.0) | st.just(math.nan),
                          st.lists(_coord, min_size=2, max_size=4)),
                min_size=1, max_size=60),
       st.floats(-2.0, 4.0))
def test_no_input_crashes_the_tracker(samples, t_pred):
    trk = Tracker()
    for oid, t, pos in samples:
        res = trk.update(Measurement(oid, t, np.array(pos)))
        assert res.accepted or res.reason
    for p in trk.predict(t_pred):
        assert np.isfinite(p.pos_m).all() and np.isfinite(p.pos_cov_m2).all()
        assert np.isfinite(p.clearance_m).all()
    assert sum(trk.stats.rejected.values()) + trk.stats.accepted == len(samples)


def test_a_full_tracker_keeps_the_tracks_nearest_the_vehicle():
    tr = Tracker(TrackerConfig(max_tracks=3))
    tr.set_focus(np.zeros(3))
    for i in range(3):  # junk far away fills the tracker first
        assert tr.update(Measurement(obstacle_id=150 + i, t_s=0.0,
                                     pos_m=np.array([20.0 + i, 0.0, 1.0]))).accepted
    far = tr.update(Measurement(obstacle_id=160, t_s=0.01, pos_m=np.array([40.0, 0.0, 1.0])))
    assert not far.accepted and far.reason == "too_many_tracks"
    near = tr.update(Measurement(obstacle_id=100, t_s=0.01, pos_m=np.array([2.0, 0.0, 1.0])))
    assert near.accepted and 100 in tr.track_ids and 152 not in tr.track_ids
    tr.set_focus(None)  # without a focus: first come, first served
    assert not tr.update(Measurement(obstacle_id=101, t_s=0.02,
                                     pos_m=np.array([1.0, 0.0, 1.0]))).accepted


def test_eviction_follows_the_focus_as_it_moves():
    """The farthest track is found again when the vehicle moves and when tracks change."""
    tr = Tracker(TrackerConfig(max_tracks=2))
    tr.set_focus(np.zeros(3))
    assert tr.update(Measurement(obstacle_id=150, t_s=0.0, pos_m=np.array([10.0, 0, 1]))).accepted
    assert tr.update(Measurement(obstacle_id=151, t_s=0.0, pos_m=np.array([-5.0, 0, 1]))).accepted
    assert not tr.update(Measurement(obstacle_id=160, t_s=0.01,
                                     pos_m=np.array([0.0, 20.0, 1.0]))).accepted  # 150 farthest
    tr.set_focus(np.array([12.0, 0.0, 1.0]))  # now 151 is the farthest (17 m)
    assert tr.update(Measurement(obstacle_id=161, t_s=0.02,
                                 pos_m=np.array([12.0, 3.0, 1.0]))).accepted
    assert set(tr.track_ids) == {150, 161}
    # 161 (3 m) is the farthest now, so an id 5 m away stays out
    assert not tr.update(Measurement(obstacle_id=162, t_s=0.03,
                                     pos_m=np.array([12.0, -5.0, 1.0]))).accepted


@pytest.mark.parametrize("seed", range(3))
def test_the_horizon_bound_holds_every_predicted_sphere(seed):
    """After every sample of every kind of track (at rest, walking, thrown and bouncing,
    jumping, first seen in flight), each predicted sphere lies in Track.horizon_bound."""
    tracks = [*syn.all_tracks(seed), syn.inflight_ball(seed, phase="descending")]
    for tr in tracks:
        trk = Tracker()
        for i, res, track in feed(trk, tr):
            if not res.accepted or track is None:
                continue
            t = float(tr.t_s[i]) + 0.03
            pred = track.predict(t)
            centre, bound = track.horizon_bound(t)
            reach = np.linalg.norm(pred.pos_m - centre, axis=1) + pred.clearance_m
            assert reach.max() <= bound + 1e-9, (tr.name, i, pred.motion_class, reach.max(),
                                                 bound)


def test_the_horizon_bound_holds_a_fall_with_no_floor_in_reach():
    """A ball falling from 40 m (no bounce within the horizon): gravity's part of the
    bound is what holds its predicted path."""
    trk = Tracker()
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 0.4, 0.01)
    pos = np.stack([3.0 * t, 0.0 * t, 40.0 + 1.0 * t - 0.5 * syn.G * t * t], axis=1)
    for tk, p in zip(t, pos + rng.normal(0.0, 0.002, pos.shape), strict=True):
        trk.update(Measurement(7, float(tk), p))
    track = trk.track(7)
    assert track.motion_class is MotionClass.PROJECTILE
    pred = track.predict(float(t[-1]) + 0.02)
    centre, bound = track.horizon_bound(float(t[-1]) + 0.02)
    reach = np.linalg.norm(pred.pos_m - centre, axis=1) + pred.clearance_m
    assert pred.pos_m[-1, 2] < centre[2] - 15.0  # it falls most of the way
    assert reach.max() <= bound
