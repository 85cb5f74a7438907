"""COMMAND_LONG with ACK waits and retries, one command at a time, over one link."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable

from pymavlink.dialects.v20 import common as mavlink2

from .px4 import CommandDenied, CommandTimeout, enum_name, px4_mode_numbers

logger = logging.getLogger(__name__)

ACK_TIMEOUT_S = 0.5  # a command's wait for its COMMAND_ACK, per attempt
COMMAND_ATTEMPTS = 3  # sends of a command before CommandTimeout
IN_PROGRESS_MAX_WAITS = 10  # MAV_RESULT_IN_PROGRESS extends a wait up to this many timeouts


class CommandChannel:
    """Sends COMMAND_LONG and waits for its COMMAND_ACK.

    ``cond`` is the owner's condition (its lock guards ``counts`` and the ACK table); the
    owner hands every ACK addressed to us to ``on_ack`` while holding it. It cannot tell an
    ACK to a retry from a late ACK to the previous try: both count as the answer.
    """

    def __init__(self, send: Callable[[mavlink2.MAVLink_message], bool],
                 target_system: Callable[[], int], cond: threading.Condition,
                 counts: dict[str, int]) -> None:
        self._send = send
        self._target_system = target_system
        self._cond = cond
        self._counts = counts
        self._acks: dict[int, int] = {}
        self._lock = threading.Lock()

    def on_ack(self, command: int, result: int) -> None:
        """An ACK for us (the caller holds ``cond``)."""
        self._acks[command] = result
        self._cond.notify_all()

    def command_long(self, command: int, params: Iterable[float] = (), *,
                     timeout_s: float = ACK_TIMEOUT_S, attempts: int = COMMAND_ATTEMPTS) -> None:
        """Send and wait; retries on silence (confirmation = try).

        Raises CommandDenied on DENIED/FAILED/UNSUPPORTED/... at once (TEMPORARILY_REJECTED
        is retried), CommandTimeout when no ACK came after ``attempts`` tries.
        """
        p = [float(v) for v in params]
        if len(p) > 7:
            raise ValueError(f"params: at most 7, got {len(p)}")
        p += [0.0] * (7 - len(p))
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
        if not isinstance(attempts, int) or attempts < 1:
            raise ValueError(f"attempts: must be an integer >= 1, got {attempts!r}")
        with self._lock:
            last_result: int | None = None
            for attempt in range(attempts):
                with self._cond:
                    self._acks.pop(command, None)
                msg = mavlink2.MAVLink_command_long_message(
                    self._target_system(), mavlink2.MAV_COMP_ID_AUTOPILOT1, command,
                    attempt, *p)
                with self._cond:
                    self._counts["command_retries"] += 1 if attempt else 0
                    self._counts["commands_sent"] += 1
                self._send(msg)
                result = self._wait_ack(command, timeout_s)
                if result is None:
                    logger.warning("no ACK for %s (try %d/%d)", enum_name("MAV_CMD", command),
                                   attempt + 1, attempts)
                    continue
                if result == mavlink2.MAV_RESULT_ACCEPTED:
                    logger.info("%s accepted", enum_name("MAV_CMD", command))
                    return
                if result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED:
                    last_result = result
                    logger.warning("%s temporarily rejected (try %d/%d)",
                                   enum_name("MAV_CMD", command), attempt + 1, attempts)
                    continue
                raise CommandDenied(command, result)
            if last_result is not None:
                raise CommandDenied(command, last_result)
            raise CommandTimeout(command, attempts, timeout_s)

    def _wait_ack(self, command: int, timeout_s: float) -> int | None:
        start = time.monotonic()
        deadline = start + timeout_s
        with self._cond:
            while True:
                result = self._acks.pop(command, None)
                if result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    # progress extends the wait, up to IN_PROGRESS_MAX_WAITS timeouts in all
                    deadline = min(time.monotonic() + timeout_s,
                                   start + IN_PROGRESS_MAX_WAITS * timeout_s)
                elif result is not None:
                    return result
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)


class AutopilotCommands:
    """The autopilot commands of AutopilotClient, over its CommandChannel ``_commands``."""

    _commands: CommandChannel
    armed: bool

    def set_mode(self, mode: str, *, timeout_s: float = ACK_TIMEOUT_S,
                 attempts: int = COMMAND_ATTEMPTS) -> None:
        """MAV_CMD_DO_SET_MODE to "OFFBOARD", "HOLD" (AUTO.LOITER), "LAND" (AUTO.LAND), ..."""
        main, sub = px4_mode_numbers(mode)
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, (float(base), float(main), float(sub)),
                          timeout_s=timeout_s, attempts=attempts)

    def arm(self, *, timeout_s: float = ACK_TIMEOUT_S, attempts: int = COMMAND_ATTEMPTS) -> None:
        self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,),
                          timeout_s=timeout_s, attempts=attempts)

    def disarm(self, *, force: bool = False, timeout_s: float = ACK_TIMEOUT_S,
               attempts: int = COMMAND_ATTEMPTS) -> None:
        params = (0.0, 21196.0) if force else (0.0,)
        self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params,
                          timeout_s=timeout_s, attempts=attempts)

    def set_message_interval(self, message_id: int, rate_hz: float, *,
                             timeout_s: float = ACK_TIMEOUT_S,
                             attempts: int = COMMAND_ATTEMPTS) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ask for ``message_id`` at ``rate_hz`` (0: stop)."""
        if not (math.isfinite(rate_hz) and rate_hz >= 0):
            raise ValueError(f"rate_hz: must be finite and >= 0, got {rate_hz!r}")
        interval_us = -1.0 if rate_hz == 0 else 1e6 / rate_hz
        self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                          (float(message_id), interval_us), timeout_s=timeout_s,
                          attempts=attempts)

    def command_long(self, command: int, params: Iterable[float] = (), *,
                     timeout_s: float = ACK_TIMEOUT_S, attempts: int = COMMAND_ATTEMPTS) -> None:
        """Send COMMAND_LONG and wait for its ACK; retries on silence (confirmation = try).

        Raises CommandDenied on DENIED/FAILED/UNSUPPORTED/... at once (TEMPORARILY_REJECTED
        is retried), CommandTimeout when no ACK came after ``attempts`` tries.
        """
        self._commands.command_long(command, params, timeout_s=timeout_s, attempts=attempts)
