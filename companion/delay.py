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

from companion.validation import check_ranges
from perception.noise import GAUSS_MEDIAN_SQ, quadratic_weights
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
        check_ranges("margins", self, (("window_s", 0.2, 60.0), ("k", 0.0, 10.0),
                                       ("max_m", 0.0, 1.0), ("floor_m", 0.0, 0.5)))


@dataclass(frozen=True)
class EstimatorConfig:
    """Observer on the measured state: x = x_model + gain (x_meas - x_model), x_model the
    previous estimate predicted over the cycle under the inputs sent. A gain of 1 uses the
    measurement as it is; smaller gains trade noise for lag. A jump beyond ``reset_m`` /
    ``reset_m_s`` (or a gap in time) takes the measurement as it is.

    ``adaptive``: the configured position and velocity gains are right for measurements
    with ``reference_pos_noise_m`` / ``reference_vel_noise_m_s`` of white noise; each axis
    measures its own noise and, when it is noisier, lowers its gains as a scalar Kalman
    filter's steady-state gain falls with the measurement variance (the process noise kept
    at the one that makes the configured gain optimal at the reference). The noise is
    measured without the model, from the median over ``noise_window`` samples of two
    residuals: position against the trapezoid of the measured velocities, velocity against
    the quadratic through three neighbours. Near an obstacle (the controller says when) the
    configured gains apply: there lag costs clearance. The gains never exceed the
    configured ones nor fall below ``min_gain_scale`` of them. Noise correlated in time
    (an estimator's output) measures as small and keeps the configured gains.
    """

    enabled: bool = True
    position_gain: float = 0.6
    velocity_gain: float = 0.35
    attitude_gain: float = 1.0
    reset_m: float = 0.5
    reset_m_s: float = 2.0
    max_gap_s: float = 0.3
    adaptive: bool = True
    reference_pos_noise_m: float = 0.01
    reference_vel_noise_m_s: float = 0.05
    noise_window: int = 60
    min_gain_scale: float = 0.2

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
        if not isinstance(self.adaptive, bool):
            raise ValueError(f"estimator.adaptive: must be true or false, got {self.adaptive!r}")
        if isinstance(self.noise_window, bool) or not isinstance(self.noise_window, int) \
                or not 10 <= self.noise_window <= 10000:
            raise ValueError(f"estimator.noise_window: must be an integer in [10, 10000], "
                             f"got {self.noise_window!r}")
        check_ranges("estimator", self, (("reference_pos_noise_m", 1e-4, 1.0),
                                         ("reference_vel_noise_m_s", 1e-4, 10.0),
                                         ("min_gain_scale", 0.01, 1.0)))


NOISE_MIN_RESIDUALS = 10  # residuals before a measured noise changes any gain
NOISE_EVERY = 10  # samples between two evaluations of the noise (it changes slowly)


def kalman_gain(lam: np.ndarray | float) -> np.ndarray:
    """Steady-state gain of a scalar random walk measured in white noise, lam = q / r."""
    lam = np.asarray(lam, dtype=float)
    return 0.5 * (np.sqrt(lam * lam + 4.0 * lam) - lam)


class NoiseMeter:
    """White measurement noise of position and velocity per axis, without a model: the
    median over a window of the squared residuals of position against the trapezoid of the
    measured velocities, and of velocity against the quadratic through three neighbours
    (exact to the jerk, so a manoeuvre does not read as noise). Residuals go into ring
    buffers; the medians are computed when asked."""

    def __init__(self, window: int) -> None:
        self._samples: deque[tuple[float, list[float]]] = deque(maxlen=4)
        # per row: three axes' residuals and the variance factor (or the step) they carry
        self._res_p = np.zeros((window, 4))
        self._res_v = np.zeros((window, 4))
        self._n_p = self._n_v = 0  # residuals written so far

    def clear(self) -> None:
        self._samples.clear()

    def add(self, t_s: float, pv: np.ndarray) -> None:
        """One measurement (position xyz, velocity xyz) at t_s, after the last one."""
        s = self._samples
        if s and t_s <= s[-1][0]:
            return
        s.append((t_s, [float(v) for v in pv[:6]]))  # plain floats: a cycle's budget
        if len(s) >= 2:
            (t0, a), (t1, b) = s[-2], s[-1]
            h = t1 - t0
            # var = 2 var_p + h^2 / 2 var_v: the velocity's part is taken out in variances()
            self._res_p[self._n_p % len(self._res_p)] = (
                b[0] - a[0] - 0.5 * h * (a[3] + b[3]), b[1] - a[1] - 0.5 * h * (a[4] + b[4]),
                b[2] - a[2] - 0.5 * h * (a[5] + b[5]), h)
            self._n_p += 1
        if len(s) == 4:
            (t0, a), (t1, b), (t2, c), (t3, d) = s
            # v(t2) against the quadratic through t0, t1 and t3: var = factor var_v
            w0, w1, w3, factor = quadratic_weights(t0, t1, t2, t3)
            self._res_v[self._n_v % len(self._res_v)] = (
                *(c[i] - w0 * a[i] - w1 * b[i] - w3 * d[i] for i in (3, 4, 5)), factor)
            self._n_v += 1

    def variances(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, velocity) noise variance per axis, or None before enough samples."""
        if min(self._n_p, self._n_v) < NOISE_MIN_RESIDUALS:
            return None
        rv = self._res_v[: self._n_v]
        var_v = np.median(rv[:, :3] ** 2 / rv[:, 3:], axis=0) / GAUSS_MEDIAN_SQ
        # the three residuals and the step together: one median call (~20 us a call)
        med_p = np.median(np.square(self._res_p[: self._n_p]), axis=0)
        var_p = np.maximum(0.5 * (med_p[:3] / GAUSS_MEDIAN_SQ - 0.5 * med_p[3] * var_v), 0.0)
        return var_p, var_v


class StateObserver:
    """The observer of EstimatorConfig (planner state, NWU); ``gain`` is the gain of the
    last update (position xyz, velocity xyz, attitude)."""

    def __init__(self, cfg: EstimatorConfig, pcfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.pcfg = pcfg
        self._base = np.array([cfg.position_gain] * 3 + [cfg.velocity_gain] * 3
                              + [cfg.attitude_gain] * 2)
        self.gain = self._base.copy()
        g = self._base[:6]
        # q / r of the scalar filter whose optimal gain is the configured one, at the
        # reference noise: at another noise it is that times r_ref / r
        self._lam_ref = g * g / (1.0 - np.minimum(g, 0.999))
        self._var_ref = np.array([cfg.reference_pos_noise_m ** 2] * 3
                                 + [cfg.reference_vel_noise_m_s ** 2] * 3)
        self._noise = NoiseMeter(cfg.noise_window)
        self._since_noise = NOISE_EVERY  # samples since the noise was last evaluated
        self._scale: np.ndarray | None = None  # of the configured gains, for that noise
        self.noise_m: np.ndarray | None = None  # measured noise std (position, velocity)
        self._t: float | None = None
        self._x: np.ndarray | None = None
        self.resets = 0

    def update(self, t_s: float, x_meas: np.ndarray, history: CommandHistory, delay_s: float,
               model: ModelParams | None, *, near: bool = False) -> np.ndarray:
        """The estimate at t_s from the measurement taken then; ``near``: an obstacle is
        near, the configured gains apply."""
        cfg = self.cfg
        if not cfg.enabled:
            return x_meas
        if self._t is not None and t_s == self._t and self._x is not None:
            return self._x
        x = x_meas
        if cfg.adaptive:
            self._adapt(t_s, x_meas, near)
        if self._x is not None and self._t is not None and 0.0 < t_s - self._t <= cfg.max_gap_s:
            prior = predict_over_delay(self._x, history.pending(self._t, delay_s), t_s - self._t,
                                       cfg=self.pcfg, model=model, max_step_s=self.pcfg.ts_s)
            innov = x_meas - prior
            if float(np.linalg.norm(innov[:3])) <= cfg.reset_m and \
                    float(np.linalg.norm(innov[3:6])) <= cfg.reset_m_s and _finite(prior):
                x = prior + self.gain * innov
            else:
                self.resets += 1
        self._t, self._x = t_s, x
        return x

    def _adapt(self, t_s: float, x_meas: np.ndarray, near: bool) -> None:
        """The gains for the noise measured so far (the configured ones when near)."""
        cfg = self.cfg
        if self._t is not None and not 0.0 < t_s - self._t <= cfg.max_gap_s:
            self._noise.clear()  # a gap or the clock back: residuals across it mean nothing
        self._noise.add(t_s, x_meas)
        self._since_noise += 1
        var = self._noise.variances() if self._since_noise >= NOISE_EVERY else None
        if var is not None:
            self._since_noise = 0
            r = np.maximum(np.concatenate(var), 1e-12)
            self.noise_m = np.sqrt(r)
            scale = kalman_gain(self._lam_ref * self._var_ref / r) / kalman_gain(self._lam_ref)
            self._scale = np.clip(scale, cfg.min_gain_scale, 1.0)
        use = 1.0 if near or self._scale is None else self._scale
        self.gain[:6] = self._base[:6] * use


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
        for t, u in reversed(self._items):  # newest first: stop at the one acting at t0
            off = t + delay_s - t0_s
            out.append((off, u))
            if off <= 0.0:
                break
        out.reverse()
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
