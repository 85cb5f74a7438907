"""SQP real-time iteration; each QP solved by HPIPM through casadi.conic.

Per iteration: linearise the stage-local problem at the current guess (one casadi
Function), solve the structured QP in the deviations (HPIPM: N stages of 11 states and
4 inputs), check HPIPM's return status, and take the full step. The sphere constraint is
linearised as the tangent half-space at the guess; it lies in the feasible side of the
sphere, and its slack keeps the QP feasible (obstacle rows carry a 1 cm margin for the
linearisation error). The plan is the model rollout of the QP's inputs; when that drifts
into a sphere, the rollout with hover-LQR feedback on the QP trajectory is tried instead.
A further iteration runs only while the plan still violates a sphere by more than
rti_violation_tol_m. Plan.iterations counts HPIPM iterations (1 for the fast path).

The QP is built for several slot counts (1, 2, 4, ... max_obstacles): active obstacles
are packed into the smallest variant that holds them, so inactive slots cost nothing.
Fast paths: each iteration first solves the QP with the inequalities dropped (a Riccati
recursion over the stages, backends/riccati.py: one compiled Function for every variant,
its input gathered by the linearisation) or, after a QP whose active set is known
(HPIPM's multipliers, or the last fast solve, shifted one stage between solves), with
that active set held as equalities (one sparse LDL solve of a KKT system,
backends/active_set.py); a solution that meets the KKT conditions is the QP's and HPIPM
is skipped. After a few misses the fast path rests for a while.
Variants past the first EAGER_VARIANTS that the disk cache holds are loaded by complete()
(the planner calls it from a thread after its warm-up; a solve that needs one first waits
for it).
The fast paths cannot hold a slack above zero; such QPs (often the first after an
obstacle appears) go to HPIPM.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace

import casadi as ca
import numpy as np

from planner.backends import codegen, riccati
from planner.backends.active_set import active_set_qp, ineq_rows, input_vars
from planner.backends.base import Backend, BackendResult, Buffered
from planner.backends.feedback import feedback_rollout, hover_lqr_gain
from planner.backends.riccati import RiccatiGather, SharedRiccati
from planner.cache import BUILD_LOCK, Bundle, default_cache
from planner.config import PlannerConfig
from planner.model import NU, NX
from planner.problem import NW, NZ, Problem, all_finite

logger = logging.getLogger(__name__)

# Lower bound of the rows of inactive obstacle slots: finite and far from binding (the rows
# are n'(p - c) + s >= bound with |n| = 1, and everything here lives within metres).
INACTIVE_BOUND = 50.0
FAST_TOL = 1e-8  # inequality violation accepted from the fast path
FAST_RES_TOL = 1e-6  # dynamics residual of the active-set path's regularised KKT solve
FAST_RETRY = 3  # after this many misses the fast path rests for as many iterations
EAGER_VARIANTS = 2  # slot variants loaded in the constructor (the others: see complete());
# two: one obstacle near the floor (the floor takes a slot) plans from the first cycle
VARIANT_FUNCTIONS = {"lin", "fin", "act", "feedback", "h"}
# The parts compiled to C (rti_codegen_slots), with gcc's optimisation level for each.
# Median us per call of the 1-slot variant's generated code, with gcc 12's compile time
# (docs/speed.md): lin 75 interpreted, 76 at -O0 (3 s), 26 at -Og (6 s), 24 at -O1
# (14 s), 19-21 at -O2 (20 s), outputs bit for bit equal; eval 23 -> 3 at -O2 (2 s). The
# active-set solve stays interpreted (190 us; 330 compiled at -Og or -O1). The
# constructor waits for the compilers on a cold cache, so the levels are the fastest that
# compile in seconds.
COMPILED_OPT = {"lin": "-Og", "fin": "-O2", "eval": "-O2"}
HPIPM_STATUS = {0: "success", 1: "max_iter", 2: "min_step", 3: "nan"}
ACTIVE_LAM_TOL = 1e-6  # a multiplier above this (in size) marks its constraint active
ACTIVE_GAP = 1e-6  # ... when its bound is met to this
ACTIVE_UPDATES = 4  # corrections of a guessed active set before HPIPM takes over (with 2
# a violated row was often left after an appearance; more than 4 changes nothing: speed.md)


def _variant_key(cfg: PlannerConfig, slots: int) -> str:
    return default_cache().key("rti_variant", cfg.build_material() | {"slots": slots})


def slot_variants(max_obstacles: int) -> tuple[int, ...]:
    """Slot counts a QP is built for: powers of two below max_obstacles, and max itself."""
    out, k = [], 1
    while k < max_obstacles:
        out.append(k)
        k *= 2
    out.append(max_obstacles)
    return tuple(out)


def _compiled_name(part: str, slots: int) -> str:
    """Name of the Function behind a compiled part (the library's symbols carry it)."""
    return {"lin": f"rti_lin_{slots}", "fin": f"rti_fin_{slots}", "eval": "evaluate"}[part]


def _variant_functions(cfg: PlannerConfig, problem: Problem) -> dict[str, ca.Function]:
    """The Functions of one slot count: lin (v, p) -> (g, a, lba, uba, lbx, ubx, ric, chk),
    fin (the Riccati fast path's step and check), act (the active-set fast path), the
    feedback rollout and h () -> the constant Hessian."""
    lay = problem.layout
    n, m = lay.n, lay.m
    v, p = problem.v, problem.p
    v_bar = ca.SX.sym("v_bar", lay.n_var)
    g_lin = problem.halfspace_g(v_bar, cfg.rti_inside_weight_z)
    hess, grad = ca.hessian(problem.cost, v)
    jac = ca.jacobian(g_lin, v)
    hess_dm = ca.Function("h", [v, p], [hess])(np.zeros(lay.n_var), np.zeros(problem.n_p))
    inf = cfg.qp_inf
    # obstacle rows get a small margin for the linearisation error of the dynamics
    margin = ca.DM(([0.0] * (NZ + 2) + [cfg.rti_margin_m] * m) * n)
    lba = ca.fmax(problem.lbg + margin - g_lin, -INACTIVE_BOUND)
    uba = ca.fmin(problem.ubg - g_lin, inf)
    lbx = ca.fmax(problem.lbx - v, -inf)
    ubx = ca.fmin(problem.ubx - v, inf)
    outs = [ca.substitute(e, v_bar, v) for e in (grad, jac, lba, uba, lbx, ubx)]
    # the Riccati fast path's input and check data, gathered in the same call
    ga = riccati.gather(lay, jac.sparsity(), np.array(ineq_rows(lay)))
    outs += riccati.gather_outputs(ga, ca.vertcat(*outs[1].nonzeros()), outs[0], *outs[2:])
    return {"lin": ca.Function(_compiled_name("lin", m), [v, p], outs),
            "fin": riccati.check_function(ga, lay.n_var, _compiled_name("fin", m)),
            "act": active_set_qp(problem, jac, hess_dm),
            "feedback": feedback_rollout(cfg, problem, hover_lqr_gain(cfg)),
            "h": ca.Function("h", [], [ca.SX(hess_dm)])}


class _Variant:
    """Linearisation, QP and rollout for one slot count, set up by load() (from the disk
    cache when it has them; a miss builds them and stores them, with their compiled code,
    in finish_build(), which also sets ready)."""

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        self.cfg = cfg
        self.problem = problem
        self._cache = default_cache()
        self._key = _variant_key(cfg, problem.layout.m)
        self.ready = False

    def is_cached(self) -> bool:
        return self._cache.path(self._key).exists()

    def load(self) -> None:
        """Load (or build) everything; then finish_build()."""
        cfg, problem = self.cfg, self.problem
        lay = problem.layout
        n, m = lay.n, lay.m
        self._compiling: dict[str, codegen.Compilation] = {}
        self._store: Bundle | None = None
        cg = m <= cfg.rti_codegen_slots and codegen.compiler() is not None
        # beside compiled twins in the cache the interpreted ones are not deserialised (the
        # evaluation is the problem's, not in the bundle)
        defer = COMPILED_OPT.keys() & VARIANT_FUNCTIONS if cg else set()
        bundle = self._cache.load(self._key, defer=defer)
        if bundle is None or bundle.names() != VARIANT_FUNCTIONS:
            bundle = self._store = Bundle(_variant_functions(cfg, problem))
        compiled: dict[str, ca.Function] = {}
        for part in COMPILED_OPT if cg else ():
            lib = bundle.blobs.get(part)
            g = None if lib is None else codegen.load(_compiled_name(part, m), lib)
            if g is not None:
                compiled[part] = g
            else:  # compiled while the other variants load; interpreted until finish_build()
                self._compiling[part] = codegen.start(self._interpreted(bundle, part),
                                                      COMPILED_OPT[part])
                self._store = bundle  # stored again with the library
        lin, ev, self._fin_f = (compiled.get(k) or self._interpreted(bundle, k)
                                for k in ("lin", "eval", "fin"))
        fs = bundle.functions
        hess_dm = fs["h"]()["o0"]
        opts = {
            "N": n, "nx": [NZ] * (n + 1), "nu": [NW] * n + [0], "ng": [2 + m] * n + [0],
            "inf": cfg.qp_inf, "error_on_fail": False, "print_time": False,
            "hpipm": {"mode": cfg.hpipm_mode, "iter_max": cfg.hpipm_iter_max,
                      "warm_start": cfg.hpipm_warm_start},
        }
        qp_sp = {"h": hess_dm.sparsity(), "a": lin.sparsity_out(1)}
        qp = ca.conic(f"rti_qp_{m}", "hpipm", qp_sp, opts)
        self._robust_args = (f"rti_qp_robust_{m}", qp_sp, dict(opts, hpipm={
            "mode": "robust", "iter_max": 2 * cfg.hpipm_iter_max, "warm_start": 0}))
        self.lin = Buffered(lin)
        g_a, a_a, lba_a, uba_a, lbx_a, ubx_a = self.lin.outs[:6]
        self.hess = hess_dm
        names = qp.name_in()
        h_arr = np.array(hess_dm.nonzeros(), dtype=float)
        ins = {names.index("h"): h_arr, names.index("g"): g_a, names.index("a"): a_a,
               names.index("lba"): lba_a, names.index("uba"): uba_a,
               names.index("lbx"): lbx_a, names.index("ubx"): ubx_a}
        self.qp = Buffered(qp, ins, rebind_outputs=True)
        self._qp_ins = ins
        self._qp_robust: Buffered | None = None
        self.i_x = qp.name_out().index("x")
        self.eval = Buffered(ev)
        self.feedback = Buffered(fs["feedback"])
        self.ric: RiccatiGather | None = None  # attach_riccati(), before finish_build()
        self.act = Buffered(fs["act"], {0: a_a, 1: g_a, 2: lba_a, 3: uba_a, 4: lbx_a, 5: ubx_a})
        self.rows = np.array(ineq_rows(lay))
        self.inputs = np.array(input_vars(lay))
        self.i_lam_a = qp.name_out().index("lam_a")
        self.i_lam_x = qp.name_out().index("lam_x")
        self.has_guess = False
        a_sp = lin.sparsity_out(1)
        self._a_rows, self._a_cols = (np.asarray(i) for i in a_sp.get_triplet())
        self._n_con = a_sp.size1()
        self._slacks = np.array([lay.w_idx(k) + NU for k in range(n)])

    def attach_riccati(self, f: ca.Function) -> None:
        """The shared Riccati Function of the empty-active-set fast path."""
        lay, a_sp = self.problem.layout, self.lin.f.sparsity_out(1)
        self.ric = RiccatiGather(f, riccati.gather(lay, a_sp, self.rows), self.lin.outs,
                                 self._fin_f)
        self.fin = self.ric.check  # rebound by finish_build() once compiled
        v, p = self.lin.ins
        v[:], p[:] = 0.0, 0.0
        self.lin()  # a linearisation to check the dynamics' structure on (no solve yet)
        self.ric.check_identity()

    def set_guess(self, lam_rows: np.ndarray, lam_u: np.ndarray) -> None:
        """Active set of the next fast path from a QP's multipliers (casadi's signs)."""
        lo_r, hi_r, lo_u, hi_u = self.act.ins[6:10]
        np.less(lam_rows, -ACTIVE_LAM_TOL, out=lo_r, casting="unsafe")
        np.greater(lam_rows, ACTIVE_LAM_TOL, out=hi_r, casting="unsafe")
        np.less(lam_u, -ACTIVE_LAM_TOL, out=lo_u, casting="unsafe")
        np.greater(lam_u, ACTIVE_LAM_TOL, out=hi_u, casting="unsafe")
        self.has_guess = bool(lo_r.any() or hi_r.any() or lo_u.any() or hi_u.any())

    def guess_from_qp(self, dv: np.ndarray, lam_a: np.ndarray, lam_x: np.ndarray) -> None:
        """Active set from a QP solution: a multiplier of the right sign and the bound met
        (interior-point multipliers of inactive constraints are small, not zero). None
        when a slack is positive (the fast path holds the slacks at zero)."""
        lin = self.lin.outs
        if (dv[self._slacks] + self.lin.ins[0][self._slacks] > ACTIVE_GAP).any():
            self.clear_guess()
            return
        av = np.bincount(self._a_rows, weights=lin[1] * dv[self._a_cols],
                         minlength=self._n_con)[self.rows]
        du = dv[self.inputs]
        lr, lu = lam_a[self.rows].copy(), lam_x[self.inputs].copy()
        lr[(lr < 0) & (av - lin[2][self.rows] > ACTIVE_GAP)] = 0.0
        lr[(lr > 0) & (lin[3][self.rows] - av > ACTIVE_GAP)] = 0.0
        lu[(lu < 0) & (du - lin[4][self.inputs] > ACTIVE_GAP)] = 0.0
        lu[(lu > 0) & (lin[5][self.inputs] - du > ACTIVE_GAP)] = 0.0
        self.set_guess(lr, lu)

    def solve_active_set(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dv, viol, res) of the guessed active set, corrected up to ACTIVE_UPDATES times
        (violated constraints added, wrong-signed multipliers dropped); the guess becomes
        the last one tried."""
        lo_r, hi_r, lo_u, hi_u = self.act.ins[6:10]
        lin = self.lin.outs
        lba, uba = lin[2][self.rows], lin[3][self.rows]
        lbx, ubx = lin[4][self.inputs], lin[5][self.inputs]
        for attempt in range(ACTIVE_UPDATES + 1):
            dv, viol, res, lam_r, lam_u, av, nu_s = self.act()
            if viol[0] <= FAST_TOL or attempt == ACTIVE_UPDATES or nu_s.min() < -FAST_TOL \
                    or res[0] > FAST_RES_TOL:
                break
            du = dv[self.inputs]
            lo_r[:] = (lo_r > 0) & (lam_r <= FAST_TOL) | (av < lba - FAST_TOL)
            hi_r[:] = (hi_r > 0) & (lam_r >= -FAST_TOL) | (av > uba + FAST_TOL)
            lo_u[:] = (lo_u > 0) & (lam_u <= FAST_TOL) | (du < lbx - FAST_TOL)
            hi_u[:] = (hi_u > 0) & (lam_u >= -FAST_TOL) | (du > ubx + FAST_TOL)
        self.has_guess = bool(lo_r.any() or hi_r.any() or lo_u.any() or hi_u.any())
        return dv, viol, res

    def clear_guess(self) -> None:
        for a in self.act.ins[6:10]:
            a[:] = 0.0
        self.has_guess = False

    def shift_guess(self) -> None:
        """One stage ahead (the warm start's shift), the last stage repeated."""
        n = self.problem.layout.n
        for a in self.act.ins[6:10]:
            b = a.size // n
            a[:-b] = a[b:].copy()

    @property
    def qp_robust(self) -> Buffered:
        """HPIPM in robust mode, built on first use (about 10 ms, only after a failure)."""
        if self._qp_robust is None:
            name, sp, opts = self._robust_args
            with BUILD_LOCK:
                self._qp_robust = Buffered(ca.conic(name, "hpipm", sp, opts), self._qp_ins,
                                           rebind_outputs=True)
        return self._qp_robust

    def finish_build(self) -> None:
        """Switch to the compiled parts once the compiler is done, and store what this
        load built or compiled in the disk cache (a part that did not compile stays
        interpreted; the next start tries again)."""
        for part, comp in self._compiling.items():
            getattr(self, part).rebind(comp.result())
            if comp.library is not None:
                assert self._store is not None
                self._store.blobs[part] = comp.library
        self._compiling = {}
        if self._store is not None:
            self._cache.store(self._key, self._store)
            self._store = None
        self.ready = True

    def _interpreted(self, bundle: Bundle, part: str) -> ca.Function:
        return self.problem.evaluate_function() if part == "eval" else bundle.function(part)


class SqpRtiHpipm(Backend):
    """Default back-end: real-time iteration SQP with HPIPM."""

    name = "sqp_rti_hpipm"

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        super().__init__(cfg, problem)
        self.variants: dict[int, _Variant] = {}
        for k in slot_variants(cfg.max_obstacles):
            sub = problem if k == cfg.max_obstacles else Problem(replace(cfg, max_obstacles=k))
            self.variants[k] = _Variant(cfg, sub)
        # Variants beyond the first two that the disk cache holds may load later (complete(),
        # from a background thread); a solve that needs one first waits for it.
        now = [v for i, v in enumerate(self.variants.values())
               if i < EAGER_VARIANTS or not v.is_cached()]
        for var in now:
            var.load()
        first = now[0]
        self._riccati = SharedRiccati(default_cache().key("rti_riccati", cfg.build_material()),
                                      first.problem.layout, first.lin.f.sparsity_out(1),
                                      first.hess, compile_c=cfg.rti_codegen_slots > 0)
        for var in now:
            var.attach_riccati(self._riccati.function)
        for var in now:
            var.finish_build()
        if self._riccati.finish():
            for var in now:
                assert var.ric is not None
                var.ric.rebind(self._riccati.function)
        self._complete_lock = threading.Lock()
        self._gather: dict[tuple[int, ...], tuple[_Variant, np.ndarray | None]] = {}
        self._o_active = problem.offsets.active
        self._p_ext = np.zeros(problem.n_p + 2)
        self._p_ext[-1] = 1.0
        self.qp_failures = 0
        self.linearisations = 0  # SQP iterations, over all solves
        self.fast_solves = 0
        self.feedback_used = 0
        self._fast_credit = FAST_RETRY
        self._fast_wait = FAST_RETRY
        self._last_variant: _Variant | None = None

    @classmethod
    def is_cached(cls, cfg: PlannerConfig) -> bool:
        cache = default_cache()
        return all(cache.path(_variant_key(cfg, k)).exists()
                   for k in slot_variants(cfg.max_obstacles))

    def reset(self) -> None:
        """Back to the state after construction: no active set, the fast path's credit full
        (a planner shared between flights flies each one the same)."""
        self._last_variant = None
        self._fast_credit = self._fast_wait = FAST_RETRY
        for var in self.variants.values():
            if var.ready:
                var.clear_guess()

    def prewarm(self) -> None:
        """The last variant's linearisation, fast-path solves (the Riccati one, and the
        active-set one when a guess is held) and plan evaluation on the inputs of the last
        solve: the same outputs again (every one is recomputed before the next solve reads
        it). After 45 ms asleep a solve costs about three times one back to back
        (docs/speed.md); this leaves the cold misses to the pre-warm."""
        var = self._last_variant
        if var is None or not var.ready or var.ric is None:
            return
        var.lin()
        var.ric.solve()
        if var.has_guess:
            var.act()
        var.eval()

    def complete(self) -> None:
        with self._complete_lock, BUILD_LOCK:
            for var in self.variants.values():
                if not var.ready:
                    var.load()
                    var.attach_riccati(self._riccati.function)
                    var.finish_build()
            _ = self._eval  # the shifted plan's evaluation, ready before a solve fails

    def _compact(self, p: np.ndarray) -> tuple[_Variant, np.ndarray]:
        """Pick the smallest variant holding every active slot; pack p for it."""
        flags = p[self._o_active:].tolist()
        idx = tuple(i for i, a in enumerate(flags) if a > 0.5)
        hit = self._gather.get(idx)
        if hit is None:
            hit = self._gather[idx] = self._gather_index(idx)
        var, gather = hit
        if not var.ready:
            self.complete()
        if gather is None:
            return var, p
        self._p_ext[: len(p)] = p  # [p, 0, 1]
        return var, self._p_ext.take(gather)

    def _gather_index(self, idx: tuple[int, ...]) -> tuple[_Variant, np.ndarray | None]:
        """Index into [p, 0, 1] that builds the packed parameter vector of a variant."""
        n, m = self.layout.n, self.layout.m
        off = self.problem.offsets
        k = next(s for s in self.variants if s >= len(idx))
        if k == m:
            return self.variants[k], None
        zero, one = off.size, off.size + 1
        c_old = off.c + np.arange(3 * n * m).reshape(3 * m, n)  # column-major (n, 3m)
        r_old = off.r + np.arange(n * m).reshape(m, n)
        c_new = np.full((3 * k, n), zero)
        r_new = np.full((k, n), zero)
        a_new = np.full(k, zero)
        for j, i in enumerate(idx):
            c_new[3 * j: 3 * j + 3] = c_old[3 * i: 3 * i + 3]
            r_new[j] = r_old[i]
            a_new[j] = one
        gather = np.concatenate([np.arange(off.c), c_new.ravel(), r_new.ravel(), a_new])
        return self.variants[k], gather

    def _iterate(self, var: _Variant, v: np.ndarray, p: np.ndarray, t0: float,
                 budget_ms: float) -> tuple[np.ndarray, bool, str, int]:
        self.linearisations += 1
        var.lin.ins[0][:] = v
        var.lin.ins[1][:] = p
        var.lin()
        if self.cfg.rti_fast_path and self._fast_credit > 0:
            if var.has_guess:  # the last QP's active set, held as equalities
                dv, viol, res = var.solve_active_set()
            else:  # no inequality active
                dv, viol, res = var.ric.solve()
            if viol[0] <= FAST_TOL and res[0] <= FAST_RES_TOL and all_finite(dv):
                self._fast_credit = FAST_RETRY
                self.fast_solves += 1
                return v + dv, True, "ok", 1
            self._fast_credit -= 1
        elif self.cfg.rti_fast_path:
            self._fast_wait -= 1
            if self._fast_wait <= 0:
                self._fast_credit, self._fast_wait = 1, FAST_RETRY
        qp_iter = 0
        status = -1
        # speed mode first; HPIPM's robust mode when it stalls (badly scaled cold starts)
        for robust in (False, True):
            if robust and (time.perf_counter() - t0) * 1e3 > 0.5 * budget_ms:
                break
            qp = var.qp_robust if robust else var.qp
            dv = qp()[var.i_x]
            st = qp.stats()
            status = int(st.get("return_status", -1))
            qp_iter += int(st.get("iter_count", 0))
            if status == 0 and np.isfinite(dv).all():
                var.guess_from_qp(dv, qp.outs[var.i_lam_a], qp.outs[var.i_lam_x])
                return v + dv, True, "ok", qp_iter
            self.qp_failures += 1
        return v, False, f"qp_{HPIPM_STATUS.get(status, status)}", qp_iter

    def solve(self, v_guess: np.ndarray, p: np.ndarray, budget_ms: float,
              shift_duals: bool) -> BackendResult:
        t0 = time.perf_counter()
        var, p_k = self._compact(p)
        if var is not self._last_variant or not shift_duals:
            var.clear_guess()  # another slot layout, or no warm start: no active set
        else:
            var.shift_guess()
        self._last_variant = var
        v = np.asarray(v_guess, dtype=float).copy()
        it = qp_iters = 0
        best: BackendResult | None = None
        reason = "not_run"
        while it < self.cfg.rti_max_iterations:
            v_new, ok, reason, n_qp = self._iterate(var, v, p_k, t0, budget_ms)
            it += 1
            qp_iters += n_qp
            if not ok:
                break
            v = v_new
            best = self._result(var, v, p_k, qp_iters)
            if best.max_clearance_violation_m > self.cfg.rti_violation_tol_m:
                var.feedback.ins[0][:] = v
                var.feedback.ins[1][:] = p_k
                v_fb = var.feedback()[0]
                res_fb = self._result(var, v_fb, p_k, qp_iters)
                if res_fb.max_clearance_violation_m < best.max_clearance_violation_m:
                    v, best = res_fb.v, res_fb
                    self.feedback_used += 1
            if best.max_clearance_violation_m <= self.cfg.rti_violation_tol_m:
                break
            elapsed = (time.perf_counter() - t0) * 1e3
            if elapsed * (it + 1) / it > budget_ms:
                break
        if best is None:
            best = self._result(var, v, p_k, qp_iters, ok=False, reason=reason)
        elif reason != "ok":
            best.reason = f"ok({reason} in iteration {it})"
        best.sqp_iterations = it
        return best

    def _result(self, var: _Variant, v: np.ndarray, p: np.ndarray, iters: int,
                ok: bool = True, reason: str = "ok") -> BackendResult:
        var.eval.ins[0][:] = v
        var.eval.ins[1][:] = p
        u, x, viol, rate, cost = var.eval()
        n = self.layout.n
        res = BackendResult(v=v.copy(), u_traj=u.reshape(n, NU).copy(),
                            x_traj=x.reshape(n + 1, NX).copy(), ok=ok, reason=reason,
                            iterations=iters, cost=float(cost[0]),
                            max_clearance_violation_m=max(float(viol[0]), 0.0),
                            max_rate_violation_rad=max(float(rate[0]), 0.0))
        if not (all_finite(res.v) and math.isfinite(res.cost)):
            res.ok, res.reason = False, "nan"
        return res
