"""The Riccati fast path: the equality QP's solution against a dense KKT solve of the same
QP, its check against the dropped inequalities, and the structure it refuses."""

import casadi as ca
import numpy as np
import pytest

from planner import Planner, PlannerConfig
from planner.backends import riccati
from planner.backends.active_set import ineq_rows
from planner.model import NU
from planner.problem import NZ


@pytest.fixture(scope="module")
def variant():
    pl = Planner(PlannerConfig(max_obstacles=2, fallback_backends=()))
    return pl.backends[0].variants[2]


def _linearise(var, seed: int) -> None:
    """The variant's linearisation at a random point near hover (z_0 fixed to x0)."""
    rng = np.random.default_rng(seed)
    lay, off = var.problem.layout, var.problem.offsets
    p = np.zeros(var.lin.ins[1].size)
    p[off.x0: off.x0 + 8] = [0.1, -0.2, 1.0, 0.3, 0.0, -0.1, 0.05, -0.02]
    p[off.u_prev: off.u_prev + NU] = [9.81, 0.01, 0.0]
    p[off.x_ref + 2] = 1.0
    p[off.theta: off.theta + 7] = [0.2, 0.2, 1.0, 1.0, 0.1, 0.1, 0.2]
    v = np.zeros(lay.n_var)
    for k in range(lay.n + 1):
        v[lay.z_idx(k): lay.z_idx(k) + NZ] = rng.normal(0.0, 0.05, NZ)
    v[:8] = p[off.x0: off.x0 + 8]
    v[8:NZ] = p[off.u_prev: off.u_prev + NU]
    for k in range(lay.n):
        v[lay.w_idx(k): lay.w_idx(k) + NU] = np.array([9.81, 0.0, 0.0]) + rng.normal(0.0, 0.05, NU)
        v[lay.w_idx(k) + NU] = abs(rng.normal(0.0, 0.01))  # a slack the step takes to 0
    var.lin.ins[0][:] = v
    var.lin.ins[1][:] = p
    var.lin()


def _dense_equality_qp(var) -> np.ndarray:
    """min 0.5 dv'H dv + g'dv s.t. the dynamics rows, z_0 and the slacks fixed: one dense
    KKT solve (numpy), independent of the recursion."""
    g, a, lba = var.lin.outs[0], var.lin.outs[1], var.lin.outs[2]
    lbx = var.lin.outs[4]
    lay = var.problem.layout
    a_sp = var.lin.f.sparsity_out(1)
    jac = np.array(ca.DM(a_sp, a))
    hess = np.array(ca.DM(var.hess))
    per = NZ + lay.ng_stage
    dyn = [k * per + i for k in range(lay.n) for i in range(NZ)]
    fixed = list(range(NZ)) + [lay.w_idx(k) + NU for k in range(lay.n)]
    e = np.zeros((len(fixed), lay.n_var))
    e[np.arange(len(fixed)), fixed] = 1.0
    c = np.vstack([jac[dyn], e])
    rhs_c = np.concatenate([lba[dyn], lbx[fixed]])
    nv, nc = lay.n_var, c.shape[0]
    kkt = np.block([[hess, c.T], [c, np.zeros((nc, nc))]])
    sol = np.linalg.solve(kkt, np.concatenate([-g, rhs_c]))
    return sol[:nv]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_recursion_solves_the_equality_qp(variant, seed):
    _linearise(variant, seed)
    dv, viol, res = variant.ric.solve()
    want = _dense_equality_qp(variant)
    assert np.abs(want).max() > 1e-2  # a real step, not the solution already
    np.testing.assert_allclose(dv, want, atol=1e-8 * max(1.0, np.abs(want).max()))
    assert res[0] == 0.0
    # viol: the largest violation of a dropped row or input bound, computed directly
    _g, a, lba, uba, lbx, ubx = variant.lin.outs[:6]
    jac = np.array(ca.DM(variant.lin.f.sparsity_out(1), a))
    rows = np.array(ineq_rows(variant.problem.layout))
    av = jac[rows] @ dv
    u = variant.inputs
    direct = max((lba[rows] - av).max(), (av - uba[rows]).max(), (lbx[u] - dv[u]).max(),
                 (dv[u] - ubx[u]).max())
    assert viol[0] == pytest.approx(direct, abs=1e-9)


def test_a_nan_in_the_step_reaches_dv_for_the_fast_path_to_refuse(variant):
    """The check's maximum (casadi's fmax) skips a NaN, so the step itself must carry it:
    the caller refuses a fast-path step that is not finite."""
    from planner.problem import all_finite
    _linearise(variant, 1)
    ric_in = variant.lin.outs[6]
    ric_in[ric_in.size // 2] = np.nan
    dv, viol, _res = variant.ric.solve()
    assert not all_finite(dv)
    _linearise(variant, 1)  # a clean linearisation gives a finite step again
    dv, viol, _res = variant.ric.solve()
    assert all_finite(dv) and np.isfinite(viol[0])


def test_a_next_state_block_that_is_not_the_identity_is_refused(variant):
    _linearise(variant, 0)
    variant.ric.check_identity()
    a = variant.lin.outs[1]
    i = variant.ric.ga.next_diag[5]
    a[i] = 0.5
    with pytest.raises(ValueError, match="identity"):
        variant.ric.check_identity()


def test_dynamics_beyond_their_stage_are_refused(variant):
    lay = variant.problem.layout
    a_sp = variant.lin.f.sparsity_out(1)
    rows = np.array(ineq_rows(lay))
    riccati.gather(lay, a_sp, rows)  # the planner's own structure passes
    r, c = (list(x) for x in a_sp.get_triplet())
    slack = lay.w_idx(3) + NU
    per = NZ + lay.ng_stage
    bad = ca.Sparsity.triplet(a_sp.size1(), a_sp.size2(), [*r, 3 * per], [*c, slack])
    with pytest.raises(ValueError, match="slack"):
        riccati.gather(lay, bad, rows)
    far = ca.Sparsity.triplet(a_sp.size1(), a_sp.size2(), [*r, 3 * per + 1],
                              [*c, lay.z_idx(6)])
    with pytest.raises(ValueError, match=r"beyond its stage|differ"):
        riccati.gather(lay, far, rows)


def test_a_hessian_coupling_stages_is_refused(variant):
    lay = variant.problem.layout
    a_sp = variant.lin.f.sparsity_out(1)
    hess = np.array(ca.DM(variant.hess))
    pattern = riccati.stage_pattern(lay, a_sp)
    coupled = hess.copy()
    i, j = lay.z_idx(2), lay.z_idx(3)
    coupled[i, j] = coupled[j, i] = 0.1
    with pytest.raises(ValueError, match="block-diagonal"):
        riccati.riccati_function(lay, pattern, coupled)
