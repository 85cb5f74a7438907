"""Model of eq. 1: the numpy and casadi twins agree; signs and integrators behave."""

import casadi as ca
import numpy as np
import pytest

from planner.config import PlannerConfig
from planner.model import (
    GAIN_BOUNDS,
    NX,
    TAU_BOUNDS_S,
    ModelParams,
    euler_function,
    euler_np,
    reach_m,
    rk4_np,
    rollout_np,
    xdot_ca,
    xdot_np,
)

CFG = PlannerConfig()


def _xdot_ca_function() -> ca.Function:
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", 3)
    return ca.Function("f", [x, u], [xdot_ca(x, u, cfg=CFG)])


def test_twins_agree_on_random_states():
    rng = np.random.default_rng(0)
    f = _xdot_ca_function()
    step = euler_function(CFG)
    for _ in range(200):
        x = rng.uniform(-2, 2, NX)
        x[6:8] = rng.uniform(-0.8, 0.8, 2)
        u = np.array([rng.uniform(0, 15), *rng.uniform(-0.5, 0.5, 2)])
        np.testing.assert_allclose(np.array(f(x, u)).ravel(), xdot_np(x, u, cfg=CFG),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.array(step(x, u)).ravel(), euler_np(x, u, cfg=CFG),
                                   rtol=1e-12, atol=1e-12)


def test_hover_is_an_equilibrium():
    x = np.array([0.3, -0.2, 1.0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(xdot_np(x, np.array(CFG.u_ref), cfg=CFG), 0.0, atol=1e-12)


def test_sign_conventions():
    """Positive pitch accelerates north (+x); positive roll accelerates east (-y)."""
    g = CFG.gravity_m_s2
    a_pitch = xdot_np(np.array([0, 0, 1, 0, 0, 0, 0, 0.2]), np.array([g, 0, 0.2]), cfg=CFG)
    a_roll = xdot_np(np.array([0, 0, 1, 0, 0, 0, 0.2, 0]), np.array([g, 0.2, 0]), cfg=CFG)
    assert a_pitch[3] > 0.0 and abs(a_pitch[4]) < 1e-12
    assert a_roll[4] < 0.0 and abs(a_roll[3]) < 1e-12


def test_attitude_is_first_order_with_gain_and_time_constant():
    x = np.zeros(NX)
    u = np.array([CFG.gravity_m_s2, 0.1, -0.1])
    d = xdot_np(x, u, cfg=CFG)
    assert d[6] == pytest.approx(CFG.k_phi * 0.1 / CFG.tau_phi_s)
    assert d[7] == pytest.approx(-CFG.k_theta * 0.1 / CFG.tau_theta_s)


def test_rk4_is_accurate_and_euler_is_first_order():
    x0 = np.array([0, 0, 1, 0.5, -0.3, 0.1, 0.1, -0.1])
    u = np.array([10.5, 0.2, 0.15])
    x_fine = x0.copy()
    for _ in range(1000):
        x_fine = rk4_np(x_fine, u, 0.05 / 1000, cfg=CFG)
    x_rk4 = x0.copy()
    for _ in range(10):
        x_rk4 = rk4_np(x_rk4, u, 0.005, cfg=CFG)
    assert np.max(np.abs(x_rk4 - x_fine)) < 1e-9
    err_euler = np.max(np.abs(euler_np(x0, u, cfg=CFG) - x_fine))
    assert 1e-6 < err_euler < 1e-2


def test_rollout_matches_repeated_euler():
    u = np.tile([9.0, 0.05, -0.05], (5, 1))
    xs = rollout_np(np.zeros(NX), u, cfg=CFG)
    x = np.zeros(NX)
    for k in range(5):
        x = euler_np(x, u[k], cfg=CFG)
        np.testing.assert_allclose(xs[k + 1], x)


def test_reach_bounds_every_path_the_input_box_allows():
    """Bang-bang and random inputs in the box, on the fastest and strongest model of the
    stable box, from random velocities: the displacement over 2 s stays within reach_m,
    and the bound is not loose by more than a factor of two on the hardest of them."""
    rng = np.random.default_rng(5)
    fast = ModelParams(TAU_BOUNDS_S[0], TAU_BOUNDS_S[0], GAIN_BOUNDS[1], GAIN_BOUNDS[1],
                       (0.0, 0.0, 0.0))
    lo, hi = np.array(CFG.u_min), np.array(CFG.u_max)
    worst = 0.0
    for trial in range(60):
        x = np.zeros(NX)
        x[3:6] = rng.normal(0.0, 1.5, 3)
        speed = float(np.linalg.norm(x[3:6]))
        x0 = x.copy()
        u = np.where(rng.random(3) < 0.5, lo, hi) if trial % 2 else rng.uniform(lo, hi)
        for k in range(40):
            if trial % 2 == 0 and k % 5 == 0:
                u = rng.uniform(lo, hi)
            x = rk4_np(x, u, CFG.ts_s, cfg=CFG, model=fast)
        moved = float(np.linalg.norm(x[:3] - x0[:3]))
        bound = reach_m(CFG, speed, 40 * CFG.ts_s)
        assert moved <= bound, (trial, moved, bound)
        worst = max(worst, moved / bound)
    assert worst > 0.5
