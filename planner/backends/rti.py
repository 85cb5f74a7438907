"""SQP real-time iteration; each QP solved by HPIPM through casadi.conic.

Per iteration: linearise the stage-local problem at the current guess (one casadi
Function), solve the structured QP in the deviations (HPIPM, N stages of 11 states and
4 inputs), check the QP's KKT residuals (HPIPM's speed mode can stop at its iteration
limit with a wrong answer), and take the full step. The sphere constraint is linearised
as the tangent half-space at the guess, which lies in the feasible side of the sphere;
its slack keeps the QP feasible. A further iteration runs only while the plan's rollout
still violates a sphere by more than rti_violation_tol_m.
"""

from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from planner.backends.base import Backend, BackendResult, Buffered
from planner.config import PlannerConfig
from planner.problem import NW, NZ, Problem

logger = logging.getLogger(__name__)

PRIMAL_TOL = 1e-6
INACTIVE_BOUND = 50.0
STATIONARITY_TOL = 1e-4


class SqpRtiHpipm(Backend):
    """Default back-end: real-time iteration SQP with HPIPM."""

    name = "sqp_rti_hpipm"

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        super().__init__(cfg, problem)
        lay = self.layout
        n, m = lay.n, lay.m
        v, p = problem.v, problem.p
        hess, grad = ca.hessian(problem.cost, v)
        jac = ca.jacobian(problem.g, v)
        hess_dm = ca.Function("h", [v, p], [hess])(np.zeros(lay.n_var), np.zeros(problem.n_p))
        self._hess_sp = hess.sparsity()
        self._jac_sp = jac.sparsity()
        inf = cfg.qp_inf
        # Bounds equal to +-inf are masked out by the HPIPM interface once and for all, so a
        # row switching between inactive and active (an obstacle slot) keeps a finite bound.
        lba = ca.fmax(problem.lbg - problem.g, -INACTIVE_BOUND)
        uba = ca.fmin(problem.ubg - problem.g, inf)
        lbx = ca.fmax(problem.lbx - v, -inf)
        ubx = ca.fmin(problem.ubx - v, inf)
        lin = ca.Function("rti_lin", [v, p], [grad, jac, lba, uba, lbx, ubx])
        # KKT check of the QP solution: 0 = H dv + g + A' lam_a + lam_x, primal feasibility
        dv = ca.SX.sym("dv", lay.n_var)
        lam_a = ca.SX.sym("lam_a", lay.n_con)
        lam_x = ca.SX.sym("lam_x", lay.n_var)
        g_s = ca.SX.sym("g", lay.n_var)
        a_nz = ca.SX.sym("a", self._jac_sp.nnz())
        lba_s, uba_s = ca.SX.sym("lba", lay.n_con), ca.SX.sym("uba", lay.n_con)
        lbx_s, ubx_s = ca.SX.sym("lbx", lay.n_var), ca.SX.sym("ubx", lay.n_var)
        a_mat = ca.SX(self._jac_sp, a_nz)
        h_mat = ca.DM(hess_dm)
        stat = ca.mmax(ca.fabs(ca.mtimes(h_mat, dv) + g_s + ca.mtimes(a_mat.T, lam_a) + lam_x))
        av = ca.mtimes(a_mat, dv)
        prim = ca.mmax(ca.vertcat(ca.fmax(lba_s - av, 0), ca.fmax(av - uba_s, 0),
                                  ca.fmax(lbx_s - dv, 0), ca.fmax(dv - ubx_s, 0)))
        kkt = ca.Function("rti_kkt", [dv, lam_a, lam_x, g_s, a_nz, lba_s, uba_s, lbx_s, ubx_s],
                          [prim, stat])
        opts = {
            "N": n, "nx": [NZ] * (n + 1), "nu": [NW] * n + [0], "ng": [2 + m] * n + [0],
            "inf": inf, "error_on_fail": False, "print_time": False,
            "hpipm": {"mode": cfg.hpipm_mode, "iter_max": cfg.hpipm_iter_max,
                      "warm_start": 0},
        }
        qp = ca.conic("rti_qp", "hpipm", {"h": self._hess_sp, "a": self._jac_sp}, opts)

        self._lin = Buffered(lin)
        g_a, a_a, lba_a, uba_a, lbx_a, ubx_a = self._lin.outs
        names = qp.name_in()
        h_arr = np.array(hess_dm.nonzeros(), dtype=float)
        ins = {names.index("h"): h_arr, names.index("g"): g_a, names.index("a"): a_a,
               names.index("lba"): lba_a, names.index("uba"): uba_a,
               names.index("lbx"): lbx_a, names.index("ubx"): ubx_a}
        self._qp_fn, self._qp_ins = qp, ins
        self._qp = Buffered(qp, ins)
        out_names = qp.name_out()
        self._qp_out = [out_names.index(k) for k in ("x", "lam_a", "lam_x")]
        self._dv = np.zeros(lay.n_var)
        self._qlam_a = np.zeros(lay.n_con)
        self._qlam_x = np.zeros(lay.n_var)
        self._kkt = Buffered(kkt, {0: self._dv, 1: self._qlam_a, 2: self._qlam_x, 3: g_a,
                                   4: a_a, 5: lba_a, 6: uba_a, 7: lbx_a, 8: ubx_a})
        self.fresh_qp_calls = 0

    def _solve_qp(self, fresh: bool) -> None:
        """Run HPIPM; a fresh solver memory when asked (the interface keeps state across
        calls that can stall the next solve when the active set changes)."""
        if fresh:
            self._qp = Buffered(self._qp_fn, self._qp_ins)
            self.fresh_qp_calls += 1
        outs = self._qp()
        np.copyto(self._dv, outs[self._qp_out[0]])
        np.copyto(self._qlam_a, outs[self._qp_out[1]])
        np.copyto(self._qlam_x, outs[self._qp_out[2]])

    def _iterate(self, v: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, bool, str]:
        self._lin.ins[0][:] = v
        self._lin.ins[1][:] = p
        self._lin()
        scale = 1.0 + float(np.max(np.abs(self._lin.outs[0])))
        reason = "qp"
        for attempt in range(2):
            self._solve_qp(fresh=self.cfg.rti_fresh_qp or attempt > 0)
            prim, stat = self._kkt()
            dv = self._dv
            if not np.all(np.isfinite(dv)):
                reason = "qp_nan"
            elif prim[0] > PRIMAL_TOL or stat[0] > STATIONARITY_TOL * scale:
                reason = f"qp_kkt(prim={prim[0]:.1e},stat={stat[0]:.1e})"
            else:
                return v + dv, True, "ok"
        return v, False, reason

    def solve(self, v_guess: np.ndarray, p: np.ndarray, budget_ms: float,
              shift_duals: bool) -> BackendResult:
        t0 = time.perf_counter()
        v = np.asarray(v_guess, dtype=float).copy()
        it = 0
        ok, reason = False, "not_run"
        res = None
        while it < self.cfg.rti_max_iterations:
            v_new, ok, reason = self._iterate(v, p)
            it += 1
            if not ok:
                break
            v = v_new
            res = self.result(v, p, True, "ok", it)
            if res.max_clearance_violation_m <= self.cfg.rti_violation_tol_m:
                break
            if (time.perf_counter() - t0) * 1e3 * (it + 1) / it > budget_ms:
                break
        if res is None or (not ok and it == 1):
            return self.result(v, p, False, reason, it)
        if not ok:
            res.reason = f"ok(after {reason})"
        return res
