"""Steady horizontal disturbance: wind, or a thrust axis off the reported attitude.

The planner's model (eq. 1) knows thrust, tilt and linear drag; a vehicle in a steady wind
(or whose IMU sits off level) feels a further horizontal acceleration, so it drifts at a
command the model calls hover and each plan of an avoidance mispredicts its own path by
d t^2 / 2. This estimate is the acceleration the measured velocity shows beyond what the
model makes of the measured tilt, the thrust acting and the drag, low-passed; the planner
takes it as the model's disturbance (``ModelParams.dist_m_s2``) and holds against it
without an offset (``Problem.references``).

What it cannot do: tell a disturbance from a thrust or drag error (a wrong drag reads as a
wind that grows with speed; it is measured only in calm flight, where speed is low); follow
gusts faster than its time constant; see a vertical disturbance (the hover-throttle
estimate already integrates that one). It pauses near an obstacle, where a manoeuvre's
unmodelled transients would read as wind, and keeps its value.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from companion.validation import check_ranges
from planner.config import PlannerConfig
from planner.model import DIST_MAX_M_S2, ModelParams, xdot_floats

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DisturbanceConfig:
    """``[disturbance]``: the estimate's low-pass time constant, its bound (at most the
    planner's box, ``planner.model.DIST_MAX_M_S2``) and the calm flight it learns in: tilt
    and thrust near hover, consecutive states at most ``max_gap_s`` apart."""

    enabled: bool = True
    time_constant_s: float = 2.0
    max_m_s2: float = DIST_MAX_M_S2
    max_tilt_rad: float = 0.25
    max_thrust_dev: float = 0.3  # |T / g - 1|
    max_gap_s: float = 0.2

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"disturbance.enabled: must be true or false, got {self.enabled!r}")
        check_ranges("disturbance", self, (
            ("time_constant_s", 0.1, 60.0), ("max_m_s2", 0.0, DIST_MAX_M_S2),
            ("max_tilt_rad", 0.01, 1.0), ("max_thrust_dev", 0.01, 1.0), ("max_gap_s", 0.01, 1.0)))


class DisturbanceEstimator:
    """The low-passed residual of the horizontal acceleration (planner world frame, NWU)."""

    def __init__(self, cfg: DisturbanceConfig, pcfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.pcfg = pcfg
        self.estimate_m_s2 = np.zeros(2)
        self._prev: tuple[float, list[float]] | None = None

    def reset(self) -> None:
        self._prev = None

    def update(self, t_s: float, x_meas: np.ndarray, thrust_m_s2: float, model: ModelParams,
               *, near: bool = False) -> np.ndarray:
        """Take the state measured at t_s (planner state, before any observer) with the
        mass-normalised thrust acting since the last one; returns the estimate."""
        cfg = self.cfg
        if not cfg.enabled:
            return self.estimate_m_s2
        x = [float(v) for v in x_meas[:8]]
        if not all(math.isfinite(v) for v in x) or not math.isfinite(thrust_m_s2):
            self._prev = None
            return self.estimate_m_s2
        if self._prev is not None and t_s == self._prev[0]:
            return self.estimate_m_s2  # the same state again (a cycle between two states)
        prev, self._prev = self._prev, (t_s, x)
        if prev is None:
            return self.estimate_m_s2
        dt = t_s - prev[0]
        g = self.pcfg.gravity_m_s2
        calm = (not near and 0.0 < dt <= cfg.max_gap_s
                and abs(thrust_m_s2 / g - 1.0) <= cfg.max_thrust_dev
                and max(abs(v) for v in (x[6], x[7], prev[1][6], prev[1][7])) <= cfg.max_tilt_rad)
        if not calm:
            return self.estimate_m_s2
        mid = [0.5 * (a + b) for a, b in zip(prev[1], x, strict=True)]
        th = model.as_vector()
        th[7:9] = 0.0  # the model without its disturbance: what is left is the disturbance
        acc = xdot_floats(mid, [thrust_m_s2, 0.0, 0.0], th.tolist(), g)
        resid = np.array([(x[3] - prev[1][3]) / dt - acc[3], (x[4] - prev[1][4]) / dt - acc[4]])
        alpha = min(1.0, dt / cfg.time_constant_s)
        est = self.estimate_m_s2 + alpha * (resid - self.estimate_m_s2)
        self.estimate_m_s2 = np.clip(est, -cfg.max_m_s2, cfg.max_m_s2)
        return self.estimate_m_s2
