"""UAV model of eq. 1: numpy and casadi twins, forward Euler (prediction) and RK4 (plant).

State x = [px, py, pz, vx, vy, vz, phi, theta] (NWU, m, m/s, rad),
input u = [T (m/s^2), phi_ref, theta_ref] (rad), R = Ry(theta) Rx(phi).
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from planner.config import PlannerConfig

logger = logging.getLogger(__name__)

NX = 8
NU = 3


def xdot_np(x: np.ndarray, u: np.ndarray, *, cfg: PlannerConfig) -> np.ndarray:
    """Continuous-time dynamics (numpy twin)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    v = x[3:6]
    phi, theta = x[6], x[7]
    thrust = u[0]
    drag = np.asarray(cfg.drag_1_s)
    acc = np.array([
        thrust * np.cos(phi) * np.sin(theta),
        -thrust * np.sin(phi),
        thrust * np.cos(phi) * np.cos(theta) - cfg.gravity_m_s2,
    ]) - drag * v
    dphi = (cfg.k_phi * u[1] - phi) / cfg.tau_phi_s
    dtheta = (cfg.k_theta * u[2] - theta) / cfg.tau_theta_s
    return np.concatenate([v, acc, [dphi, dtheta]])


def xdot_ca(x: ca.SX | ca.MX, u: ca.SX | ca.MX, *, cfg: PlannerConfig) -> ca.SX | ca.MX:
    """Continuous-time dynamics (casadi twin)."""
    v = x[3:6]
    phi, theta = x[6], x[7]
    thrust = u[0]
    ax = thrust * ca.cos(phi) * ca.sin(theta) - cfg.drag_1_s[0] * v[0]
    ay = -thrust * ca.sin(phi) - cfg.drag_1_s[1] * v[1]
    az = thrust * ca.cos(phi) * ca.cos(theta) - cfg.gravity_m_s2 - cfg.drag_1_s[2] * v[2]
    dphi = (cfg.k_phi * u[1] - phi) / cfg.tau_phi_s
    dtheta = (cfg.k_theta * u[2] - theta) / cfg.tau_theta_s
    return ca.vertcat(v, ax, ay, az, dphi, dtheta)


def euler_np(x: np.ndarray, u: np.ndarray, *, cfg: PlannerConfig) -> np.ndarray:
    """One forward-Euler step of length ts_s (the prediction model zeta)."""
    return np.asarray(x, dtype=float) + cfg.ts_s * xdot_np(x, u, cfg=cfg)


def euler_ca(x: ca.SX | ca.MX, u: ca.SX | ca.MX, *, cfg: PlannerConfig) -> ca.SX | ca.MX:
    """One forward-Euler step of length ts_s (casadi twin)."""
    return x + cfg.ts_s * xdot_ca(x, u, cfg=cfg)


def rk4_np(x: np.ndarray, u: np.ndarray, dt_s: float, *, cfg: PlannerConfig) -> np.ndarray:
    """One classical Runge-Kutta step of length dt_s with u held constant (bench plant)."""
    x = np.asarray(x, dtype=float)
    k1 = xdot_np(x, u, cfg=cfg)
    k2 = xdot_np(x + 0.5 * dt_s * k1, u, cfg=cfg)
    k3 = xdot_np(x + 0.5 * dt_s * k2, u, cfg=cfg)
    k4 = xdot_np(x + dt_s * k3, u, cfg=cfg)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout_np(x0: np.ndarray, u_traj: np.ndarray, *, cfg: PlannerConfig) -> np.ndarray:
    """Forward-Euler prediction of x_0..x_N from x0 under u_traj[N, 3]."""
    n = u_traj.shape[0]
    xs = np.empty((n + 1, NX))
    xs[0] = x0
    for k in range(n):
        xs[k + 1] = euler_np(xs[k], u_traj[k], cfg=cfg)
    return xs


def euler_function(cfg: PlannerConfig) -> ca.Function:
    """casadi Function (x[8], u[3]) -> x_next[8]."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("euler", [x, u], [euler_ca(x, u, cfg=cfg)], ["x", "u"], ["x_next"])
