"""What the autopilot's state can plausibly be: absurd values, stamp leaps, jumps (pure)."""

from __future__ import annotations

import numpy as np

from . import frames
from .records import VehicleState

# Beyond these a LOCAL_POSITION_NED is dropped as absurd.
MAX_ABS_POSITION_M = 10_000.0
MAX_ABS_SPEED_M_S = 100.0
MAX_STAMP_LEAP_S = 5.0  # a stamp this far ahead of the time that passed since the last one
REBOOT_STEP_BACK_MS = 1000  # a stamp this far behind the last one: the autopilot rebooted
# A state whose position or velocity moved further from the last one than an acceleration
# of max_accel_m_s2 allows (plus these tolerances for noise and estimator corrections) is
# refused: a glitch or a forgery. A real estimator reset is accepted once enough time has
# passed for the vehicle to have got there; until then the state goes stale and the
# companion fails safe. Nothing here can tell a reset from a forgery on the pinned address.
MAX_ACCEL_M_S2 = 40.0  # 4 g: beyond any multirotor this flies
JUMP_TOLERANCE_M = 0.5
JUMP_TOLERANCE_M_S = 1.0


def state_jump(last: VehicleState, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
               stamp_ms: int, max_accel_m_s2: float = MAX_ACCEL_M_S2) -> str | None:
    """Why a state stamped ``stamp_ms`` cannot follow ``last`` (None: it can)."""
    dt = (stamp_ms - last.time_boot_ms) / 1000.0
    if dt <= 0.0:
        return None
    p0 = frames.nwu_to_ned(np.asarray(last.pos_nwu_m, dtype=float))
    v0 = frames.nwu_to_ned(np.asarray(last.vel_nwu_m_s, dtype=float))
    dp = float(np.linalg.norm(pos_ned_m - (p0 + v0 * dt)))
    dv = float(np.linalg.norm(vel_ned_m_s - v0))
    if dp > JUMP_TOLERANCE_M + 0.5 * max_accel_m_s2 * dt * dt:
        return f"position jumped {dp:.2f} m in {dt:.3f} s"
    if dv > JUMP_TOLERANCE_M_S + max_accel_m_s2 * dt:
        return f"velocity jumped {dv:.2f} m/s in {dt:.3f} s"
    return None
