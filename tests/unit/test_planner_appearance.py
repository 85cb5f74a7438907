"""The first solve after obstacles appear: bounded SQP iterations, a plan that clears them."""

from dataclasses import replace

import numpy as np
import pytest

from planner import Planner, PlannerConfig
from planner.bench import R_OBS_M, obstacle_positions

# Bound on the real-time iteration's linearisations in the first solve after 1 to 8 of the
# bench's obstacles appear at once (measured: 1 with one obstacle, 2 with more).
APPEARANCE_SQP_ITERATIONS = 2
CFG = replace(PlannerConfig(), fallback_backends=(), deadline_ms=1e4)  # load-independent


@pytest.fixture(scope="module")
def planner() -> Planner:
    pl = Planner(CFG)
    return pl


@pytest.mark.parametrize("count", [1, 2, 4, 8])
def test_first_solve_after_appearance(planner, count):
    n, m = CFG.horizon_steps, CFG.max_obstacles
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u = np.asarray(CFG.u_ref, dtype=float)
    j = np.arange(n + 1)
    obs = np.zeros((m, n + 1, 3))
    clr = np.zeros((m, n + 1))
    act = np.zeros(m, dtype=bool)
    planner.reset()
    for _ in range(3):  # hovering, nothing in sight: the warm start is the hover plan
        plan = planner.solve(x, u, x, obs, clr, act)
    assert plan.ok
    obs[:count] = obstacle_positions(j * CFG.ts_s, count, CFG.gravity_m_s2)
    clr[:count] = R_OBS_M + CFG.safety_radius_max_m * j / n
    act[:count] = True
    be = planner.backends[0]
    before = be.linearisations
    plan = planner.solve(x, u, x, obs, clr, act)
    assert plan.ok, plan.status
    assert be.linearisations - before <= APPEARANCE_SQP_ITERATIONS
    assert plan.max_clearance_violation_m <= CFG.rti_violation_tol_m
    d = np.linalg.norm(plan.x_traj[None, 1:, :3] - obs[:count, 1:], axis=2) - clr[:count, 1:]
    assert d.min() >= -CFG.rti_violation_tol_m
