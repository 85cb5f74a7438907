"""The two hypothesis filters of a track as six scalar-measurement Kalman filters.

Both hypotheses (constant velocity and projectile) model each axis on its own: F, Q, H
and R are block diagonal per axis and every covariance a track starts from (diagonal,
or a fit's 2x2 block per axis) is too, so the 12-state filter on [x_cv, x_projectile]
is exactly six independent filters on (position, velocity) with a scalar measurement.
Filter ``i = 3 * k + axis`` (k = 0 constant velocity, 1 projectile). The arithmetic is
that of filterpy's ``KalmanFilter.predict``/``update`` (Joseph form) on the 2x2 blocks,
in plain floats: a 12-state filterpy step costs ~30 us per sample, these ~3 us
(``python -m perception.bench --json``, ``filter_step_us``). Not thread-safe.
"""

from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)

N_FILTERS = 6


class AxisFilters:
    """Means ``p``, ``v`` and covariance entries ``ppp``, ``ppv``, ``pvv`` of six filters."""

    __slots__ = ("p", "ppp", "ppv", "pvv", "v")

    def __init__(self) -> None:
        self.p = [0.0] * N_FILTERS
        self.v = [0.0] * N_FILTERS
        self.ppp = [0.0] * N_FILTERS
        self.ppv = [0.0] * N_FILTERS
        self.pvv = [0.0] * N_FILTERS

    def set(self, p: list[float], v: list[float], ppp: list[float], ppv: list[float],
            pvv: list[float]) -> None:
        """Set all six filters (each argument has six entries)."""
        self.p, self.v = list(p), list(v)
        self.ppp, self.ppv, self.pvv = list(ppp), list(ppv), list(pvv)

    def copy_from(self, other: AxisFilters) -> None:
        self.p, self.v = other.p[:], other.v[:]
        self.ppp, self.ppv, self.pvv = other.ppp[:], other.ppv[:], other.pvv[:]

    def predict(self, a: tuple[float, ...], d: tuple[float, ...], up: tuple[float, ...],
                uv: tuple[float, ...], qpp: tuple[float, ...], qpv: tuple[float, ...],
                qvv: tuple[float, ...]) -> None:
        """x = F x + u, P = F P F^T + Q with F = [[1, a], [0, d]] and u = (up, uv)."""
        p, v, ppp, ppv, pvv = self.p, self.v, self.ppp, self.ppv, self.pvv
        for i in range(N_FILTERS):
            ai, di, vi, pv, vv = a[i], d[i], v[i], ppv[i], pvv[i]
            p[i] += ai * vi + up[i]
            v[i] = di * vi + uv[i]
            ppp[i] += 2.0 * ai * pv + ai * ai * vv + qpp[i]
            ppv[i] = di * pv + ai * di * vv + qpv[i]
            pvv[i] = di * di * vv + qvv[i]

    def update(self, z: tuple[float, float, float], r: float) -> None:
        """Fuse one position measurement (variance r per axis) into every filter."""
        p, v, ppp, ppv, pvv = self.p, self.v, self.ppp, self.ppv, self.pvv
        for i in range(N_FILTERS):
            pp, pv, vv = ppp[i], ppv[i], pvv[i]
            s = pp + r
            kp, kv = pp / s, pv / s
            y = z[i % 3] - p[i]
            p[i] += kp * y
            v[i] += kv * y
            # Joseph form (I - K H) P (I - K H)^T + K r K^T
            g = 1.0 - kp
            ppp[i] = g * g * pp + kp * kp * r
            ppv[i] = g * (pv - kv * pp) + kp * kv * r
            pvv[i] = vv - 2.0 * kv * pv + kv * kv * (pp + r)

    def inflate_velocity(self, k: int, var: float) -> None:
        """Add ``var`` to the velocity variances of hypothesis k (0 or 1)."""
        for i in range(3 * k, 3 * k + 3):
            self.pvv[i] += var

    def reflect(self, k: int, pos_gain: tuple[float, ...], vel_gain: tuple[float, ...]
                ) -> None:
        """P = J P J^T for hypothesis k with J = diag(pos_gain, vel_gain) per axis."""
        for a in range(3):
            i, gp, gv = 3 * k + a, pos_gain[a], vel_gain[a]
            self.ppp[i] *= gp * gp
            self.ppv[i] *= gp * gv
            self.pvv[i] *= gv * gv

    def hypothesis_to(self, src: int, dst: int) -> None:
        """Hypothesis ``dst`` takes the mean and covariance of ``src``."""
        for arr in (self.p, self.v, self.ppp, self.ppv, self.pvv):
            arr[3 * dst:3 * dst + 3] = arr[3 * src:3 * src + 3]

    def state(self, k: int) -> list[float]:
        """[px, py, pz, vx, vy, vz] of hypothesis k."""
        return self.p[3 * k:3 * k + 3] + self.v[3 * k:3 * k + 3]

    def state_array(self, k: int) -> np.ndarray:
        return np.array(self.state(k))

    def cov_array(self, k: int) -> np.ndarray:
        """The 6x6 covariance of hypothesis k on [p, v] (zero across axes)."""
        out = np.zeros((6, 6))
        for a in range(3):
            i = 3 * k + a
            out[a, a] = self.ppp[i]
            out[a, a + 3] = out[a + 3, a] = self.ppv[i]
            out[a + 3, a + 3] = self.pvv[i]
        return out
