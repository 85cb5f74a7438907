"""UAV model of eq. 1: numpy and casadi twins, forward Euler (prediction) and RK4 (plant).

State x = [px, py, pz, vx, vy, vz, phi, theta] (NWU, m, m/s, rad),
input u = [T (m/s^2), phi_ref, theta_ref] (rad), R = Ry(theta) Rx(phi).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planner.config import PlannerConfig

logger = logging.getLogger(__name__)

NX = 8
NU = 3
NTHETA = 9  # model parameters: tau_phi, tau_theta, k_phi, k_theta, drag x, y, z, dist x, y

# Bounds of identified parameters. tau >= 2 Ts keeps forward Euler of the attitude stable
# (|1 - Ts/tau| < 1) and K, drag >= 0 keep every mode of the model damped, so no estimate
# inside the box can make the prediction unstable.
TAU_BOUNDS_S = (0.1, 1.5)
GAIN_BOUNDS = (0.3, 1.5)
DRAG_BOUNDS_1_S = (0.0, 1.5)
# A steady horizontal acceleration the vehicle feels besides its thrust and drag (wind, a
# thrust axis off the reported attitude), m/s^2 per axis: 2 m/s^2 asks for 12 deg of tilt.
DIST_MAX_M_S2 = 2.0


def reach_m(cfg: PlannerConfig, speed_m_s: float, horizon_s: float) -> float:
    """How far the model can take the vehicle within ``horizon_s`` from speed ``speed_m_s``
    under the input box (any attitude gain of the stable box): |v| t + a t^2 / 2, a the
    largest |R e3 T - g| over the thrust bounds and the tilt the gain allows. Drag only
    slows the vehicle (d|v|/dt <= a), so it is left out."""
    tilt_ref = max(abs(v) for v in (*cfg.u_min[1:], *cfg.u_max[1:]))
    tilt = min(0.5 * math.pi, GAIN_BOUNDS[1] * tilt_ref)
    cos_t = math.cos(tilt) ** 2  # both axes at the bound: the cosine of the total tilt
    g = cfg.gravity_m_s2
    # |a|^2 = T^2 - 2 T g cos + g^2 is convex in T and falls with cos: its largest value is
    # at a thrust bound and the largest tilt
    a = max(math.sqrt(max(t * t - 2.0 * t * g * cos_t + g * g, 0.0))
            for t in (cfg.u_min[0], cfg.u_max[0]))
    return speed_m_s * horizon_s + 0.5 * a * horizon_s * horizon_s


@dataclass(frozen=True)
class ModelParams:
    """The identifiable part of eq. 1: attitude time constants and gains, linear drag, and a
    steady horizontal disturbance acceleration (x, y of the planner's world frame)."""

    tau_phi_s: float
    tau_theta_s: float
    k_phi: float
    k_theta: float
    drag_1_s: tuple[float, float, float]
    dist_m_s2: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_config(cls, cfg: PlannerConfig) -> ModelParams:
        return cls(cfg.tau_phi_s, cfg.tau_theta_s, cfg.k_phi, cfg.k_theta,
                   tuple(float(d) for d in cfg.drag_1_s))  # type: ignore[arg-type]

    def as_vector(self) -> np.ndarray:
        """[tau_phi, tau_theta, k_phi, k_theta, drag x, y, z, dist x, y] (the planner's
        parameter order)."""
        return np.array([self.tau_phi_s, self.tau_theta_s, self.k_phi, self.k_theta,
                         *self.drag_1_s, *self.dist_m_s2], dtype=float)

    def bounded(self) -> ModelParams:
        """The same parameters clipped into the stable box (NaN takes the box's middle)."""
        def clip(v: float, lo_hi: tuple[float, float]) -> float:
            lo, hi = lo_hi
            return 0.5 * (lo + hi) if not math.isfinite(v) else min(max(v, lo), hi)

        dist = (-DIST_MAX_M_S2, DIST_MAX_M_S2)
        return ModelParams(clip(self.tau_phi_s, TAU_BOUNDS_S), clip(self.tau_theta_s, TAU_BOUNDS_S),
                           clip(self.k_phi, GAIN_BOUNDS), clip(self.k_theta, GAIN_BOUNDS),
                           tuple(clip(d, DRAG_BOUNDS_1_S) for d in self.drag_1_s),  # type: ignore[arg-type]
                           tuple(clip(d, dist) for d in self.dist_m_s2))  # type: ignore[arg-type]

    def is_bounded(self) -> bool:
        return self.bounded() == self


def xdot_floats(x: list[float], u: list[float], th: list[float], g: float) -> list[float]:
    """Eq. 1 on Python floats (the one copy behind xdot_np and the delay prediction)."""
    vx, vy, vz, phi, theta = x[3], x[4], x[5], x[6], x[7]
    thrust = u[0]
    c_phi = math.cos(phi)
    return [vx, vy, vz,
            thrust * c_phi * math.sin(theta) - th[4] * vx + th[7],
            -thrust * math.sin(phi) - th[5] * vy + th[8],
            thrust * c_phi * math.cos(theta) - g - th[6] * vz,
            (th[2] * u[1] - phi) / th[0],
            (th[3] * u[2] - theta) / th[1]]


def equilibrium(theta_model, gravity_m_s2: float, *, sqrt=math.sqrt, atan2=math.atan2,
                asin=math.asin) -> tuple:
    """Hover against the model's disturbance: (thrust, phi, theta, phi_ref, theta_ref) at
    rest, T R e3 = g e3 - d. On floats by default; pass casadi's functions for symbols."""
    dx, dy = theta_model[7], theta_model[8]
    thrust = sqrt(gravity_m_s2 * gravity_m_s2 + dx * dx + dy * dy)
    phi = asin(dy / thrust)
    theta = atan2(-dx, gravity_m_s2)
    return thrust, phi, theta, phi / theta_model[2], theta / theta_model[3]


def xdot_np(x: np.ndarray, u: np.ndarray, *, cfg: PlannerConfig,
            model: ModelParams | None = None) -> np.ndarray:
    """Continuous-time dynamics (numpy twin); ``model`` overrides the config's parameters."""
    th = (model or ModelParams.from_config(cfg)).as_vector().tolist()
    return np.array(xdot_floats(np.asarray(x, dtype=float).tolist(),
                                 np.asarray(u, dtype=float).tolist(), th, cfg.gravity_m_s2))


def xdot_ca(x: ca.SX | ca.MX, u: ca.SX | ca.MX, *, cfg: PlannerConfig,
            theta_model: ca.SX | ca.MX | None = None) -> ca.SX | ca.MX:
    """Continuous-time dynamics (casadi twin); ``theta_model`` is a symbolic parameter
    vector in ModelParams.as_vector() order (None: the config's numbers)."""
    th = theta_model if theta_model is not None else ca.DM(ModelParams.from_config(cfg)
                                                           .as_vector())
    v = x[3:6]
    phi, theta = x[6], x[7]
    thrust = u[0]
    ax = thrust * ca.cos(phi) * ca.sin(theta) - th[4] * v[0] + th[7]
    ay = -thrust * ca.sin(phi) - th[5] * v[1] + th[8]
    az = thrust * ca.cos(phi) * ca.cos(theta) - cfg.gravity_m_s2 - th[6] * v[2]
    dphi = (th[2] * u[1] - phi) / th[0]
    dtheta = (th[3] * u[2] - theta) / th[1]
    return ca.vertcat(v, ax, ay, az, dphi, dtheta)


def euler_np(x: np.ndarray, u: np.ndarray, *, cfg: PlannerConfig,
             model: ModelParams | None = None, dt_s: float | None = None) -> np.ndarray:
    """One forward-Euler step of length dt_s (default ts_s: the prediction model zeta)."""
    h = cfg.ts_s if dt_s is None else dt_s
    return np.asarray(x, dtype=float) + h * xdot_np(x, u, cfg=cfg, model=model)


def euler_ca(x: ca.SX | ca.MX, u: ca.SX | ca.MX, *, cfg: PlannerConfig,
             theta_model: ca.SX | ca.MX | None = None) -> ca.SX | ca.MX:
    """One forward-Euler step of length ts_s (casadi twin)."""
    return x + cfg.ts_s * xdot_ca(x, u, cfg=cfg, theta_model=theta_model)


def rk4_np(x: np.ndarray, u: np.ndarray, dt_s: float, *, cfg: PlannerConfig,
           model: ModelParams | None = None) -> np.ndarray:
    """One classical Runge-Kutta step of length dt_s with u held constant (bench plant)."""
    x = np.asarray(x, dtype=float)
    k1 = xdot_np(x, u, cfg=cfg, model=model)
    k2 = xdot_np(x + 0.5 * dt_s * k1, u, cfg=cfg, model=model)
    k3 = xdot_np(x + 0.5 * dt_s * k2, u, cfg=cfg, model=model)
    k4 = xdot_np(x + dt_s * k3, u, cfg=cfg, model=model)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout_np(x0: np.ndarray, u_traj: np.ndarray, *, cfg: PlannerConfig,
               model: ModelParams | None = None) -> np.ndarray:
    """Forward-Euler prediction of x_0..x_N from x0 under u_traj[N, 3]."""
    n = u_traj.shape[0]
    xs = np.empty((n + 1, NX))
    xs[0] = x0
    for k in range(n):
        xs[k + 1] = euler_np(xs[k], u_traj[k], cfg=cfg, model=model)
    return xs


def predict_over_delay(x: np.ndarray, pending: list[tuple[float, np.ndarray]],
                       delay_s: float, *, cfg: PlannerConfig, model: ModelParams | None = None,
                       max_step_s: float = 0.01) -> np.ndarray:
    """State ``delay_s`` after ``x`` under the inputs still on their way to the vehicle.

    ``pending`` lists (start offset s, u) in time order: input u acts from that offset
    (relative to the time of ``x``) until the next one starts; the first one acts from 0
    whatever its offset. Integrated with forward Euler in steps of at most ``max_step_s``.
    """
    x = np.asarray(x, dtype=float).copy()
    if delay_s <= 0.0 or not pending:
        return x
    th = (model or ModelParams.from_config(cfg)).as_vector().tolist()
    g = cfg.gravity_m_s2
    xs = x.tolist()  # on floats: a few dozen steps of 8 numbers, numpy's overhead dominates
    t = 0.0
    for i, (start, u) in enumerate(pending):
        end = pending[i + 1][0] if i + 1 < len(pending) else delay_s
        a, b = (t if i == 0 else max(start, t)), min(end, delay_s)
        if b <= a:
            continue
        n = max(1, math.ceil((b - a) / max_step_s - 1e-9))
        h = (b - a) / n
        us = np.asarray(u, dtype=float).tolist()
        for _ in range(n):
            xs = [xi + h * di for xi, di in zip(xs, xdot_floats(xs, us, th, g), strict=True)]
        t = b
    return np.array(xs)


def euler_function(cfg: PlannerConfig) -> ca.Function:
    """casadi Function (x[8], u[3]) -> x_next[8]."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("euler", [x, u], [euler_ca(x, u, cfg=cfg)], ["x", "u"], ["x_next"])
