"""One control cycle: vehicle state and tracks in, attitude command out (no I/O).

This is the one place that converts between the packages' records:
mavlink_io's VehicleState / ObstacleMeasurement, perception's Measurement and
ObstaclePrediction, and the planner's arrays.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.attitude import (
    HoverThrottleEstimator,
    ThrustMap,
    heading_tilt_from_world,
    world_tilt_from_attitude,
)
from companion.config import MOTION_CLASSES, THRUST_CURVES, CompanionConfig
from companion.delay import MAX_LATENCY_MS, CommandHistory, StateObserver, TrackingError
from companion.disturbance import DisturbanceEstimator
from companion.echo import EchoDelay
from companion.floor import floor_slot
from companion.identification import OnlineIdentifier
from mavlink_io import frames
from mavlink_io.ratelimit import RateLimitedLog
from mavlink_io.records import AttitudeTargetEcho, ObstacleMeasurement, VehicleState
from perception import Measurement, ObstaclePrediction, Tracker, TrackerConfig
from planner import Plan, Planner, PlannerConfig
from planner.baselines import PlannerLike, build_planner
from planner.model import ModelParams, predict_over_delay, reach_m

logger = logging.getLogger(__name__)

INTEGRATOR_WINDOW_M = 0.5  # the position integrator runs only this close to the set-point
INTEGRATOR_MAX_DT_S = 0.5  # ... and not across a gap in the cycles
NEAR_OBSTACLE_M = 1.0  # an obstacle's predicted surface this close pauses the integrator
# On the vehicle clock (lockstep) the plant waits for each command: the planner gets this
# deadline instead of its wall-clock one, so a run does not depend on the machine's load.
LOCKSTEP_DEADLINE_MS = 10_000.0

@dataclass(frozen=True)
class AttitudeCommand:
    """What goes to the autopilot: q (w, x, y, z) NED -> FRD and throttle 0..1."""

    q_wxyz: tuple[float, float, float, float]
    thrust_norm: float
    roll_ned_rad: float
    pitch_ned_rad: float
    yaw_ned_rad: float
    hover: bool = False


@dataclass(frozen=True)
class CycleRecord:
    """Everything one cycle decided, for the safety layer and the flight log."""

    time_s: float
    state: VehicleState
    x_planner: np.ndarray
    x_ref: np.ndarray
    u_world: np.ndarray
    command: AttitudeCommand
    plan: Plan | None
    predictions: tuple[ObstaclePrediction, ...]
    distances_m: dict[int, float]
    hover_throttle: float
    plan_ok: bool
    rejected_measurements: int = 0
    perception_ms: float = 0.0
    notes: tuple[str, ...] = field(default_factory=tuple)
    delay_s: float = 0.0  # command-to-effect delay compensated this cycle
    prediction_span_s: float = 0.0  # state stamp -> the time the plan starts at
    echo_delay_s: float = math.nan  # the ATTITUDE_TARGET echo's delay (NaN: none yet)
    model: ModelParams | None = None  # the model the planner used
    tracking_error_m: float = 0.0  # RMS of the model's lead-step position error
    tracking_margin_m: float = 0.0  # the largest clearance added for it
    observer_gain: tuple[float, float] = (math.nan, math.nan)  # position, velocity (mean)


@dataclass(frozen=True)
class _AfterCommand:
    """What a step leaves for ``Controller.after_command``."""

    time_s: float
    command: AttitudeCommand
    u_world: np.ndarray  # the command in the planner's world frame (clipped)
    identify: bool  # in control and flying: a sample for identification
    phi_w_rad: float
    theta_w_rad: float
    vel_nwu_m_s: np.ndarray


def _tracker_config(cfg: CompanionConfig, pcfg: PlannerConfig) -> TrackerConfig:
    ob = cfg.obstacles
    return TrackerConfig(
        ts_s=pcfg.ts_s,
        horizon_steps=pcfg.horizon_steps,
        default_radius_m=ob.default_radius_m,
        radius_by_id=dict(ob.radius_by_id),
        radius_by_class=dict(ob.radius_by_class),
        safety_radius_max_m=ob.safety_radius_max_m,
        track_timeout_s=ob.track_timeout_s,
        cov_margin_max_m=ob.uncertainty_margin_max_m,
        max_tracks=ob.max_tracks,
        meas_noise_m=ob.tracking_noise_m,
        adaptive_noise=ob.tracking_noise_adaptive,
        unverified_noise_m=ob.tracking_noise_unverified_m,
        **({} if ob.uncertainty_margins else
           {"cov_inflation_k_sigma_by_class": dict.fromkeys(MOTION_CLASSES, 0.0)}),
    )


def planner_config(cfg: CompanionConfig) -> PlannerConfig:
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.planner.items()}
    overrides.setdefault("safety_radius_max_m", cfg.obstacles.safety_radius_max_m)
    try:
        return PlannerConfig(**overrides)
    except TypeError as exc:
        raise ValueError(f"planner: {exc}") from None


def prior_model(cfg: CompanionConfig) -> ModelParams:
    """The model flown until identification accepts a fit: the planner table's, with the
    attitude time constants of ``identification.prior_tau_s`` where the table sets none."""
    m = ModelParams.from_config(planner_config(cfg))
    tau = cfg.identification.prior_tau_s
    if tau > 0.0:
        m = dataclasses.replace(m, tau_phi_s=cfg.planner.get("tau_phi_s", tau),
                                tau_theta_s=cfg.planner.get("tau_theta_s", tau))
    return m.bounded()


def _finite(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).all())


class Controller:
    """Perception, planner, yaw and thrust handling for one vehicle.

    ``planner``: a planner shared between flights (any variant's); cfg.variant chooses what
    flies, built on the shared object's NMPC when the variant needs one.
    """

    def __init__(self, cfg: CompanionConfig, planner: Planner | PlannerLike | None = None
                 ) -> None:
        self.cfg = cfg
        if planner is not None:
            planner.reset()  # a planner shared between flights starts cold
        self.pcfg = planner.cfg if planner is not None else planner_config(cfg)
        self.planner = build_planner(cfg.variant, self.pcfg, shared=planner)
        self.tracker = Tracker(_tracker_config(cfg, self.pcfg))
        # ingest may run on another thread (the runner's, on the wall clock): the tracker is
        # touched only under this lock
        self._tracker_lock = threading.Lock()
        g = self.pcfg.gravity_m_s2
        th = cfg.thrust
        self._hover = HoverThrottleEstimator(
            th.hover_throttle, time_constant_s=th.estimator_time_constant_s, gravity_m_s2=g,
            drag_z_per_s=self.pcfg.drag_1_s[2], minimum=th.hover_throttle_min,
            maximum=th.hover_throttle_max, exponent=THRUST_CURVES[th.curve])
        self._thrust_exponent = THRUST_CURVES[th.curve]
        self._u_min = np.asarray(self.pcfg.u_min, dtype=float)
        self._u_max = np.asarray(self.pcfg.u_max, dtype=float)
        self._u_min_f, self._u_max_f = self._u_min.tolist(), self._u_max.tolist()
        self._u_hover = np.array([g, 0.0, 0.0])
        self.u_prev = self._u_hover.copy()
        self._integ_nwu_m = np.zeros(3)
        self._last_time_s: float | None = None
        self._nonok = 0
        self._last_plan: Plan | None = None
        waypoints = list(cfg.mission.waypoints_ned_m) or [cfg.mission.hold_ned_m]
        self._waypoints_nwu = [frames.ned_to_nwu(np.asarray(w, dtype=float)) for w in waypoints]
        self._wp_index = 0
        self.yaw_nwu_rad = -cfg.mission.yaw_ned_rad
        self._history = CommandHistory(keep_s=2.0 + self.pcfg.horizon_steps * self.pcfg.ts_s)
        dc = cfg.delay
        self.echo = EchoDelay(dc.echo_window, dc.echo_min_samples, MAX_LATENCY_MS / 1000.0) \
            if dc.echo else None
        self._tracking = TrackingError(cfg.margins, self.pcfg)
        self._observer = StateObserver(cfg.estimator, self.pcfg)
        self._disturbance = DisturbanceEstimator(cfg.disturbance, self.pcfg)
        self._near = False  # an obstacle was near at the last cycle
        self._horizon_s = self.pcfg.horizon_steps * self.pcfg.ts_s
        # what the companion adds to a track's clearance: tracking margin and floor
        self._added_clearance_m = cfg.margins.max_m + cfg.margins.floor_m
        self._warn = RateLimitedLog(logger)
        self._deadline_ms = None if cfg.link.cycle_clock == "wall" else LOCKSTEP_DEADLINE_MS
        # the config's model (an identified vehicle) even when the planner object is shared:
        # the model is a runtime parameter of the planner
        self._prior_model = prior_model(cfg)
        icfg = dataclasses.replace(cfg.identification,
                                   thrust_exponent=THRUST_CURVES[th.curve],
                                   initial_delay_s=(cfg.delay.initial_latency_ms or 0.0) / 1000.0)
        self.identifier = OnlineIdentifier(
            icfg, self._prior_model, gravity_m_s2=g,
            wait_for_refit=cfg.link.cycle_clock == "vehicle") if icfg.enabled else None
        self._after: _AfterCommand | None = None

    def after_command(self) -> None:
        """The last step's work that does not shape its command: the echo's record of the
        command sent, and the identification sample (with a refit's hand-over or start when
        one is due). The runner calls it once the command is out; otherwise the next
        ``step`` runs it first, so the order of everything the estimates see is the same."""
        job, self._after = self._after, None
        if job is None:
            return
        cmd = job.command
        if self.echo is not None:
            self.echo.sent(job.time_s, cmd.q_wxyz, cmd.thrust_norm)
        if self.identifier is not None and job.identify:
            self.identifier.observe(job.time_s, job.u_world, job.phi_w_rad, job.theta_w_rad,
                                    job.vel_nwu_m_s, cmd.thrust_norm)

    def prewarm(self) -> None:
        """Before a cycle on the wall clock: the planner's pre-warm, if it has one."""
        prewarm = getattr(self.planner, "prewarm", None)
        if prewarm is not None:
            prewarm()

    def close(self) -> None:
        """Stop the identification worker."""
        if self.identifier is not None:
            self.identifier.close()

    # -- model and delay ---------------------------------------------------------------

    def delay_s(self) -> float:
        """The command-to-effect delay compensated now (0 when compensation is off)."""
        dc = self.cfg.delay
        if not dc.compensate:
            return 0.0
        if dc.latency_ms is not None:
            return dc.latency_ms / 1000.0
        if self.identifier is not None:
            identified = self.identifier.identified_delay_s
            if identified is not None:
                return identified
        if dc.initial_latency_ms is not None:
            return dc.initial_latency_ms / 1000.0
        echo = self.echo_delay_s()
        return 0.0 if echo is None else echo

    def echo_delay_s(self) -> float | None:
        """The ATTITUDE_TARGET echo's delay (companion/echo.py), None before one."""
        return None if self.echo is None else self.echo.estimate_s()

    def observe_echoes(self, echoes: Iterable[AttitudeTargetEcho]) -> None:
        """ATTITUDE_TARGETs from the autopilot (call before the cycle's step)."""
        if self.echo is None:
            return
        for e in echoes:
            self.echo.observe(e.time_boot_ms / 1000.0, e.q_wxyz, e.thrust_norm)

    def model(self) -> ModelParams:
        """The model the planner uses now (the config's until identification says more),
        with the disturbance estimated so far."""
        return self._with_disturbance(self._identified_model())

    def _identified_model(self) -> ModelParams:
        return self.identifier.model if self.identifier is not None \
            else self._prior_model

    def _with_disturbance(self, m: ModelParams) -> ModelParams:
        d = self._disturbance.estimate_m_s2
        return dataclasses.replace(m, dist_m_s2=(float(d[0]), float(d[1])))

    # -- references ------------------------------------------------------------------------

    @property
    def target_nwu_m(self) -> np.ndarray:
        return self._waypoints_nwu[self._wp_index]

    def _reference(self, pos_nwu_m: np.ndarray) -> np.ndarray:
        ms = self.cfg.mission
        if (self._wp_index + 1 < len(self._waypoints_nwu)
                and np.linalg.norm(pos_nwu_m - self.target_nwu_m) < ms.waypoint_acceptance_m):
            self._wp_index += 1
            logger.info("waypoint %d reached, next %s", self._wp_index, self.target_nwu_m)
        x_ref = np.zeros(8)
        x_ref[:3] = self.target_nwu_m + self._integ_nwu_m
        return x_ref

    def _integrate(self, pos_nwu_m: np.ndarray, dt_s: float, obstacle_near: bool) -> None:
        """Bounded integral action on the position error (offset-free hold); horizontally
        only without the disturbance estimate: two integrators of one offset wind each
        other up (a hold in the wind overshot by 6-8 cm with both, docs/vehicle.md)."""
        sf = self.cfg.safety
        if sf.position_integrator_gain <= 0.0 or obstacle_near \
                or not 0.0 < dt_s < INTEGRATOR_MAX_DT_S:
            return
        err = self.target_nwu_m - pos_nwu_m
        if np.linalg.norm(err) > INTEGRATOR_WINDOW_M:
            return
        if self.cfg.disturbance.enabled:
            err[:2] = 0.0
        lim = sf.position_integrator_limit_m
        self._integ_nwu_m = np.clip(self._integ_nwu_m + sf.position_integrator_gain * err * dt_s,
                                    -lim, lim)

    # -- the cycle -------------------------------------------------------------------------

    def ingest(self, measurements: Iterable[ObstacleMeasurement]) -> int:
        """Feed obstacle measurements to the tracker; returns how many were refused."""
        rejected = 0
        for m in measurements:
            meas = Measurement(obstacle_id=m.obstacle_id, t_s=m.t_vehicle_s,
                               pos_m=np.asarray(m.pos_nwu_m, dtype=float))
            with self._tracker_lock:  # per sample: the cycle never waits for a whole batch
                res = self.tracker.update(meas)
            if not res.accepted:
                rejected += 1
                logger.debug("obstacle %d sample refused: %s", m.obstacle_id, res.reason)
        return rejected

    def _predict_tracks(self, t_plan: float, pos_nwu_m: np.ndarray, vel_nwu_m_s: np.ndarray
                        ) -> tuple[ObstaclePrediction, ...]:
        """Predictions of the tracks the plan could meet within the horizon: a track whose
        bound (Track.horizon_bound) stays farther than the vehicle's reach over the horizon
        (planner.model.reach_m) plus the clearance the companion adds cannot constrain
        the plan, and is not predicted (a flood of far tracks costs no prediction)."""
        tracks = [self.tracker.track(k) for k in self.tracker.track_ids]
        if not (_finite(pos_nwu_m) and _finite(vel_nwu_m_s)):  # nothing to bound from
            return tuple(t.predict(t_plan) for t in tracks)
        speed = float(np.linalg.norm(vel_nwu_m_s))
        reach = reach_m(self.pcfg, speed, self._horizon_s) + self._added_clearance_m
        out = []
        for track in tracks:
            centre, bound = track.horizon_bound(t_plan)
            if float(np.linalg.norm(centre - pos_nwu_m)) - bound < reach:
                out.append(track.predict(t_plan))
        return tuple(out)

    def _obstacle_arrays(self, preds: Sequence[ObstaclePrediction], pos_nwu_m: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, float], float]:
        """Slots for the planner: the floor first when near it, then the nearest tracks;
        also each track's distance now and the smallest gap (distance minus clearance)
        over the horizon of any track (inf: none)."""
        slots, n1 = self.pcfg.max_obstacles, self.pcfg.horizon_steps + 1
        obs = np.zeros((slots, n1, 3))
        clr = np.zeros((slots, n1))
        active = np.zeros(slots, dtype=bool)
        z_min = self.cfg.safety.min_altitude_m
        floor = None if z_min is None else floor_slot(
            z_min, pos_nwu_m, None if self._last_plan is None else self._last_plan.x_traj, n1)
        if floor is not None:
            obs[-1], clr[-1] = floor
            active[-1] = True
            slots -= 1
        dist = {p.obstacle_id: float(np.linalg.norm(p.pos_m[0] - pos_nwu_m)) for p in preds}
        # the nearest over the horizon first, if there are more tracks than slots
        gaps = [float(np.min(np.linalg.norm(p.pos_m - pos_nwu_m, axis=1) - p.clearance_m))
                for p in preds]
        ranked = [preds[i] for i in sorted(range(len(preds)), key=gaps.__getitem__)]
        if len(ranked) > slots:
            self._warn.warning("slots", "%d tracks for %d planner slots: the farthest are "
                               "ignored", len(ranked), slots)
        for k, p in enumerate(ranked[:slots]):
            obs[k], clr[k], active[k] = p.pos_m, p.clearance_m, True
        return obs, clr, active, dist, min(gaps, default=math.inf)

    def hover_command(self, state: VehicleState) -> AttitudeCommand:
        return self._command(state, self._u_hover, hover=True)

    def _command(self, state: VehicleState, u_world: np.ndarray, *, hover: bool = False
                 ) -> AttitudeCommand:
        # NaN to 0, then into the input box (an infinity to its bound), on floats
        u = [min(max(0.0 if v != v else v, lo), hi)
             for v, lo, hi in zip(np.asarray(u_world, dtype=float).tolist(),
                                  self._u_min_f, self._u_max_f, strict=True)]
        phi_h, theta_h = heading_tilt_from_world(u[1], u[2], state.yaw_rad)
        roll, pitch, yaw = frames.planner_euler_to_px4(phi_h, theta_h, self.yaw_nwu_rad)
        q = frames.quat_from_euler_zyx(roll, pitch, yaw)
        thrust = ThrustMap(self._hover.hover_throttle, self.pcfg.gravity_m_s2,
                           self._thrust_exponent).throttle(u[0])
        return AttitudeCommand(q_wxyz=tuple(q.tolist()), thrust_norm=thrust,
                               roll_ned_rad=roll, pitch_ned_rad=pitch, yaw_ned_rad=yaw,
                               hover=hover)

    def _observer_gain(self) -> tuple[float, float]:
        if not self.cfg.estimator.enabled:
            return (1.0, 1.0)
        g = self._observer.gain.tolist()
        return ((g[0] + g[1] + g[2]) / 3.0, (g[3] + g[4] + g[5]) / 3.0)

    def step(self, state: VehicleState, measurements: Iterable[ObstacleMeasurement] = (), *,
             in_control: bool = True, cycle_time_s: float | None = None) -> CycleRecord:
        """Run one cycle on a fresh vehicle state; never raises for numerical trouble.

        ``in_control`` is False while the autopilot still flies its own mode (before
        OFFBOARD): the command is computed and streamed, but thrust learning then uses
        the autopilot's own throttle instead of ours. ``cycle_time_s`` is the autopilot-clock
        time this cycle stands for (default: the state's stamp); the plan starts from the
        state predicted to that time plus the command-to-effect delay.
        """
        self.after_command()  # the last cycle's, if its caller did not run it
        state_time_s = state.time_boot_ms / 1000.0
        time_s = state_time_s if cycle_time_s is None else max(cycle_time_s, state_time_s)
        t0 = time.perf_counter()
        pos_meas = np.asarray(state.pos_nwu_m, dtype=float)
        if _finite(pos_meas):
            with self._tracker_lock:
                self.tracker.set_focus(pos_meas)  # a full tracker keeps the nearest tracks
        rejected = self.ingest(measurements)
        vel = np.asarray(state.vel_nwu_m_s, dtype=float)
        phi_w, theta_w = world_tilt_from_attitude(state.roll_rad, state.pitch_rad, state.yaw_rad)
        x_meas = np.concatenate([pos_meas, vel, [phi_w, theta_w]])
        delay = self.delay_s()
        identified = self._identified_model()
        if in_control and not state.landed:
            acting = self._history.pending(state_time_s, delay)
            self._disturbance.update(state_time_s, x_meas, float(acting[0][1][0]) if acting
                                     else float(self.u_prev[0]), identified, near=self._near)
        else:
            self._disturbance.reset()
        model = self._with_disturbance(identified)
        echo = self.echo_delay_s()
        span = time_s - state_time_s + delay
        if _finite(x_meas):
            x_meas = self._observer.update(state_time_s, x_meas, self._history, delay, model,
                                           near=self._near)
        x = x_meas
        if span > 0.0 and _finite(x_meas):
            x = predict_over_delay(x_meas, self._history.pending(state_time_s, delay), span,
                                   cfg=self.pcfg, model=model,
                                   max_step_s=self.cfg.delay.prediction_step_s)
        track_err = self._tracking.observe(state_time_s, x_meas, self._history, delay, model) \
            if _finite(x_meas) else self._tracking.rms_m
        pos = x[:3]
        dt = 0.0 if self._last_time_s is None else time_s - self._last_time_s
        self._last_time_s = time_s
        tilt_cos = math.cos(phi_w) * math.cos(theta_w)
        if self.cfg.thrust.estimate_hover and not state.landed:
            if in_control:
                self._hover.update(time_s, float(vel[2]), tilt_cos, float(self.u_prev[0]))
            elif state.autopilot_thrust_norm is not None:
                self._hover.observe_autopilot(time_s, state.autopilot_thrust_norm,
                                              float(vel[2]), tilt_cos)
        t_plan = state_time_s + span  # the time the plan (and the obstacles' horizon) starts
        with self._tracker_lock:
            self.tracker.expire(time_s)
            preds = self._predict_tracks(t_plan, pos, x[3:6])
        perception_ms = (time.perf_counter() - t0) * 1000.0
        obs, clr, active, dist, gap = self._obstacle_arrays(preds, pos)
        margin = self._tracking.margin_profile_m(clr.shape[1])
        clr[active] += margin
        near = gap < NEAR_OBSTACLE_M
        self._near = near
        self._integrate(pos, dt, near)
        x_ref = self._reference(pos)
        notes: list[str] = []
        plan: Plan | None = None
        try:
            plan = self.planner.solve(x, self.u_prev, x_ref, obs, clr, active, model=model,
                                      deadline_ms=self._deadline_ms)
        except ValueError as exc:  # a state the planner refuses (NaN from the wire, ...)
            notes.append(f"planner refused input: {exc}")
            self._warn.warning("refused", "planner refused input: %s", exc)
        ok = plan is not None and plan.ok
        self._last_plan = plan if ok else None
        self._nonok = 0 if ok else self._nonok + 1
        hover = plan is None or self._nonok >= self.cfg.safety.max_nonok_plans
        if hover:
            u = self._u_hover.copy()
            notes.append(f"hover command after {self._nonok} non-ok plans")
        else:
            u = np.asarray(plan.u0, dtype=float)
        cmd = self._command(state, u, hover=hover)
        self.u_prev = np.clip(u, self._u_min, self._u_max)
        self._history.record(time_s, self.u_prev)
        self._after = _AfterCommand(time_s, cmd, self.u_prev,
                                    in_control and not state.landed, phi_w, theta_w, vel)
        return CycleRecord(time_s=time_s, state=state, x_planner=x, x_ref=x_ref,
                           u_world=self.u_prev.copy(), command=cmd, plan=plan,
                           predictions=tuple(preds), distances_m=dist,
                           hover_throttle=self._hover.hover_throttle, plan_ok=ok,
                           rejected_measurements=rejected, perception_ms=perception_ms,
                           notes=tuple(notes), delay_s=delay, prediction_span_s=span,
                           echo_delay_s=math.nan if echo is None else echo,
                           model=model, tracking_error_m=track_err,
                           tracking_margin_m=float(margin[-1]),
                           observer_gain=self._observer_gain())
