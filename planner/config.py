"""Planner configuration: the paper's defaults (Lindqvist et al. 2020, sec. III-A)."""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "sqp_rti_hpipm", "fatrop", "ipopt", "alpaqa_panoc")
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")
# Fields read only at solve time or when solvers are set up from cached parts: the disk
# cache of built Functions (planner.cache) does not key on them.
RUNTIME_FIELDS = frozenset({
    "backend", "fallback_backends", "deadline_ms", "rti_max_iterations",
    "rti_violation_tol_m", "rti_fast_path", "rti_codegen_slots", "hpipm_mode",
    "hpipm_iter_max", "hpipm_warm_start", "max_abs_angle_rad", "max_speed_m_s",
    "safety_radius_max_m", "escape_offset_m", "escape_trigger_m"})


@dataclass(frozen=True)
class PlannerConfig:
    """All NMPC parameters. Frames: NWU, z up; thrust is mass-normalised (m/s^2)."""

    horizon_steps: int = 40
    ts_s: float = 0.05
    gravity_m_s2: float = 9.81
    tau_phi_s: float = 0.5
    tau_theta_s: float = 0.5
    k_phi: float = 1.0
    k_theta: float = 1.0
    drag_1_s: tuple[float, float, float] = (0.1, 0.1, 0.2)
    q_x: tuple[float, ...] = (5.0, 5.0, 30.0, 3.0, 3.0, 3.0, 8.0, 8.0)
    q_u: tuple[float, float, float] = (5.0, 10.0, 10.0)
    q_du: tuple[float, float, float] = (5.0, 12.0, 12.0)
    u_min: tuple[float, float, float] = (5.0, -0.35, -0.35)
    u_max: tuple[float, float, float] = (13.5, 0.35, 0.35)
    dphi_max_rad: float = 0.08
    dtheta_max_rad: float = 0.08
    safety_radius_max_m: float = 0.2
    max_obstacles: int = 8
    deadline_ms: float = 40.0
    backend: str = "auto"
    # Tried in order when the primary back-end fails and time is left; then the shifted plan.
    fallback_backends: tuple[str, ...] = ("ipopt",)
    # Obstacle constraints are soft: linear + quadratic slack penalty keeps every problem feasible.
    slack_weight_lin: float = 1.0e4
    slack_weight_quad: float = 1.0e4
    # SQP real-time iteration: extra iterations when the predicted clearance is violated.
    # Plans that cannot keep their clearance are solved again from the warm start moved up
    # and down by this much at the horizon's end (0: never); the least violating is kept.
    escape_offset_m: float = 0.3
    escape_trigger_m: float = 1.0e-3  # ... when the predicted clearance is violated by more
    rti_max_iterations: int = 4
    rti_violation_tol_m: float = 1.0e-4
    rti_margin_m: float = 0.01
    rti_inside_weight_z: float = 3.0
    # Try the equality-constrained QP first (exact when no inequality is active).
    rti_fast_path: bool = True
    # Variants with at most this many obstacle slots get linearisation, evaluation and the
    # fast path's solve compiled to C (system C compiler, cached on disk; interpreted when
    # there is none). 0 = never. Two: one obstacle near the floor.
    rti_codegen_slots: int = 2
    hpipm_mode: str = "speed"
    hpipm_iter_max: int = 50
    hpipm_warm_start: int = 0
    qp_inf: float = 1.0e3
    nlp_max_iter: int = 100
    nlp_tol: float = 1.0e-6
    # State sanitising at the input (plants that do not match the model).
    max_abs_angle_rad: float = 1.0
    max_speed_m_s: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(v))
        self._validate()

    def build_material(self, *keep: str) -> dict[str, Any]:
        """The fields a build depends on (all but RUNTIME_FIELDS, except those in keep)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in RUNTIME_FIELDS or f.name in keep}

    @property
    def u_ref(self) -> tuple[float, float, float]:
        """Hover input (g, 0, 0)."""
        return (self.gravity_m_s2, 0.0, 0.0)

    def _validate(self) -> None:
        def need(cond: bool, name: str, msg: str) -> None:
            if not cond:
                raise ValueError(f"PlannerConfig.{name}: {msg} (got {getattr(self, name)!r})")

        def finite_pos(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v)
            ok = ok and (v >= 0 if allow_zero else v > 0)
            kind = "non-negative" if allow_zero else "positive"
            need(ok, name, f"must be a finite {kind} number")

        need(isinstance(self.horizon_steps, int) and self.horizon_steps >= 2, "horizon_steps",
             "must be an integer >= 2")
        need(isinstance(self.max_obstacles, int) and 1 <= self.max_obstacles <= 64,
             "max_obstacles", "must be an integer in [1, 64]")
        for name in ("ts_s", "gravity_m_s2", "tau_phi_s", "tau_theta_s", "k_phi", "k_theta",
                     "dphi_max_rad", "dtheta_max_rad", "deadline_ms", "slack_weight_lin",
                     "slack_weight_quad", "qp_inf", "nlp_tol", "max_abs_angle_rad",
                     "max_speed_m_s", "rti_violation_tol_m"):
            finite_pos(name)
        finite_pos("safety_radius_max_m", allow_zero=True)
        finite_pos("rti_margin_m", allow_zero=True)
        finite_pos("escape_offset_m", allow_zero=True)
        finite_pos("escape_trigger_m", allow_zero=True)
        finite_pos("rti_inside_weight_z")
        for name, n in (("drag_1_s", 3), ("q_x", 8), ("q_u", 3), ("q_du", 3), ("u_min", 3),
                        ("u_max", 3)):
            v = getattr(self, name)
            need(isinstance(v, tuple) and len(v) == n
                 and all(isinstance(e, (int, float)) and math.isfinite(e) for e in v),
                 name, f"must be {n} finite numbers")
        for name in ("drag_1_s", "q_x", "q_u", "q_du"):
            need(all(e >= 0 for e in getattr(self, name)), name, "must be non-negative")
        need(all(lo < hi for lo, hi in zip(self.u_min, self.u_max, strict=True)), "u_min",
             "must be below u_max in every component")
        need(self.u_min[0] >= 0.0, "u_min", "thrust lower bound must be >= 0")
        need(self.u_min[0] <= self.gravity_m_s2 <= self.u_max[0], "u_max",
             "thrust bounds must contain hover thrust g")
        need(all(lo <= 0.0 <= hi for lo, hi in zip(self.u_min[1:], self.u_max[1:], strict=True)),
             "u_min", "angle bounds must contain 0")
        need(self.backend in BACKENDS, "backend", f"must be one of {BACKENDS}")
        need(isinstance(self.fallback_backends, tuple)
             and all(b in BACKENDS[1:] for b in self.fallback_backends),
             "fallback_backends", f"must be a tuple of {BACKENDS[1:]}")
        need(self.hpipm_mode in HPIPM_MODES, "hpipm_mode", f"must be one of {HPIPM_MODES}")
        for name in ("rti_max_iterations", "hpipm_iter_max", "nlp_max_iter"):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 1, name, "must be an integer >= 1")
        need(isinstance(self.rti_codegen_slots, int) and self.rti_codegen_slots >= 0,
             "rti_codegen_slots", "must be an integer >= 0")

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> PlannerConfig:
        """Build from a mapping; unknown keys raise ValueError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"PlannerConfig: unknown field(s) {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    @classmethod
    def default_toml_path(cls) -> Path:
        """The packaged TOML file with the paper's defaults."""
        return Path(__file__).with_name("planner.toml")

    @classmethod
    def from_toml(cls, path: str | Path) -> PlannerConfig:
        """Load from a TOML file: keys at the top level or under a [planner] table."""
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
        if "planner" in data and isinstance(data["planner"], dict):
            data = data["planner"]
        return cls.from_mapping(data)
