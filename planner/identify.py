"""Identification of eq. 1 from flight data: delayed attitude response, drag, hover throttle.

Pure numpy, no I/O. Frames and units are the planner's (NWU, rad, m/s, mass-normalised thrust).
Every fit returns a frozen record with an ``ok`` flag and a ``reason``; computed values are
clipped into the bounds of planner/model.py (delay into DELAY_BOUNDS_S), so a record can never
make the prediction model unstable. The fits assume one contiguous stretch of data in which the
commands are the vehicle's (OFFBOARD); they cannot tell a slow vehicle from a slow estimator,
and thrust and attitude are assumed to share one delay.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from planner.model import DRAG_BOUNDS_1_S, GAIN_BOUNDS, TAU_BOUNDS_S, ModelParams

logger = logging.getLogger(__name__)

DELAY_BOUNDS_S = (0.0, 0.4)
HOVER_THROTTLE_BOUNDS = (0.05, 0.95)
THRUST_EXPONENTS = (1.0, 2.0)  # "linear" and "quadratic" throttle-to-thrust curves
MAX_GAP_S = 0.3  # longer gaps split the data: a fit needs one contiguous stretch
_TAU_GRID = np.geomspace(0.5 * TAU_BOUNDS_S[0], 2.0 * TAU_BOUNDS_S[1], 28)


def _clip(v: float, lo_hi: tuple[float, float]) -> float:
    return min(max(v, lo_hi[0]), lo_hi[1])


def _outside(name: str, v: float, lo_hi: tuple[float, float]) -> str:
    return "" if lo_hi[0] <= v <= lo_hi[1] else f"{name} {v:.3g} outside {lo_hi}"


def _check_series(t: np.ndarray, min_duration_s: float) -> str:
    if t.size < 10:
        return f"too few samples ({t.size})"
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        return "time stamps not strictly increasing"
    if dt.max() > MAX_GAP_S:
        return f"gap of {dt.max():.2f} s in the data (one contiguous stretch expected)"
    if t[-1] - t[0] < min_duration_s:
        return f"too short ({t[-1] - t[0]:.1f} s < {min_duration_s:.1f} s)"
    return ""


def _finite_rows(*cols: np.ndarray) -> np.ndarray:
    keep = np.ones(cols[0].shape[0], dtype=bool)
    for c in cols:
        keep &= np.isfinite(c).reshape(c.shape[0], -1).all(axis=1)
    return keep


def _hold_integral(t: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Integral from t[0] to s of u held constant from each stamp to the next (s >= t[0])."""
    cum = np.concatenate([[0.0], np.cumsum(u[:-1] * np.diff(t))])
    i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, t.size - 1)
    return cum[i] + u[i] * (s - t[i])


def _hold_value(t: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """u held from each stamp to the next, sampled at times s (before t[0]: u[0])."""
    return u[np.clip(np.searchsorted(t, s, side="right") - 1, 0, t.size - 1)]


@dataclass(frozen=True)
class AttitudeFit:
    """meas' = (gain * cmd(t - delay_s) + bias_rad - meas) / tau_s on one axis.

    rms_rad and r2 are output-error figures: the fitted model simulated over the whole record
    from the first measurement, against the measurement. Values are NaN when no fit ran. A
    response faster than TAU_BOUNDS_S allows is fitted at its floor, a gain above
    GAIN_BOUNDS is clipped to its ceiling (ok, noted in reason); either only makes the plans
    gentler. Out of the box the other way the fit is refused.
    """

    delay_s: float
    tau_s: float
    gain: float
    bias_rad: float
    rms_rad: float
    r2: float
    excitation_rad: float
    n_samples: int
    ok: bool
    reason: str


def _failed_attitude(n: int, excitation: float, reason: str) -> AttitudeFit:
    nan = math.nan
    return AttitudeFit(nan, nan, nan, nan, nan, nan, excitation, n, False, reason)


def _simulate_first_order(ubar: np.ndarray, a: np.ndarray) -> np.ndarray:
    """x[k+1] = a x[k] + (1 - a) ubar[k], x[0] = 0; ubar (n-1, m), a (m,) -> x (n, m)."""
    x = np.zeros((ubar.shape[0] + 1, ubar.shape[1]))
    b = 1.0 - a
    for k in range(ubar.shape[0]):
        x[k + 1] = a * x[k] + b * ubar[k]
    return x


def _batched_sse(cols: list[np.ndarray], y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares y ~ sum_i coef_i cols[i][:, m] for every column m at once.

    cols: regressors of shape (n, m); returns (sum of squared residuals (m,), coef (m, p)),
    by the normal equations (well conditioned here: a few regressors of similar scale).
    """
    k = len(cols)
    G = np.empty((cols[0].shape[1], k, k))
    for i in range(k):
        for j in range(i, k):
            G[:, i, j] = G[:, j, i] = np.einsum("nm,nm->m", cols[i], cols[j])
    r = np.stack([y @ c for c in cols], axis=-1)
    G = G + 1e-12 * np.eye(k) * np.trace(G, axis1=1, axis2=2)[:, None, None]
    coef = np.linalg.solve(G, r[..., None])[..., 0]
    sse = float(y @ y) - np.einsum("mi,mi->m", coef, r)
    return np.maximum(sse, 0.0), coef


def _parabola_min(xs: np.ndarray, cost: np.ndarray, i: int) -> float:
    """Vertex of the parabola through the grid minimum and its neighbours (clamped to them)."""
    if i <= 0 or i >= xs.size - 1:
        return float(xs[i])
    c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
    den = c0 - 2.0 * c1 + c2
    if den <= 0.0:
        return float(xs[i])
    h = xs[i + 1] - xs[i]
    return float(xs[i] + _clip(0.5 * h * (c0 - c2) / den, (-h, h)))


def fit_attitude(t_s: np.ndarray, cmd_rad: np.ndarray, meas_rad: np.ndarray, *,
                 delays_s: np.ndarray | None = None, dt_s: float = 0.01,
                 min_excitation_rad: float = 0.01, min_duration_s: float = 3.0,
                 min_r2: float = 0.3) -> AttitudeFit:
    """Fit a delayed first-order response; cmd[k] holds from t_s[k] until t_s[k+1].

    On a uniform grid of dt_s the exact step of the ODE is y+ = a y + (1 - a)(K ubar + c),
    a = exp(-dt/tau), where ubar is the delayed command averaged over the step (its exact
    integral, so the delay has sub-sample resolution; treating it as constant within the step
    is an O(dt/tau) approximation). Equation error (ARX) least squares over the delay grid
    (default 0..0.4 s every 5 ms) picks the delay; an output-error search over (delay, tau)
    around it, with (K, bias, initial state) by linear least squares, removes ARX's bias under
    measurement noise. The measurement is interpolated linearly onto the grid.
    """
    t = np.asarray(t_s, dtype=float).ravel()
    u = np.asarray(cmd_rad, dtype=float).ravel()
    y_raw = np.asarray(meas_rad, dtype=float).ravel()
    if not t.size == u.size == y_raw.size:
        raise ValueError(f"t_s, cmd_rad, meas_rad: lengths differ ({t.size}, {u.size}, "
                         f"{y_raw.size})")
    keep = _finite_rows(t, u, y_raw)
    t, u, y_raw = t[keep], u[keep], y_raw[keep]
    excitation = float(np.std(u)) if u.size else math.nan
    d_grid = (np.arange(DELAY_BOUNDS_S[0], DELAY_BOUNDS_S[1] + 1e-9, 0.005)
              if delays_s is None else np.asarray(delays_s, dtype=float))
    d_max = float(d_grid.max())
    reason = _check_series(t, min_duration_s + d_max)
    if not reason and keep.mean() < 0.9:
        reason = f"{(~keep).sum()} non-finite samples"
    if reason:
        return _failed_attitude(int(t.size), excitation, reason)
    if not excitation >= min_excitation_rad:
        return _failed_attitude(int(t.size), excitation,
                                f"too little excitation (command std {excitation:.4f} rad "
                                f"< {min_excitation_rad} rad)")
    h = dt_s
    tg = t[0] + d_max + h * np.arange(int((t[-1] - t[0] - d_max) / h) + 1)
    y = np.interp(tg, t, y_raw)

    def ubar(d: np.ndarray) -> np.ndarray:  # (n-1, len(d))
        s = tg[:, None] - d[None, :]
        return np.diff(_hold_integral(t, u, s), axis=0) / h

    # ARX over the whole delay grid: y[k+1] = a y[k] + b ubar[k] + c.
    ub = ubar(d_grid)
    y0, y1 = y[:-1], y[1:]
    ones = np.ones_like(y0)
    sse = _batched_sse([np.broadcast_to(y0[:, None], ub.shape), ub,
                        np.broadcast_to(ones[:, None], ub.shape)], y1)[0]
    j_arx = int(np.argmin(sse))

    # Output error around the ARX delay: grid over (delay, tau), linear LS for (K, c, y0).
    d_loc = d_grid[max(0, j_arx - 10): j_arx + 11]
    taus = _TAU_GRID
    a = np.exp(-h / taus)
    ub_loc = ubar(d_loc)
    n = tg.size
    decay = a[None, :] ** np.arange(n)[:, None]  # (n, n_tau)
    xs = _simulate_first_order(np.repeat(ub_loc, taus.size, axis=1), np.tile(a, d_loc.size))
    dec_all = np.tile(decay, (1, d_loc.size))
    cost = _batched_sse([xs, 1.0 - dec_all, dec_all], y)[0].reshape(d_loc.size, taus.size)
    i_best, j_best = np.unravel_index(int(np.argmin(cost)), cost.shape)
    delay = _parabola_min(d_loc, cost[:, j_best], int(i_best))
    tau = math.exp(_parabola_min(np.log(taus), cost[i_best, :], int(j_best)))
    notes = []
    if tau < TAU_BOUNDS_S[0]:
        # a response faster than the model can hold (its floor is 2 Ts, for the integration,
        # not for plausibility): the floor is the nearest model, with the delay refitted for
        # it (the lag the clipped tau misses moves into the delay)
        notes.append(f"tau_s {tau:.3g} clipped to {TAU_BOUNDS_S[0]}")
        tau = TAU_BOUNDS_S[0]
        a_b = math.exp(-h / tau)
        xs_b = _simulate_first_order(ub_loc, np.full(d_loc.size, a_b))
        dec_b = np.broadcast_to((a_b ** np.arange(n))[:, None], xs_b.shape)
        cost_b = _batched_sse([xs_b, 1.0 - dec_b, dec_b], y)[0]
        delay = _parabola_min(d_loc, cost_b, int(np.argmin(cost_b)))
    # Final linear LS and figures at the refined (delay, tau).
    a1 = math.exp(-h / tau)
    x1 = _simulate_first_order(ubar(np.array([delay])), np.array([a1]))[:, 0]
    dec = a1 ** np.arange(n)
    X = np.column_stack([x1, 1.0 - dec, dec])
    coef = np.linalg.lstsq(X, y, rcond=None)[0]
    gain, bias = float(coef[0]), float(coef[1])
    resid = X @ coef - y
    rms = float(np.sqrt(np.mean(resid**2)))
    var = float(np.var(y))
    r2 = 1.0 - float(np.mean(resid**2)) / var if var > 0.0 else math.nan
    if gain > GAIN_BOUNDS[1]:
        # a stronger response than the box holds (an underdamped attitude excited near its
        # resonance fits K 1.5-1.9): the ceiling, like the tau floor, only makes the plans
        # gentler than the vehicle would allow
        notes.append(f"gain {gain:.3g} clipped to {GAIN_BOUNDS[1]}")
    # out of the box the other way, the model would plan harder than the vehicle: a slower
    # attitude, a weaker gain or a delay at its bound is what a fit of a limit cycle gives
    # (its data hold one frequency), so such fits are refused
    problems = [p for p in (_outside("delay_s", delay, DELAY_BOUNDS_S),
                            _outside("tau_s", tau, TAU_BOUNDS_S),
                            "" if gain >= GAIN_BOUNDS[0] else _outside("gain", gain, GAIN_BOUNDS))
                if p]
    if not r2 >= min_r2:
        problems.insert(0, f"poor fit (r2 {r2:.2f} < {min_r2})")
    logger.debug("attitude fit: delay %.3f s tau %.3f s K %.3f r2 %.3f", delay, tau, gain, r2)
    return AttitudeFit(_clip(delay, DELAY_BOUNDS_S), _clip(tau, TAU_BOUNDS_S),
                       _clip(float(gain), GAIN_BOUNDS), float(bias), rms, r2, excitation,
                       int(t.size), not problems, "; ".join(problems + notes))


# -- translational part: drag and thrust ------------------------------------------------------

def _box(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average along axis 0 (edges: shorter windows)."""
    if width <= 1:
        return x
    k = np.ones(width) / width
    norm = np.convolve(np.ones(x.shape[0]), k, mode="same")
    if x.ndim == 1:
        return np.convolve(x, k, mode="same") / norm
    return np.column_stack([np.convolve(c, k, mode="same") / norm for c in x.T])


@dataclass(frozen=True)
class _Translational:
    """Smoothed regressors on a uniform grid (edges cut by the smoothing width)."""

    acc: np.ndarray  # (n, 3) NWU, from the smoothed velocity
    vel: np.ndarray  # (n, 3)
    phi: np.ndarray
    theta: np.ndarray
    throttle: np.ndarray  # held command (throttle or thrust), delayed


def _translational(t: np.ndarray, vel: np.ndarray, phi: np.ndarray, theta: np.ndarray,
                   throttle: np.ndarray, delay_s: float, smoothing_s: float,
                   dt_s: float) -> _Translational:
    tg = np.arange(t[0] + delay_s, t[-1], dt_s)
    w = max(1, round(smoothing_s / dt_s))
    v = _box(np.column_stack([np.interp(tg, t, vel[:, i]) for i in range(3)]), w)
    acc = np.gradient(v, dt_s, axis=0)
    cut = slice(w, max(w, tg.size - w))
    return _Translational(acc[cut], v[cut], _box(np.interp(tg, t, phi), w)[cut],
                          _box(np.interp(tg, t, theta), w)[cut],
                          _box(_hold_value(t, throttle, tg - delay_s), w)[cut])


@dataclass(frozen=True)
class ThrustFit:
    """T = g (throttle / hover_throttle)^exponent, fitted on the vertical axis.

    z drag is fitted jointly as a nuisance term (drag_z_1_s). exponent_identified is False when
    the exponent was given or the throttle varied too little to tell the curves apart (then
    the given exponent, or 2, is kept).
    """

    hover_throttle: float
    exponent: float
    exponent_identified: bool
    drag_z_1_s: float
    rms_m_s2: float
    r2: float
    n_samples: int
    ok: bool
    reason: str


def _thrust_ls(tr: _Translational, g: float, p: float) -> tuple[np.ndarray, np.ndarray, float]:
    tilt = np.cos(tr.phi) * np.cos(tr.theta)
    X = np.column_stack([tilt * np.maximum(tr.throttle, 0.0) ** p, -tr.vel[:, 2]])
    rhs = tr.acc[:, 2] + g
    coef, *_ = np.linalg.lstsq(X, rhs, rcond=None)
    resid = X @ coef - rhs
    return coef, resid, float(np.sum(resid**2))


def fit_thrust(t_s: np.ndarray, throttle: np.ndarray, vel_nwu_m_s: np.ndarray,
               phi_rad: np.ndarray, theta_rad: np.ndarray, *, gravity_m_s2: float = 9.81,
               exponent: float | None = 2.0, delay_s: float = 0.0, smoothing_s: float = 0.3,
               dt_s: float = 0.02, min_duration_s: float = 3.0) -> ThrustFit:
    """Hover throttle (and, with exponent=None, the curve 1 or 2) from vertical acceleration.

    Least squares of a_z + g = g/h^p throttle(t - delay)^p cos(phi) cos(theta) - D_z v_z,
    with a_z the derivative of the box-smoothed velocity and every regressor smoothed alike.
    """
    t = np.asarray(t_s, dtype=float).ravel()
    thr = np.asarray(throttle, dtype=float).ravel()
    vel = np.asarray(vel_nwu_m_s, dtype=float).reshape(-1, 3)
    phi = np.asarray(phi_rad, dtype=float).ravel()
    theta = np.asarray(theta_rad, dtype=float).ravel()
    keep = _finite_rows(t, thr, vel, phi, theta)
    t, thr, vel, phi, theta = t[keep], thr[keep], vel[keep], phi[keep], theta[keep]
    p_given = 2.0 if exponent is None else float(exponent)
    nan = math.nan
    reason = _check_series(t, min_duration_s)
    if not reason and np.any((thr <= 0.0) | (thr > 1.0)):
        reason = "throttle outside (0, 1]"
    if reason:
        return ThrustFit(nan, p_given, False, nan, nan, nan, int(t.size), False, reason)
    tr = _translational(t, vel, phi, theta, thr, delay_s, smoothing_s, dt_s)
    fits = {p: _thrust_ls(tr, gravity_m_s2, p)
            for p in (THRUST_EXPONENTS if exponent is None else (p_given,))}
    p_best = min(fits, key=lambda p: fits[p][2])
    spread = float(np.std(np.log(np.maximum(tr.throttle, 1e-6))))
    # Tell the curves apart only when the throttle moved and one curve is clearly better.
    identified = exponent is None and spread > 0.01 and (
        fits[p_best][2] < 0.8 * max(f[2] for f in fits.values()))
    p = p_best if identified else p_given
    coef, resid, _ = fits[p]
    var = float(np.var(tr.acc[:, 2]))
    r2 = 1.0 - float(np.mean(resid**2)) / var if var > 0.0 else nan
    problems = []
    if not coef[0] > 0.0:
        problems.append("non-positive thrust coefficient")
        hover = nan
    else:
        hover = (gravity_m_s2 / coef[0]) ** (1.0 / p)
        problems += [s for s in (_outside("hover_throttle", hover, HOVER_THROTTLE_BOUNDS),) if s]
        hover = _clip(hover, HOVER_THROTTLE_BOUNDS)
    return ThrustFit(float(hover), p, bool(identified), _clip(float(coef[1]), DRAG_BOUNDS_1_S),
                     float(np.sqrt(np.mean(resid**2))), r2, int(t.size), not problems,
                     "; ".join(problems))


@dataclass(frozen=True)
class DragAxisFit:
    """a = (thrust term) - drag_1_s v + bias on one NWU axis; excitation is the speed std."""

    drag_1_s: float
    bias_m_s2: float
    rms_m_s2: float
    r2: float
    excitation_m_s: float
    ok: bool
    reason: str


@dataclass(frozen=True)
class DragFit:
    axes: tuple[DragAxisFit, DragAxisFit, DragAxisFit]
    n_samples: int

    @property
    def drag_1_s(self) -> tuple[float, float, float]:
        return tuple(a.drag_1_s for a in self.axes)  # type: ignore[return-value]


def fit_drag(t_s: np.ndarray, vel_nwu_m_s: np.ndarray, phi_rad: np.ndarray,
             theta_rad: np.ndarray, thrust_m_s2: np.ndarray, *, gravity_m_s2: float = 9.81,
             delay_s: float = 0.0, smoothing_s: float = 0.3, dt_s: float = 0.02,
             min_speed_std_m_s: float = 0.15, min_r2: float = 0.05,
             min_duration_s: float = 3.0) -> DragFit:
    """Per-axis linear drag by least squares on eq. 1's acceleration (with a bias per axis).

    thrust_m_s2[k] is the mass-normalised thrust commanded at t_s[k]; it acts delay_s later.
    Low speeds identify drag poorly: an axis whose speed std is below min_speed_std_m_s is
    not ok; a tilt or thrust bias the per-axis bias cannot absorb shows up as drag.
    """
    t = np.asarray(t_s, dtype=float).ravel()
    vel = np.asarray(vel_nwu_m_s, dtype=float).reshape(-1, 3)
    phi = np.asarray(phi_rad, dtype=float).ravel()
    theta = np.asarray(theta_rad, dtype=float).ravel()
    thr = np.asarray(thrust_m_s2, dtype=float).ravel()
    keep = _finite_rows(t, vel, phi, theta, thr)
    t, vel, phi, theta, thr = t[keep], vel[keep], phi[keep], theta[keep], thr[keep]
    nan = math.nan
    reason = _check_series(t, min_duration_s)
    if reason:
        bad = DragAxisFit(nan, nan, nan, nan, nan, False, reason)
        return DragFit((bad, bad, bad), int(t.size))
    tr = _translational(t, vel, phi, theta, thr, delay_s, smoothing_s, dt_s)
    thrust = tr.throttle  # the held, delayed and smoothed thrust command
    cp, sp = np.cos(tr.phi), np.sin(tr.phi)
    model_acc = np.column_stack([thrust * cp * np.sin(tr.theta), -thrust * sp,
                                 thrust * cp * np.cos(tr.theta) - gravity_m_s2])
    axes = []
    for i in range(3):
        rhs = model_acc[:, i] - tr.acc[:, i]  # = drag v - bias
        X = np.column_stack([tr.vel[:, i], -np.ones(rhs.size)])
        (drag, bias), *_ = np.linalg.lstsq(X, rhs, rcond=None)
        resid = X @ np.array([drag, bias]) - rhs
        var = float(np.var(tr.acc[:, i]))
        r2 = 1.0 - float(np.mean(resid**2)) / var if var > 0.0 else nan
        # Share of the acceleration the drag term explains beyond the thrust term alone.
        base = float(np.mean((rhs - rhs.mean()) ** 2))
        gain_r2 = 1.0 - float(np.mean(resid**2)) / base if base > 0.0 else nan
        speed = float(np.std(tr.vel[:, i]))
        problems = []
        if speed < min_speed_std_m_s:
            problems.append(f"too little excitation (speed std {speed:.3f} m/s "
                            f"< {min_speed_std_m_s} m/s)")
        elif not gain_r2 >= min_r2:
            problems.append(f"drag explains too little (r2 {gain_r2:.2f} < {min_r2})")
        s = _outside("drag_1_s", float(drag), DRAG_BOUNDS_1_S)
        if s:
            problems.append(s)
        axes.append(DragAxisFit(_clip(float(drag), DRAG_BOUNDS_1_S), float(bias),
                                float(np.sqrt(np.mean(resid**2))), r2, speed, not problems,
                                "; ".join(problems)))
    return DragFit(tuple(axes), int(tr.vel.shape[0]))  # type: ignore[arg-type]


# -- everything together ------------------------------------------------------------------------

@dataclass(frozen=True)
class ModelIdentification:
    """The identified model: fitted where its fit is ok, the prior elsewhere; always bounded."""

    model: ModelParams
    delay_s: float
    hover_throttle: float
    exponent: float
    roll: AttitudeFit
    pitch: AttitudeFit
    thrust: ThrustFit
    drag: DragFit

    @property
    def identified(self) -> dict[str, bool]:
        return {"roll": self.roll.ok, "pitch": self.pitch.ok,
                "delay": self.roll.ok or self.pitch.ok, "thrust": self.thrust.ok,
                **{f"drag_{c}": a.ok for c, a in zip("xyz", self.drag.axes, strict=True)}}


def combined_delay_s(fits: tuple[AttitudeFit, ...], prior_delay_s: float) -> float:
    """Mean delay of the ok fits, weighted by r2 times command variance; else the prior."""
    ok = [f for f in fits if f.ok]
    if not ok:
        return _clip(prior_delay_s, DELAY_BOUNDS_S)
    w = np.array([max(f.r2, 1e-6) * f.excitation_rad**2 for f in ok])
    return _clip(float(np.dot(w, [f.delay_s for f in ok]) / w.sum()), DELAY_BOUNDS_S)


def identify_model(t_s: np.ndarray, cmd_phi_rad: np.ndarray, cmd_theta_rad: np.ndarray,
                   phi_rad: np.ndarray, theta_rad: np.ndarray, vel_nwu_m_s: np.ndarray,
                   throttle: np.ndarray, *, prior: ModelParams, prior_delay_s: float = 0.0,
                   prior_hover_throttle: float = 0.5, exponent: float | None = 2.0,
                   gravity_m_s2: float = 9.81, min_excitation_rad: float = 0.01,
                   min_r2: float = 0.3) -> ModelIdentification:
    """Fit both attitude axes, the thrust curve and the drag, and merge them with the prior."""
    roll = fit_attitude(t_s, cmd_phi_rad, phi_rad, min_excitation_rad=min_excitation_rad,
                        min_r2=min_r2)
    pitch = fit_attitude(t_s, cmd_theta_rad, theta_rad, min_excitation_rad=min_excitation_rad,
                         min_r2=min_r2)
    delay = combined_delay_s((roll, pitch), prior_delay_s)
    thrust = fit_thrust(t_s, throttle, vel_nwu_m_s, phi_rad, theta_rad,
                        gravity_m_s2=gravity_m_s2, exponent=exponent, delay_s=delay)
    hover = thrust.hover_throttle if thrust.ok else prior_hover_throttle
    p = thrust.exponent
    # T = g (throttle / hover)^p: the thrust curve the companion's ThrustMap inverts.
    thrust_m_s2 = gravity_m_s2 * (np.maximum(np.asarray(throttle, dtype=float), 0.0)
                                  / hover) ** p
    drag = fit_drag(t_s, vel_nwu_m_s, phi_rad, theta_rad, thrust_m_s2,
                    gravity_m_s2=gravity_m_s2, delay_s=delay)
    model = ModelParams(
        roll.tau_s if roll.ok else prior.tau_phi_s,
        pitch.tau_s if pitch.ok else prior.tau_theta_s,
        roll.gain if roll.ok else prior.k_phi,
        pitch.gain if pitch.ok else prior.k_theta,
        tuple(a.drag_1_s if a.ok else d  # type: ignore[arg-type]
              for a, d in zip(drag.axes, prior.drag_1_s, strict=True))).bounded()
    return ModelIdentification(model, delay, hover, p, roll, pitch, thrust, drag)
