"""Per-configuration constants shared by all tracks: step coefficients and horizon terms."""

from __future__ import annotations

import logging

import numpy as np

from perception.classes import (
    cv_transition,
    drag_transition,
    horizon_covariance_terms,
    phi_psi,
    phi_psi_scalar,
    white_noise_q,
)
from perception.config import TrackerConfig
from perception.records import MotionClass

logger = logging.getLogger(__name__)

# step coefficients kept per interval: steady sample rates repeat a few intervals
_STEP_CACHE_SIZE = 64

StepCoefs = tuple[tuple[float, ...], ...]


class ModelCache:
    """Per-configuration constants shared by all tracks (horizon terms, r_s profile).

    ``step_coefs(dt)`` are the arguments of ``AxisFilters.predict`` for both hypotheses:
    constant velocity on filters 0-2, the drag transition with gravity on 3-5, and the
    piecewise white-noise acceleration Q of each. The horizon terms are per axis (every
    covariance here is diagonal across axes): the position coefficient c_j of F^j
    (``c_cv``, ``c_b``) and the accumulated process noise Q_j (``qd_cv``, ``qd_b``),
    each (n + 1, 3).
    """

    def __init__(self, cfg: TrackerConfig) -> None:
        n = cfg.horizon_steps
        self.cfg = cfg
        self.meas_var_m2 = cfg.meas_noise_m**2
        self.drag = np.asarray(cfg.drag_per_s, dtype=float)
        self.drag_t = tuple(float(v) for v in self.drag)
        self.var_cv = cfg.cv_accel_noise_m_s2**2
        self.var_bal = cfg.projectile_accel_noise_m_s2**2
        self.tau_h = np.arange(n + 1) * cfg.ts_s
        self.r_s = cfg.safety_radius_max_m * np.arange(n + 1) / n
        self.k_sigma = {c: cfg.cov_inflation_k_sigma_by_class[c.value] for c in MotionClass}
        self.k_noise_scaled = {c: c.value in cfg.cov_margin_noise_scaled for c in MotionClass}
        self.zero_margin = np.zeros(n + 1)
        self.zero_margin.setflags(write=False)
        self.coef_h = phi_psi(self.tau_h, self.drag)
        self.c_cv, self.qd_cv = _horizon_diag(cv_transition(cfg.ts_s),
                                              white_noise_q(cfg.ts_s, self.var_cv), n)
        self.c_b, self.qd_b = _horizon_diag(
            drag_transition(cfg.ts_s, self.drag, cfg.gravity_m_s2)[0],
            white_noise_q(cfg.ts_s, self.var_bal), n)
        self._steps: dict[float, StepCoefs] = {}

    def step_coefs(self, dt: float) -> StepCoefs:
        """(a, d, up, uv, qpp, qpv, qvv) of both hypotheses over ``dt`` (cached)."""
        co = self._steps.get(dt)
        if co is not None:
            return co
        dec, phi, psi = phi_psi_scalar(dt, self.drag_t)
        g = self.cfg.gravity_m_s2
        d2, d3, d4 = dt * dt, 0.5 * dt**3, 0.25 * dt**4
        vc, vb = self.var_cv, self.var_bal
        co = ((dt, dt, dt, *phi), (1.0, 1.0, 1.0, *dec),
              (0.0, 0.0, 0.0, 0.0, 0.0, -psi[2] * g), (0.0, 0.0, 0.0, 0.0, 0.0, -phi[2] * g),
              (d4 * vc,) * 3 + (d4 * vb,) * 3, (d3 * vc,) * 3 + (d3 * vb,) * 3,
              (d2 * vc,) * 3 + (d2 * vb,) * 3)
        if len(self._steps) >= _STEP_CACHE_SIZE:
            self._steps.clear()
        self._steps[dt] = co
        return co


def _horizon_diag(f: np.ndarray, q: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis position coefficient of F^j and diagonal of Q_j, j = 0..steps."""
    phis, qs = horizon_covariance_terms(f, q, steps)
    return (np.einsum("jii->ji", phis[:, :3, 3:]).copy(),
            np.einsum("jii->ji", qs[:, :3, :3]).copy())


def horizon_pos_cov(c: np.ndarray, qd: np.ndarray, ppp: list[float], ppv: list[float],
                    pvv: list[float]) -> np.ndarray:
    """Position covariances (n, 3, 3) over the horizon from per-axis [p, v] covariances.

    Axis a at step j: Ppp + 2 c_ja Ppv + c_ja^2 Pvv + Q_j (the rows [1, c_j] of F^j);
    zero across axes.
    """
    var = c * (2.0 * np.asarray(ppv) + c * np.asarray(pvv))
    var += qd
    var += np.asarray(ppp)
    out = np.zeros((c.shape[0], 3, 3))
    out.reshape(-1, 9)[:, ::4] = var
    return out
