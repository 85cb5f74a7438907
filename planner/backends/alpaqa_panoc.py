"""The paper's solver (sec. II-D): PANOC inside an augmented Lagrangian, through alpaqa.

Single-shooting form: the decision variable is the N inputs u_0..u_{N-1} (3N numbers,
divided by INPUT_SCALE); the states are the forward-Euler rollout from x0. PANOC handles
the input box of eq. 7 by projection. The general constraints are handled by alpaqa's
ALM (at most ALM_MAX_OUTER outer iterations, i.e. at most ALM_MAX_OUTER - 1 penalty
updates, as the paper's penalty method), stage-blocked as, for k = 0..N-1,

    u_k[1:3] - u_{k-1}[1:3] in [-dmax, dmax]                 (eq. 6, u_{-1} = u_prev)
    active_i * (r_{i,k+1} - |p_{k+1} - c_{i,k+1}|) <= 0      ([h]_+ = 0 of eqs. 3-5)

Cost: eq. 2 as in planner.problem (same weights, smoothness against u_prev). The sphere
rows are hard here: the shared problem's slack is not a decision variable. The returned
primal vector carries, per stage, the smallest slack that makes the shared problem's rows
hold, so its cost is the shared problem's cost at that point.

Parameters are the shared problem's vector p (x0, u_prev, x_ref, obstacle centres,
clearances, active flags), set at every solve: no rebuild. The casadi expressions are
compiled once to C by alpaqa (about a minute for N = 40, 8 slots) and cached under a user
cache directory (ALPAQA_CACHE_DIR if set, else $XDG_CACHE_HOME/dynobs-nmpc/alpaqa or
~/.cache/dynobs-nmpc/alpaqa; alpaqa keys the cache by the generated functions, so a
changed config compiles anew).

Warm start: inputs from the planner's shifted guess, multipliers of the previous solve
shifted by one stage. Limits: ALM and PANOC wall-time caps from the budget of each call,
and iteration caps. The ALM result meets the rate limits only to its tolerance; the inputs
are then clipped, stage by stage, into the box and the rate window of the previous input
(a move of the order of that tolerance), and the plan is the rollout of the clipped inputs.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import alpaqa
import casadi as ca
import numpy as np
from alpaqa import casadi_loader

from planner.backends.base import Backend, BackendResult, Buffered
from planner.backends.base import shift_duals as shift_multipliers
from planner.config import PlannerConfig
from planner.model import NU, euler_ca
from planner.problem import Problem, sphere_distance

logger = logging.getLogger(__name__)

ALM_MAX_OUTER = 5  # the first solve and at most 4 penalty updates (paper sec. II-D)
ALM_TOL = 1e-2  # inner stationarity tolerance (projected-gradient norm in scaled inputs)
ALM_DUAL_TOL_M = 1e-4  # constraint violation tolerance (m for spheres, rad for rates)
ALM_INITIAL_PENALTY = 1e4
ALM_PENALTY_UPDATE = 10.0
PANOC_MAX_ITER = 200  # per outer iteration
LBFGS_MEMORY = 10
# An outcome that did not converge (time or iteration cap) still counts as a plan when
# the rollout of its clipped inputs violates no sphere by more than this.
ACCEPT_VIOLATION_M = 1e-3
# PANOC's step is one scalar for all variables: the solver works on xi = u / INPUT_SCALE so
# that thrust (weak effect on the cost) and the angles (strong) have similar curvature.
INPUT_SCALE = (30.0, 1.0, 1.0)
TIME_SHARE = 0.8  # share of the call's budget given to the solver (the rest: preemption, overhead)
CACHE_ENV = "ALPAQA_CACHE_DIR"


def cache_dir() -> Path:
    """Where alpaqa's generated C and compiled problems live (never inside the repo)."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dynobs-nmpc" / "alpaqa"


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[Path]:
    """Send file descriptor 1 (cmake and compiler output) to a temporary file."""
    with tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False) as log:
        path = Path(log.name)
    sys.stdout.flush()
    fd = os.dup(1)
    try:
        with open(path, "w") as out:
            os.dup2(out.fileno(), 1)
        yield path
    finally:
        os.dup2(fd, 1)
        os.close(fd)


def _compile(f: ca.Function, g: ca.Function, c_box: tuple[np.ndarray, np.ndarray],
             d_box: tuple[np.ndarray, np.ndarray], p0: np.ndarray,
             name: str) -> alpaqa.CasADiProblem:
    """Generate, compile (first use only, under a file lock) and load the problem."""
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    old = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(root)  # alpaqa reads its cache location from here
    t0 = time.perf_counter()
    try:
        with open(root / "build.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            with _quiet_stdout() as log_path:
                try:
                    so = casadi_loader.generate_and_compile_casadi_problem_no_load(
                        f, g, C=c_box, D=d_box, param=p0, name=name, second_order="no")
                except Exception:
                    logger.error("alpaqa build failed:\n%s", log_path.read_text())
                    raise
                finally:
                    build_log = log_path.read_text()
                    log_path.unlink(missing_ok=True)
    finally:
        if old is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = old
    if build_log:
        logger.debug("alpaqa build output:\n%s", build_log)
    prob = alpaqa.load_casadi_problem(str(so))
    prob.variable_bounds.lower, prob.variable_bounds.upper = c_box
    prob.general_bounds.lower, prob.general_bounds.upper = d_box
    prob.param = p0
    logger.info("alpaqa problem %s ready in %.1f s (%s)", name, time.perf_counter() - t0, so)
    return prob


def _rate_project(u: ca.SX, problem: Problem) -> list[ca.SX]:
    """Clip u_k into the box and the rate window of u_{k-1}, stage by stage."""
    out, prev = [], problem.u_prev
    for k in range(problem.layout.n):
        uk = problem.limits.project_sym(u[NU * k: NU * (k + 1)], prev)
        out.append(uk)
        prev = uk
    return out


class AlpaqaPanoc(Backend):
    """PANOC + ALM (alpaqa) on the single-shooting form."""

    name = "alpaqa_panoc"

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        super().__init__(cfg, problem)
        n, m = cfg.horizon_steps, cfg.max_obstacles
        self._block = 2 + m  # constraint rows per stage
        self._scale = np.tile(np.asarray(INPUT_SCALE, dtype=float), n)
        xi = ca.SX.sym("xi", NU * n)
        u = xi * ca.DM(self._scale)
        p = problem.p
        f_expr, g_expr = self._expressions(u, problem)
        f = ca.Function("f", [xi, p], [f_expr])
        g = ca.Function("g", [xi, p], [g_expr])
        c_box = (np.tile(cfg.u_min, n) / self._scale, np.tile(cfg.u_max, n) / self._scale)
        dmax = [cfg.dphi_max_rad, cfg.dtheta_max_rad]
        d_lo = np.tile(np.array([-dmax[0], -dmax[1]] + [-np.inf] * m), n)
        d_hi = np.tile(np.array(dmax + [0.0] * m), n)
        self._c_box = c_box
        self._prob = _compile(f, g, c_box, (d_lo, d_hi), np.zeros(problem.n_p),
                              f"nmpc_ss_n{n}_m{m}")
        self._to_v = Buffered(self._lift_function(ca.SX.sym("u", NU * n), problem))
        self._y: np.ndarray | None = None
        self.raw_rate_violation_rad = 0.0  # of the last ALM result, before clipping
        self.last_status = "not_run"

    # ------------------------------------------------------------------ build
    def _expressions(self, u: ca.SX, problem: Problem) -> tuple[ca.SX, ca.SX]:
        cfg = self.cfg
        n, m = cfg.horizon_steps, cfg.max_obstacles
        x, up = problem.x0, problem.u_prev
        cost = ca.SX(0)
        rows = []
        for k in range(n):
            uk = u[NU * k: NU * (k + 1)]
            cost += problem.stage_cost(x, uk, up)
            rows.append(uk[1:3] - up[1:3])
            x = euler_ca(x, uk, cfg=cfg, theta_model=problem.theta)
            for i in range(m):
                dist = sphere_distance(x[0:3] - problem.c[k, 3 * i: 3 * i + 3].T)
                rows.append(problem.active[i] * (problem.r[k, i] - dist))
            up = uk
        cost += problem.terminal_cost(x)
        return cost, ca.vertcat(*rows)

    def _lift_function(self, u: ca.SX, problem: Problem) -> ca.Function:
        """(u, p) -> (v in the shared layout, raw rate violation) with clipped inputs."""
        cfg = self.cfg
        n, m = cfg.horizon_steps, cfg.max_obstacles
        us = _rate_project(u, problem)
        dmax = ca.DM([cfg.dphi_max_rad, cfg.dtheta_max_rad])
        raw = ca.SX(0)
        prev = problem.u_prev
        for k in range(n):
            uk = u[NU * k: NU * (k + 1)]
            raw = ca.fmax(raw, ca.mmax(ca.fabs(uk[1:3] - prev[1:3]) - dmax))
            prev = uk
        x, up = problem.x0, problem.u_prev
        parts = []
        for k in range(n):
            x_next = euler_ca(x, us[k], cfg=cfg, theta_model=problem.theta)
            s = ca.SX(0)
            for i in range(m):
                dist = sphere_distance(x_next[0:3] - problem.c[k, 3 * i: 3 * i + 3].T)
                s = ca.fmax(s, problem.active[i] * (problem.r[k, i] - dist))
            parts += [x, up, us[k], s]
            x, up = x_next, us[k]
        parts += [x, up]
        v = ca.vertcat(*parts)
        return ca.Function("alpaqa_lift", [u, problem.p], [v, raw])

    def _solver(self, budget_ms: float) -> alpaqa.ALMSolver:
        cap = datetime.timedelta(milliseconds=max(TIME_SHARE * budget_ms, 0.1))
        panoc = alpaqa.PANOCSolver(
            {"max_iter": PANOC_MAX_ITER, "max_time": cap,
             "stop_crit": alpaqa.PANOCStopCrit.ProjGradUnitNorm},
            {"memory": LBFGS_MEMORY})
        alm = {"tolerance": ALM_TOL, "dual_tolerance": ALM_DUAL_TOL_M,
               "initial_penalty": ALM_INITIAL_PENALTY,
               "penalty_update_factor": ALM_PENALTY_UPDATE,
               "max_iter": ALM_MAX_OUTER, "max_time": cap, "print_interval": 0}
        return alpaqa.ALMSolver(alm, panoc)

    # ------------------------------------------------------------------ solve
    def reset(self) -> None:
        self._y = None

    def solve(self, v_guess: np.ndarray, p: np.ndarray, budget_ms: float,
              shift_duals: bool) -> BackendResult:
        lay = self.layout
        v_guess = np.asarray(v_guess, dtype=float)
        u0 = np.concatenate([v_guess[lay.w_idx(k): lay.w_idx(k) + NU] for k in range(lay.n)])
        if not np.isfinite(u0).all():
            u0 = np.tile(self.cfg.u_ref, lay.n).astype(float)
        xi0 = np.clip(u0 / self._scale, *self._c_box)
        y0 = self._y
        if y0 is not None and shift_duals:
            y0 = shift_multipliers(y0, self._block, 0)
        if y0 is None:
            y0 = np.zeros(self._prob.num_constraints)
        self._prob.param = p
        solver = self._solver(budget_ms)
        xi, y, stats = solver(self._prob, xi0, y0, asynchronous=False)
        status = stats["status"]
        self.last_status = str(status).rsplit(".", 1)[-1]
        iters = int(stats.get("inner", {}).get("iterations", stats.get("outer_iterations", 0)))
        u = np.asarray(xi, dtype=float).ravel() * self._scale
        y = np.asarray(y, dtype=float).ravel()
        if np.isfinite(u).all() and np.isfinite(y).all():
            self._y = y
        else:
            self.reset()
            u = xi0 * self._scale
        self._to_v.ins[0][:] = u
        self._to_v.ins[1][:] = p
        v, raw = self._to_v()
        self.raw_rate_violation_rad = max(float(raw[0]), 0.0)
        converged = status == alpaqa.SolverStatus.Converged
        res = self.result(v.copy(), p, converged, "ok" if converged else self.last_status,
                          iters)
        if (not converged and res.reason != "nan" and np.isfinite(u).all()
                and res.max_clearance_violation_m <= ACCEPT_VIOLATION_M):
            res.ok, res.reason = True, f"ok({self.last_status})"
        return res
