"""Input delay and the vehicle's own tracking error, for the control cycle (no I/O).

A command computed for cycle time t acts on the vehicle from t + d, d the command-to-effect
delay (link, autopilot and the part of the attitude response the first-order model does not
explain). The cycle therefore plans from the state predicted d ahead under the commands
already sent (the standard treatment of input delay in MPC, a Smith predictor in effect).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from planner import PlannerConfig
from planner.identify import DELAY_BOUNDS_S
from planner.model import ModelParams, predict_over_delay

logger = logging.getLogger(__name__)

MAX_LATENCY_MS = 1000.0 * DELAY_BOUNDS_S[1]  # the largest delay any estimate or setting claims


@dataclass(frozen=True)
class DelayConfig:
    """``latency_ms`` fixes the delay; None takes the online estimate (identification)."""

    compensate: bool = True
    latency_ms: float | None = None
    # a delay known beforehand (companion identify writes it), used until the attitude fit
    # is accepted; None: the ATTITUDE_TARGET echo's delay until then (0 before it)
    initial_latency_ms: float | None = None
    prediction_step_s: float = 0.01
    # the ATTITUDE_TARGET echo's delay (companion/echo.py) until the attitude fit is accepted
    echo: bool = True
    echo_window: int = 40
    echo_min_samples: int = 5

    def __post_init__(self) -> None:
        for name in ("latency_ms", "initial_latency_ms"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or not 0.0 <= v <= MAX_LATENCY_MS:
                raise ValueError(f"delay.{name}: must be a number in [0, {MAX_LATENCY_MS}] ms, "
                                 f"got {v!r}")
        if not isinstance(self.echo, bool):
            raise ValueError(f"delay.echo: must be true or false, got {self.echo!r}")
        for name, lo, hi in (("echo_window", 4, 1000), ("echo_min_samples", 1, 1000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"delay.{name}: must be an integer in [{lo}, {hi}], got {v!r}")
        if self.echo_min_samples > self.echo_window:
            raise ValueError(f"delay.echo_min_samples: must be <= echo_window "
                             f"({self.echo_window}), got {self.echo_min_samples!r}")
        if not (isinstance(self.prediction_step_s, int | float)
                and 0.001 <= self.prediction_step_s <= 0.05):
            raise ValueError(f"delay.prediction_step_s: must be in [0.001, 0.05] s, "
                             f"got {self.prediction_step_s!r}")


@dataclass(frozen=True)
class MarginConfig:
    """Clearance added for the vehicle's own tracking error.

    The error is the gap between the measured position and the model's prediction of it
    from the state ``lead_steps`` cycles earlier under the commands actually sent; its RMS
    over ``window_s``, times ``k``, capped at ``max_m``, is added to every obstacle's
    clearance at horizon step j, ramped in as min(1, j / lead_steps). ``floor_m`` is added
    at every step whatever the estimates say: what they cannot see (a manoeuvre the recent
    error never sampled, latency jitter); 0 leaves r_obs + r_s + the estimated margins.
    """

    tracking: bool = True
    floor_m: float = 0.0
    lead_steps: int = 10
    window_s: float = 3.0
    k: float = 2.0
    max_m: float = 0.15

    def __post_init__(self) -> None:
        if not isinstance(self.lead_steps, int) or not 1 <= self.lead_steps <= 40:
            raise ValueError(f"margins.lead_steps: must be an integer in [1, 40], "
                             f"got {self.lead_steps!r}")
        for name, lo, hi in (("window_s", 0.2, 60.0), ("k", 0.0, 10.0), ("max_m", 0.0, 1.0),
                             ("floor_m", 0.0, 0.5)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or not lo <= v <= hi:
                raise ValueError(f"margins.{name}: must be a number in [{lo}, {hi}], got {v!r}")


@dataclass(frozen=True)
class EstimatorConfig:
    """Fixed-gain observer on the measured state: x = x_model + gain (x_meas - x_model),
    x_model the previous estimate predicted over the cycle under the inputs sent. A gain of
    1 uses the measurement as it is; smaller gains trade noise for lag. A jump beyond
    ``reset_m`` / ``reset_m_s`` (or a gap in time) takes the measurement as it is."""

    enabled: bool = True
    position_gain: float = 0.6
    velocity_gain: float = 0.35
    attitude_gain: float = 1.0
    reset_m: float = 0.5
    reset_m_s: float = 2.0
    max_gap_s: float = 0.3

    def __post_init__(self) -> None:
        for name in ("position_gain", "velocity_gain", "attitude_gain"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0.05 <= v <= 1.0:
                raise ValueError(f"estimator.{name}: must be a number in [0.05, 1], got {v!r}")
        for name in ("reset_m", "reset_m_s", "max_gap_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0.0:
                raise ValueError(f"estimator.{name}: must be a finite number > 0, got {v!r}")


class StateObserver:
    """The fixed-gain observer of EstimatorConfig (planner state, NWU)."""

    def __init__(self, cfg: EstimatorConfig, pcfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.pcfg = pcfg
        self._gain = np.array([cfg.position_gain] * 3 + [cfg.velocity_gain] * 3
                              + [cfg.attitude_gain] * 2)
        self._t: float | None = None
        self._x: np.ndarray | None = None
        self.resets = 0

    def update(self, t_s: float, x_meas: np.ndarray, history: CommandHistory, delay_s: float,
               model: ModelParams | None) -> np.ndarray:
        """The estimate at t_s from the measurement taken then."""
        cfg = self.cfg
        if not cfg.enabled:
            return x_meas
        x = x_meas
        if self._x is not None and self._t is not None and 0.0 < t_s - self._t <= cfg.max_gap_s:
            prior = predict_over_delay(self._x, history.pending(self._t, delay_s), t_s - self._t,
                                       cfg=self.pcfg, model=model, max_step_s=self.pcfg.ts_s)
            innov = x_meas - prior
            if float(np.linalg.norm(innov[:3])) <= cfg.reset_m and \
                    float(np.linalg.norm(innov[3:6])) <= cfg.reset_m_s and _finite(prior):
                x = prior + self._gain * innov
            else:
                self.resets += 1
        elif self._t is not None and t_s == self._t and self._x is not None:
            return self._x
        self._t, self._x = t_s, x
        return x


def _finite(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).all())


class CommandHistory:
    """Inputs sent, with the cycle time each was computed for (planner world frame)."""

    def __init__(self, keep_s: float) -> None:
        self._keep_s = keep_s
        self._items: deque[tuple[float, np.ndarray]] = deque()

    def record(self, t_s: float, u: np.ndarray) -> None:
        if self._items and t_s <= self._items[-1][0]:
            self._items.clear()  # the clock went back (autopilot reboot): start over
        self._items.append((t_s, np.array(u, dtype=float)))
        while self._items and self._items[0][0] < t_s - self._keep_s:
            self._items.popleft()

    def clear(self) -> None:
        self._items.clear()

    def pending(self, t0_s: float, delay_s: float) -> list[tuple[float, np.ndarray]]:
        """(offset from t0, u) of the input acting at t0 and every later one, in order."""
        out: list[tuple[float, np.ndarray]] = []
        for t, u in self._items:
            off = t + delay_s - t0_s
            if off <= 0.0:
                out = [(off, u)]  # the newest one already acting replaces older ones
            else:
                out.append((off, u))
        return out


class TrackingError:
    """RMS of the model's lead-step prediction error under the inputs actually sent."""

    def __init__(self, cfg: MarginConfig, pcfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.pcfg = pcfg
        self._states: deque[tuple[float, np.ndarray]] = deque()
        self._errors: deque[tuple[float, float]] = deque()
        self.rms_m = 0.0

    def observe(self, t_s: float, x: np.ndarray, history: CommandHistory, delay_s: float,
                model: ModelParams | None) -> float:
        """Add the state measured at t_s; returns the current RMS error (m)."""
        cfg, lead_s = self.cfg, self.cfg.lead_steps * self.pcfg.ts_s
        if self._states and t_s <= self._states[-1][0]:
            self._states.clear()
            self._errors.clear()
        self._states.append((t_s, np.array(x, dtype=float)))
        while len(self._states) > 1 and self._states[1][0] <= t_s - lead_s + 1e-6:
            self._states.popleft()
        t0, x0 = self._states[0]
        if t_s - t0 >= lead_s - 0.5 * self.pcfg.ts_s:
            x_hat = predict_over_delay(x0, history.pending(t0, delay_s), t_s - t0,
                                       cfg=self.pcfg, model=model,
                                       max_step_s=self.pcfg.ts_s)
            err = float(np.linalg.norm(x_hat[:3] - x[:3]))
            if math.isfinite(err):
                self._errors.append((t_s, err))
        while self._errors and self._errors[0][0] < t_s - cfg.window_s:
            self._errors.popleft()
        if self._errors:
            e = np.fromiter((v for _, v in self._errors), dtype=float)
            self.rms_m = float(math.sqrt(float(e.dot(e)) / e.size))
        return self.rms_m

    def margin_profile_m(self, n1: int) -> np.ndarray:
        """Margin per horizon step j = 0..n1-1: the floor, plus the tracking part ramped in
        from 0 at j = 0."""
        cfg = self.cfg
        if not cfg.tracking:
            return np.full(n1, cfg.floor_m)
        top = min(cfg.max_m, cfg.k * self.rms_m)
        ramp = np.minimum(1.0, np.arange(n1) / cfg.lead_steps)
        return cfg.floor_m + top * ramp
