"""Baseline planners with Planner.solve's call shape, so one controller flies any of them.

    planner = build_planner("apf", PlannerConfig())        # or "nmpc", "nmpc-static", "hover"
    plan = planner.solve(x, u_prev, x_ref, obs_pos_m, clearance_m, active)

- ``nmpc``: the Planner itself.
- ``nmpc-static``: the same NMPC with every obstacle frozen at its position at the plan's
  start (obs_pos_m[:, 0], which is already the estimate at the time the plan starts, i.e.
  after the delay compensation's extrapolation). The clearance profile stays as perception
  built it, so the only difference from ``nmpc`` is the prediction of the position.
- ``hover``: the same NMPC with no obstacle active: it holds or follows waypoints and
  avoids nothing, which measures how hard a case is.
- ``apf``: an artificial potential field on a PD position controller (ApfPlanner).

The wrappers share the NMPC object they wrap (its warm start, stats and reset), so a
campaign worker builds the expensive Planner once for every NMPC variant.
"""

from __future__ import annotations

import logging
import math
import time
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, fields
from typing import Protocol

import numpy as np

from planner.config import PlannerConfig
from planner.model import NU, NX, ModelParams, euler_np
from planner.planner import Plan, Planner
from planner.problem import InputLimits

logger = logging.getLogger(__name__)

VARIANTS = ("nmpc", "nmpc-static", "apf", "hover")

_EPS = 1e-9
_UP = np.array([0.0, 0.0, 1.0])
_NORTH = np.array([1.0, 0.0, 0.0])


class PlannerLike(Protocol):
    """What the controller needs from a planner."""

    cfg: PlannerConfig

    def solve(self, x: np.ndarray, u_prev: np.ndarray, x_ref: np.ndarray,
              obs_pos_m: np.ndarray, clearance_m: np.ndarray, active: np.ndarray, *,
              model: ModelParams | None = None, deadline_ms: float | None = None) -> Plan: ...

    def reset(self) -> None: ...


class _NmpcWrapper(ABC):
    """The wrapped NMPC with its obstacle arguments rewritten before every solve."""

    def __init__(self, nmpc: PlannerLike) -> None:
        self.nmpc = nmpc
        self.cfg = nmpc.cfg

    @property
    def stats(self) -> Counter[str]:
        return getattr(self.nmpc, "stats", Counter())

    @property
    def backend_name(self) -> str:
        return str(getattr(self.nmpc, "backend_name", "nmpc"))

    def reset(self) -> None:
        self.nmpc.reset()

    @abstractmethod
    def _obstacles(self, obs_pos_m: np.ndarray, active: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The obstacle positions and active flags the wrapped NMPC sees."""

    def solve(self, x: np.ndarray, u_prev: np.ndarray, x_ref: np.ndarray,
              obs_pos_m: np.ndarray, clearance_m: np.ndarray, active: np.ndarray, *,
              model: ModelParams | None = None, deadline_ms: float | None = None) -> Plan:
        """The NMPC's solve on rewritten obstacles; the NMPC validates every argument."""
        obs, act = self._obstacles(obs_pos_m, active)
        return self.nmpc.solve(x, u_prev, x_ref, obs, clearance_m, act, model=model,
                               deadline_ms=deadline_ms)


class StaticObstaclePlanner(_NmpcWrapper):
    """``nmpc-static``: every obstacle's predicted positions replaced by the first one."""

    def _obstacles(self, obs_pos_m: np.ndarray, active: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs_pos_m, dtype=float)
        if obs.ndim != 3 or obs.shape[1] == 0:
            return obs, active  # a malformed array: the NMPC names the problem
        return np.repeat(obs[:, :1], obs.shape[1], axis=1), active


class NoAvoidancePlanner(_NmpcWrapper):
    """``hover``: the NMPC with no obstacle slot active (obstacles are ignored)."""

    def _obstacles(self, obs_pos_m: np.ndarray, active: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(obs_pos_m, dtype=float), np.zeros(np.shape(active), dtype=bool)


@dataclass(frozen=True)
class ApfConfig:
    """Gains of the potential field and of the position controller under it.

    Attraction: a PD law on the reference, a_att = kp (p_ref - p) + kd (v_ref - v), its
    position part capped at attraction_max_m_s2. Repulsion (Khatib 1986, FIRAS):
    eta (1/rho - 1/rho_0) / rho^2 along the outward normal, for a surface distance rho
    below influence_m, capped at repulsion_max_m_s2 per obstacle. rho is taken at the
    constant-velocity closest approach within lookahead_s (obstacle's and vehicle's own
    velocity), so an approaching obstacle repels before it is near; a head-on approach is
    broken towards "up, across the approach" by tie_break_m. The acceleration is inverted
    through the model: tilt towards the specific force (clipped to the box), thrust for the
    vertical part at the current tilt (altitude first), and the attitude reference
    overdriven so the model's first-order tilt response acts with attitude_time_constant_s.
    """

    kp_xy_1_s2: float = 2.0
    kd_xy_1_s: float = 2.5
    kp_z_1_s2: float = 4.0
    kd_z_1_s: float = 3.5
    attraction_max_m_s2: float = 3.0
    attitude_time_constant_s: float = 0.15
    influence_m: float = 1.0
    repulsion_gain_m3_s2: float = 0.125
    repulsion_max_m_s2: float = 10.0
    min_surface_distance_m: float = 0.05
    lookahead_s: float = 1.0
    tie_break_m: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0.0:
                raise ValueError(f"ApfConfig.{f.name}: must be a finite positive number "
                                 f"(got {v!r})")
        if self.min_surface_distance_m >= self.influence_m:
            raise ValueError("ApfConfig.min_surface_distance_m: must be below influence_m "
                             f"(got {self.min_surface_distance_m!r})")


class ApfPlanner:
    """``apf``: potential-field acceleration, inverted through eq. 1 into (T, phi, theta).

    Sees only each obstacle's position at the plan's start and its velocity (the first
    step of obs_pos_m), never the predicted trajectory; it can stall in a local minimum
    (an obstacle sitting on the reference) and has no notion of gravity acting on a ball.
    The input checks, state sanitising and the final guard are the Planner's own methods,
    so one projection keeps every input in the box and the rate window; that projection is
    the law's saturation here, so a plan is "ok" (or "late"), never "+u0_projected".
    plan.u_traj / x_traj are the law's closed-loop rollout against obs_pos_m; cost is NaN
    (nothing is minimised) and iterations 0.
    """

    backend_name = "apf"
    _validate = Planner._validate
    _sanitise = Planner._sanitise
    _guard = Planner._guard

    def __init__(self, config: PlannerConfig | None = None, apf: ApfConfig | None = None
                 ) -> None:
        self.cfg = cfg = config or PlannerConfig()
        self.apf = apf or ApfConfig()
        self.stats: Counter[str] = Counter()
        self.limits = InputLimits.from_config(cfg)
        c = self.apf
        self._kp = np.array([c.kp_xy_1_s2, c.kp_xy_1_s2, c.kp_z_1_s2])
        self._kd = np.array([c.kd_xy_1_s, c.kd_xy_1_s, c.kd_z_1_s])

    def reset(self) -> None:
        """Nothing to forget: the law is memoryless (u_prev comes with every call)."""

    def solve(self, x: np.ndarray, u_prev: np.ndarray, x_ref: np.ndarray,
              obs_pos_m: np.ndarray, clearance_m: np.ndarray, active: np.ndarray, *,
              model: ModelParams | None = None, deadline_ms: float | None = None) -> Plan:
        """One control step; raises ValueError (naming the field) on bad input only.
        ``deadline_ms`` is accepted for the shared call shape; the law has no iterations."""
        t0 = time.perf_counter()
        cfg = self.cfg
        x, u_prev, x_ref, obs, clr, act = self._validate(x, u_prev, x_ref, obs_pos_m,
                                                         clearance_m, active)
        x, u_prev = self._sanitise(x, u_prev)
        m = model if model is not None else ModelParams.from_config(cfg)
        if not m.is_bounded():
            self.stats["model_clipped"] += 1
            m = m.bounded()
        o, r = obs[act], clr[act]
        vo = np.diff(o, axis=1) / cfg.ts_s  # (k, N, 3): velocity over each step
        n = cfg.horizon_steps
        xs = np.empty((n + 1, NX))
        us = np.empty((n, NU))
        xs[0] = x
        prev = u_prev
        for k in range(n):
            a = self.acceleration(xs[k], x_ref, o[:, k], vo[:, k], r[:, max(k, 1)])
            prev = us[k] = self._guard(self.input_for(a, xs[k], m), prev)
            xs[k + 1] = euler_np(xs[k], us[k], cfg=cfg, model=m)
        viol = 0.0
        if o.shape[0]:
            dist = np.linalg.norm(xs[None, 1:, :3] - o[:, 1:], axis=2)
            viol = max(float(np.max(r[:, 1:] - dist)), 0.0)
        solve_ms = (time.perf_counter() - t0) * 1e3
        status = "late" if solve_ms > (cfg.deadline_ms if deadline_ms is None
                                       else deadline_ms) else "ok"
        self.stats["solves"] += 1
        self.stats[status] += 1
        for a in (us, xs):
            a.setflags(write=False)
        u0 = us[0].copy()
        u0.setflags(write=False)
        return Plan(u0=u0, u_traj=us, x_traj=xs, ok=status == "ok", status=status,
                    solve_ms=solve_ms, iterations=0, cost=float("nan"),
                    max_clearance_violation_m=viol, max_rate_violation_rad=0.0,
                    backend=self.backend_name)

    def acceleration(self, x: np.ndarray, x_ref: np.ndarray, obs_m: np.ndarray,
                     obs_vel_m_s: np.ndarray, clearance_m: np.ndarray) -> np.ndarray:
        """Desired acceleration (NWU): attraction plus the repulsion of every obstacle row."""
        c = self.apf
        p, v = x[:3], x[3:6]
        a_pos = self._kp * (x_ref[:3] - p)
        norm = math.sqrt(float(a_pos @ a_pos))
        if norm > c.attraction_max_m_s2:
            a_pos *= c.attraction_max_m_s2 / norm
        a = a_pos + self._kd * (x_ref[3:6] - v)
        if obs_m.shape[0] == 0:
            return a
        d = p - obs_m  # obstacle -> vehicle
        vr = v - obs_vel_m_s  # rate of change of d
        vv = np.einsum("ij,ij->i", vr, vr)
        t = np.minimum(np.maximum(-np.einsum("ij,ij->i", d, vr) / np.maximum(vv, _EPS), 0.0),
                       c.lookahead_s)
        d_star = d + vr * t[:, None]
        dist = np.sqrt(np.einsum("ij,ij->i", d_star, d_star))
        rho = np.maximum(dist - clearance_m, c.min_surface_distance_m)
        mag = np.minimum(c.repulsion_gain_m3_s2 * (1.0 / rho - 1.0 / c.influence_m) / rho**2,
                         c.repulsion_max_m_s2)
        mag[rho >= c.influence_m] = 0.0
        if not mag.any():
            return a
        normal = d_star + c.tie_break_m * _across(vr, vv)
        normal /= np.maximum(np.sqrt(np.einsum("ij,ij->i", normal, normal)), _EPS)[:, None]
        return a + mag @ normal

    def input_for(self, a: np.ndarray, x: np.ndarray, model: ModelParams) -> np.ndarray:
        """(T, phi_ref, theta_ref) whose model response gives acceleration a (before limits)."""
        cfg = self.cfg
        th = model.as_vector()
        f = a + th[4:7] * x[3:6]  # specific force: drag compensated
        f[:2] -= th[7:9]  # and the model's steady disturbance
        f[2] = max(f[2] + cfg.gravity_m_s2, _EPS)  # thrust only pushes up the body z axis
        phi_des = math.asin(min(max(-f[1] / math.sqrt(float(f @ f)), -1.0), 1.0))
        theta_des = math.atan2(f[0], f[2])
        des = np.minimum(np.maximum([phi_des, theta_des], self.limits.u_min[1:] * th[2:4]),
                         self.limits.u_max[1:] * th[2:4])  # the tilts the box can reach
        att = x[6:8]
        # the vertical demand first: thrust along the body axis as it is tilted now
        thrust = f[2] / (math.cos(att[0]) * math.cos(att[1]))
        ref = (att + th[0:2] / self.apf.attitude_time_constant_s * (des - att)) / th[2:4]
        return np.array([thrust, ref[0], ref[1]])


def _across(vr: np.ndarray, vv: np.ndarray) -> np.ndarray:
    """Per row, the unit vector "up" made perpendicular to vr (north when vr is vertical)."""
    w = vr / np.sqrt(np.maximum(vv, _EPS))[:, None]
    w[vv <= _EPS] = 0.0
    up = _UP - w[:, 2:3] * w
    n_up = np.einsum("ij,ij->i", up, up)
    vertical = n_up < 0.01
    if vertical.any():
        up[vertical] = _NORTH - w[vertical, 0:1] * w[vertical]
        n_up[vertical] = np.einsum("ij,ij->i", up[vertical], up[vertical])
    return up / np.sqrt(np.maximum(n_up, _EPS))[:, None]


def nmpc_of(planner: PlannerLike | None) -> PlannerLike | None:
    """The NMPC object under a planner (itself, a wrapper's, or None for the APF)."""
    if isinstance(planner, _NmpcWrapper):
        return planner.nmpc
    if isinstance(planner, ApfPlanner):
        return None
    return planner


def build_planner(variant: str, cfg: PlannerConfig, *, shared: PlannerLike | None = None,
                  apf: ApfConfig | None = None) -> PlannerLike:
    """The planner of a variant; ``shared`` (any variant's planner) supplies the NMPC object,
    so only a missing NMPC is built (slow: compiles and exercises the back-ends)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant: must be one of {VARIANTS}, got {variant!r}")
    if variant == "apf":
        if isinstance(shared, ApfPlanner) and apf in (None, shared.apf):
            return shared
        return ApfPlanner(cfg, apf)
    nmpc = nmpc_of(shared)
    if nmpc is None:
        logger.info("building the NMPC for variant %s", variant)
        nmpc = Planner(cfg)
    if variant == "nmpc-static":
        return StaticObstaclePlanner(nmpc)
    if variant == "hover":
        return NoAvoidancePlanner(nmpc)
    return nmpc
