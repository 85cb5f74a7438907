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


def drag_terms(t: float, b: float) -> tuple[float, float, float]:
    """The scalar kernel of the linear-drag solution on one axis at offset t.

    v(t) = decay v0 + phi c,  p(t) = p0 + phi v0 + psi c, with decay = exp(-b t),
    phi = (1 - exp(-b t)) / b, psi = (t - phi) / b (1, t and t^2 / 2 when b = 0); c is the
    constant acceleration of that axis.
    """
    if b > 0.0:
        phi = -math.expm1(-b * t) / b
        return math.exp(-b * t), phi, (t - phi) / b
    return 1.0, t, 0.5 * t * t


def phi_psi(tau: np.ndarray, drag: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vector kernel: ``drag_terms`` at offsets ``tau`` for three axes, (n, 3) each."""
    tau = np.asarray(tau, dtype=float)[:, None]
    b = np.asarray(drag, dtype=float)
    nz = b > 0.0
    b_safe = np.where(nz, b, 1.0)
    bt = tau * -b_safe
    decay = np.where(nz, np.exp(bt), 1.0)
    phi = np.where(nz, -np.expm1(bt) / b_safe, tau)
    psi = np.where(nz, (tau - phi) / b_safe, 0.5 * tau * tau)
    return decay, phi, psi


def phi_psi_scalar(dt: float, drag: tuple[float, float, float]) -> tuple[tuple, tuple, tuple]:
    """``drag_terms`` of three axes at one offset, as (decay, phi, psi) triples."""
    b0, b1, b2 = drag
    if b0 == b1 == b2:
        e, f, p = drag_terms(dt, b0)
        return (e, e, e), (f, f, f), (p, p, p)
    t0, t1, t2 = drag_terms(dt, b0), drag_terms(dt, b1), drag_terms(dt, b2)
    return (t0[0], t1[0], t2[0]), (t0[1], t1[1], t2[1]), (t0[2], t1[2], t2[2])


def free_flight(x0: np.ndarray, tau: np.ndarray, gravity_m_s2: float,
                drag: np.ndarray,
                coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Projectile states at offsets ``tau`` without floor contact, shape (n, 6).

    ``coef`` may carry precomputed ``phi_psi(tau, drag)``.
    """
    decay, phi, psi = phi_psi(tau, drag) if coef is None else coef
    out = np.empty((decay.shape[0], 6))
    out[:, :3] = x0[:3] + phi * x0[3:]
    out[:, 3:] = decay * x0[3:]
    out[:, 2] -= psi[:, 2] * gravity_m_s2
    out[:, 5] -= phi[:, 2] * gravity_m_s2
    return out


def _flight_floats(x: list[float], dt: float, gravity_m_s2: float,
                   drag: tuple[float, float, float]) -> list[float]:
    dec, ph, ps = phi_psi_scalar(dt, drag)
    return [
        x[0] + ph[0] * x[3], x[1] + ph[1] * x[4], x[2] + ph[2] * x[5] - ps[2] * gravity_m_s2,
        dec[0] * x[3], dec[1] * x[4], dec[2] * x[5] - ph[2] * gravity_m_s2,
    ]


def free_flight_one(x0: np.ndarray, dt: float, gravity_m_s2: float,
                    drag: tuple[float, float, float]) -> np.ndarray:
    """``free_flight`` for a single offset."""
    return np.array(_flight_floats(x0.tolist() if isinstance(x0, np.ndarray) else list(x0),
                                   dt, gravity_m_s2, drag))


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
    decay, phi, psi = drag_terms(t, b)
    return z0 + phi * vz0 - g * psi, decay * vz0 - g * phi


def contact_time(x0: np.ndarray | list[float], a: float, c: float,
                 model: ProjectileModel) -> float:
    """Offset in [a, c] (either order) where free flight from x0 meets the bounce plane.

    Requires z(a) >= plane > z(c); safeguarded Newton on the exact solution.
    """
    z0, vz0 = float(x0[2]), float(x0[5])
    b, g, plane = float(model.drag_per_s[2]), model.gravity_m_s2, model.plane_z_m
    # start from the drag-free root on the side of c
    disc = vz0 * vz0 + 2.0 * g * (z0 - plane)
    t = c
    if disc >= 0.0:
        r = (vz0 + math.sqrt(disc)) / g if c > a else (vz0 - math.sqrt(disc)) / g
        lo, hi = (a, c) if a < c else (c, a)
        if lo < r < hi:
            t = r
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


def projectile_states(x0: np.ndarray, tau: np.ndarray, model: ProjectileModel,
                      coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                      ) -> tuple[np.ndarray, float | None]:
    """Projectile class (eq. 11) with floor bounces, at monotonic offsets ``tau``.

    ``tau`` is ascending and >= 0 (forward) or descending and <= 0 (backward). The start
    is clamped to the bounce plane (the floor is solid). Returns the states (n, 6) and the
    offset of the first bounce met (None if none). ``coef`` may carry precomputed
    ``phi_psi(tau, drag)`` for the first flight segment.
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
        X = free_flight(x, rel, g, drag, coef if (start == 0 and t_off == 0.0) else None)
        below = np.flatnonzero(X[:, 2] < plane - _EPS_Z)
        if below.size == 0:
            out[start:] = X
            return out, first
        i = int(below[0])
        a = float(rel[i - 1]) if i > 0 else 0.0
        tc = contact_time(x, a, float(rel[i]), model)
        out[start:start + i] = X[:i]
        xc = free_flight_one(x, tc, g, model.drag_per_s)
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


def projectile_positions(x0: np.ndarray, tau: np.ndarray, model: ProjectileModel,
                         coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                         ) -> tuple[np.ndarray, float | None, float]:
    """Forward projectile positions (n, 3) at ascending ``tau >= 0`` with floor bounces.

    The positions-only twin of ``projectile_states`` for the horizon: the bounce chain is
    found with scalar math, then all positions are evaluated in one vectorised pass.
    Returns the positions, the offset of the first bounce (None if none) and the normal
    speed at it. ``coef`` may carry precomputed ``phi_psi(tau, drag)``.
    """
    tau = np.asarray(tau, dtype=float)
    g, plane = model.gravity_m_s2, model.plane_z_m
    drag = np.asarray(model.drag_per_s, dtype=float)
    x = np.array(x0, dtype=float)
    first: float | None = None
    vz_first = 0.0
    if x[2] < plane:
        x[2] = plane
        if x[5] < 0.0:
            first, vz_first = 0.0, -float(x[5])
            x = _reflect(x, model, False)
    resting = x[2] <= plane + 1e-6 and abs(x[5]) < model.rest_speed_m_s
    if not resting and first is None:
        # z is concave in time: no contact if it is still above the plane at the end
        z_end, _ = _z_and_vz(float(tau[-1]), float(x[2]), float(x[5]), float(drag[2]), g)
        if z_end >= plane:
            _, phi, psi = coef if coef is not None else phi_psi(tau, drag)
            out = x[:3] + phi * x[3:]
            out[:, 2] -= g * psi[:, 2]
            return out, None, 0.0
    # bounce chain with plain floats: segment start offsets and states; resting segments
    # carry no gravity
    t_end = float(tau[-1])
    xs = x.tolist()
    seg_t, seg_x, seg_g = [0.0], [xs], [0.0 if resting else 1.0]
    t = 0.0
    bz = float(drag[2])
    drag_t = model.drag_per_s
    en, et = model.restitution, model.restitution_tangential
    while not resting and len(seg_t) <= model.max_bounces + 1:
        z_end, _ = _z_and_vz(t_end - t, xs[2], xs[5], bz, g)
        if z_end >= plane:
            break
        tc = contact_time(xs, 0.0, t_end - t, model)
        xc = _flight_floats(xs, tc, g, drag_t)
        if first is None:
            first, vz_first = t + tc, abs(xc[5])
        xs = [xc[0], xc[1], plane, xc[3] * et, xc[4] * et, -xc[5] * en]
        t += tc
        resting = abs(xs[5]) < model.rest_speed_m_s
        if resting:
            xs[5] = 0.0
        seg_t.append(t)
        seg_x.append(xs)
        seg_g.append(0.0 if resting else 1.0)
    if len(seg_t) > model.max_bounces + 1 and not resting:
        seg_x[-1] = [*seg_x[-1][:5], 0.0]
        seg_g[-1] = 0.0
    # one table row per segment: [start offset, state (6), gravity]; one gather per sample
    table = np.array([[ts, *xs_, gs * g] for ts, xs_, gs in zip(seg_t, seg_x, seg_g,
                                                              strict=True)])
    rows = table[np.searchsorted(table[:, 0], tau, side="right") - 1]
    _, phi, psi = phi_psi(tau - rows[:, 0], drag)
    out = rows[:, 1:4] + phi * rows[:, 4:7]
    out[:, 2] -= rows[:, 7] * psi[:, 2]
    np.maximum(out[:, 2], plane, out=out[:, 2])
    return out, first, vz_first


def projectile_one(x0: np.ndarray, dt: float, model: ProjectileModel) -> np.ndarray:
    """Projectile state at one offset (fast path without floor contact)."""
    plane = model.plane_z_m
    if x0[2] >= plane:
        x = free_flight_one(x0, dt, model.gravity_m_s2, model.drag_per_s)
        if x[2] >= plane:
            return x
    return projectile_states(x0, np.array([dt]), model)[0][0]


def projectile_at(x0: tuple[float, ...], taus: list[float],
                  model: ProjectileModel) -> list[list[float]] | None:
    """Free-flight projectile states at a few offsets in plain floats (no arrays).

    Returns None when the start or any state lies below the bounce plane (the caller then
    uses ``projectile_states``, which handles the contact).
    """
    plane = model.plane_z_m
    if x0[2] < plane:
        return None
    x = list(x0)
    out = []
    for t in taus:
        xt = _flight_floats(x, t, model.gravity_m_s2, model.drag_per_s)
        if xt[2] < plane:
            return None
        out.append(xt)
    return out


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
    decay, phi, psi = phi_psi_scalar(dt, tuple(float(b) for b in drag))
    f = np.eye(6) if f_out is None else f_out
    bm = np.zeros((6, 3)) if b_out is None else b_out
    for i in range(3):
        f[i, i + 3] = phi[i]
        f[i + 3, i + 3] = decay[i]
        bm[i, i] = psi[i]
        bm[i + 3, i] = phi[i]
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
