"""Flight-log metrics: command ringing, hold error, attitude lag and gain (numpy, no I/O
except :func:`log_report`, which reads one flight CSV).

Samples may be irregular (a companion cycle follows state arrivals); every metric
resamples onto a uniform grid first (linear interpolation).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

logger = logging.getLogger(__name__)

RINGING_CUT_HZ = 0.3  # a hold's own motion lies below this; the command above it is ringing

OFFBOARD_STATE = 2  # companion/flightlog.py's safety_state code for OFFBOARD
DEFAULT_GRID_HZ = 100.0
HOLD_BAND_HZ = (0.2, 1.5)  # where a plain hold moves the attitude


class Ringing(NamedTuple):
    std_rad: float
    period_s: float


class HoldError(NamedTuple):
    rms_m: float
    worst_m: float


class LagGain(NamedTuple):
    lag_s: float
    gain: float


def uniform_grid(t_s, *signals, rate_hz: float = DEFAULT_GRID_HZ
                 ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Resample ``signals`` (sampled at increasing ``t_s``) onto a uniform grid."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 4:
        raise ValueError(f"t_s: need at least 4 samples, got {t.size}")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t_s must be strictly increasing")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    grid = np.arange(t[0], t[-1], 1.0 / rate_hz)
    out = []
    for x in signals:
        x = np.asarray(x, dtype=float)
        if x.shape != t.shape:
            raise ValueError(f"signal of shape {x.shape} does not match t_s {t.shape}")
        out.append(np.interp(grid, t, x))
    return grid, out


def detrend(x: np.ndarray) -> np.ndarray:
    """``x`` minus its least-squares line."""
    n = np.arange(x.size, dtype=float)
    slope, offset = np.polyfit(n, x, 1)
    return x - (slope * n + offset)


def band_filter(x: np.ndarray, rate_hz: float, lo_hz: float = 0.0,
                hi_hz: float = math.inf) -> np.ndarray:
    """Zero the FFT bins of ``x`` outside ``lo_hz <= f <= hi_hz``."""
    spec = np.fft.rfft(x)
    f = np.fft.rfftfreq(x.size, 1.0 / rate_hz)
    spec[(f < lo_hz) | (f > hi_hz)] = 0.0
    return np.fft.irfft(spec, x.size)


def ringing_std_rad(t_s, x, f_cut_hz: float = RINGING_CUT_HZ, *,
                    rate_hz: float = DEFAULT_GRID_HZ) -> Ringing:
    """Std of the part of ``x`` above ``f_cut_hz`` and its dominant period (s)."""
    _, (u,) = uniform_grid(t_s, x, rate_hz=rate_hz)
    u = detrend(u)
    spec = np.fft.rfft(u)
    f = np.fft.rfftfreq(u.size, 1.0 / rate_hz)
    spec[f < f_cut_hz] = 0.0
    high = np.fft.irfft(spec, u.size)
    k = int(np.argmax(np.abs(spec)))
    period = 1.0 / f[k] if f[k] > 0 else math.inf
    return Ringing(float(np.std(high)), float(period))


def hold_error_m(t_s, pos_n, pos_e, ref_n, ref_e, *,
                 rate_hz: float = DEFAULT_GRID_HZ) -> HoldError:
    """Horizontal distance to the reference: time-weighted RMS and worst sample (m)."""
    err = np.hypot(np.asarray(pos_n, float) - np.asarray(ref_n, float),
                   np.asarray(pos_e, float) - np.asarray(ref_e, float))
    _, (u,) = uniform_grid(t_s, err, rate_hz=rate_hz)
    return HoldError(float(np.sqrt(np.mean(u * u))), float(np.max(err)))


def lag_and_gain(t_s, cmd, meas, *, band_hz: tuple[float, float] | None = None,
                 max_lag_s: float = 1.0, rate_hz: float = DEFAULT_GRID_HZ) -> LagGain:
    """Delay (s) of ``meas`` behind ``cmd`` and its amplitude ratio.

    The delay is the cross-correlation peak in ``[0, max_lag_s]`` (parabolic
    sub-sample refinement); the gain is the least-squares factor of ``meas``
    on ``cmd`` delayed by it. Both use the mean/trend-free signals, band-passed
    to ``band_hz`` if given.
    """
    _, (c, m) = uniform_grid(t_s, cmd, meas, rate_hz=rate_hz)
    c, m = detrend(c), detrend(m)
    if band_hz is not None:
        c = band_filter(c, rate_hz, *band_hz)
        m = band_filter(m, rate_hz, *band_hz)
    n = c.size
    max_k = min(n // 2, round(max_lag_s * rate_hz))
    if max_k < 2:
        raise ValueError("signal too short for the lag search")
    xc = np.array([np.dot(m[k:], c[:n - k]) / (n - k) for k in range(max_k + 1)])
    k = int(np.argmax(xc))
    frac = 0.0
    if 0 < k < max_k:
        y0, y1, y2 = xc[k - 1], xc[k], xc[k + 1]
        denom = y0 - 2.0 * y1 + y2
        if denom < 0:
            frac = 0.5 * (y0 - y2) / denom
    lag_s = (k + frac) / rate_hz
    idx = np.arange(n, dtype=float)
    delayed = np.interp(idx - lag_s * rate_hz, idx, c, left=np.nan, right=np.nan)
    ok = np.isfinite(delayed)
    den = float(np.dot(delayed[ok], delayed[ok]))
    gain = float(np.dot(m[ok], delayed[ok]) / den) if den > 0 else math.nan
    return LagGain(float(lag_s), gain)


def log_report(path: str | Path) -> dict:
    """Ringing, hold error, lag and gain of the OFFBOARD rows of a companion flight CSV."""
    d = np.genfromtxt(path, delimiter=",", names=True)
    rows = d[d["safety_state"] == OFFBOARD_STATE]
    if rows.size < 4:
        raise ValueError(f"{path}: fewer than 4 OFFBOARD rows")
    t = rows["time_s"]
    report: dict = {"rows": int(rows.size), "duration_s": round(float(t[-1] - t[0]), 3),
                    "row_rate_hz": round(float((rows.size - 1) / (t[-1] - t[0])), 2)}
    for axis in ("roll", "pitch"):
        cmd, meas = rows[f"cmd_{axis}_rad"], rows[f"{axis}_rad"]
        ring = ringing_std_rad(t, cmd)
        broad = lag_and_gain(t, cmd, meas)
        band = lag_and_gain(t, cmd, meas, band_hz=HOLD_BAND_HZ)
        report[axis] = {
            "cmd_ringing_std_rad": round(ring.std_rad, 4),
            "cmd_ringing_period_s": round(ring.period_s, 3),
            "lag_s": round(broad.lag_s, 3), "gain": round(broad.gain, 3),
            "band_lag_s": round(band.lag_s, 3), "band_gain": round(band.gain, 3),
        }
    hold = hold_error_m(t, rows["pos_n_m"], rows["pos_e_m"], rows["ref_n_m"], rows["ref_e_m"])
    report["hold_rms_m"] = round(hold.rms_m, 3)
    report["hold_worst_m"] = round(hold.worst_m, 3)
    report["band_hz"] = list(HOLD_BAND_HZ)
    logger.debug("log report %s: %s", path, report)
    return report
