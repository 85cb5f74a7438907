"""Baseline planners on their own: hover, nmpc-static, the potential field, the factory."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import (
    VARIANTS,
    ApfConfig,
    ApfPlanner,
    NoAvoidancePlanner,
    Planner,
    PlannerConfig,
    StaticObstaclePlanner,
    build_planner,
)
from planner.model import euler_np

CFG = PlannerConfig()
N, M = CFG.horizon_steps, CFG.max_obstacles
TS = CFG.ts_s
HOVER_X = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
U_HOVER = np.array(CFG.u_ref)
U_MIN, U_MAX = np.array(CFG.u_min), np.array(CFG.u_max)
DMAX = np.array([CFG.dphi_max_rad, CFG.dtheta_max_rad])
TOL = 1e-9


@pytest.fixture(scope="module")
def nmpc() -> Planner:
    pl = Planner(CFG)
    return pl


def obstacles(*tracks, clearance_m=0.45):
    """Slots from (start NWU, velocity) pairs: straight lines over the horizon."""
    obs = np.zeros((M, N + 1, 3))
    clr = np.zeros((M, N + 1))
    act = np.zeros(M, dtype=bool)
    t = np.arange(N + 1)[:, None] * TS
    for k, (p0, v) in enumerate(tracks):
        obs[k] = np.asarray(p0, float) + t * np.asarray(v, float)
        clr[k] = clearance_m + np.linspace(0.0, CFG.safety_radius_max_m, N + 1)
        act[k] = True
    return obs, clr, act


def cold(planner, *args):
    planner.reset()
    return planner.solve(*args)


# ------------------------------------------------------------------------------ hover


def test_hover_holds_and_ignores_obstacles(nmpc):
    hover = NoAvoidancePlanner(nmpc)
    near = obstacles(([0.5, 0.0, 1.0], [-2.0, 0.0, 0.0]))
    plan = cold(hover, HOVER_X, U_HOVER, HOVER_X, *near)
    free = cold(nmpc, HOVER_X, U_HOVER, HOVER_X, *obstacles())
    np.testing.assert_allclose(plan.u_traj, free.u_traj, atol=1e-8)
    np.testing.assert_allclose(plan.u0, U_HOVER, atol=1e-3)  # holds the reference
    avoid = cold(nmpc, HOVER_X, U_HOVER, HOVER_X, *near)
    assert np.abs(avoid.u_traj - plan.u_traj).max() > 1e-2  # the NMPC itself would move


# ------------------------------------------------------------------------ nmpc-static


def test_nmpc_static_equals_nmpc_on_frozen_obstacles(nmpc):
    static = StaticObstaclePlanner(nmpc)
    x = HOVER_X.copy()
    moving = obstacles(([2.0, 0.1, 1.0], [-3.0, 0.0, 0.0]))
    frozen = obstacles(([2.0, 0.1, 1.0], [0.0, 0.0, 0.0]))
    p_static = cold(static, x, U_HOVER, x, *moving)
    p_frozen = cold(nmpc, x, U_HOVER, x, *frozen)
    p_moving = cold(nmpc, x, U_HOVER, x, *moving)
    np.testing.assert_allclose(p_static.u_traj, p_frozen.u_traj, atol=1e-8)
    np.testing.assert_allclose(p_static.x_traj, p_frozen.x_traj, atol=1e-8)
    # the prediction matters: an obstacle 2 m away at 3 m/s is inside the horizon
    assert np.abs(p_moving.u_traj - p_static.u_traj).max() > 1e-2


def test_wrappers_share_the_nmpc_and_pass_its_validation(nmpc):
    static = StaticObstaclePlanner(nmpc)
    assert static.cfg is nmpc.cfg and static.stats is nmpc.stats
    with pytest.raises(ValueError, match="obs_pos_m"):
        static.solve(HOVER_X, U_HOVER, HOVER_X, np.zeros((M, 3)), np.zeros((M, N + 1)),
                     np.zeros(M, dtype=bool))
    with pytest.raises(ValueError, match="x: contains NaN"):
        NoAvoidancePlanner(nmpc).solve(np.full(8, np.nan), U_HOVER, HOVER_X, *obstacles())


# ------------------------------------------------------------------------------- apf


def closed_loop(apf, x, tracks, steps):
    """Fly the APF on its own model; returns the states and inputs."""
    u = U_HOVER.copy()
    xs, us = [x.copy()], []
    for k in range(steps):
        moved = [(np.asarray(p0) + k * TS * np.asarray(v), v) for p0, v in tracks]
        # the law's behaviour, not its timing: a loaded machine must not make it "late"
        plan = apf.solve(x, u, HOVER_X, *obstacles(*moved), deadline_ms=1e4)
        assert plan.ok and plan.backend == "apf"
        u = plan.u0
        x = euler_np(x, u, cfg=CFG)
        xs.append(x.copy())
        us.append(u.copy())
    return np.array(xs), np.array(us)


def test_apf_holds_without_obstacles_and_returns_to_the_reference():
    apf = ApfPlanner(CFG)
    plan = apf.solve(HOVER_X, U_HOVER, HOVER_X, *obstacles())
    np.testing.assert_allclose(plan.u_traj, np.tile(U_HOVER, (N, 1)), atol=1e-12)
    assert plan.max_clearance_violation_m == 0.0 and plan.status == "ok"
    x0 = HOVER_X + np.array([0.6, -0.4, 0.3, 0, 0, 0, 0, 0])
    xs, _ = closed_loop(apf, x0, [], 120)
    assert np.linalg.norm(xs[-1, :3] - HOVER_X[:3]) < 0.02
    assert np.abs(xs[-1, 3:6]).max() < 0.02


def test_apf_pushes_away_from_a_static_obstacle():
    apf = ApfPlanner(CFG)
    obstacle = ([0.6, 0.0, 1.0], [0.0, 0.0, 0.0])  # 0.15 m outside its clearance, to the north
    plan = apf.solve(HOVER_X, U_HOVER, HOVER_X, *obstacles(obstacle))
    assert plan.u0[2] < -0.05  # pitch towards -x (south), at the rate limit
    assert plan.u0[2] == pytest.approx(-CFG.dtheta_max_rad)
    xs, _ = closed_loop(apf, HOVER_X, [obstacle], 30)
    dist = np.linalg.norm(xs[:, :3] - obstacle[0], axis=1)
    assert np.all(np.diff(dist[:25]) >= 0.0) and dist[20] > dist[0] + 0.3
    assert xs[20, 0] < -0.3 and abs(xs[:, 1]).max() < 1e-9  # straight away (south)


def test_apf_ignores_an_obstacle_beyond_its_influence():
    apf = ApfPlanner(CFG)
    far = obstacles(([3.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(apf.solve(HOVER_X, U_HOVER, HOVER_X, *far).u_traj,
                                  apf.solve(HOVER_X, U_HOVER, HOVER_X, *obstacles()).u_traj)


def test_apf_dodges_an_obstacle_thrown_at_it():
    """Head on at 4 m/s: repelled before the obstacle is within the influence distance."""
    apf = ApfPlanner(CFG)
    ball = ([2.5, 0.0, 1.0], [-4.0, 0.0, 0.0])
    plan = apf.solve(HOVER_X, U_HOVER, HOVER_X, *obstacles(ball))
    assert plan.u0[0] > U_HOVER[0] + 0.5  # up, across the approach (tie break)
    xs, _ = closed_loop(apf, HOVER_X, [ball], 25)
    t = np.arange(26) * TS
    ball_pos = np.asarray(ball[0]) + t[:, None] * np.asarray(ball[1])
    assert np.linalg.norm(xs[:, :3] - ball_pos, axis=1).min() > 0.45  # outside the clearance


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
       vel=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       att=st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2),
       u_prev=st.lists(finite, min_size=3, max_size=3),
       tracks=st.lists(st.tuples(st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
                                 st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3)),
                       max_size=4),
       clearance_m=st.floats(0.1, 1.0))
def test_apf_inputs_stay_in_the_box_and_the_rate_window(pos, vel, att, u_prev, tracks,
                                                         clearance_m):
    apf = ApfPlanner(CFG)
    x = np.array([pos[0], pos[1], 1.0 + pos[2], *vel, *att])
    u_p = U_MIN + (np.asarray(u_prev) + 1.0) / 2.0 * (U_MAX - U_MIN)
    plan = apf.solve(x, u_p, HOVER_X, *obstacles(*tracks, clearance_m=clearance_m))
    assert plan.ok, plan.status
    assert np.isfinite(plan.u_traj).all() and np.isfinite(plan.x_traj).all()
    assert plan.u_traj.shape == (N, 3) and plan.x_traj.shape == (N + 1, 8)
    np.testing.assert_array_equal(plan.u0, plan.u_traj[0])
    assert np.all(plan.u_traj >= U_MIN - TOL) and np.all(plan.u_traj <= U_MAX + TOL)
    steps = np.abs(np.diff(np.vstack([u_p, plan.u_traj])[:, 1:], axis=0))
    assert np.all(steps <= DMAX + TOL)
    assert plan.max_clearance_violation_m >= 0.0


def test_apf_validates_like_the_planner():
    apf = ApfPlanner(CFG)
    with pytest.raises(ValueError, match="u_prev"):
        apf.solve(HOVER_X, np.zeros(2), HOVER_X, *obstacles())
    obs, clr, act = obstacles(([1.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    obs[0, 3] = np.nan
    with pytest.raises(ValueError, match="obs_pos_m"):
        apf.solve(HOVER_X, U_HOVER, HOVER_X, obs, clr, act)


def test_apf_config_names_a_bad_gain():
    with pytest.raises(ValueError, match=r"ApfConfig\.influence_m"):
        ApfConfig(influence_m=0.0)
    with pytest.raises(ValueError, match=r"ApfConfig\.min_surface_distance_m"):
        ApfConfig(min_surface_distance_m=2.0)


# --------------------------------------------------------------------------- factory


def test_build_planner_reuses_one_nmpc(nmpc):
    built = {v: build_planner(v, CFG, shared=nmpc) for v in VARIANTS}
    assert built["nmpc"] is nmpc
    assert isinstance(built["nmpc-static"], StaticObstaclePlanner)
    assert isinstance(built["hover"], NoAvoidancePlanner)
    assert built["nmpc-static"].nmpc is nmpc and built["hover"].nmpc is nmpc
    assert isinstance(built["apf"], ApfPlanner)
    # a wrapper or an APF as the shared object: the same NMPC (or APF) is reused
    assert build_planner("nmpc", CFG, shared=built["hover"]) is nmpc
    assert build_planner("hover", CFG, shared=built["nmpc-static"]).nmpc is nmpc
    assert build_planner("apf", CFG, shared=built["apf"]) is built["apf"]
    with pytest.raises(ValueError, match="variant"):
        build_planner("rrt", CFG)
