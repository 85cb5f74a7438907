"""What every solver back-end provides, and a zero-copy caller for casadi Functions."""

from __future__ import annotations

import functools
import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.cache import BUILD_LOCK
from planner.config import PlannerConfig
from planner.model import NU, NX
from planner.problem import Problem

logger = logging.getLogger(__name__)


class Buffered:
    """Calls a casadi Function on numpy arrays it owns (no per-call conversion).

    casadi converts numpy arguments element by element on every ordinary call; its buffer
    interface binds the memory once. Inputs may be shared with another Buffered's outputs.
    Conic solvers write their results only if the result pointers are bound again before
    every call (rebind_outputs=True).
    """

    def __init__(self, f: ca.Function, inputs: dict[int, np.ndarray] | None = None,
                 rebind_outputs: bool = False) -> None:
        self.f = f
        self.rebind_outputs = rebind_outputs
        self.buf, self._trigger = f.buffer()
        inputs = inputs or {}
        self.ins = []
        for i in range(f.n_in()):
            a = inputs.get(i)
            if a is None:
                a = np.zeros(f.nnz_in(i))
            if a.dtype != np.float64 or not a.flags.c_contiguous or a.size != f.nnz_in(i):
                raise ValueError(f"Buffered input {f.name_in(i)}: "
                                 f"need {f.nnz_in(i)} contiguous floats")
            self.buf.set_arg(i, memoryview(a))
            self.ins.append(a)
        self.outs = []
        for i in range(f.n_out()):
            a = np.zeros(f.nnz_out(i))
            self.buf.set_res(i, memoryview(a))
            self.outs.append(a)

    def rebind(self, f: ca.Function) -> None:
        """Call f instead (same signature) on the same input and output arrays."""
        for i in range(f.n_in()):
            if f.nnz_in(i) != self.ins[i].size:
                raise ValueError(f"Buffered.rebind: input {f.name_in(i)} does not match")
        for i in range(f.n_out()):
            if f.nnz_out(i) != self.outs[i].size:
                raise ValueError(f"Buffered.rebind: output {f.name_out(i)} does not match")
        self.f = f
        self.buf, self._trigger = f.buffer()
        for i, a in enumerate(self.ins):
            self.buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outs):
            self.buf.set_res(i, memoryview(a))

    def __call__(self) -> list[np.ndarray]:
        if self.rebind_outputs:  # conic plugins drop the result pointers after a call
            for i, a in enumerate(self.outs):
                self.buf.set_res(i, memoryview(a))
        self._trigger()
        return self.outs

    def stats(self) -> dict:
        """Solver statistics of the last call (return_status, iter_count, ...)."""
        return dict(self.buf.stats())


@dataclass
class BackendResult:
    """Raw outcome of one back-end solve; the planner turns it into a Plan."""

    v: np.ndarray  # stacked primal solution (problem layout)
    u_traj: np.ndarray  # [N, 3]
    x_traj: np.ndarray  # [N+1, 8], Euler rollout of u_traj from x0
    ok: bool
    reason: str
    iterations: int
    cost: float
    max_clearance_violation_m: float
    max_rate_violation_rad: float
    sqp_iterations: int = 1  # linearisations (1 for a back-end that solves the NLP at once)


class Backend(ABC):
    """One way to solve the problem of planner.problem; same problem for every back-end."""

    name: str = "base"

    def __init_subclass__(cls, **kwargs: object) -> None:
        """Every back-end builds under BUILD_LOCK (fallbacks are built in a thread)."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is not None:
            @functools.wraps(init)
            def locked(self, *args, **kw) -> None:
                with BUILD_LOCK:
                    init(self, *args, **kw)
            cls.__init__ = locked  # type: ignore[method-assign]

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        self.cfg = cfg
        self.problem = problem
        self.layout = problem.layout
        self._eval_buf: Buffered | None = None

    @property
    def _eval(self) -> Buffered:
        """The whole problem's plan evaluation, loaded on first use (back-ends that
        evaluate on their own Functions may never need it; complete() loads it ahead)."""
        if self._eval_buf is None:
            with BUILD_LOCK:  # checked again: a loader thread may be making it
                if self._eval_buf is None:
                    self._eval_buf = Buffered(self.problem.evaluate_function())
        return self._eval_buf

    @classmethod
    def is_cached(cls, cfg: PlannerConfig) -> bool:
        """True when the disk cache holds what building for cfg needs (a cheap guess)."""
        return False

    @abstractmethod
    def solve(self, v_guess: np.ndarray, p: np.ndarray, budget_ms: float,
              shift_duals: bool) -> BackendResult:
        """Solve from the primal guess v_guess with parameters p within about budget_ms."""

    def complete(self) -> None:  # noqa: B027 - optional hook
        """Load what the constructor left for later (thread-safe; solve() calls it when it
        needs something not loaded yet)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget dual warm starts (after a fallback or a jump in the problem)."""

    def prewarm(self) -> None:  # noqa: B027 - optional hook
        """Run the next solve's compiled parts on their current inputs, changing nothing,
        so that their code and data are in the caches when the solve comes."""

    def evaluate(self, v: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float,
                                                              float, float]:
        """(u_traj, x_traj, clearance violation, rate violation, cost) of a primal vector."""
        ev = self._eval
        ev.ins[0][:] = v
        ev.ins[1][:] = p
        u, x, viol, rate, cost = ev()
        n = self.layout.n
        return (u.reshape(n, NU).copy(), x.reshape(n + 1, NX).copy(), float(viol[0]),
                float(max(rate[0], 0.0)), float(cost[0]))

    def result(self, v: np.ndarray, p: np.ndarray, ok: bool, reason: str,
               iterations: int) -> BackendResult:
        u, x, viol, rate, cost = self.evaluate(v, p)
        finite = bool(np.isfinite(v).all() and np.isfinite(cost))
        if not finite:
            ok, reason = False, "nan"
        return BackendResult(v=v.copy(), u_traj=u, x_traj=x, ok=ok, reason=reason,
                             iterations=iterations, cost=cost,
                             max_clearance_violation_m=max(viol, 0.0),
                             max_rate_violation_rad=rate)


def shift_duals(lam: np.ndarray | None, block: int, tail: int) -> np.ndarray | None:
    """Shift a stage-blocked multiplier vector one stage ahead (last stage repeated)."""
    if lam is None:
        return None
    out = lam.copy()
    body = len(lam) - tail
    if body >= 2 * block:
        out[: body - block] = lam[block:body]
    return out
