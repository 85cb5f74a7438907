"""The SET_ATTITUDE_TARGET the companion sends, checked before it goes out (pure)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

TYPE_MASK_ATTITUDE_THRUST = 7  # ignore body roll, pitch and yaw rates


def checked_setpoint(time_boot_ms: Any, q_wxyz: Any, thrust_norm: Any
                     ) -> tuple[int, list[float], float]:
    """(stamp, q w-x-y-z, thrust 0..1) as the wire takes them; ValueError naming what is
    wrong otherwise (a non-integer or out-of-range stamp, q not a finite unit quaternion,
    thrust outside [0, 1] or not finite)."""
    if isinstance(time_boot_ms, bool) or not isinstance(time_boot_ms, (int, np.integer)):
        raise ValueError(f"time_boot_ms: expected an integer, got {time_boot_ms!r}")
    if not 0 <= int(time_boot_ms) < 2**32:
        raise ValueError(f"time_boot_ms: out of range 0..2^32-1: {time_boot_ms}")
    try:
        q = np.asarray(q_wxyz, dtype=float).reshape(-1)
        thrust = float(thrust_norm)
    except (TypeError, ValueError):
        raise ValueError(f"q_wxyz/thrust_norm: not numbers: {q_wxyz!r}, "
                         f"{thrust_norm!r}") from None
    if q.shape != (4,):
        raise ValueError(f"q_wxyz: expected 4 values, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"q_wxyz: not finite: {q.tolist()}")
    if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
        raise ValueError(f"q_wxyz: not a unit quaternion (norm {np.linalg.norm(q):.6f})")
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise ValueError(f"thrust_norm: must be finite in [0, 1], got {thrust_norm!r}")
    return int(time_boot_ms), [float(v) for v in q], thrust

