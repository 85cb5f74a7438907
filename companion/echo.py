"""Command-to-effect delay from the autopilot's ATTITUDE_TARGET echo (no I/O).

PX4 (and the built-in simulator) stream ATTITUDE_TARGET: the setpoint its attitude
controller tracks. In OFFBOARD that is the companion's own SET_ATTITUDE_TARGET once it has
arrived and taken effect, so the first echo that shows command i, stamped e_i on the
autopilot's clock, bounds the delay of that command from above: d_i <= e_i - t_i < d_i + P,
t_i the cycle time the command was computed for and P the echo period. Unlike the attitude
fit (companion/identification.py) it needs no excitation, so it gives the delay within a
few cycles of the first command, hovering or not.

What it cannot see: the part of the delay after the autopilot's setpoint (its attitude and
rate loops, the motors). The attitude fit measures that; the controller takes the fit once
it is accepted and this estimate until then. An autopilot whose echo is not the command it
was sent (it shapes or replaces the setpoint) gives no matches, hence no estimate.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

# An echo matches a command when every quaternion component and the throttle agree to this
# (the wire carries float32: 1e-7; the autopilot may rebuild q from Euler angles: 1e-6);
# commands of consecutive cycles differ by far more unless the command stands still.
ECHO_MATCH_TOL = 2.0e-5
ECHO_KEEP_COMMANDS = 64  # commands remembered for matching (3.2 s at 20 Hz)
ECHO_PERIOD_SAMPLES = 16  # echo stamp gaps kept for the period's median


@dataclass(frozen=True)
class EchoSample:
    """One echoed command: its cycle time and the first echo that showed it (autopilot s)."""

    command_t_s: float
    echo_t_s: float

    @property
    def lag_s(self) -> float:
        return self.echo_t_s - self.command_t_s


class EchoDelay:
    """The delay bound of the module docstring, from (command, echo) pairs.

    The estimate is the middle of the lags' 10th and 90th percentiles minus half the echo
    period: with the echo's phase uniform against the commands the lags spread over
    [d, d + P) and this is d; with a fixed phase (lockstep) it is d within P / 2.
    """

    def __init__(self, window: int, min_samples: int, max_delay_s: float) -> None:
        self.min_samples = min_samples
        self.max_delay_s = max_delay_s
        # the newest ECHO_KEEP_COMMANDS commands, a ring (NaN time: empty)
        self._cmd_t = np.full(ECHO_KEEP_COMMANDS, np.nan)
        self._cmd_v = np.zeros((ECHO_KEEP_COMMANDS, 5))
        self._next = 0
        self._last_cmd_t_s = -math.inf
        self._lags: deque[float] = deque(maxlen=window)
        self._gaps: deque[float] = deque(maxlen=ECHO_PERIOD_SAMPLES)
        self._last_echo_t_s: float | None = None
        self._matched_t_s: float | None = None  # the newest command an echo has shown
        self.matches = 0
        self.unmatched = 0
        self._estimate_s: float | None = None
        self._stale = False  # a lag or an echo gap came since _estimate_s was computed

    def sent(self, t_s: float, q_wxyz: Sequence[float], thrust_norm: float) -> None:
        """The command computed for cycle time ``t_s`` (autopilot clock, s) went out."""
        v = np.array([*q_wxyz, thrust_norm], dtype=float)
        if v.shape != (5,) or not np.all(np.isfinite(v)) or not math.isfinite(t_s):
            return
        if t_s <= self._last_cmd_t_s:
            self._cmd_t[:] = np.nan  # the clock went back (a reboot, a new run): start over
            self._matched_t_s = None
        self._cmd_t[self._next] = t_s
        self._cmd_v[self._next] = v
        self._next = (self._next + 1) % ECHO_KEEP_COMMANDS
        self._last_cmd_t_s = float(t_s)

    def observe(self, echo_t_s: float, q_wxyz: Sequence[float], thrust_norm: float
                ) -> EchoSample | None:
        """An ATTITUDE_TARGET stamped ``echo_t_s``; the sample it gives, if any."""
        v = np.array([*q_wxyz, thrust_norm], dtype=float)
        if v.shape != (5,) or not np.all(np.isfinite(v)) or not math.isfinite(echo_t_s):
            return None
        last = self._last_echo_t_s
        if last is not None and echo_t_s > last:
            self._gaps.append(echo_t_s - last)
            self._stale = True
        self._last_echo_t_s = echo_t_s
        close = (np.abs(self._cmd_v - v).max(axis=1) <= ECHO_MATCH_TOL) \
            & (self._cmd_t <= echo_t_s)  # empty slots (NaN time) compare False
        n_hits = int(np.count_nonzero(close))
        if n_hits != 1:  # none (not ours, or shaped), or a command that stood still
            if n_hits == 0:
                self.unmatched += 1
            return None
        t_cmd = float(self._cmd_t[np.flatnonzero(close)[0]])
        if self._matched_t_s is not None and t_cmd <= self._matched_t_s:
            return None  # already seen (the setpoint still in effect) or out of order
        self._matched_t_s = t_cmd
        sample = EchoSample(t_cmd, echo_t_s)
        self._lags.append(sample.lag_s)
        self._stale = True
        self.matches += 1
        return sample

    @property
    def period_s(self) -> float | None:
        """The echo's period (median stamp gap), None before two echoes."""
        # statistics on a few dozen floats: numpy's per-call overhead is ten times the sort
        return statistics.median(self._gaps) if self._gaps else None

    def estimate_s(self) -> float | None:
        """The delay (s), bounded to [0, max_delay_s]; None before ``min_samples`` lags.
        Computed once per new lag or echo, however often it is asked for."""
        if self._stale:
            self._estimate_s = self._estimate()
            self._stale = False
        return self._estimate_s

    def _estimate(self) -> float | None:
        period = self.period_s
        if len(self._lags) < self.min_samples or period is None:
            return None
        # deciles with linear interpolation between order statistics (numpy's default)
        deciles = statistics.quantiles(self._lags, n=10, method="inclusive")
        d = 0.5 * (deciles[0] + deciles[-1]) - 0.5 * period
        return min(max(d, 0.0), self.max_delay_s)
