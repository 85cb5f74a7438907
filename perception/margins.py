"""Uncertainty margin of the clearance: k_class times the predicted position sigma, capped.

sigma_j is the square root of an upper bound on the largest eigenvalue of the predicted
position covariance at step j: the largest absolute row sum (Gershgorin). The planner
keeps the vehicle outside a sphere, so the margin must hold in every direction, which the
largest eigenvalue does; the direction to the vehicle is not known to perception. The
bound equals the largest eigenvalue when the covariance is axis-aligned, which is what
this tracker's filters produce (per-axis models, isotropic measurement noise), and costs
a fraction of an eigen-decomposition per step.
"""

from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)


def sigma_max_m(cov_m2: np.ndarray) -> np.ndarray:
    """sqrt of the Gershgorin bound on the largest eigenvalue of each (3, 3) covariance."""
    return np.sqrt(np.abs(cov_m2).sum(axis=2).max(axis=1))


def uncertainty_margin_m(cov_m2: np.ndarray, k_sigma: float, max_m: float) -> np.ndarray:
    """min(k_sigma * sigma_max_m(cov), max_m) per step, shape (n,)."""
    margin = sigma_max_m(cov_m2)
    margin *= k_sigma
    return np.minimum(margin, max_m, out=margin)
