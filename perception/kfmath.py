"""Per-configuration constants and small linear algebra shared by all tracks."""

from __future__ import annotations

import logging
import math

import numpy as np

from perception.classes import (
    cv_transition,
    drag_transition,
    horizon_covariance_terms,
    phi_psi,
    white_noise_q,
)
from perception.config import TrackerConfig
from perception.records import MotionClass

logger = logging.getLogger(__name__)


class ModelCache:
    """Per-configuration constants shared by all tracks (horizon terms, r_s profile)."""

    def __init__(self, cfg: TrackerConfig) -> None:
        n = cfg.horizon_steps
        self.cfg = cfg
        self.R = np.eye(3) * cfg.meas_noise_m**2
        self.drag = np.asarray(cfg.drag_per_s, dtype=float)
        self.var_cv = cfg.cv_accel_noise_m_s2**2
        self.var_bal = cfg.projectile_accel_noise_m_s2**2
        self.tau_h = np.arange(n + 1) * cfg.ts_s
        self.r_s = cfg.safety_radius_max_m * np.arange(n + 1) / n
        self.k_sigma = {c: cfg.cov_inflation_k_sigma_by_class[c.value] for c in MotionClass}
        self.zero_margin = np.zeros(n + 1)
        self.zero_margin.setflags(write=False)
        f_cv = cv_transition(cfg.ts_s)
        phi, q = horizon_covariance_terms(f_cv, white_noise_q(cfg.ts_s, self.var_cv), n)
        self.w_cv, self.q_cv_pos = cov_weights(phi), q[:, :3, :3].reshape(n + 1, 9).copy()
        f_b, _ = drag_transition(cfg.ts_s, self.drag, cfg.gravity_m_s2)
        phi, q = horizon_covariance_terms(f_b, white_noise_q(cfg.ts_s, self.var_bal), n)
        self.w_b, self.q_b_pos = cov_weights(phi), q[:, :3, :3].reshape(n + 1, 9).copy()
        self.u_gravity = np.array([0.0, 0.0, -cfg.gravity_m_s2])
        self.coef_h = phi_psi(self.tau_h, self.drag)
        self.mirror_z = np.array([[1.0, 1.0, -1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
        self.drag_t = tuple(float(v) for v in self.drag)
        # flat indices into the stacked 12x12 F, 12x3 B and 12x12 Q
        r3 = np.arange(3)
        self.f_idx = np.concatenate([r3 * 12 + r3 + 3, (r3 + 6) * 12 + r3 + 9,
                                     (r3 + 9) * 12 + r3 + 9])
        self.b_idx = np.concatenate([(r3 + 6) * 3 + r3, (r3 + 9) * 3 + r3])
        qi = []
        for off in (0, 6):
            pp = (r3 + off) * 12 + r3 + off
            pv = np.concatenate([(r3 + off) * 12 + r3 + off + 3, (r3 + off + 3) * 12 + r3 + off])
            vv = (r3 + off + 3) * 12 + r3 + off + 3
            qi.append((pp, pv, vv))
        self.q_idx = np.concatenate([qi[0][0], qi[0][1], qi[0][2], qi[1][0], qi[1][1], qi[1][2]])
        self.s_idx = np.array([(r + o) * 12 + c + o for o in (0, 6) for r in range(3)
                               for c in range(3)])


def cov_weights(phi: np.ndarray) -> np.ndarray:
    """Weights W (n, 4, 9) with pos_cov_j = sum_k W[j, k] * blocks_k(P) + Q_j.

    For transitions whose position rows are [I, diag(c_j)] (constant velocity: c = t,
    linear drag: c = phi(t)), the position covariance of step j is
    Ppp + Ppv diag(c) + diag(c) Pvp + diag(c) Pvv diag(c), element-wise in c.
    """
    c = np.einsum("jii->ji", phi[:, :3, 3:])  # (n, 3)
    ca = np.repeat(c[:, :, None], 3, axis=2).reshape(-1, 9)  # c_a for element (a, b)
    cb = np.repeat(c[:, None, :], 3, axis=1).reshape(-1, 9)  # c_b
    w = np.empty((phi.shape[0], 4, 9))
    w[:, 0] = 1.0  # Ppp
    w[:, 1] = cb  # Ppv diag(c)
    w[:, 2] = ca  # diag(c) Pvp
    w[:, 3] = ca * cb  # diag(c) Pvv diag(c)
    return w


def pos_cov(w: np.ndarray, p6: np.ndarray, q: np.ndarray) -> np.ndarray:
    blocks = p6.reshape(2, 3, 2, 3).transpose(0, 2, 1, 3).reshape(4, 9)
    return (np.einsum("jkm,km->jm", w, blocks) + q).reshape(-1, 3, 3)


def _inv3_rows(a: list[list[float]]) -> list[list[float]] | None:
    """Rows of the inverse of a 3x3 matrix by cofactors (None if singular)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        return None
    r = 1.0 / det
    return [
        [c00 * r, (a02 * a21 - a01 * a22) * r, (a01 * a12 - a02 * a11) * r],
        [c01 * r, (a00 * a22 - a02 * a20) * r, (a02 * a10 - a00 * a12) * r],
        [c02 * r, (a01 * a20 - a00 * a21) * r, (a00 * a11 - a01 * a10) * r],
    ]


def inv_blocks(a: np.ndarray) -> np.ndarray:
    """Inverse of the block-diagonal 6x6 innovation covariance (filterpy's ``inv`` hook)."""
    rows = a.tolist()
    top = _inv3_rows([r[:3] for r in rows[:3]])
    bot = _inv3_rows([r[3:] for r in rows[3:]])
    if top is None or bot is None:
        return np.linalg.inv(a)
    z = [0.0, 0.0, 0.0]
    return np.array([t + z for t in top] + [z + b for b in bot])
