"""Multiple-shooting NLP back-ends through casadi.nlpsol: fatrop and ipopt.

Both solve the exact problem of planner.problem (sphere constraints as distances, with
the same slack); fatrop detects the OCP structure from the variable order
x0, u0, x1, ... with dynamics first in every stage.
"""

from __future__ import annotations

import logging
import time
from abc import abstractmethod

import casadi as ca
import numpy as np

from planner.backends.base import Backend, BackendResult, Buffered
from planner.backends.base import shift_duals as shift_multipliers
from planner.cache import Bundle, default_cache
from planner.config import PlannerConfig
from planner.problem import Problem

logger = logging.getLogger(__name__)

_OK_STATUSES = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


class _NlpBackend(Backend):
    plugin = "ipopt"

    def __init__(self, cfg: PlannerConfig, problem: Problem) -> None:
        super().__init__(cfg, problem)
        self._solver = default_cache().get_or_build(
            *self._cache_id(cfg), lambda: Bundle({"solver": self._build()})).functions["solver"]
        self._bounds = Buffered(problem.bounds_function())
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    @classmethod
    def _cache_id(cls, cfg: PlannerConfig) -> tuple[str, dict]:
        return f"nlp_{cls.name}", cfg.build_material("deadline_ms")

    @classmethod
    def is_cached(cls, cfg: PlannerConfig) -> bool:
        cache = default_cache()
        return cache.path(cache.key(*cls._cache_id(cfg))).exists()

    def _build(self) -> ca.Function:
        pb = self.problem
        nlp = {"x": pb.v, "p": pb.p, "f": pb.cost, "g": pb.g}
        return ca.nlpsol(f"{self.name}_nlp", self.plugin, nlp, self._options())

    @abstractmethod
    def _options(self) -> dict:
        """casadi nlpsol options of the plugin."""

    def reset(self) -> None:
        self._lam_x = None
        self._lam_g = None

    def solve(self, v_guess: np.ndarray, p: np.ndarray, budget_ms: float,
              shift_duals: bool) -> BackendResult:
        """Solve from v_guess; the time cap is fixed at build (ipopt's max_wall_time,
        fatrop's iteration limit), so budget_ms is not used per call."""
        self._bounds.ins[0][:] = p
        lbx, ubx, lbg, ubg = (a.copy() for a in self._bounds())
        args = {"x0": v_guess, "p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if self._lam_x is not None and self._lam_g is not None:
            args["lam_x0"] = self._shift(self._lam_x, x=True) if shift_duals else self._lam_x
            args["lam_g0"] = self._shift(self._lam_g, x=False) if shift_duals else self._lam_g
        t0 = time.perf_counter()
        try:
            sol = self._solver(**args)
        except RuntimeError as exc:  # casadi raises on evaluation errors
            logger.warning("%s failed: %s", self.name, exc)
            return self.result(np.asarray(v_guess, dtype=float), p, False, "exception", 0)
        stats = self._solver.stats()
        v = np.asarray(sol["x"], dtype=float).ravel()
        # interior-point solvers relax bounds by ~1e-8: put the inputs exactly in the box
        np.clip(v, lbx, ubx, out=v)
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False)) or status in _OK_STATUSES
        iters = int(stats.get("iter_count", 0))
        lam_x = np.asarray(sol["lam_x"], dtype=float).ravel()
        lam_g = np.asarray(sol["lam_g"], dtype=float).ravel()
        if np.isfinite(lam_x).all() and np.isfinite(lam_g).all():  # also of an interrupted solve
            self._lam_x, self._lam_g = lam_x, lam_g
        else:
            self.reset()
        logger.debug("%s: %s in %.2f ms", self.name, status, (time.perf_counter() - t0) * 1e3)
        return self.result(v, p, ok, "ok" if ok else status, iters)

    def _shift(self, lam: np.ndarray, x: bool) -> np.ndarray:
        lay = self.layout
        if x:
            return shift_multipliers(lam, lay.z_idx(1), lay.n_var - lay.z_idx(lay.n))
        return shift_multipliers(lam, lay.n_con // lay.n, 0)


class FatropBackend(_NlpBackend):
    """casadi + fatrop on the multiple-shooting form."""

    name = "fatrop"
    plugin = "fatrop"

    def _options(self) -> dict:
        return {
            "structure_detection": "auto",
            "equality": self.problem.equality,
            "expand": True,
            "print_time": False,
            "debug": False,
            "fatrop": {"print_level": 0, "max_iter": self.cfg.nlp_max_iter,
                       "tol": self.cfg.nlp_tol, "mu_init": 1e-1},
        }


class IpoptBackend(_NlpBackend):
    """ipopt on the multiple-shooting form: the robust fallback."""

    name = "ipopt"
    plugin = "ipopt"

    def _options(self) -> dict:
        return {
            "expand": True,
            "print_time": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": self.cfg.nlp_max_iter,
                      "tol": self.cfg.nlp_tol, "max_wall_time": 0.9 * self.cfg.deadline_ms / 1e3,
                      "warm_start_init_point": "yes", "mu_init": 1e-2,
                      "linear_solver": "mumps", "mu_strategy": "adaptive"},
        }
