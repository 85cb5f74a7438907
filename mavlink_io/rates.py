"""Rates of the messages received, counted from their autopilot stamps (pure)."""

from __future__ import annotations


class MessageRates:
    """Rates of named messages from their autopilot stamps (first, last, count each); the
    caller serialises access."""

    def __init__(self) -> None:
        self._stamps: dict[str, tuple[int, int, int]] = {}

    def note(self, name: str, stamp_ms: int) -> None:
        first, last, n = self._stamps.get(name, (stamp_ms, stamp_ms, 0))
        if stamp_ms < last:  # the autopilot's clock went back: count afresh
            first, n = stamp_ms, 0
        self._stamps[name] = (first, stamp_ms, n + 1)

    def clear(self) -> None:
        self._stamps.clear()

    def rates_hz(self) -> dict[str, float]:
        return {k: round((n - 1) * 1000.0 / (last - first), 1)
                for k, (first, last, n) in dict(self._stamps).items() if n > 2 and last > first}
