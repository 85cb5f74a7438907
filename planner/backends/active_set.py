"""Fast path of the real-time iteration on a guessed active set: the QP solved as one
sparse LDL solve of a KKT system, exact when the guess is the QP's active set (the empty
active set has its own path: backends/riccati.py).

It eliminates the fixed variables (z_0, and the slacks at zero) and the copies u_{k-1}
in z_k with their dynamics rows (constant +-1 coefficients, so the elimination is exact):
the KKT system has 8 of 11 states per stage.

active_set_qp: the rows and input bounds of a guessed active set held as equalities (the
others dropped), with the multipliers' signs and the slacks' bound multipliers checked,
so that a solution that passes is the convex QP's solution (KKT conditions hold). The
guess comes from the last QP's multipliers (HPIPM or this path), shifted by one stage
between solves. It cannot find a solution whose slack is positive: such a QP goes to
HPIPM.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.model import NU, NX
from planner.problem import NZ, Layout, Problem

logger = logging.getLogger(__name__)

# With active rows the multipliers reach the slack weight (1e4): the regularisation's
# error reg * lam in the rows must stay below the fast path's tolerances.
KKT_REG_ACTIVE = 1e-13


@dataclass
class _Reduced:
    """The QP's data as symbols, and the deviation dv as an affine function of y (free)."""

    a_nz: ca.SX
    g: ca.SX
    lba: ca.SX
    uba: ca.SX
    lbx: ca.SX
    ubx: ca.SX
    a: ca.SX
    y: ca.SX
    dv: ca.SX
    obj: ca.SX
    dyn: list[int]  # every dynamics row
    dyn_kept: list[int]  # the dynamics rows of the 8 model states
    ineq: list[int]  # rate and obstacle rows
    inputs: list[int]  # variable index of every u_k (bounded, free)
    inputs_y: list[int]  # their position in y
    slacks: list[int]  # variable index of every s_k (fixed at zero)


def ineq_rows(lay: Layout) -> list[int]:
    """Constraint index of every rate and obstacle row, in stage order."""
    per = NZ + lay.ng_stage
    return [k * per + i for k in range(lay.n) for i in range(NZ, per)]


def input_vars(lay: Layout) -> list[int]:
    """Variable index of every input u_k, in stage order."""
    return [lay.w_idx(k) + i for k in range(lay.n) for i in range(NU)]


def _reduce(problem: Problem, jac: ca.SX, hess: ca.DM) -> _Reduced:
    lay = problem.layout
    n, nv, nc = lay.n, lay.n_var, lay.n_con
    jac_sp = jac.sparsity()
    per = NZ + lay.ng_stage
    fixed = np.zeros(nv, dtype=bool)
    fixed[:NZ] = True
    copy = np.zeros(nv, dtype=bool)
    for k in range(n):
        fixed[lay.w_idx(k) + NU] = True
        copy[lay.z_idx(k + 1) + NX: lay.z_idx(k + 1) + NZ] = True
    free = np.flatnonzero(~fixed & ~copy).tolist()
    fix = np.flatnonzero(fixed).tolist()
    a_nz = ca.SX.sym("a", jac_sp.nnz())
    g = ca.SX.sym("g", nv)
    lba, uba = ca.SX.sym("lba", nc), ca.SX.sym("uba", nc)
    lbx, ubx = ca.SX.sym("lbx", nv), ca.SX.sym("ubx", nv)
    a = ca.SX(jac_sp, a_nz)
    y = ca.SX.sym("y", len(free))
    dv = ca.SX.zeros(nv)
    dv[fix] = lbx[fix]
    dv[free] = y
    for k in range(n):  # row z_{k+1}[8+i] - u_k[i] = 0: the copy from the input it copies
        for i in range(NU):
            row, col = k * per + NX + i, lay.z_idx(k + 1) + NX + i
            r = jac[row, :]
            terms = dict(zip(r.sparsity().get_col(), r.nonzeros(), strict=True))
            if not all(e.is_constant() for e in terms.values()) or float(terms.pop(col)) != 1.0 \
                    or any(copy[c] for c in terms):
                raise ValueError("rti fast path: unexpected structure of a copy row")
            dv[col] = lba[row] - sum(float(e) * dv[c] for c, e in terms.items())
    obj = 0.5 * ca.bilin(ca.SX(hess), dv, dv) + ca.dot(g, dv)
    inputs = input_vars(lay)
    pos = {c: j for j, c in enumerate(free)}
    return _Reduced(
        a_nz=a_nz, g=g, lba=lba, uba=uba, lbx=lbx, ubx=ubx, a=a, y=y, dv=dv, obj=obj,
        dyn=[k * per + i for k in range(n) for i in range(NZ)],
        dyn_kept=[k * per + i for k in range(n) for i in range(NX)],
        ineq=ineq_rows(lay),
        inputs=inputs, inputs_y=[pos[c] for c in inputs],
        slacks=[lay.w_idx(k) + NU for k in range(n)])


def _kkt(q: _Reduced, cons: ca.SX, weights: ca.SX | None, reg: float
         ) -> tuple[ca.SX, ca.SX]:
    """KKT matrix and right-hand side of min obj s.t. cons(y) = 0; rows after the dynamics
    carry a 0/1 weight: weight 0 makes the row the multiplier's equation lam = 0."""
    ny = q.y.numel()
    zero = ca.SX.zeros(ny)
    h_red = ca.SX(ca.evalf(ca.hessian(q.obj, q.y)[0]))
    a_red = ca.substitute(ca.jacobian(cons, q.y), q.y, zero)
    nd = len(q.dyn_kept)
    nc = cons.numel()
    lower = -reg * ca.SX.eye(nc)
    if weights is not None:
        lower[nd:, nd:] = ca.diag(weights - 1.0) - reg * ca.SX.eye(nc - nd)
    kkt = ca.blockcat([[h_red + reg * ca.SX.eye(ny), a_red.T], [a_red, lower]])
    rhs = ca.substitute(ca.vertcat(-ca.gradient(q.obj, q.y), -cons), q.y, zero)
    return kkt, rhs


def _solution(q: _Reduced, sol: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """dv, max violation of every inequality and bound, dynamics residual of a solution."""
    dv = ca.substitute(q.dv, q.y, sol[: q.y.numel()])
    av = ca.mtimes(q.a, dv)
    viol = ca.mmax(ca.vertcat(q.lba[q.ineq] - av[q.ineq], av[q.ineq] - q.uba[q.ineq],
                              q.lbx - dv, dv - q.ubx))
    res = ca.mmax(ca.fabs(av[q.dyn] - q.lba[q.dyn]))
    return dv, viol, res


ACTIVE_NAMES_IN = ("a", "g", "lba", "uba", "lbx", "ubx", "lo_rows", "hi_rows", "lo_u", "hi_u")
ACTIVE_NAMES_OUT = ("dv", "viol", "res", "lam_rows", "lam_u", "rows", "nu_slack")


def active_set_qp(problem: Problem, jac: ca.SX, hess: ca.DM) -> ca.Function:
    """(a, g, lba, uba, lbx, ubx, lo_rows, hi_rows, lo_u, hi_u) -> (dv, viol, res, lam_rows,
    lam_u, rows, nu_slack): the QP with the flagged rows (rate and obstacle rows, in stage
    order) at their lower or upper bound and the flagged inputs at theirs, every other
    inequality dropped.

    viol is the largest violation of a primal inequality, of a multiplier's sign (lam <= 0
    at a lower bound, >= 0 at an upper one, casadi's convention) and of a slack's bound
    multiplier (>= 0), so viol <= tol means the QP's KKT conditions hold to tol; rows
    (the flagged rows' values) and nu_slack (the slacks' bound multipliers) tell what to
    change when they do not.
    """
    q = _reduce(problem, jac, hess)
    nr, nu = len(q.ineq), len(q.inputs)
    lo_r, hi_r = ca.SX.sym("lo_rows", nr), ca.SX.sym("hi_rows", nr)
    lo_u, hi_u = ca.SX.sym("lo_u", nu), ca.SX.sym("hi_u", nu)
    w_r, w_u = lo_r + hi_r, lo_u + hi_u
    av = ca.mtimes(q.a, q.dv)
    target_r = lo_r * q.lba[q.ineq] + hi_r * q.uba[q.ineq]
    target_u = lo_u * q.lbx[q.inputs] + hi_u * q.ubx[q.inputs]
    cons = ca.vertcat(av[q.dyn_kept] - q.lba[q.dyn_kept], w_r * (av[q.ineq] - target_r),
                      w_u * (q.dv[q.inputs] - target_u))
    kkt, rhs = _kkt(q, cons, ca.vertcat(w_r, w_u), KKT_REG_ACTIVE)
    ins_sx = [q.a_nz, q.g, q.lba, q.uba, q.lbx, q.ubx, lo_r, hi_r, lo_u, hi_u]
    assemble = ca.Function("as_kkt", ins_sx, [kkt, rhs])
    ny, nd = q.y.numel(), len(q.dyn_kept)
    sol = ca.SX.sym("sol", kkt.shape[0])
    dv, viol, res = _solution(q, sol)
    lam_r, lam_u = sol[ny + nd: ny + nd + nr], sol[ny + nd + nr:]
    # the slack's bound multiplier: d/ds of the Lagrangian (no dynamics row holds a slack)
    grad = ca.mtimes(ca.SX(hess), dv) + q.g
    lam_full = ca.SX.zeros(q.a.shape[0])
    lam_full[q.ineq] = w_r * lam_r
    nu_s = grad[q.slacks] + ca.mtimes(q.a[:, q.slacks].T, lam_full)
    dual = ca.vertcat(lo_r * lam_r, -hi_r * lam_r, lo_u * lam_u, -hi_u * lam_u, -nu_s)
    check = ca.Function("as_check", [sol, *ins_sx],
                        [dv, ca.fmax(viol, ca.mmax(dual)), res, lam_r, lam_u,
                         ca.mtimes(q.a, dv)[q.ineq], nu_s])
    mx_ins = [ca.MX.sym(nm, assemble.sparsity_in(i)) for i, nm in enumerate(ACTIVE_NAMES_IN)]
    k_mx, r_mx = assemble(*mx_ins)
    x = ca.solve(k_mx, r_mx, "ldl")
    return ca.Function("as_qp", mx_ins, list(check(x, *mx_ins)), list(ACTIVE_NAMES_IN),
                       list(ACTIVE_NAMES_OUT))
