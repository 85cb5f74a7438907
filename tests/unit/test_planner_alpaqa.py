"""alpaqa PANOC + ALM back-end: same answer as the default, limits held, safe closed loop.

alpaqa is an optional extra (it pins its own casadi and compiles C at first use), outside
CI's default install; these tests run where it is installed.
"""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("alpaqa")

from planner import Planner, PlannerConfig, available_backends
from planner.backends import BACKEND_CLASSES
from planner.backends.alpaqa_panoc import (
    ALM_DUAL_TOL_M,
    AlpaqaPanoc,
    cache_dir,
)
from planner.backends.rti import SqpRtiHpipm
from planner.bench import R_OBS_M, closed_loop, obstacle_positions
from planner.problem import Problem

CFG = PlannerConfig(max_obstacles=2, fallback_backends=())
N = CFG.horizon_steps
RATE_TOL_RAD = 10 * ALM_DUAL_TOL_M  # ALM's own rate residual, before the final clipping


@pytest.fixture(scope="module")
def problem():
    return Problem(CFG)


@pytest.fixture(scope="module")
def alpaqa_backend(problem):
    return AlpaqaPanoc(CFG, problem)


def _projectile_case(problem, t_s: float = 0.0):
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u = np.array(CFG.u_ref)
    j = np.arange(N + 1)
    obs = np.zeros((2, N + 1, 3))
    obs[0] = obstacle_positions(t_s + j * CFG.ts_s, 1, CFG.gravity_m_s2)[0]
    clr = np.zeros((2, N + 1))
    clr[0] = R_OBS_M + CFG.safety_radius_max_m * j / N
    act = np.array([True, False])
    p = problem.pack(x0, u, x0, *problem.pack_obstacles(obs, clr, act))
    z = np.tile(np.concatenate([x0, u]), (N + 1, 1))
    w = np.tile(np.concatenate([u, [0.0]]), (N, 1))
    return p, problem.layout.stack(z, w)


def test_registered_and_cached_outside_the_repo():
    assert "alpaqa_panoc" in available_backends()
    assert available_backends()[0] == "sqp_rti_hpipm"
    assert BACKEND_CLASSES["alpaqa_panoc"] is AlpaqaPanoc
    repo = __file__.rsplit("/tests/", 1)[0]
    assert not str(cache_dir().resolve()).startswith(repo)


def test_agrees_with_the_default_backend(problem, alpaqa_backend):
    p, guess = _projectile_case(problem)
    rti = SqpRtiHpipm(replace(CFG, rti_margin_m=0.0), problem)
    v = guess
    for _ in range(10):  # iterate the real-time scheme to convergence
        r_rti = rti.solve(v, p, 1000.0, shift_duals=False)
        assert r_rti.ok, r_rti.reason
        v = r_rti.v
    assert r_rti.max_clearance_violation_m <= 1e-4
    # the problem is nonconvex (pass above or below the ball): start in RTI's basin
    alpaqa_backend.reset()
    r = alpaqa_backend.solve(r_rti.v, p, 2000.0, shift_duals=False)
    assert r.ok, r.reason
    assert alpaqa_backend.last_status == "Converged"
    assert r.max_clearance_violation_m <= ALM_DUAL_TOL_M
    np.testing.assert_allclose(r.u_traj, r_rti.u_traj, atol=1e-3)
    assert r.cost == pytest.approx(r_rti.cost, rel=5e-4)


def test_box_exact_and_rates_within_tolerance(problem, alpaqa_backend):
    lo, hi = np.array(CFG.u_min), np.array(CFG.u_max)
    dmax = np.array([CFG.dphi_max_rad, CFG.dtheta_max_rad])
    # a far reference drives the inputs into the box and the rate limits
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    x_ref = np.array([3.0, -3.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u_prev = np.array([CFG.gravity_m_s2, 0.2, -0.2])
    obs = np.zeros((2, N + 1, 3))
    clr = np.zeros((2, N + 1))
    act = np.zeros(2, dtype=bool)
    p = problem.pack(x0, u_prev, x_ref, *problem.pack_obstacles(obs, clr, act))
    z = np.tile(np.concatenate([x0, u_prev]), (N + 1, 1))
    w = np.tile(np.concatenate([u_prev, [0.0]]), (N, 1))
    alpaqa_backend.reset()
    r = alpaqa_backend.solve(problem.layout.stack(z, w), p, 2000.0, shift_duals=False)
    assert r.ok, r.reason
    u = r.u_traj
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.isclose(u[:, 0], hi[0]).any() or np.isclose(u[:, 0], lo[0]).any()
    steps = np.abs(np.diff(np.vstack([u_prev, u])[:, 1:], axis=0))
    assert np.all(steps <= dmax + 1e-12)
    assert np.isclose(steps, dmax, atol=1e-6).any()  # the rate limit binds somewhere
    assert alpaqa_backend.raw_rate_violation_rad <= RATE_TOL_RAD


def test_closed_loop_projectile_keeps_distance(problem):
    cfg = replace(PlannerConfig(), fallback_backends=())
    planner = Planner(cfg, backends=[AlpaqaPanoc(cfg, Problem(cfg))])
    run = closed_loop(planner, 1)
    assert run["min_distance_m"] >= R_OBS_M
    assert max(run["rate"]) <= 1e-9
    assert sum(s == "ok" for s in run["statuses"]) >= 0.9 * len(run["statuses"])
