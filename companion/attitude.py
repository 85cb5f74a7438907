"""Yaw handling and thrust mapping between the planner and the autopilot.

The planner works in a yaw-compensated world frame (NWU): its roll and pitch
tilt the thrust axis about the world x and y axes. The vehicle flies at some
heading psi, so the commanded tilt is re-expressed in the heading frame
(exactly, through the thrust direction, not by a small-angle rotation), and
the measured attitude is turned back into a world-frame tilt the same way.
All angles here are in the planner's NWU convention (ZYX Euler, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _direction(roll_rad: float, pitch_rad: float, yaw_rad: float
               ) -> tuple[float, float, float]:
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    dx, dy = cr * sp, -sr
    return cy * dx - sy * dy, sy * dx + cy * dy, cr * cp


def _tilt(x: float, y: float, z: float) -> tuple[float, float]:
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"thrust direction must be a finite non-zero vector, got {(x, y, z)!r}")
    return -math.asin(max(-1.0, min(1.0, y / n))), math.atan2(x / n, z / n)


def thrust_direction_nwu(roll_rad: float, pitch_rad: float, yaw_rad: float = 0.0) -> np.ndarray:
    """Unit thrust axis in NWU of R = Rz(yaw) Ry(pitch) Rx(roll) applied to e_z."""
    return np.array(_direction(roll_rad, pitch_rad, yaw_rad))


def tilt_from_direction(d_nwu: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) with Ry(pitch) Rx(roll) e_z = d (d need not be unit)."""
    x, y, z = (float(c) for c in d_nwu)
    return _tilt(x, y, z)


def world_tilt_from_attitude(roll_rad: float, pitch_rad: float,
                             yaw_rad: float) -> tuple[float, float]:
    """World-frame (yaw-compensated) roll and pitch of a measured attitude."""
    return _tilt(*_direction(roll_rad, pitch_rad, yaw_rad))


def heading_tilt_from_world(phi_w_rad: float, theta_w_rad: float,
                            yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch that, flown at heading yaw_rad, give the world-frame tilt."""
    dx, dy, dz = _direction(phi_w_rad, theta_w_rad, 0.0)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return _tilt(cy * dx + sy * dy, -sy * dx + cy * dy, dz)


@dataclass(frozen=True)
class ThrustMap:
    """throttle = hover_throttle * (T / g)^(1 / exponent), clipped to [0, 1].

    exponent 2 (default) is thrust quadratic in throttle (the paper's set-up);
    exponent 1 is an autopilot whose throttle is already linear in thrust.
    """

    hover_throttle: float = 0.5
    gravity_m_s2: float = 9.81
    exponent: float = 2.0

    def throttle(self, thrust_m_s2: float) -> float:
        if not math.isfinite(thrust_m_s2):
            raise ValueError(f"thrust_m_s2 must be finite, got {thrust_m_s2!r}")
        t = max(0.0, thrust_m_s2) / self.gravity_m_s2
        return min(1.0, max(0.0, self.hover_throttle * t ** (1.0 / self.exponent)))

    def thrust(self, throttle: float) -> float:
        """Inverse map, throttle 0..1 to model thrust in m/s^2."""
        return self.gravity_m_s2 * (max(0.0, throttle) / self.hover_throttle) ** self.exponent


# The fastest the hover-throttle estimate may move (throttle per second): fast enough to
# learn a 0.62 vehicle from 0.5 in the 1.2 s of streaming before OFFBOARD, slow enough that
# a few wrong samples cannot drop the vehicle.
HOVER_RATE_MAX_PER_S = 0.15
AUTOPILOT_HOVER_RATE_MAX_PER_S = 0.6  # learning from the autopilot's own hover throttle
# What a sample must look like to teach the hover throttle (both estimators):
LEVEL_VZ_MAX_M_S = 0.15  # the autopilot's own hover: nearly no climb or sink ...
LEVEL_TILT_COS_MIN = 0.97  # ... and nearly level (14 deg)
FLYING_TILT_COS_MIN = 0.8  # in our OFFBOARD: tilted at most 37 deg
MIN_THRUST_M_S2 = 1.0  # a commanded thrust below this says nothing about hover
SAMPLE_DT_S = (1e-3, 0.5)  # the time between two samples, exclusive bounds
AUTOPILOT_THROTTLE_TAU_S = 0.3  # low-pass of the autopilot's own throttle
THRUST_RATIO_BOUNDS = (0.5, 2.0)  # produced / commanded thrust, clamped


class HoverThrottleEstimator:
    """Online hover-throttle estimate from the vertical acceleration residual.

    Compares the vertical acceleration measured between two vehicle states
    with the one the model predicts for the thrust that was commanded, and
    low-passes the ratio of produced to commanded thrust (like PX4's hover
    thrust estimator). Only the steady component is meaningful: the time
    constant must stay well above the vehicle's latency.
    """

    def __init__(self, hover_throttle: float, *, time_constant_s: float, gravity_m_s2: float,
                 drag_z_per_s: float, minimum: float, maximum: float,
                 exponent: float = 2.0) -> None:
        self.hover_throttle = hover_throttle
        self._exponent = exponent
        self._tau = time_constant_s
        self._g = gravity_m_s2
        self._az = drag_z_per_s
        self._min, self._max = minimum, maximum
        self._prev: tuple[float, float] | None = None  # (time_s, vz)

    def observe_autopilot(self, time_s: float, throttle: float, vz_m_s: float,
                          tilt_cos: float) -> float:
        """Learn from the autopilot's own throttle while it hovers in its own mode.

        Outside OFFBOARD, the autopilot's ATTITUDE_TARGET throttle at a steady,
        level hover is the vehicle's hover throttle, measured before we fly it.
        """
        prev_t = self._prev[0] if self._prev is not None else None
        self._prev = (time_s, vz_m_s)
        if prev_t is None or abs(vz_m_s) > LEVEL_VZ_MAX_M_S or tilt_cos < LEVEL_TILT_COS_MIN \
                or not 0.0 < throttle < 1.0:
            return self.hover_throttle
        dt = time_s - prev_t
        if not SAMPLE_DT_S[0] < dt < SAMPLE_DT_S[1]:
            return self.hover_throttle
        alpha = dt / (AUTOPILOT_THROTTLE_TAU_S + dt)
        # a measurement, not an inference from noisy accelerations: it may move faster, so
        # the estimate has settled when OFFBOARD starts (at the in-flight rate it was short
        # by up to 0.03 on a vehicle hovering at 0.7, which then sank 0.3 m after the switch)
        return self._move(alpha * (throttle - self.hover_throttle), dt,
                          AUTOPILOT_HOVER_RATE_MAX_PER_S)

    def _move(self, step: float, dt: float, rate_per_s: float = HOVER_RATE_MAX_PER_S
              ) -> float:
        """Apply one step, rate-limited and clamped into [minimum, maximum]."""
        lim = rate_per_s * dt
        est = self.hover_throttle + min(lim, max(-lim, step))
        self.hover_throttle = min(self._max, max(self._min, est))
        return self.hover_throttle

    def update(self, time_s: float, vz_m_s: float, tilt_cos: float,
               commanded_thrust_m_s2: float | None) -> float:
        """Feed one vehicle state and the thrust in force since the previous one."""
        prev, self._prev = self._prev, (time_s, vz_m_s)
        if prev is None or commanded_thrust_m_s2 is None \
                or commanded_thrust_m_s2 < MIN_THRUST_M_S2:
            return self.hover_throttle
        dt = time_s - prev[0]
        if not SAMPLE_DT_S[0] < dt < SAMPLE_DT_S[1] or tilt_cos < FLYING_TILT_COS_MIN:
            return self.hover_throttle
        accel_z = (vz_m_s - prev[1]) / dt
        produced = (accel_z + self._g + self._az * vz_m_s) / tilt_cos
        ratio = min(THRUST_RATIO_BOUNDS[1], max(THRUST_RATIO_BOUNDS[0],
                                                produced / commanded_thrust_m_s2))
        # produced / commanded = (h_est / h_true)^p, so h_true = h_est / ratio^(1/p), taken to
        # first order in (ratio - 1): the step is linear in the noisy ratio, so its noise
        # averages out; the power's curvature, with the thrust following the same noise
        # through the controller, settled 0.8 % high (a 7-12 cm high hold on px4_sih)
        target = self.hover_throttle * (1.0 - (ratio - 1.0) / self._exponent)
        alpha = dt / (self._tau + dt)
        return self._move(alpha * (target - self.hover_throttle), dt)
