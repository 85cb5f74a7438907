"""NED/FRD attitude math of the simulator (its own, independent of the companion).

Conventions (PX4): local frame NED, body frame FRD, Tait-Bryan ZYX angles
(yaw about down, pitch about the new right axis, roll about forward), and a
Hamilton quaternion ``(w, x, y, z)`` rotating FRD vectors into NED (MAVLink's
"from NED to FRD" attitude).
"""

from __future__ import annotations

import math

import numpy as np


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, ...]:
    """Quaternion (w, x, y, z) of ZYX Euler angles."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q_wxyz) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def body_down_axis_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The body z (down) axis expressed in NED: third column of R_ned_frd."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], dtype=float
    )


def tilt_from_specific_force(
    force_ned_m_s2: np.ndarray, yaw_rad: float
) -> tuple[float, float, float]:
    """Roll, pitch and collective thrust (m/s^2) that produce a specific force.

    ``force_ned_m_s2`` is the thrust acceleration wanted in NED (pointing up,
    so its z is negative in hover). Returns ``(roll_rad, pitch_rad, thrust_m_s2)``.
    """
    fx, fy, fz = (float(v) for v in force_ned_m_s2)
    thrust = math.sqrt(fx * fx + fy * fy + fz * fz)
    if thrust < 1e-9:
        return 0.0, 0.0, 0.0
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    fxh = cy * fx + sy * fy
    fyh = -sy * fx + cy * fy
    roll = math.asin(max(-1.0, min(1.0, fyh / thrust)))
    pitch = math.atan2(-fxh, -fz)
    return roll, pitch, thrust
