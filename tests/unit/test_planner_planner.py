"""Planner behaviour: hover, limits, the projectile run, fallbacks and input validation."""

import time

import numpy as np
import pytest

from planner import Planner, PlannerConfig
from planner.backends.base import Backend
from planner.backends.rti import SqpRtiHpipm
from planner.bench import R_OBS_M, closed_loop, obstacle_positions
from planner.model import rk4_np
from planner.problem import Problem

CFG = PlannerConfig()
N, M = CFG.horizon_steps, CFG.max_obstacles
HOVER_X = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
U_MIN, U_MAX = np.array(CFG.u_min), np.array(CFG.u_max)
DMAX = np.array([CFG.dphi_max_rad, CFG.dtheta_max_rad])
TOL = 1e-9


@pytest.fixture(scope="module")
def planner() -> Planner:
    pl = Planner(CFG)
    return pl


def no_obstacles():
    return np.zeros((M, N + 1, 3)), np.zeros((M, N + 1)), np.zeros(M, dtype=bool)


def assert_valid(plan, u_prev):
    assert np.all(np.isfinite(plan.u0)) and np.all(np.isfinite(plan.u_traj))
    assert np.all(np.isfinite(plan.x_traj))
    assert plan.u_traj.shape == (N, 3) and plan.x_traj.shape == (N + 1, 8)
    assert np.all(plan.u_traj >= U_MIN - TOL) and np.all(plan.u_traj <= U_MAX + TOL)
    np.testing.assert_array_equal(plan.u0, plan.u_traj[0])
    assert np.all(np.abs(plan.u0[1:] - u_prev[1:]) <= DMAX + TOL)
    steps = np.abs(np.diff(plan.u_traj[:, 1:], axis=0))
    assert np.all(steps <= DMAX + 1e-6)


def test_no_obstacle_converges_to_hover(planner):
    planner.reset()
    x = np.array([0.4, -0.3, 0.7, 0.2, 0.0, -0.1, 0.05, -0.05])
    u_prev = np.array(CFG.u_ref)
    for _ in range(120):
        plan = planner.solve(x, u_prev, HOVER_X, *no_obstacles())
        assert plan.ok, plan.status
        assert_valid(plan, u_prev)
        for _ in range(10):
            x = rk4_np(x, plan.u0, 0.005, cfg=CFG)
        u_prev = np.array(plan.u0)
    np.testing.assert_allclose(plan.u0, CFG.u_ref, atol=2e-3)
    np.testing.assert_allclose(x[:3], HOVER_X[:3], atol=2e-2)
    assert plan.max_clearance_violation_m == 0.0


def test_hover_plan_at_rest_is_hover(planner):
    planner.reset()
    plan = planner.solve(HOVER_X, np.array(CFG.u_ref), HOVER_X, *no_obstacles())
    np.testing.assert_allclose(plan.u_traj, np.tile(CFG.u_ref, (N, 1)), atol=1e-6)
    np.testing.assert_allclose(plan.x_traj, np.tile(HOVER_X, (N + 1, 1)), atol=1e-6)
    assert plan.backend == "sqp_rti_hpipm" and plan.status == "ok"


def test_far_goto_respects_box_and_rate_limits(planner):
    planner.reset()
    x, u_prev = HOVER_X.copy(), np.array(CFG.u_ref)
    ref = np.array([4.0, -3.0, 2.5, 0, 0, 0, 0, 0])
    saturated = False
    for _ in range(40):
        plan = planner.solve(x, u_prev, ref, *no_obstacles())
        assert_valid(plan, u_prev)
        saturated |= bool(np.any(np.abs(plan.u_traj[:, 1:]) > 0.35 - 1e-6))
        for _ in range(10):
            x = rk4_np(x, plan.u0, 0.005, cfg=CFG)
        u_prev = np.array(plan.u0)
    assert saturated  # the limits were actually in play


def test_projectile_run_clears_every_sphere(planner):
    run = closed_loop(planner, 2)
    assert run["min_distance_m"] >= R_OBS_M
    assert max(run["viol"]) <= 1e-3
    assert max(run["rate"]) <= 1e-9
    assert all(s == "ok" for s in run["statuses"])


@pytest.mark.parametrize("t0_s", [0.0, 0.2])
def test_predicted_trajectory_clears_spheres(planner, t0_s):
    """First plan for the projectile, seen at launch or late (0.55 s before it passes).
    The plan's quality, not its time: a long deadline, so that a loaded machine (or the
    background loading of a cold cache) cannot cut the iterations short."""
    planner.reset()
    j = np.arange(N + 1)
    obs, clr, act = no_obstacles()
    obs[0] = obstacle_positions(t0_s + j * CFG.ts_s, 1, CFG.gravity_m_s2)[0]
    clr[0] = R_OBS_M + CFG.safety_radius_max_m * j / N
    act[0] = True
    plan = planner.solve(HOVER_X, np.array(CFG.u_ref), HOVER_X, obs, clr, act,
                         deadline_ms=1e4)
    d = np.linalg.norm(plan.x_traj[1:, :3] - obs[0, 1:], axis=1) - clr[0, 1:]
    assert plan.ok and np.min(d) >= -1e-4
    assert plan.max_clearance_violation_m == pytest.approx(max(0.0, -np.min(d)), abs=1e-9)


def test_inactive_slots_are_ignored_even_if_garbage(planner):
    planner.reset()
    obs, clr, act = no_obstacles()
    obs[3] = np.nan
    clr[3] = -5.0
    plan = planner.solve(HOVER_X, np.array(CFG.u_ref), HOVER_X, obs, clr, act)
    assert plan.ok
    np.testing.assert_allclose(plan.u0, CFG.u_ref, atol=1e-6)


def test_fewer_slots_than_max_are_accepted(planner):
    planner.reset()
    plan = planner.solve(HOVER_X, np.array(CFG.u_ref), HOVER_X, np.zeros((0, N + 1, 3)),
                         np.zeros((0, N + 1)), np.zeros(0, dtype=bool))
    assert plan.ok


def test_u_prev_outside_box_still_gives_valid_u0(planner):
    planner.reset()
    u_prev = np.array([20.0, 0.9, -0.9])
    plan = planner.solve(HOVER_X, u_prev, HOVER_X, *no_obstacles())
    assert_valid(plan, np.clip(u_prev, U_MIN, U_MAX))


def test_wild_state_is_clipped_not_raised(planner):
    planner.reset()
    x = np.array([0, 0, 1, 60.0, 0, 0, 2.5, -2.5])
    plan = planner.solve(x, np.array(CFG.u_ref), HOVER_X, *no_obstacles())
    assert_valid(plan, np.array(CFG.u_ref))
    assert planner.stats["state_clipped"] >= 1


# ----------------------------------------------------------------- failures
class Raising(Backend):
    name = "raising"

    def solve(self, v_guess, p, budget_ms, shift_duals):
        raise RuntimeError("numerical trouble")


class NanBackend(SqpRtiHpipm):
    name = "nan"

    def solve(self, v_guess, p, budget_ms, shift_duals):
        res = super().solve(v_guess, p, budget_ms, shift_duals)
        return self.result(np.full_like(res.v, np.nan), p, True, "ok", 1)


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem(CFG)


def _run_short(pl, steps=6):
    x, u_prev = HOVER_X.copy(), np.array([9.0, 0.1, -0.1])
    j = np.arange(N + 1)
    obs, clr, act = no_obstacles()
    clr[0] = R_OBS_M + CFG.safety_radius_max_m * j / N
    act[0] = True
    plans = []
    for k in range(steps):
        obs[0] = obstacle_positions(k * CFG.ts_s + j * CFG.ts_s, 1, CFG.gravity_m_s2)[0]
        plan = pl.solve(x, u_prev, HOVER_X, obs, clr, act)
        assert_valid(plan, u_prev)
        plans.append(plan)
        x = rk4_np(x, plan.u0, CFG.ts_s, cfg=CFG)
        u_prev = np.array(plan.u0)
    return plans


def test_raising_backend_falls_back_to_shifted_plan(problem):
    pl = Planner(CFG, backends=[Raising(CFG, problem)])
    plans = _run_short(pl)
    assert all(not p.ok and p.status.startswith("fallback:shifted:") for p in plans)
    assert all(p.backend == "shifted" for p in plans)
    assert pl.stats["exceptions"] == len(plans)


def test_nan_backend_never_returns_nan(problem):
    pl = Planner(CFG, backends=[NanBackend(CFG, problem)])
    plans = _run_short(pl, 3)
    assert all(p.status.startswith("fallback:shifted:nan") for p in plans)


def test_failing_primary_falls_back_to_next_backend(problem):
    from planner.backends.nlp import IpoptBackend
    cfg = PlannerConfig(deadline_ms=2000.0)  # ipopt needs more than 40 ms from a cold start
    pl = Planner(cfg, backends=[Raising(cfg, problem), IpoptBackend(cfg, problem)])
    plans = _run_short(pl, 3)
    assert all(p.status.startswith("fallback:ipopt:") and p.backend == "ipopt" for p in plans)
    assert all(not p.ok for p in plans)


def test_tiny_deadline_is_flagged_and_valid(problem):
    cfg = PlannerConfig(deadline_ms=1e-3)
    pl = Planner(cfg, backends=[SqpRtiHpipm(cfg, problem)])
    plans = _run_short(pl, 4)
    assert all(p.status == "late" and not p.ok for p in plans)
    assert all(p.solve_ms > cfg.deadline_ms for p in plans)


# ----------------------------------------------------------------- bad input
def _args():
    obs, clr, act = no_obstacles()
    return dict(x=HOVER_X.copy(), u_prev=np.array(CFG.u_ref), x_ref=HOVER_X.copy(),
                obs_pos_m=obs, clearance_m=clr, active=act)


def _bad(field, value):
    a = _args()
    a[field] = value
    return a


def _active_with(field, value):
    a = _args()
    a["active"][0] = True
    a["clearance_m"][0] = 0.5
    a[field][0, 5] = value
    return a


@pytest.mark.parametrize(("field", "kwargs"), [
    ("x", _bad("x", np.zeros(7))),
    ("x", _bad("x", np.array([0, 0, np.nan, 0, 0, 0, 0, 0]))),
    ("u_prev", _bad("u_prev", np.array([9.81, np.inf, 0]))),
    ("x_ref", _bad("x_ref", np.zeros((8, 1)))),
    ("obs_pos_m", _bad("obs_pos_m", np.zeros((M, N, 3)))),
    ("obs_pos_m", _bad("obs_pos_m", np.zeros((M + 1, N + 1, 3)))),
    ("clearance_m", _bad("clearance_m", np.zeros((M, N)))),
    ("active", _bad("active", np.zeros(M - 1, dtype=bool))),
    ("active", _bad("active", np.full(M, 0.5))),
    ("obs_pos_m", _active_with("obs_pos_m", np.nan)),
    ("clearance_m", _active_with("clearance_m", -0.1)),
    ("clearance_m", _active_with("clearance_m", np.inf)),
])
def test_bad_input_raises_value_error_naming_the_field(planner, field, kwargs):
    before = planner.stats["solves"]
    with pytest.raises(ValueError, match=field):
        planner.solve(**kwargs)
    assert planner.stats["solves"] == before


class OutOfBox(SqpRtiHpipm):
    name = "out_of_box"

    def solve(self, v_guess, p, budget_ms, shift_duals):
        res = super().solve(v_guess, p, budget_ms, shift_duals)
        res.u_traj[0] = [20.0, 0.3, -0.3]
        return res


def test_out_of_limits_u0_is_projected_and_flagged(problem):
    pl = Planner(CFG, backends=[OutOfBox(CFG, problem)])
    u_prev = np.array(CFG.u_ref)
    plan = pl.solve(HOVER_X, u_prev, HOVER_X, *no_obstacles())
    assert plan.status.endswith("+u0_projected") and not plan.ok
    np.testing.assert_allclose(plan.u0, [U_MAX[0], 0.08, -0.08])
    assert_valid(plan, u_prev)


def test_mismatched_plant_with_latency_and_noise_stays_valid(planner):
    """Weaker motors, faster attitude loop, one step of latency, noisy state."""
    from dataclasses import replace
    plant = replace(CFG, tau_phi_s=0.3, tau_theta_s=0.3, drag_1_s=(0.2, 0.2, 0.3))
    rng = np.random.default_rng(1)
    planner.reset()
    j = np.arange(N + 1)
    obs, clr, act = no_obstacles()
    clr[:2] = R_OBS_M + CFG.safety_radius_max_m * j / N
    act[:2] = True
    x, u_prev, u_applied = HOVER_X.copy(), np.array(CFG.u_ref), np.array(CFG.u_ref)
    min_d = np.inf
    for k in range(60):
        obs[:2] = obstacle_positions(k * CFG.ts_s + j * CFG.ts_s, 2, CFG.gravity_m_s2)
        x_meas = x + rng.normal(0, [0.01] * 3 + [0.05] * 3 + [0.01] * 2)
        plan = planner.solve(x_meas, u_prev, HOVER_X, obs, clr, act)
        assert_valid(plan, u_prev)
        for s in range(10):
            u_eff = u_applied * np.array([0.9, 1.0, 1.0])
            x = rk4_np(x, u_eff, 0.005, cfg=plant)
            t = k * CFG.ts_s + (s + 1) * 0.005
            p_obs = obstacle_positions(np.array([t]), 2, CFG.gravity_m_s2)[:, 0]
            min_d = min(min_d, float(np.min(np.linalg.norm(p_obs - x[:3], axis=1))))
        u_applied = np.array(plan.u0)  # applied one step late
        u_prev = np.array(plan.u0)
    assert min_d >= R_OBS_M - 0.05
    assert planner.stats["exceptions"] == 0


def test_unavoidable_obstacle_gives_valid_plan_and_reports_violation(planner):
    """An obstacle already on the vehicle: the slack keeps the QP feasible."""
    planner.reset()
    obs, clr, act = no_obstacles()
    obs[0] = HOVER_X[:3] + np.array([0.05, 0.0, 0.0])
    clr[0] = 0.6
    act[0] = True
    plan = planner.solve(HOVER_X, np.array(CFG.u_ref), HOVER_X, obs, clr, act)
    assert_valid(plan, np.array(CFG.u_ref))
    assert plan.max_clearance_violation_m > 0.1
    assert planner.stats["exceptions"] == 0


def test_far_reference_gives_valid_plans(planner):
    planner.reset()
    x, u_prev = HOVER_X.copy(), np.array(CFG.u_ref)
    ref = np.array([60.0, -40.0, 30.0, 0, 0, 0, 0, 0])
    for _ in range(5):
        plan = planner.solve(x, u_prev, ref, *no_obstacles())
        assert_valid(plan, u_prev)
        x = rk4_np(x, plan.u0, CFG.ts_s, cfg=CFG)
        u_prev = np.array(plan.u0)
    assert plan.u0[0] == pytest.approx(U_MAX[0])  # climbing at full thrust


def test_random_situations_always_give_valid_plans(planner):
    rng = np.random.default_rng(7)
    planner.reset()
    for _ in range(80):
        x = np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3),
                            rng.uniform(-0.6, 0.6, 2)])
        u_prev = rng.uniform(U_MIN, U_MAX)
        obs, clr, act = no_obstacles()
        k = int(rng.integers(0, M + 1))
        act[:k] = True
        start = x[:3] + rng.uniform(-1.5, 1.5, (k, 3))
        vel = rng.uniform(-4, 4, (k, 3))
        t = np.arange(N + 1)[None, :, None] * CFG.ts_s
        obs[:k] = start[:, None, :] + vel[:, None, :] * t
        clr[:k] = rng.uniform(0.2, 0.8, (k, 1))
        plan = planner.solve(x, u_prev, HOVER_X, obs, clr, act)
        assert_valid(plan, u_prev)
        assert np.isfinite(plan.cost) and np.isfinite(plan.max_clearance_violation_m)
    assert planner.stats["exceptions"] == 0


def test_identified_model_is_a_parameter_not_a_rebuild(planner):
    """The plan's prediction follows the model passed at solve time, same Planner object."""
    from planner.model import ModelParams, rollout_np

    x = np.array([0.3, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u_prev = np.array(CFG.u_ref)
    fast = ModelParams(0.15, 0.15, 0.6, 0.6, (0.4, 0.4, 0.5))
    plans = {}
    for name, model in (("config", None), ("fast", fast)):
        planner.reset()
        plans[name] = planner.solve(x, u_prev, HOVER_X, *no_obstacles(), model=model)
        assert_valid(plans[name], u_prev)
    for name, model in (("config", ModelParams.from_config(CFG)), ("fast", fast)):
        plan = plans[name]
        np.testing.assert_allclose(plan.x_traj, rollout_np(x, plan.u_traj, cfg=CFG, model=model),
                                   atol=1e-8)
    # a weaker attitude gain asks for more tilt to correct the same offset
    assert abs(plans["fast"].u_traj[:10, 2]).max() > abs(plans["config"].u_traj[:10, 2]).max()


def test_unstable_estimate_is_clipped_into_the_stable_box(planner):
    from planner.model import TAU_BOUNDS_S, ModelParams

    planner.reset()
    bad = ModelParams(1e-4, float("nan"), -3.0, 50.0, (-1.0, 0.1, 1e3))
    x = np.array([0.3, -0.2, 1.2, 0.5, 0.0, 0.0, 0.1, 0.0])
    u_prev = np.array(CFG.u_ref)
    for _ in range(20):
        plan = planner.solve(x, u_prev, HOVER_X, *no_obstacles(), model=bad)
        assert_valid(plan, u_prev)
        assert np.abs(plan.x_traj).max() < 50.0  # the prediction stays bounded
        x = rk4_np(x, plan.u0, CFG.ts_s, cfg=CFG)
        u_prev = plan.u0
    assert planner.stats["model_clipped"] >= 20
    clipped = bad.bounded()
    assert clipped.tau_phi_s == TAU_BOUNDS_S[0] and clipped.is_bounded()


class Recording(SqpRtiHpipm):
    """The default back-end, noting the time budget of every solve it is given."""

    name = "recording"

    def __init__(self, cfg, problem):
        super().__init__(cfg, problem)
        self.budgets_ms = []
        self.called_s = []

    def solve(self, v_guess, p, budget_ms, shift_duals):
        self.budgets_ms.append(budget_ms)
        self.called_s.append(time.perf_counter())
        return super().solve(v_guess, p, budget_ms, shift_duals)


def test_escape_starts_share_the_deadline_while_plans_fail(problem):
    """On the wall clock: the first plan that cannot keep its clearance had the whole
    deadline; while plans keep failing, the first solve gets its part of the escape share
    (one of 1 + the number of starts) and the starts no more than the rest; a feasible plan gives
    the deadline back."""
    from planner.planner import ESCAPE_SHARE, ESCAPE_SIGNS
    be = Recording(CFG, problem)
    pl = Planner(CFG, backends=[be])
    obs, clr, act = no_obstacles()
    clr[0], act[0] = 0.5, True
    obs[0] = np.linspace([0.4, 0.0, 1.0], [-7.6, 0.0, 1.0], N + 1)  # on the vehicle in 0.1 s
    u = np.array(CFG.u_ref)
    share = ESCAPE_SHARE * CFG.deadline_ms
    be.budgets_ms.clear()
    first = pl.solve(HOVER_X, u, HOVER_X, obs, clr, act)
    assert first.max_clearance_violation_m > CFG.escape_trigger_m
    assert be.budgets_ms[0] > 0.9 * CFG.deadline_ms
    for _ in range(3):
        be.budgets_ms.clear()
        be.called_s.clear()
        plan = pl.solve(HOVER_X, u, HOVER_X, obs, clr, act)
        assert_valid(plan, u)
        assert be.budgets_ms[0] <= share / (1 + len(ESCAPE_SIGNS)) + 1e-9
        # no start is given time past the share (measured from the first solve's call; the
        # planner's clock starts earlier, the 0.5 ms allow for a preempted call in between)
        for t_s, budget in zip(be.called_s[1:], be.budgets_ms[1:], strict=True):
            assert (t_s - be.called_s[0]) * 1e3 + budget <= share + 0.5
    obs[0] = [3.0, 0.0, 1.0]  # far: the plan keeps its clearance
    pl.solve(HOVER_X, u, HOVER_X, obs, clr, act)
    be.budgets_ms.clear()
    pl.solve(HOVER_X, u, HOVER_X, obs, clr, act)
    # one solve with the deadline back: what is left of it when the back-end is called (on
    # a loaded machine the planner's own work before the call takes several ms), beyond
    # the escape share the failing plans had
    (budget,) = be.budgets_ms
    assert share < budget <= CFG.deadline_ms, budget


def test_a_planner_plans_before_everything_has_loaded(planner):
    """The constructor returns with the first slot variants; a solve that needs a larger
    one (five obstacles) at once waits for it and plans as a fully loaded planner does."""
    planner.wait_ready()
    fresh = Planner(CFG)
    obs, clr, act = no_obstacles()
    for i in range(5):
        obs[i] = [2.0 + 0.3 * i, 1.5 - 0.7 * i, 1.0]
        clr[i], act[i] = 0.5, True
    u = np.array(CFG.u_ref)
    planner.reset()
    plans = [pl.solve(HOVER_X, u, HOVER_X, obs, clr, act, deadline_ms=1e4)
             for pl in (fresh, planner)]
    assert all(p.ok for p in plans)
    np.testing.assert_allclose(plans[0].u_traj, plans[1].u_traj, atol=1e-9)
    assert fresh.wait_ready(120.0) and fresh.ready
    assert [b.name for b in fresh.backends] == [b.name for b in planner.backends]


def test_prewarm_changes_no_plan(planner):
    """A pre-warm before every solve (as the wall-clock loop runs it) leaves each plan
    exactly what it is without: it recomputes the last solve's parts on their inputs."""
    def run(prewarm: bool) -> list[np.ndarray]:
        planner.reset()
        planner.prewarm()  # nothing solved yet: nothing to warm, no error
        x, u_prev = HOVER_X.copy(), np.array(CFG.u_ref, dtype=float)
        j = np.arange(N + 1)
        clr = np.zeros((M, N + 1))
        clr[0] = R_OBS_M + CFG.safety_radius_max_m * j / N
        act = np.zeros(M, dtype=bool)
        act[0] = True
        obs = np.zeros((M, N + 1, 3))
        plans = []
        for k in range(20):
            obs[:1] = obstacle_positions((k + j) * CFG.ts_s, 1, CFG.gravity_m_s2)
            if prewarm:
                planner.prewarm()
            plan = planner.solve(x, u_prev, HOVER_X, obs, clr, act)
            plans.append(plan.u_traj.copy())
            for _ in range(10):
                x = rk4_np(x, plan.u0, CFG.ts_s / 10, cfg=CFG)
            u_prev = np.array(plan.u0)
        return plans

    without, with_prewarm = run(False), run(True)
    for a, b in zip(without, with_prewarm, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_deterministic_planner_waits_for_the_fallback_its_primary_needs(monkeypatch):
    """While the fallbacks load in the background a failing primary falls back to what
    has loaded (the wall clock), or, with ``deterministic`` (lockstep), waits for them:
    the same plan however far the loading got."""
    cfg = PlannerConfig(deadline_ms=2000.0)  # ipopt needs more than 40 ms from a cold start
    Planner(cfg).wait_ready()  # the disk cache holds the fallback from here on
    real = Planner._load_fallbacks

    def slow(self, names):
        time.sleep(1.5)
        real(self, names)

    monkeypatch.setattr(Planner, "_load_fallbacks", slow)
    statuses = {}
    for deterministic in (False, True):
        pl = Planner(cfg)
        assert [b.name for b in pl.backends] == ["sqp_rti_hpipm"]  # ipopt still loading
        pl.deterministic = deterministic
        monkeypatch.setattr(pl.backends[0], "solve", Raising.solve.__get__(pl.backends[0]))
        obs, clr, act = no_obstacles()
        # (lockstep passes a long deadline: the wait is not the fallback's time)
        plan = pl.solve(HOVER_X, np.array(cfg.u_ref), HOVER_X, obs, clr, act,
                        deadline_ms=1e4)
        assert_valid(plan, np.array(cfg.u_ref))
        statuses[deterministic] = plan.status
    assert statuses[False].startswith("fallback:shifted:")
    assert statuses[True].startswith("fallback:ipopt:")
