"""One copy of each formula: Problem's versions against explicit numpy ones."""

import casadi as ca
import numpy as np
import pytest

from planner import PlannerConfig
from planner.backends.base import shift_duals
from planner.model import NTHETA, NU, NX, ModelParams, xdot_np
from planner.problem import DIST_EPS_M2, Problem, all_finite, sphere_distance

CFG = PlannerConfig(horizon_steps=6, max_obstacles=2)
RNG = np.random.default_rng(7)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem(CFG)


def test_sphere_distance_is_the_smoothed_norm():
    d = ca.SX.sym("d", 3)
    f = ca.Function("dist", [d], [sphere_distance(d)])
    for v in RNG.normal(size=(20, 3)) * 3.0:
        assert float(f(v)) == pytest.approx(np.sqrt(v @ v + DIST_EPS_M2), rel=1e-15)
    assert float(f(np.zeros(3))) == pytest.approx(np.sqrt(DIST_EPS_M2))


def _project_explicit(u, u_prev):
    u = np.where(np.isfinite(u), u, CFG.u_ref)
    lim = np.array([np.inf, CFG.dphi_max_rad, CFG.dtheta_max_rad])
    lo = np.maximum(CFG.u_min, u_prev - lim)
    hi = np.minimum(CFG.u_max, u_prev + lim)
    return np.clip(u, lo, hi)


def test_input_projection_and_its_casadi_twin(problem):
    u, up = ca.SX.sym("u", NU), ca.SX.sym("up", NU)
    twin = ca.Function("proj", [u, up], [problem.limits.project_sym(u, up)])
    for _ in range(50):
        u_n = np.array(CFG.u_ref) + RNG.normal(size=3) * [4.0, 0.4, 0.4]
        up_n = np.array(CFG.u_ref) + RNG.normal(size=3) * [2.0, 0.2, 0.2]
        want = _project_explicit(u_n, up_n)
        np.testing.assert_array_equal(problem.limits.project(u_n, up_n), want)
        np.testing.assert_array_equal(np.array(twin(u_n, up_n)).ravel(), want)
    got = problem.limits.project(np.array([np.nan, np.inf, -0.01]), np.array(CFG.u_ref))
    np.testing.assert_array_equal(got, [CFG.gravity_m_s2, 0.0, -0.01])  # non-finite: hover


def test_named_offsets_slice_what_pack_wrote(problem):
    n, m = CFG.horizon_steps, CFG.max_obstacles
    x0, up, xr = RNG.normal(size=NX), RNG.normal(size=NU), RNG.normal(size=NX)
    c, r = RNG.normal(size=(n, 3 * m)), RNG.normal(size=(n, m))
    act = np.array([1.0, 0.0])
    model = ModelParams(0.3, 0.4, 0.9, 1.1, (0.1, 0.2, 0.3))
    p = problem.pack(x0, up, xr, c, r, act, model)
    o = problem.offsets
    assert p.size == o.size == problem.n_p
    np.testing.assert_array_equal(p[o.x0: o.x0 + NX], x0)
    np.testing.assert_array_equal(p[o.u_prev: o.u_prev + NU], up)
    np.testing.assert_array_equal(p[o.x_ref: o.x_ref + NX], xr)
    np.testing.assert_array_equal(p[o.theta: o.theta + NTHETA], model.as_vector())
    np.testing.assert_array_equal(p[o.c: o.r].reshape(3 * m, n).T, c)
    np.testing.assert_array_equal(p[o.r: o.active].reshape(m, n).T, r)
    np.testing.assert_array_equal(p[o.active:], act)
    sym = ca.Function("c", [problem.p], [problem.c, problem.r, problem.active])
    for a, b in zip(sym(p), (c, r, act), strict=True):
        np.testing.assert_array_equal(np.array(a).reshape(b.shape), b)


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_all_finite():
    assert all_finite(np.array([1e200, -1e200, 3.0]))  # the dot product overflows
    assert not all_finite(np.array([1.0, np.nan]))
    assert not all_finite(np.array([[np.inf, 0.0]]))
    assert all_finite(np.zeros(0))


def test_dual_shift_moves_one_stage_and_repeats_the_last():
    lam = np.arange(10.0)  # 4 stages of 2, then a tail of 2
    np.testing.assert_array_equal(shift_duals(lam, 2, 2), [2, 3, 4, 5, 6, 7, 6, 7, 8, 9])
    assert shift_duals(None, 2, 0) is None


def test_the_eq2_cost_is_the_papers_quadratic_form(problem):
    """Problem's stage and terminal cost (every back-end builds on them) against eq. 2
    written out: (x - x_ref)'Qx(x - x_ref) + (u - u_ref)'Qu(u - u_ref) + du'Qdu du, for a
    model without a disturbance (any attitude gains and drag)."""
    x, u, up = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("up", NU)
    f = ca.Function("c", [x, u, up, problem.x_ref, problem.theta],
                    [problem.stage_cost(x, u, up), problem.terminal_cost(x)])
    qx, qu, qdu = (np.diag(q) for q in (CFG.q_x, CFG.q_u, CFG.q_du))
    for _ in range(10):
        xv, xr = RNG.normal(size=NX), RNG.normal(size=NX)
        uv, upv = RNG.normal(size=NU) + CFG.u_ref, RNG.normal(size=NU) + CFG.u_ref
        model = ModelParams(*RNG.uniform(0.2, 1.2, 4), tuple(RNG.uniform(0.0, 1.0, 3)))
        stage, term = (float(v) for v in f(xv, uv, upv, xr, model.as_vector()))
        ex, eu, du = xv - xr, uv - np.asarray(CFG.u_ref), uv - upv
        assert stage == pytest.approx(ex @ qx @ ex + eu @ qu @ eu + du @ qdu @ du, rel=1e-12)
        assert term == pytest.approx(ex @ qx @ ex, rel=1e-12)


def test_the_cost_references_the_hover_that_holds_against_the_disturbance(problem):
    """With a disturbance the cost's references are the model's rest: at x_ref's position
    with the referenced tilt and input, eq. 1 (disturbance included) neither accelerates
    nor turns, so a hold in a steady wind costs no offset."""
    refs = ca.Function("refs", [problem.x_ref, problem.theta], list(problem.references()))
    for _ in range(10):
        dist = tuple(RNG.choice([-1.0, 1.0], 2) * RNG.uniform(0.5, 2.0, 2))
        model = ModelParams(*RNG.uniform(0.2, 1.2, 4), tuple(RNG.uniform(0.0, 1.0, 3)), dist)
        xr = np.concatenate([RNG.normal(size=3), np.zeros(5)])
        x_ref, u_ref = (np.asarray(v, dtype=float).ravel()
                        for v in refs(xr, model.as_vector()))
        np.testing.assert_allclose(x_ref[:6], xr[:6])
        assert np.hypot(x_ref[6], x_ref[7]) > 0.05  # tilted into the wind
        np.testing.assert_allclose(xdot_np(x_ref, u_ref, cfg=CFG, model=model), 0.0, atol=1e-12)
    still = ModelParams(0.5, 0.5, 1.0, 1.0, (0.1, 0.1, 0.2))
    x_ref, u_ref = (np.asarray(v, dtype=float).ravel() for v in refs(np.zeros(NX),
                                                                     still.as_vector()))
    np.testing.assert_allclose(u_ref, CFG.u_ref, atol=1e-15)  # eq. 2's level hover
    np.testing.assert_allclose(x_ref, 0.0, atol=1e-15)
