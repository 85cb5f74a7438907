"""Warnings that hostile or broken input could repeat at the message rate, at most one per
period per kind, with the count of those held back."""

from __future__ import annotations

import logging
import threading
import time

logger = logging.getLogger(__name__)

WARNING_PERIOD_S = 5.0


class RateLimitedLog:
    """``warning(kind, msg, *args)`` logs the first of each kind, then at most once per
    ``period_s`` (saying how many were held back); the rest go to debug."""

    def __init__(self, log: logging.Logger, period_s: float = WARNING_PERIOD_S) -> None:
        self._log = log
        self._period_s = period_s
        self._next: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, kind: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            if now < self._next.get(kind, 0.0):
                self._held[kind] = self._held.get(kind, 0) + 1
                held = -1
            else:
                self._next[kind] = now + self._period_s
                held = self._held.pop(kind, 0)
        if held < 0:
            self._log.debug(msg, *args)
        elif held:
            self._log.warning(msg + " (%d more like it in the last %g s)", *args, held,
                              self._period_s)
        else:
            self._log.warning(msg, *args)
