"""NED/FRD (PX4, wire) <-> NWU/FLU (planner) conversions; the only place that knows both.

PX4: local frame NED, body FRD, quaternion w-x-y-z rotating FRD vectors into NED,
Euler angles ZYX (yaw, pitch, roll). Planner: world x north, y west, z up (NWU),
body x forward, y left, z up (FLU), R = Rz(psi) Ry(theta) Rx(phi). The two are related by
T = diag(1, -1, -1) on both sides, so roll is the same and pitch and yaw change sign.
"""

from __future__ import annotations

import logging
import math

import numpy as np

logger = logging.getLogger(__name__)

_FLIP = np.array([1.0, -1.0, -1.0])


def ned_to_nwu(vec_ned: np.ndarray) -> np.ndarray:
    """Position or velocity (..., 3) from NED to NWU: (x, -y, -z)."""
    v = np.asarray(vec_ned, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError(f"vec_ned: expected shape (..., 3), got {v.shape}")
    return v * _FLIP


def nwu_to_ned(vec_nwu: np.ndarray) -> np.ndarray:
    """Position or velocity (..., 3) from NWU to NED: (x, -y, -z)."""
    v = np.asarray(vec_nwu, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError(f"vec_nwu: expected shape (..., 3), got {v.shape}")
    return v * _FLIP


def px4_euler_to_planner(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float]:
    """PX4 (roll, pitch, yaw) in NED/FRD -> planner (phi, theta, psi) in NWU/FLU."""
    return float(roll_rad), -float(pitch_rad), -float(yaw_rad)


def planner_euler_to_px4(
    phi_rad: float, theta_rad: float, psi_rad: float
) -> tuple[float, float, float]:
    """Planner (phi, theta, psi) in NWU/FLU -> PX4 (roll, pitch, yaw) in NED/FRD."""
    return float(phi_rad), -float(theta_rad), -float(psi_rad)


def quat_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion w-x-y-z of R = Rz(yaw) Ry(pitch) Rx(roll) (body -> world)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)  # floats: once a cycle
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_zyx_from_quat(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a w-x-y-z quaternion, ZYX convention (PX4's Eulerf)."""
    q = _unit(q_wxyz)
    w, x, y, z = q
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


def quat_px4_from_planner_euler(phi_rad: float, theta_rad: float, psi_rad: float) -> np.ndarray:
    """PX4 quaternion (w-x-y-z, FRD -> NED) for a planner attitude (phi, theta, psi)."""
    return quat_from_euler_zyx(*planner_euler_to_px4(phi_rad, theta_rad, psi_rad))


def planner_euler_from_quat_px4(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """Planner (phi, theta, psi) from a PX4 quaternion (w-x-y-z, FRD -> NED)."""
    return px4_euler_to_planner(*euler_zyx_from_quat(q_wxyz))


def quat_ned_to_nwu(q_wxyz: np.ndarray) -> np.ndarray:
    """PX4 quaternion (FRD -> NED) to the planner's (FLU -> NWU): (w, x, -y, -z)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"q_wxyz: expected shape (4,), got {q.shape}")
    return q * np.array([1.0, 1.0, -1.0, -1.0])


def quat_nwu_to_ned(q_wxyz: np.ndarray) -> np.ndarray:
    """Planner quaternion (FLU -> NWU) to PX4's (FRD -> NED): (w, x, -y, -z)."""
    return quat_ned_to_nwu(q_wxyz)


def _unit(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"q_wxyz: expected shape (4,), got {q.shape}")
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"q_wxyz: not a usable quaternion ({q.tolist()})")
    return q / n
