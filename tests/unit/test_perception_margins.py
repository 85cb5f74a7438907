"""Uncertainty margin of the clearance: k_class * sigma_j, capped, per prediction."""

from __future__ import annotations

import numpy as np
import pytest

from perception import Measurement, MotionClass, Tracker, TrackerConfig
from perception import synthetic as syn
from perception.margins import sigma_max_m

K = {"static": 3.0, "linear": 2.0, "projectile": 1.0}


def walker(cfg: TrackerConfig, n: int) -> Tracker:
    trk = Tracker(cfg)
    for k in range(n):
        t = 0.01 * k
        trk.update(Measurement(1, t, np.array([1.2 * t, 0.0, 1.0])))
    return trk


def test_clearance_is_radius_plus_safety_plus_margin_and_grows_with_covariance():
    cfg = TrackerConfig(cov_inflation_k_sigma_by_class=K, cov_margin_max_m=10.0)
    p = walker(cfg, 60).predict(0.59)[0]
    assert p.motion_class is MotionClass.LINEAR
    n = cfg.horizon_steps
    r_s = np.linspace(0.0, cfg.safety_radius_max_m, n + 1)
    np.testing.assert_allclose(p.clearance_m, p.radius_m + r_s + p.uncertainty_margin_m)
    np.testing.assert_allclose(p.uncertainty_margin_m, 2.0 * sigma_max_m(p.pos_cov_m2))
    assert np.all(np.diff(p.uncertainty_margin_m) > 0)  # grows along the horizon
    assert p.uncertainty_margin_m.shape == (n + 1,)


def test_margin_shrinks_back_as_the_track_settles():
    cfg = TrackerConfig(cov_inflation_k_sigma_by_class=K, cov_margin_max_m=10.0)
    trk = Tracker(cfg)
    margins = []
    for k in range(80):
        t = 0.01 * k
        trk.update(Measurement(1, t, np.array([1.2 * t, 0.0, 1.0])))
        p = trk.predict(t)[0]
        if p.motion_class is MotionClass.LINEAR:
            margins.append(p.uncertainty_margin_m[5])
    assert margins[0] > 1.5 * margins[-1]
    assert np.all(np.diff(margins) <= 1e-6)  # shrinks as the track settles
    assert margins[-1] == pytest.approx(min(margins), rel=0.05)


def test_margin_is_capped():
    cfg = TrackerConfig(cov_inflation_k_sigma_by_class=K, cov_margin_max_m=0.15)
    p = walker(cfg, 60).predict(0.59)[0]
    assert p.uncertainty_margin_m.max() == pytest.approx(0.15)
    assert p.uncertainty_margin_m[0] < 0.15
    assert (p.clearance_m - p.radius_m).max() <= cfg.safety_radius_max_m + 0.15 + 1e-12


def test_zero_k_gives_zero_margin():
    cfg = TrackerConfig(cov_inflation_k_sigma_by_class={c: 0.0 for c in K})
    p = walker(cfg, 60).predict(0.59)[0]
    assert not p.uncertainty_margin_m.any()
    np.testing.assert_allclose(p.clearance_m,
                               p.radius_m + np.linspace(0.0, 0.2, cfg.horizon_steps + 1))


def test_sigma_bound_equals_the_largest_eigenvalue_on_tracker_covariances():
    trk = Tracker(TrackerConfig(cov_inflation_k_sigma_by_class=K))
    tr = syn.thrown_ball(2, bounce_once=True)
    for t, p in zip(tr.t_s, tr.pos_m, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        cov = trk.predict(float(t))[0].pos_cov_m2
        np.testing.assert_allclose(sigma_max_m(cov),
                                   np.sqrt(np.linalg.eigvalsh(cov)[:, -1]), rtol=1e-9)


def test_replaced_global_k_is_named():
    with pytest.raises(ValueError, match="cov_inflation_k_sigma_by_class"):
        TrackerConfig.from_mapping({"cov_inflation_k_sigma": 1.0})
