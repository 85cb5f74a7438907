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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)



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


def _reflect(x: list[float], model: ProjectileModel, backward: bool) -> list[float]:
    """State across a bounce, on the plane: forward post from pre, backward pre from post."""
    en, et = model.restitution, model.restitution_tangential
    if backward:
        kt = 1.0 / et if et > 0 else 0.0
        kn = -1.0 / en if en > 0 else 0.0
    else:
        kt, kn = et, -en
    return [x[0], x[1], model.plane_z_m, x[3] * kt, x[4] * kt, x[5] * kn]


def _rest(x: list[float], model: ProjectileModel) -> list[float]:
    """On the plane at rest: no normal velocity (the tangential one decays with drag)."""
    return [x[0], x[1], model.plane_z_m, x[3], x[4], 0.0]


def bounce_chain(x0: np.ndarray | list[float], t_end: float, model: ProjectileModel
                 ) -> tuple[list[tuple[float, list[float], bool]], float | None, float]:
    """Flight segments of the projectile from offset 0 to ``t_end`` (< 0: backward).

    Each segment is (start offset, state there, gravity on); a segment at rest on the
    plane carries no gravity. The start is clamped to the bounce plane (the floor is
    solid); after ``max_bounces`` + 1 contacts the ball rests. Returns the segments, the
    offset of the first bounce met (None if none) and the normal speed at it. z is
    concave in time, so a segment still above the plane at ``t_end`` has no contact
    before it.
    """
    g, plane, rest = model.gravity_m_s2, model.plane_z_m, model.rest_speed_m_s
    backward = t_end < 0.0
    x = [float(v) for v in x0]
    first: float | None = None
    vz_first = 0.0
    if x[2] < plane:
        x[2] = plane
        if (x[5] > 0.0) if backward else (x[5] < 0.0):
            first, vz_first = 0.0, abs(x[5])
            x = _reflect(x, model, backward)
    resting = x[2] <= plane + 1e-6 and abs(x[5]) < rest
    if resting:
        x = _rest(x, model)
    segs = [(0.0, x, not resting)]
    t = 0.0
    bz = model.drag_per_s[2]
    while not resting:
        if len(segs) > model.max_bounces + 1:
            segs[-1] = (t, _rest(x, model), False)
            break
        z_end, _ = _z_and_vz(t_end - t, x[2], x[5], bz, g)
        if z_end >= plane:
            break
        tc = contact_time(x, 0.0, t_end - t, model)
        xc = _flight_floats(x, tc, g, model.drag_per_s)
        if first is None:
            first, vz_first = t + tc, abs(xc[5])
        x = _reflect(xc, model, backward)
        t += tc
        resting = abs(xc[5] if backward else x[5]) < rest
        if resting:
            x = _rest(x, model)
        segs.append((t, x, not resting))
    return segs, first, vz_first


def projectile_states(x0: np.ndarray, tau: np.ndarray, model: ProjectileModel,
                      coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                      ) -> tuple[np.ndarray, float | None]:
    """Projectile class (eq. 11) with floor bounces, at monotonic offsets ``tau``.

    ``tau`` is ascending and >= 0 (forward) or descending and <= 0 (backward). Returns
    the states (n, 6) and the offset of the first bounce met (None if none). ``coef``
    may carry precomputed ``phi_psi(tau, drag)`` (used when there is no bounce).
    """
    states, first, _ = _projectile(x0, tau, model, coef, with_vel=True)
    return states, first


def projectile_positions(x0: np.ndarray, tau: np.ndarray, model: ProjectileModel,
                         coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                         ) -> tuple[np.ndarray, float | None, float]:
    """Forward projectile positions (n, 3) at ascending ``tau >= 0`` with floor bounces.

    Returns the positions, the offset of the first bounce (None if none) and the normal
    speed at it.
    """
    pos, first, vz_first = _projectile(x0, tau, model, coef, with_vel=False)
    return pos, first, vz_first


def _projectile(x0: np.ndarray, tau: np.ndarray, model: ProjectileModel,
                coef: tuple[np.ndarray, np.ndarray, np.ndarray] | None, *, with_vel: bool
                ) -> tuple[np.ndarray, float | None, float]:
    """The bounce chain in plain floats, then every state (or position) in one pass."""
    tau = np.asarray(tau, dtype=float).reshape(-1)
    n = tau.shape[0]
    if n == 0:
        return np.empty((0, 6 if with_vel else 3)), None, 0.0
    backward = bool(tau[-1] < 0.0 or (n > 1 and tau[0] > tau[-1]))
    segs, first, vz_first = bounce_chain(x0, float(tau[-1]), model)
    g = model.gravity_m_s2
    if len(segs) == 1:
        x = np.array(segs[0][1])
        out = free_flight(x, tau, g if segs[0][2] else 0.0, model.drag_per_s,
                          coef if segs[0][2] else None)
        if not with_vel:
            out = out[:, :3]
    else:
        # one table row per segment: [start offset, state (6), gravity]; one gather
        table = np.array([[ts, *xs, g if on else 0.0] for ts, xs, on in segs])
        key = -table[:, 0] if backward else table[:, 0]
        rows = table[np.searchsorted(key, -tau if backward else tau, side="right") - 1]
        decay, phi, psi = phi_psi(tau - rows[:, 0], model.drag_per_s)
        out = np.empty((n, 6 if with_vel else 3))
        out[:, :3] = rows[:, 1:4] + phi * rows[:, 4:7]
        out[:, 2] -= rows[:, 7] * psi[:, 2]
        if with_vel:
            out[:, 3:] = decay * rows[:, 4:7]
            out[:, 5] -= rows[:, 7] * phi[:, 2]
    np.maximum(out[:, 2], model.plane_z_m, out=out[:, 2])
    return out, first, vz_first


def projectile_one(x0: np.ndarray, dt: float, model: ProjectileModel) -> np.ndarray:
    """Projectile state at one offset (fast path without floor contact)."""
    plane = model.plane_z_m
    if x0[2] >= plane:
        x = free_flight_one(x0, dt, model.gravity_m_s2, model.drag_per_s)
        if x[2] >= plane:
            return x
    return _projectile(x0, np.array([dt]), model, None, with_vel=True)[0][0]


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


def window_errors(hist: Sequence[tuple], x_cv: Sequence[float], x_proj: Sequence[float],
                  model: ProjectileModel) -> tuple[dict[str, float], float]:
    """e_traj (eq. 12) of each class over a classification window, and its span.

    ``hist`` holds (t_s, z, v_cv, v_projectile, velocity weight) per sample, oldest first;
    ``x_cv`` and ``x_proj`` are the filters' current states (at the newest sample). Each
    hypothesis is back-propagated from its state to the real times of the past samples (no
    resampling); the position term compares with the measured positions (common to all
    classes), the velocity term with that filter's past velocities. The span is the sum
    over past samples of |tau_j| + w_j. ({} and 0 with fewer than 2 samples.) Plain floats:
    the window is a handful of samples.
    """
    n = len(hist)
    if n < 2:
        return {}, 0.0
    pcx, pcy, pcz, vcx, vcy, vcz = x_cv
    t_now = hist[-1][0]
    past = [hist[i] for i in range(n - 2, -1, -1)]  # newest first
    taus = [r[0] - t_now for r in past]
    proj = projectile_at(tuple(x_proj), taus, model)
    if proj is None:
        proj = projectile_states(np.array(x_proj), np.array(taus), model)[0].tolist()
    hyp = math.hypot
    e_s = e_l = e_p = 0.0
    span = 0.0
    for (_, (zx, zy, zz), (ax, ay, az), (bx, by, bz), w), tau, xp in zip(
            past, taus, proj, strict=True):
        dx, dy, dz = zx - pcx, zy - pcy, zz - pcz
        e_s += hyp(dx, dy, dz)
        e_l += hyp(dx - vcx * tau, dy - vcy * tau, dz - vcz * tau)
        e_p += hyp(zx - xp[0], zy - xp[1], zz - xp[2])
        span += w - tau
        if w > 0.0:
            e_s += w * hyp(ax, ay, az)
            e_l += w * hyp(ax - vcx, ay - vcy, az - vcz)
            e_p += w * hyp(bx - xp[3], by - xp[4], bz - xp[5])
    return {"static": e_s, "linear": e_l, "projectile": e_p}, span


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
