"""The steady horizontal disturbance estimate: converges, stays bounded, pauses."""

import dataclasses
import math

import numpy as np
import pytest

from companion.disturbance import DisturbanceConfig, DisturbanceEstimator
from planner import PlannerConfig
from planner.model import ModelParams, rk4_np

PCFG = PlannerConfig()
MODEL = ModelParams.from_config(PCFG)
G = PCFG.gravity_m_s2


def fly(dist, seconds=12.0, *, vel_noise=0.0, seed=0, cmd_std=0.02, dt=0.05, model=MODEL,
        truth=MODEL, est=None, near=lambda t: False, tilt_bias=(0.0, 0.0)):
    """A vehicle on eq. 1 with the true disturbance ``dist``, commanded around hover with
    small random tilts, measured every dt; returns the estimator and its estimates."""
    rng = np.random.default_rng(seed)
    est = est or DisturbanceEstimator(DisturbanceConfig(), PCFG)
    true = dataclasses.replace(truth, dist_m_s2=tuple(dist))
    x = np.zeros(8)
    out = []
    for k in range(round(seconds / dt)):
        t = k * dt
        meas = x.copy()
        meas[3:6] += rng.normal(0.0, vel_noise, 3) if vel_noise else 0.0
        out.append(est.update(t, meas, G, model, near=near(t)).copy())
        u = np.array([G, tilt_bias[0] + rng.normal(0.0, cmd_std),
                      tilt_bias[1] + rng.normal(0.0, cmd_std)])
        x = rk4_np(x, u, dt, cfg=PCFG, model=true)
    return est, np.array(out)


@pytest.mark.parametrize("dist", [(0.4, -0.3), (-1.2, 0.8), (0.0, 0.0)])
def test_the_estimate_converges_to_a_steady_disturbance(dist):
    _, d = fly(dist, vel_noise=0.02)
    np.testing.assert_allclose(d[-1], dist, atol=0.03)
    # a first-order low-pass: about two thirds of the way after one time constant
    k = round(DisturbanceConfig().time_constant_s / 0.05)
    if any(dist):
        share = float(np.dot(d[k], dist) / np.dot(dist, dist))
        assert 0.4 < share < 0.8, share


def test_the_attitude_model_does_not_leak_into_the_estimate():
    """Measured tilt, not the model's attitude response: a vehicle whose attitude is twice
    as slow and weaker than the model's reads the same disturbance."""
    slow = ModelParams(1.0, 0.9, 0.7, 0.8, MODEL.drag_1_s)
    _, d = fly((0.5, 0.2), truth=slow, cmd_std=0.05)
    np.testing.assert_allclose(d[-1], (0.5, 0.2), atol=0.03)


def test_the_estimate_is_bounded_and_refuses_non_finite_states():
    cfg = DisturbanceConfig(max_m_s2=0.5)
    est = DisturbanceEstimator(cfg, PCFG)
    fly((1.5, -1.5), est=est)
    np.testing.assert_allclose(est.estimate_m_s2, (0.5, -0.5))
    before = est.estimate_m_s2.copy()
    bad = np.full(8, np.nan)
    assert np.array_equal(est.update(100.0, bad, G, MODEL), before)
    assert np.array_equal(est.update(100.05, np.zeros(8), math.inf, MODEL), before)
    assert np.isfinite(est.estimate_m_s2).all()


def test_the_estimate_pauses_near_an_obstacle_and_in_a_manoeuvre():
    _, d = fly((0.6, 0.0), seconds=3.0, near=lambda t: True)
    assert not d.any()  # never clear of obstacles: never learnt
    est, _ = fly((0.6, 0.0), seconds=4.0)
    learnt = est.estimate_m_s2.copy()
    # a hard tilt (beyond max_tilt_rad) or thrust far from hover is not calm flight: states
    # that would read as a large disturbance leave the estimate where it was
    rng = np.random.default_rng(3)
    for t0, tilt, thrust in ((100.0, (0.4, -0.3), G), (200.0, (0.0, 0.0), 1.6 * G)):
        for k in range(40):
            x = np.concatenate([np.zeros(3), rng.normal(0.0, 2.0, 3), tilt])
            est.update(t0 + 0.05 * k, x, thrust, MODEL)
        np.testing.assert_array_equal(est.estimate_m_s2, learnt)
    # the same states in calm flight do move it (the gate, not the data, held it above)
    for k in range(40):
        x = np.concatenate([np.zeros(3), rng.normal(0.0, 2.0, 3), [0.0, 0.0]])
        est.update(1000.0 + 0.05 * k, x, G, MODEL)
    assert not np.allclose(est.estimate_m_s2, learnt, atol=0.1)


def test_disabled_it_stays_zero():
    _, d = fly((0.8, 0.8), est=DisturbanceEstimator(DisturbanceConfig(enabled=False), PCFG))
    assert not d.any()


@pytest.mark.parametrize("field, value", [
    ("time_constant_s", 0.0), ("max_m_s2", 5.0), ("max_tilt_rad", float("nan")),
    ("enabled", 1), ("max_gap_s", -1.0)])
def test_bad_config_is_refused(field, value):
    with pytest.raises(ValueError, match=f"disturbance.{field}"):
        DisturbanceConfig(**{field: value})
