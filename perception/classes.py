"""Pure motion models of the trajectory classes (paper sec. II-E, eqs. 10-12).

States are ``x = [px, py, pz, vx, vy, vz]`` in NWU (z up). Each model maps a state at
time 0 to states at signed offsets ``tau`` (forward ``tau >= 0`` ascending, or backward
``tau <= 0`` descending), so the same code gives the forward prediction alpha_t at
``j * Ts`` and the backward prediction beta_t at the real times of past samples.

The projectile model ``dv/dt = [0, 0, -g] - B v`` is linear with constant input and is
integrated exactly (not by forward Euler: over a 2 s horizon Euler at 50 ms misses the
drop by ~0.5 m). A floor bounce reflects the normal velocity with the restitution, scales
the tangential velocity, and below ``rest_speed_m_s`` the ball rests on the plane.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

_EPS_Z = 1e-9


@dataclass(frozen=True)
class ProjectileModel:
    """Parameters of the projectile hypothesis; ``plane_z_m`` = floor + body radius."""

    gravity_m_s2: float = 9.81
    drag_per_s: tuple[float, float, float] = (0.1, 0.1, 0.1)
    plane_z_m: float = 0.1
    restitution: float = 0.7
    restitution_tangential: float = 1.0
    rest_speed_m_s: float = 0.3
    max_bounces: int = 4


def phi_psi(tau: np.ndarray, drag: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrals of the linear-drag solution per axis, shape (n, 3) each.

    v(t) = decay v0 + phi c,  p(t) = p0 + phi v0 + psi c, with decay = exp(-B t),
    phi = (1 - exp(-B t)) / B, psi = (t - phi) / B (t and t^2 / 2 when B = 0).
    """
    tau = np.asarray(tau, dtype=float).reshape(-1, 1)
    b = np.asarray(drag, dtype=float).reshape(1, 3)
    nz = b > 0.0
    b_safe = np.where(nz, b, 1.0)
    bt = tau * b_safe
    decay = np.where(nz, np.exp(-tau * b), 1.0)
    phi = np.where(nz, -np.expm1(-bt) / b_safe, tau)
    psi = np.where(nz, (tau - phi) / b_safe, 0.5 * tau * tau)
    return decay, phi, psi


def free_flight(x0: np.ndarray, tau: np.ndarray, gravity_m_s2: float,
                drag: np.ndarray) -> np.ndarray:
    """Projectile states at offsets ``tau`` without floor contact, shape (n, 6)."""
    decay, phi, psi = phi_psi(tau, drag)
    out = np.empty((decay.shape[0], 6))
    out[:, :3] = x0[:3] + phi * x0[3:]
    out[:, 3:] = decay * x0[3:]
    out[:, 2] -= psi[:, 2] * gravity_m_s2
    out[:, 5] -= phi[:, 2] * gravity_m_s2
    return out


def static_states(x0: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Static class: position held, zero velocity."""
    out = np.zeros((np.asarray(tau).shape[0], 6))
    out[:, :3] = x0[:3]
    return out


def linear_states(x0: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Linear class (eq. 10): constant velocity."""
    tau = np.asarray(tau, dtype=float).reshape(-1, 1)
    out = np.empty((tau.shape[0], 6))
    out[:, :3] = x0[:3] + tau * x0[3:]
    out[:, 3:] = x0[3:]
    return out


def _z_and_vz(t: float, z0: float, vz0: float, b: float, g: float) -> tuple[float, float]:
    if b > 0.0:
        e = math.exp(-b * t)
        phi = -math.expm1(-b * t) / b
        psi = (t - phi) / b
        return z0 + phi * vz0 - g * psi, e * vz0 - g * phi
    return z0 + vz0 * t - 0.5 * g * t * t, vz0 - g * t


def contact_time(x0: np.ndarray, a: float, c: float, model: ProjectileModel) -> float:
    """Offset in [a, c] (either order) where free flight from x0 meets the bounce plane.

    Requires z(a) >= plane > z(c); safeguarded Newton on the exact solution.
    """
    z0, vz0 = float(x0[2]), float(x0[5])
    b, g, plane = float(model.drag_per_s[2]), model.gravity_m_s2, model.plane_z_m
    t = c
    for _ in range(40):
        z, vz = _z_and_vz(t, z0, vz0, b, g)
        f = z - plane
        if abs(f) < 1e-10:
            break
        if f >= 0.0:
            a = t
        else:
            c = t
        tn = t - f / vz if vz != 0.0 else math.nan
        lo, hi = (a, c) if a < c else (c, a)
        if not (lo < tn < hi):
            tn = 0.5 * (a + c)
        if abs(tn - t) < 1e-12:
            t = tn
            break
        t = tn
    return t


def _reflect(x: np.ndarray, model: ProjectileModel, backward: bool) -> np.ndarray:
    """Velocity across a bounce: forward post from pre, backward pre from post."""
    y = x.copy()
    y[2] = model.plane_z_m
    en, et = model.restitution, model.restitution_tangential
    if backward:
        y[3:5] = x[3:5] / et if et > 0 else 0.0
        y[5] = -x[5] / en if en > 0 else 0.0
    else:
        y[3:5] = x[3:5] * et
        y[5] = -x[5] * en
    return y


def _resting(x: np.ndarray, tau: np.ndarray, model: ProjectileModel) -> np.ndarray:
    x = x.copy()
    x[5] = 0.0
    out = free_flight(x, tau, 0.0, np.asarray(model.drag_per_s))
    out[:, 2] = model.plane_z_m
    out[:, 5] = 0.0
    return out


def projectile_states(x0: np.ndarray, tau: np.ndarray,
                      model: ProjectileModel) -> tuple[np.ndarray, float | None]:
    """Projectile class (eq. 11) with floor bounces, at monotonic offsets ``tau``.

    ``tau`` is ascending and >= 0 (forward) or descending and <= 0 (backward). The start
    is clamped to the bounce plane (the floor is solid). Returns the states (n, 6) and the
    offset of the first bounce met (None if none).
    """
    tau = np.asarray(tau, dtype=float).reshape(-1)
    n = tau.shape[0]
    out = np.empty((n, 6))
    if n == 0:
        return out, None
    backward = bool(tau[-1] < 0.0 or (n > 1 and tau[0] > tau[-1]))
    drag = np.asarray(model.drag_per_s, dtype=float)
    g, plane = model.gravity_m_s2, model.plane_z_m
    x = np.array(x0, dtype=float)
    first: float | None = None
    resting = False
    if x[2] < plane:
        x[2] = plane
        if (x[5] > 0.0) if backward else (x[5] < 0.0):
            x = _reflect(x, model, backward)
            first = 0.0
    if x[2] <= plane + 1e-6 and abs(x[5]) < model.rest_speed_m_s:
        resting = True
    t_off = 0.0
    start = 0
    for _ in range(model.max_bounces + 1):
        rel = tau[start:] - t_off
        if resting:
            out[start:] = _resting(x, rel, model)
            return out, first
        X = free_flight(x, rel, g, drag)
        below = np.flatnonzero(X[:, 2] < plane - _EPS_Z)
        if below.size == 0:
            out[start:] = X
            return out, first
        i = int(below[0])
        a = float(rel[i - 1]) if i > 0 else 0.0
        tc = contact_time(x, a, float(rel[i]), model)
        out[start:start + i] = X[:i]
        xc = free_flight(x, np.array([tc]), g, drag)[0]
        x = _reflect(xc, model, backward)
        if first is None:
            first = t_off + tc
        t_off += tc
        start += i
        post_vz = xc[5] if backward else x[5]
        if abs(post_vz) < model.rest_speed_m_s:
            resting = True
    rel = tau[start:] - t_off
    out[start:] = _resting(x, rel, model)
    return out, first


def e_traj(pred: np.ndarray, hist: np.ndarray) -> float:
    """Eq. 12: sum over samples of |position error| + |velocity error| (Euclidean)."""
    d = pred - hist
    return float(np.sqrt((d[:, :3] ** 2).sum(1)).sum() + np.sqrt((d[:, 3:] ** 2).sum(1)).sum())


# ---------------------------------------------------------------- Kalman filter matrices

def white_noise_q(dt: float, var: float, out: np.ndarray | None = None) -> np.ndarray:
    """Piecewise white-noise acceleration Q for [x, y, z, vx, vy, vz].

    Equal to ``filterpy.common.Q_discrete_white_noise(2, dt, var, block_size=3,
    order_by_dim=False)``, written into ``out`` without allocation.
    """
    q = np.zeros((6, 6)) if out is None else out
    a, b, c = 0.25 * dt**4 * var, 0.5 * dt**3 * var, dt**2 * var
    for i in range(3):
        q[i, i] = a
        q[i, i + 3] = q[i + 3, i] = b
        q[i + 3, i + 3] = c
    return q


def cv_transition(dt: float, out: np.ndarray | None = None) -> np.ndarray:
    """Constant-velocity state transition F(dt)."""
    f = np.eye(6) if out is None else out
    f[0, 3] = f[1, 4] = f[2, 5] = dt
    return f


def drag_transition(dt: float, drag: np.ndarray, gravity_m_s2: float,
                    f_out: np.ndarray | None = None,
                    b_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition of the drag model: x' = F x + B u with u = [0, 0, -g]."""
    decay, phi, psi = phi_psi(np.array([dt]), drag)
    f = np.eye(6) if f_out is None else f_out
    bm = np.zeros((6, 3)) if b_out is None else b_out
    for i in range(3):
        f[i, i + 3] = phi[0, i]
        f[i + 3, i + 3] = decay[0, i]
        bm[i, i] = psi[0, i]
        bm[i + 3, i] = phi[0, i]
    return f, bm


def horizon_covariance_terms(f: np.ndarray, q: np.ndarray,
                             steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi_j = F^j and accumulated process noise Q_j for j = 0..steps, each (steps+1, 6, 6)."""
    phis = np.empty((steps + 1, 6, 6))
    qs = np.empty((steps + 1, 6, 6))
    phis[0] = np.eye(6)
    qs[0] = 0.0
    for j in range(1, steps + 1):
        phis[j] = f @ phis[j - 1]
        qs[j] = f @ qs[j - 1] @ f.T + q
    return phis, qs
