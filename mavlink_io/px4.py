"""PX4 specifics: custom mode numbers and names, command errors."""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
               7: "STABILIZED", 8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                   8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
_POSCTL_SUB_MODES = {1: "ORBIT", 2: "SLOW"}
_MODE_ALIASES = {"HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND",
                 "TAKEOFF": "AUTO.TAKEOFF", "RTL": "AUTO.RTL", "MISSION": "AUTO.MISSION"}


def px4_mode_name(base_mode: int, custom_mode: int) -> str:
    """Mode name of a PX4 HEARTBEAT (custom_mode = main << 16 | sub << 24), or "UNKNOWN"."""
    if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return "UNKNOWN"
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = _MAIN_MODES.get(main)
    if name is None:
        return "UNKNOWN"
    if name == "AUTO":
        return f"AUTO.{_AUTO_SUB_MODES[sub]}" if sub in _AUTO_SUB_MODES else "AUTO"
    if name == "POSCTL" and sub in _POSCTL_SUB_MODES:
        return f"POSCTL.{_POSCTL_SUB_MODES[sub]}"
    return name


def px4_mode_numbers(mode: str) -> tuple[int, int]:
    """(main, sub) of a mode name; accepts "OFFBOARD", "HOLD", "LAND" and full names."""
    if not isinstance(mode, str):
        raise ValueError(f"mode: expected a mode name, got {mode!r}")
    name = _MODE_ALIASES.get(mode.upper(), mode.upper())
    main_name, _, sub_name = name.partition(".")
    mains = {v: k for k, v in _MAIN_MODES.items()}
    if main_name not in mains:
        raise ValueError(f"mode: unknown PX4 mode {mode!r}")
    main = mains[main_name]
    if not sub_name:
        return main, 0
    subs = {"AUTO": _AUTO_SUB_MODES, "POSCTL": _POSCTL_SUB_MODES}.get(main_name, {})
    for sub, sname in subs.items():
        if sname == sub_name:
            return main, sub
    raise ValueError(f"mode: unknown PX4 mode {mode!r}")


class CommandError(RuntimeError):
    """A COMMAND_LONG did not succeed."""


class CommandDenied(CommandError):  # noqa: N818 (contract name)
    """The autopilot answered a command with a result other than ACCEPTED."""

    def __init__(self, command: int, result: int) -> None:
        self.command = command
        self.result = result
        super().__init__(f"command {enum_name('MAV_CMD', command)} refused: "
                         f"{enum_name('MAV_RESULT', result)}")


class CommandTimeout(CommandError):  # noqa: N818 (contract name)
    """No COMMAND_ACK arrived after all attempts."""

    def __init__(self, command: int, attempts: int, timeout_s: float) -> None:
        self.command = command
        self.attempts = attempts
        super().__init__(f"command {enum_name('MAV_CMD', command)}: no COMMAND_ACK after "
                         f"{attempts} attempts of {timeout_s:g} s")


def enum_name(enum: str, value: int) -> str:
    entry = mavlink2.enums.get(enum, {}).get(value)
    return f"{entry.name}({value})" if entry is not None else str(value)
