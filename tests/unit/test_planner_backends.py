"""The back-ends solve the same problem: converged RTI, fatrop and ipopt agree."""

import numpy as np
import pytest

from planner import PlannerConfig, available_backends
from planner.backends.nlp import FatropBackend, IpoptBackend
from planner.backends.rti import SqpRtiHpipm, slot_variants
from planner.bench import R_OBS_M, obstacle_positions
from planner.problem import Problem

CFG = PlannerConfig(max_obstacles=2, deadline_ms=5000.0)
N = CFG.horizon_steps


@pytest.fixture(scope="module")
def setup():
    problem = Problem(CFG)
    lay = problem.layout
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u = np.array(CFG.u_ref)
    j = np.arange(N + 1)
    obs = np.zeros((2, N + 1, 3))
    obs[0] = obstacle_positions(j * CFG.ts_s, 1, CFG.gravity_m_s2)[0]
    clr = np.zeros((2, N + 1))
    clr[0] = R_OBS_M + CFG.safety_radius_max_m * j / N
    act = np.array([True, False])
    p = problem.pack(x0, u, x0, *problem.pack_obstacles(obs, clr, act))
    z = np.tile(np.concatenate([x0, u]), (N + 1, 1))
    w = np.tile(np.concatenate([u, [0.0]]), (N, 1))
    return problem, p, lay.stack(z, w)


def test_available_backends_lists_the_default_first():
    names = available_backends()
    assert names[0] == "sqp_rti_hpipm" and {"fatrop", "ipopt"} <= set(names)


def test_slot_variants():
    assert slot_variants(8) == (1, 2, 4, 8)
    assert slot_variants(5) == (1, 2, 4, 5)
    assert slot_variants(1) == (1,)


def test_backends_agree_on_the_projectile_problem(setup):
    problem, p, guess = setup
    from dataclasses import replace
    rti = SqpRtiHpipm(replace(CFG, rti_margin_m=0.0), problem)  # exact fixed point
    v = guess
    for _ in range(10):  # iterate the real-time scheme to convergence
        r_rti = rti.solve(v, p, 1000.0, shift_duals=False)
        assert r_rti.ok, r_rti.reason
        v = r_rti.v
    results = {"rti": r_rti}
    for cls in (FatropBackend, IpoptBackend):
        be = cls(CFG, problem)
        r = be.solve(r_rti.v, p, 5000.0, shift_duals=False)
        assert r.ok, (cls.name, r.reason)
        results[cls.name] = r
    for name, r in results.items():
        assert r.max_clearance_violation_m <= 1e-4, name
        assert r.max_rate_violation_rad <= 1e-6, name
    for name in ("fatrop", "ipopt"):
        np.testing.assert_allclose(results[name].u_traj, r_rti.u_traj, atol=2e-3)
        assert results[name].cost == pytest.approx(r_rti.cost, rel=1e-4)


def test_fast_path_matches_hpipm_and_steps_aside_when_constraints_bind():
    from dataclasses import replace

    from planner import Planner
    from planner.model import rk4_np
    cfg = PlannerConfig(max_obstacles=2, fallback_backends=())
    fast = Planner(cfg)
    slow = Planner(replace(cfg, rti_fast_path=False))
    x = np.array([0.3, -0.2, 0.9, 0.1, 0.0, 0.0, 0.0, 0.0])
    u = np.array(cfg.u_ref)
    ref = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
    obs = np.zeros((2, N + 1, 3))
    clr = np.zeros((2, N + 1))
    act = np.zeros(2, dtype=bool)
    for _ in range(10):  # small offset: no inequality active, the fast path answers
        a = fast.solve(x, u, ref, obs, clr, act)
        b = slow.solve(x, u, ref, obs, clr, act)
        np.testing.assert_allclose(a.u_traj, b.u_traj, atol=1e-5)
        x = rk4_np(x, a.u0, cfg.ts_s, cfg=cfg)
        u = np.array(a.u0)
    assert fast.backends[0].fast_solves >= 5 and slow.backends[0].fast_solves == 0
    far = np.array([3.0, 0.0, 1.0, 0, 0, 0, 0, 0])  # pitch saturates: HPIPM must answer
    before = fast.backends[0].fast_solves
    a = fast.solve(x, u, far, obs, clr, act)
    b = slow.solve(x, u, far, obs, clr, act)
    assert fast.backends[0].fast_solves == before
    np.testing.assert_allclose(a.u_traj, b.u_traj, atol=1e-5)


def test_active_slots_are_packed_into_the_smallest_variant(setup):
    problem, _, _ = setup
    rti = SqpRtiHpipm(CFG, problem)
    rng = np.random.default_rng(0)
    c = rng.normal(size=(N, 6))
    r = rng.random((N, 2))
    x0, u, ref = rng.normal(size=8), rng.normal(size=3), rng.normal(size=8)
    p = problem.pack(x0, u, ref, c, r, np.array([0.0, 1.0]))
    var, p_k = rti._compact(p)
    assert var.problem.layout.m == 1
    expected = var.problem.pack(x0, u, ref, c[:, 3:6], r[:, 1:2], np.array([1.0]))
    np.testing.assert_array_equal(p_k, expected)
    var, p_k = rti._compact(problem.pack(x0, u, ref, c, r, np.array([1.0, 1.0])))
    assert var.problem.layout.m == 2 and p_k.size == problem.n_p


def test_hover_lqr_gain_stabilises_the_linearised_model():
    import casadi as ca

    from planner.backends.feedback import hover_lqr_gain
    from planner.model import euler_ca
    cfg = PlannerConfig()
    k = hover_lqr_gain(cfg)
    x, u = ca.SX.sym("x", 8), ca.SX.sym("u", 3)
    f = euler_ca(x, u, cfg=cfg)
    ax = np.array(ca.Function("ax", [x, u], [ca.jacobian(f, x)])(np.zeros(8), cfg.u_ref))
    bx = np.array(ca.Function("bx", [x, u], [ca.jacobian(f, u)])(np.zeros(8), cfg.u_ref))
    a = np.zeros((11, 11))
    a[:8, :8] = ax
    b = np.zeros((11, 3))
    b[:8], b[8:] = bx, np.eye(3)
    assert np.max(np.abs(np.linalg.eigvals(a + b @ k))) < 1.0
    assert k[0, 2] < 0 and k[1, 1] > 0 and k[2, 0] < 0  # z, y, x errors: thrust, roll, pitch


def test_a_backend_that_is_not_installed_is_a_clear_error(monkeypatch):
    import planner.planner as pp
    from planner import Planner, PlannerConfig

    monkeypatch.setattr(pp, "BACKEND_CLASSES", {k: v for k, v in pp.BACKEND_CLASSES.items()
                                                if k != "alpaqa_panoc"})
    with pytest.raises(ValueError, match="backend: 'alpaqa_panoc' is not installed"):
        Planner(PlannerConfig(backend="alpaqa_panoc"))
