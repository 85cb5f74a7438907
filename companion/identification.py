"""Online identification of the planner's model (attitude response, delay, drag, hover).

Pure apart from its own state, no I/O. Feed one sample per control cycle while the companion
commands the vehicle (OFFBOARD); the identifier refits on a sliding window every
update_period_s, on a worker thread, so the control cycle never pays for a refit. Fits are
accepted only when their excitation and quality pass; the first accepted fit replaces the
prior; accepted fits are low-passed (tau in log space) and every estimate stays inside
planner/model.py's bounds. It cannot tell a good fit in closed loop from one biased by feedback
on measurement noise: the r2 and excitation gates are the only protection.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import (
    BrokenExecutor,
    Executor,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
)
from dataclasses import dataclass

import numpy as np

from planner.identify import (
    DELAY_BOUNDS_S,
    HOVER_THROTTLE_BOUNDS,
    MAX_GAP_S,
    AttitudeFit,
    DragFit,
    ThrustFit,
    combined_delay_s,
    fit_attitude,
    fit_drag,
    fit_thrust,
)
from planner.model import TAU_BOUNDS_S, ModelParams

logger = logging.getLogger(__name__)

# refits lost to errors (a fit that raised, a worker process that died or never started)
# before identification stops for the flight; the planner keeps the last accepted model
REFIT_FAILURES_MAX = 3


@dataclass(frozen=True)
class IdentificationConfig:
    """Online identification settings; invalid values raise ValueError naming the field."""

    enabled: bool = True
    window_s: float = 9.0
    min_window_s: float = 3.5  # the first fits run on this much data, then the window grows
    update_period_s: float = 1.0
    min_excitation_rad: float = 0.02
    min_r2: float = 0.6
    smoothing_s: float = 3.0  # first-order filter on accepted fits
    initial_delay_s: float = 0.0
    identify_drag: bool = True
    min_speed_std_m_s: float = 0.15
    thrust_exponent: float = 2.0  # the companion's throttle curve (ThrustConfig.curve)
    # fit off the control cycle: on a worker process when the loop never waits for a refit
    # (the wall clock: a thread would hold the GIL the cycle needs), else on a thread
    background: bool = True
    grid_dt_s: float = 0.02  # resampling step of the attitude fit (sub-step delay anyway)
    # attitude time constant (both axes) flown until a fit is accepted, unless the config's
    # [planner] table sets tau_phi_s / tau_theta_s (an identified vehicle); 0: the planner's.
    # Near the PX4 logs' fits (0.14-0.19 s) rather than the Crazyflie's 0.5 s: a model slower
    # than the vehicle over-commands, and an underdamped cascade rings into a limit cycle
    # that no fit can then resolve (docs/vehicle.md)
    prior_tau_s: float = 0.2

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, why: str) -> None:
            if not ok:
                raise ValueError(f"{name}: {why}, got {getattr(self, name)!r}")

        for name in ("enabled", "identify_drag", "background"):
            need(isinstance(getattr(self, name), bool), name, "must be true or false")
        for name in ("window_s", "min_window_s", "update_period_s", "min_excitation_rad", "min_r2",
                     "smoothing_s", "initial_delay_s", "min_speed_std_m_s",
                     "thrust_exponent", "grid_dt_s", "prior_tau_s"):
            v = getattr(self, name)
            need(not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v),
                 name, "must be a finite number")
        need(self.window_s >= 4.0 + DELAY_BOUNDS_S[1], "window_s",
             f"must be >= {4.0 + DELAY_BOUNDS_S[1]} s (3 s of fit after the largest delay)")
        need(3.0 <= self.min_window_s <= self.window_s, "min_window_s",
             "must be within 3 s .. window_s")
        need(0.05 <= self.update_period_s <= self.window_s, "update_period_s",
             "must be within 0.05 s .. window_s")
        need(self.min_excitation_rad > 0.0, "min_excitation_rad", "must be > 0")
        need(0.0 <= self.min_r2 < 1.0, "min_r2", "must be within 0 .. 1")
        need(self.smoothing_s > 0.0, "smoothing_s", "must be > 0")
        need(DELAY_BOUNDS_S[0] <= self.initial_delay_s <= DELAY_BOUNDS_S[1], "initial_delay_s",
             f"must be within {DELAY_BOUNDS_S}")
        need(self.min_speed_std_m_s > 0.0, "min_speed_std_m_s", "must be > 0")
        need(self.thrust_exponent in (1.0, 2.0), "thrust_exponent", "must be 1 or 2")
        need(0.002 <= self.grid_dt_s <= 0.05, "grid_dt_s", "must be within 0.002 .. 0.05 s")
        need(self.prior_tau_s == 0.0 or TAU_BOUNDS_S[0] <= self.prior_tau_s <= TAU_BOUNDS_S[1],
             "prior_tau_s", f"must be 0 (the planner's) or within {TAU_BOUNDS_S} s")


@dataclass(frozen=True)
class IdentificationEstimate:
    """The model to plan with now: the prior where nothing has been identified.

    rms_rad / r2 are (roll, pitch) of the last accepted attitude fits (NaN before one);
    age_s is the time since the last accepted update (inf before one).
    """

    delay_s: float
    model: ModelParams
    hover_throttle: float | None
    rms_rad: tuple[float, float]
    r2: tuple[float, float]
    attitude_identified: tuple[bool, bool]
    delay_identified: bool
    drag_identified: tuple[bool, bool, bool]
    hover_identified: bool
    updates: int
    refits: int
    age_s: float
    last_refit_ms: float
    reason: str


class _Done:
    """A result computed at once, with the interface of a finished Future."""

    def __init__(self, value: object) -> None:
        self._value = value

    def done(self) -> bool:
        return True

    def result(self) -> object:
        return self._value


def fit_window(cfg: IdentificationConfig, gravity_m_s2: float, d: np.ndarray, delay: float
               ) -> tuple[list[AttitudeFit], ThrustFit, DragFit | None, float]:
    """Every fit of one window of OnlineIdentifier rows (pure: runs on the worker)."""
    start = time.perf_counter()
    fits = [fit_attitude(d[:, 0], d[:, 2 + i], d[:, 4 + i], dt_s=cfg.grid_dt_s,
                         min_excitation_rad=cfg.min_excitation_rad, min_r2=cfg.min_r2)
            for i in (0, 1)]
    thrust = fit_thrust(d[:, 0], d[:, 9], d[:, 6:9], d[:, 4], d[:, 5],
                        gravity_m_s2=gravity_m_s2, exponent=cfg.thrust_exponent, delay_s=delay)
    drag = None
    if cfg.identify_drag:
        drag = fit_drag(d[:, 0], d[:, 6:9], d[:, 4], d[:, 5], d[:, 1],
                        gravity_m_s2=gravity_m_s2, delay_s=delay,
                        min_speed_std_m_s=cfg.min_speed_std_m_s)
    return fits, thrust, drag, 1e3 * (time.perf_counter() - start)


def _smooth(old: float, new: float, alpha: float, *, log: bool = False) -> float:
    if log:
        return math.exp(math.log(old) + alpha * (math.log(new) - math.log(old)))
    return old + alpha * (new - old)


class OnlineIdentifier:
    """Sliding-window refits of fit_attitude / fit_drag / fit_thrust, low-passed and bounded.

    A refit starts when one is due and is applied at the first observe() after it finished;
    with ``wait_for_refit`` that is always the next observe() (deterministic, for lockstep
    runs), otherwise the control loop never waits for it. With ``config.background`` the fits
    run on one worker thread, off the control cycle.
    """

    def __init__(self, config: IdentificationConfig, prior: ModelParams, *,
                 gravity_m_s2: float = 9.81, hover_throttle: float | None = None,
                 wait_for_refit: bool = True) -> None:
        self.config = config
        self.prior = prior.bounded()
        self._g = gravity_m_s2
        self._alpha = 1.0 - math.exp(-config.update_period_s / config.smoothing_s)
        # (t, T, phi_ref, theta_ref, phi, theta, vx, vy, vz, throttle) per cycle
        self._buf: deque[tuple[float, ...]] = deque()
        self._model = self.prior
        self._delay_s = config.initial_delay_s
        self._hover = hover_throttle
        self._att_ok = [False, False]
        self._drag_ok = [False, False, False]
        self._hover_ok = False
        self._delay_ok = False
        self._rms = [math.nan, math.nan]
        self._r2 = [math.nan, math.nan]
        self._updates = 0
        self._refits = 0
        self._last_t: float | None = None
        self._last_update_t: float | None = None
        self._next_refit_t: float | None = None
        self._wait = wait_for_refit
        self._executor: Executor | None = None
        self._pending: Future | _Done | None = None
        self.last_refit_ms = math.nan  # compute time of the last refit (worker thread)
        self.max_refit_ms = 0.0
        self._reason = "no data yet"
        self._failures = 0
        self._stopped = False  # REFIT_FAILURES_MAX refits failed
        if config.enabled and config.background and not wait_for_refit:
            # start the worker process now, before the flight: its start costs the caller
            # tens of ms (hundreds on a loaded machine)
            try:
                self._executor = self._new_executor()
                self._executor.submit(int)
            except Exception as exc:  # no worker now: the first refit tries again
                logger.warning("identification worker not started (%s)", exc)
                self.close()

    def reset(self) -> None:
        """Forget the window (not the estimate): call when the data stops being ours."""
        self._buf.clear()
        self._pending = None
        self._last_t = None
        self._next_refit_t = None

    def observe(self, t_s: float, u_cmd: Sequence[float], phi_meas_rad: float,
                theta_meas_rad: float, vel_nwu_m_s: Sequence[float], throttle: float) -> None:
        """One control cycle: the command (T m/s^2, phi_ref, theta_ref) sent at t_s, in the
        planner's world frame, with the world-frame tilt and velocity measured at t_s."""
        if not self.config.enabled or self._stopped:
            return
        row = (float(t_s), *(float(c) for c in u_cmd), float(phi_meas_rad),
               float(theta_meas_rad), *(float(v) for v in vel_nwu_m_s), float(throttle))
        if len(row) != 10 or not all(math.isfinite(v) for v in row):
            return
        t = row[0]
        if self._last_t is not None and not 0.0 < t - self._last_t <= MAX_GAP_S:
            logger.info("identification: time step %.3f s, window restarted", t - self._last_t)
            self.reset()
        self._last_t = t
        self._buf.append(row)
        while t - self._buf[0][0] > self.config.window_s:
            self._buf.popleft()
        if self._pending is not None and (self._wait or self._pending.done()):
            pending, self._pending = self._pending, None
            try:
                result = pending.result()
            except Exception as exc:  # a refit never stops the flight
                self._refit_failed(exc)
                return
            self._apply(result)
        if self._pending is not None:
            return
        if self._next_refit_t is None:
            self._next_refit_t = t + self.config.update_period_s
        elif t >= self._next_refit_t and t - self._buf[0][0] >= min(
                self.config.min_window_s, 0.9 * self.config.window_s):
            self._next_refit_t = t + self.config.update_period_s
            snapshot, delay = np.array(self._buf), self._delay_s
            try:
                if self.config.background:
                    if self._executor is None:
                        self._executor = self._new_executor()
                    self._pending = self._executor.submit(fit_window, self.config, self._g,
                                                          snapshot, delay)
                else:
                    self._pending = _Done(fit_window(self.config, self._g, snapshot, delay))
            except Exception as exc:  # a refit never stops the flight
                self._refit_failed(exc)

    def _new_executor(self) -> Executor:
        if self._wait:
            return ThreadPoolExecutor(1, thread_name_prefix="identify")
        # spawn: a fork would copy the reader threads' locks in whatever state they are
        return ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))

    def _refit_failed(self, exc: Exception) -> None:
        """A refit raised or its worker failed: the model stays as it is; a broken worker
        is replaced at the next refit, and after REFIT_FAILURES_MAX failures
        identification stops for the flight."""
        self._failures += 1
        self._reason = f"refit failed: {type(exc).__name__}: {exc}"
        if isinstance(exc, BrokenExecutor) and self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
        if self._failures >= REFIT_FAILURES_MAX:
            self._stopped = True
            self.close()
            logger.error("identification stopped after %d failed refits (%s): the planner "
                         "keeps the last accepted model", self._failures, self._reason)
        else:
            logger.warning("identification %s; the model stays", self._reason)

    def close(self) -> None:
        """Stop the worker (a refit in progress is dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
        self._pending = None

    def _apply(self, result: tuple[list[AttitudeFit], ThrustFit, DragFit | None, float]
               ) -> None:
        fits, thrust, drag, ms = result
        self._accept_attitude(fits)
        self._accept_translational(thrust, drag)
        self._refits += 1
        self.last_refit_ms = ms
        self.max_refit_ms = max(self.max_refit_ms, ms)

    def _accept_attitude(self, fits: list[AttitudeFit]) -> None:
        m = self._model
        roll, pitch = fits
        reasons = [f"{n}: {f.reason}" for n, f in zip(("roll", "pitch"), fits, strict=True)
                   if f.reason]
        tau = [m.tau_phi_s, m.tau_theta_s]
        gain = [m.k_phi, m.k_theta]
        for i, f in enumerate(fits):
            if f.ok:
                a = self._alpha if self._att_ok[i] else 1.0  # the first fit replaces the prior
                tau[i] = _smooth(tau[i], f.tau_s, a, log=True)
                gain[i] = _smooth(gain[i], f.gain, a)
                self._att_ok[i] = True
                self._rms[i], self._r2[i] = f.rms_rad, f.r2
        if roll.ok or pitch.ok:
            a = self._alpha if self._delay_ok else 1.0
            self._delay_s = _smooth(self._delay_s, combined_delay_s((roll, pitch), 0.0), a)
            self._delay_ok = True
            self._mark_update()
        self._model = ModelParams(tau[0], tau[1], gain[0], gain[1], m.drag_1_s).bounded()
        self._delay_s = min(max(self._delay_s, DELAY_BOUNDS_S[0]), DELAY_BOUNDS_S[1])
        self._reason = "; ".join(reasons)

    def _accept_translational(self, thrust: ThrustFit, drag: DragFit | None) -> None:
        a = self._alpha
        updated = False
        if thrust.ok:
            h = thrust.hover_throttle if self._hover is None else _smooth(
                self._hover, thrust.hover_throttle, a)
            self._hover = min(max(h, HOVER_THROTTLE_BOUNDS[0]), HOVER_THROTTLE_BOUNDS[1])
            self._hover_ok = updated = True
        drags = list(self._model.drag_1_s)
        if drag is not None:
            for i, ax in enumerate(drag.axes):
                if ax.ok:
                    drags[i] = _smooth(drags[i], ax.drag_1_s, a)
                    self._drag_ok[i] = updated = True
        m = self._model
        self._model = ModelParams(m.tau_phi_s, m.tau_theta_s, m.k_phi, m.k_theta,
                                  tuple(drags)).bounded()  # type: ignore[arg-type]
        if updated:
            self._mark_update()

    def _mark_update(self) -> None:
        if self._last_update_t != self._last_t:
            self._updates += 1
        self._last_update_t = self._last_t

    @property
    def model(self) -> ModelParams:
        """``estimate().model``, without building the record (read every cycle)."""
        return self._model

    @property
    def identified_delay_s(self) -> float | None:
        """``estimate().delay_s`` once the delay is identified, else None."""
        return self._delay_s if self._delay_ok else None

    def estimate(self) -> IdentificationEstimate:
        age = (math.inf if self._last_update_t is None or self._last_t is None
               else self._last_t - self._last_update_t)
        return IdentificationEstimate(
            delay_s=self._delay_s, model=self._model, hover_throttle=self._hover,
            rms_rad=(self._rms[0], self._rms[1]), r2=(self._r2[0], self._r2[1]),
            attitude_identified=(self._att_ok[0], self._att_ok[1]),
            delay_identified=self._delay_ok,
            drag_identified=(self._drag_ok[0], self._drag_ok[1], self._drag_ok[2]),
            hover_identified=self._hover_ok, updates=self._updates, refits=self._refits,
            age_s=age, last_refit_ms=self.last_refit_ms, reason=self._reason)
