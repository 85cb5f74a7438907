"""Safety state machine of the offboard loop and the last check on every command."""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


class FlightState(enum.IntEnum):
    """Explicit states; the integer is the code written to the flight log."""

    WAITING_FOR_LINK = 0
    STREAMING = 1
    OFFBOARD = 2
    FAILSAFE = 3
    PREEMPTED = 4
    STOPPED = 5


_ALLOWED: dict[FlightState, set[FlightState]] = {
    FlightState.WAITING_FOR_LINK: {FlightState.STREAMING, FlightState.STOPPED},
    FlightState.STREAMING: {FlightState.OFFBOARD, FlightState.FAILSAFE, FlightState.STOPPED},
    FlightState.OFFBOARD: {FlightState.FAILSAFE, FlightState.PREEMPTED, FlightState.STOPPED},
    FlightState.FAILSAFE: {FlightState.STOPPED},
    FlightState.PREEMPTED: {FlightState.STOPPED, FlightState.FAILSAFE},
    FlightState.STOPPED: set(),
}


@dataclass(frozen=True)
class Transition:
    monotonic_s: float
    time_boot_ms: int | None
    source: FlightState
    target: FlightState
    reason: str


class SafetyStateMachine:
    """Holds the flight state; every transition is checked, logged and kept."""

    def __init__(self) -> None:
        self.state = FlightState.WAITING_FOR_LINK
        self.transitions: list[Transition] = []

    @property
    def commanding(self) -> bool:
        """True while the companion streams setpoints."""
        return self.state in (FlightState.STREAMING, FlightState.OFFBOARD)

    def to(self, target: FlightState, reason: str, time_boot_ms: int | None = None) -> None:
        if target == self.state:
            return
        if target not in _ALLOWED[self.state]:
            raise RuntimeError(f"illegal transition {self.state.name} -> {target.name} ({reason})")
        tr = Transition(time.monotonic(), time_boot_ms, self.state, target, reason)
        self.transitions.append(tr)
        logger.info("safety: %s -> %s: %s", tr.source.name, tr.target.name, reason)
        self.state = target


def command_problem(q_wxyz: tuple[float, ...], thrust_norm: float, u_world: np.ndarray,
                    u_min: np.ndarray, u_max: np.ndarray, tol: float = 1e-6) -> str | None:
    """Why a command must not be sent, or None when it is finite and inside the input box."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        return f"non-finite quaternion {q_wxyz!r}"
    if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
        return f"quaternion not unit (norm {np.linalg.norm(q):.4f})"
    if not math.isfinite(thrust_norm) or not 0.0 <= thrust_norm <= 1.0:
        return f"throttle {thrust_norm!r} outside 0..1"
    u = np.asarray(u_world, dtype=float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        return f"non-finite input {u_world!r}"
    if np.any(u < u_min - tol) or np.any(u > u_max + tol):
        return f"input {u.tolist()} outside box {u_min.tolist()}..{u_max.tolist()}"
    return None
