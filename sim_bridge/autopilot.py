"""PX4-like autopilot logic: arming, modes, offboard setpoints, failsafes, hold/land.

Pure logic: no sockets. The server feeds it commands and setpoints with their
(simulated) arrival time and asks it, each physics step, for the attitude
command of the current mode.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sim_bridge.rotation import euler_from_quat, quat_from_euler, tilt_from_specific_force
from sim_bridge.vehicle import (
    AttitudeCommand,
    VehicleParams,
    VehicleState,
    throttle_from_thrust,
    thrust_from_throttle,
)

logger = logging.getLogger(__name__)

# MAVLink enums used here (values from common.xml).
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

TYPEMASK_ROLL_RATE_IGNORE = 1
TYPEMASK_PITCH_RATE_IGNORE = 2
TYPEMASK_YAW_RATE_IGNORE = 4
TYPEMASK_THROTTLE_IGNORE = 64
TYPEMASK_ATTITUDE_IGNORE = 128

FORCE_DISARM_MAGIC = 21196


class Mode(enum.Enum):
    """Flight modes with their PX4 (main, sub) custom mode numbers."""

    HOLD = ("AUTO.LOITER", 4, 3)
    LAND = ("AUTO.LAND", 4, 6)
    OFFBOARD = ("OFFBOARD", 6, 0)

    @property
    def px4_name(self) -> str:
        return self.value[0]

    @property
    def custom_mode(self) -> int:
        """PX4 HEARTBEAT custom_mode: main << 16 | sub << 24."""
        return (self.value[1] << 16) | (self.value[2] << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        if main == 6:
            return cls.OFFBOARD  # PX4 ignores the sub mode of OFFBOARD
        for mode in cls:
            if mode.value[1] == main and mode.value[2] == sub:
                return mode
        return None


@dataclass(frozen=True)
class Setpoint:
    """An accepted SET_ATTITUDE_TARGET, already decoded."""

    apply_at_s: float
    type_mask: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    body_rates_rad_s: tuple[float, float, float]
    throttle: float


class Autopilot:
    """Mode state machine and the controllers of the non-offboard modes."""

    def __init__(self, params: VehicleParams, hold_pos_ned_m, hold_yaw_rad: float = 0.0,
                 *, armed: bool = True) -> None:
        self.params = params
        self.armed = armed
        self.mode = Mode.HOLD
        self.hold_pos_ned_m = np.asarray(hold_pos_ned_m, dtype=float).copy()
        self.hold_yaw_rad = float(hold_yaw_rad)
        self.last_setpoint_s: float | None = None
        self.failsafe_since_s: float | None = None
        self.landed_since_s: float | None = None
        self.offboard_engaged_s: float | None = None
        self.offboard_time_s = 0.0
        self.setpoints_applied = 0
        self.setpoints_rejected = 0
        self.reject_reasons: dict[str, int] = {}
        self.events: list[tuple[float, str]] = []
        self._pending: deque[Setpoint] = deque()
        self._active: Setpoint | None = None
        self._rate_ref = [0.0, 0.0, 0.0]
        self._thrust_ref_m_s2 = params.gravity_m_s2
        self.last_command = AttitudeCommand(0.0, 0.0, hold_yaw_rad, params.gravity_m_s2)

    # ----------------------------------------------------------------- helpers
    @property
    def mode_name(self) -> str:
        return self.mode.px4_name

    def _event(self, t_s: float, text: str) -> None:
        self.events.append((round(t_s, 3), text))
        logger.info("t=%.3f %s", t_s, text)

    def _set_mode(self, mode: Mode, t_s: float, state: VehicleState, reason: str) -> None:
        if mode is self.mode:
            return
        if mode in (Mode.HOLD, Mode.LAND):
            self.hold_pos_ned_m = state.pos_ned_m.copy()
            self.hold_yaw_rad = state.yaw_rad
        if mode is Mode.OFFBOARD:
            if self.offboard_engaged_s is None:
                self.offboard_engaged_s = t_s
            r, p, y = state.roll_rad, state.pitch_rad, state.yaw_rad
            self._rate_ref = [r, p, y]
        self._event(t_s, f"mode {self.mode.px4_name} -> {mode.px4_name} ({reason})")
        self.mode = mode

    def _reject(self, reason: str) -> bool:
        self.setpoints_rejected += 1
        self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        logger.debug("setpoint rejected: %s", reason)
        return False

    # ------------------------------------------------------------- setpoints
    def handle_setpoint(self, t_s: float, type_mask: int, q_wxyz, body_rates_rad_s,
                        thrust: float) -> bool:
        """Validate and queue a SET_ATTITUDE_TARGET; False (counted) if ignored."""
        use_att = not type_mask & TYPEMASK_ATTITUDE_IGNORE
        use_thr = not type_mask & TYPEMASK_THROTTLE_IGNORE
        roll = pitch = yaw = 0.0
        if use_att:
            q = [float(c) for c in q_wxyz]
            if not all(math.isfinite(c) for c in q):
                return self._reject("q_not_finite")
            norm = math.sqrt(sum(c * c for c in q))
            if not 0.5 <= norm <= 1.5:
                return self._reject("q_not_unit")
            roll, pitch, yaw = euler_from_quat([c / norm for c in q])
        rates = tuple(float(r) for r in body_rates_rad_s)
        for bit, value in zip((TYPEMASK_ROLL_RATE_IGNORE, TYPEMASK_PITCH_RATE_IGNORE,
                               TYPEMASK_YAW_RATE_IGNORE), rates, strict=True):
            if not type_mask & bit and not (math.isfinite(value) and abs(value) <= 20.0):
                return self._reject("rate_out_of_range")
        thrust = float(thrust)
        if use_thr and not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            return self._reject("thrust_out_of_range")
        if not use_att and type_mask & 7 == 7 and not use_thr:
            return self._reject("everything_ignored")
        self.last_setpoint_s = t_s
        self._pending.append(Setpoint(
            t_s + self.params.command_latency_ms / 1000.0, int(type_mask), roll, pitch, yaw,
            rates, thrust))  # type: ignore[arg-type]
        self.setpoints_applied += 1
        return True

    # --------------------------------------------------------------- commands
    def set_mode_command(self, t_s: float, state: VehicleState, base_mode: float,
                         main: float, sub: float) -> int:
        """MAV_CMD_DO_SET_MODE (param1 base mode, param2 main, param3 sub)."""
        vals = [base_mode, main, sub if math.isfinite(sub) else 0.0]
        if not all(math.isfinite(v) for v in vals[:2]):
            return MAV_RESULT_DENIED
        if not int(base_mode) & 1:
            return MAV_RESULT_UNSUPPORTED
        mode = Mode.from_main_sub(int(main), int(vals[2]))
        if mode is None:
            return MAV_RESULT_UNSUPPORTED
        if mode is Mode.OFFBOARD and (
                self.last_setpoint_s is None
                or t_s - self.last_setpoint_s > self.params.setpoint_timeout_s):
            self._event(t_s, "OFFBOARD refused: no recent setpoints")
            return MAV_RESULT_DENIED
        self.failsafe_since_s = None
        self._set_mode(mode, t_s, state, "commanded")
        return MAV_RESULT_ACCEPTED

    def arm_command(self, t_s: float, state: VehicleState, arm: float, force: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM."""
        if not math.isfinite(arm):
            return MAV_RESULT_DENIED
        if arm >= 0.5:
            if not self.armed:
                self.armed = True
                self.landed_since_s = None
                self._event(t_s, "armed")
            return MAV_RESULT_ACCEPTED
        forced = math.isfinite(force) and int(force) == FORCE_DISARM_MAGIC
        if self.armed and not state.on_ground and not forced \
                and not self.params.disarm_in_air_allowed:
            return MAV_RESULT_DENIED
        if self.armed:
            self.armed = False
            self._event(t_s, "disarmed")
        return MAV_RESULT_ACCEPTED

    def land_command(self, t_s: float, state: VehicleState) -> int:
        self.failsafe_since_s = None
        self._set_mode(Mode.LAND, t_s, state, "commanded")
        return MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- update
    def landed(self, state: VehicleState) -> bool:
        return state.on_ground and (not self.armed or
                                    self.last_command.thrust_m_s2 < self.params.gravity_m_s2)

    def update(self, t_s: float, dt_s: float, state: VehicleState) -> AttitudeCommand:
        """Mode logic and the command for the next physics step."""
        p = self.params
        while self._pending and self._pending[0].apply_at_s <= t_s + 1e-9:
            self._active = self._pending.popleft()
        if self.mode is Mode.OFFBOARD:
            self.offboard_time_s += dt_s
            if self.last_setpoint_s is None or t_s - self.last_setpoint_s > p.setpoint_timeout_s:
                self._set_mode(Mode.HOLD, t_s, state, "failsafe: offboard setpoints lost")
                self.failsafe_since_s = t_s
        if self.mode is Mode.HOLD and self.failsafe_since_s is not None \
                and t_s - self.failsafe_since_s >= p.failsafe_hold_s:
            self._set_mode(Mode.LAND, t_s, state, "failsafe: hold timeout")
            self.failsafe_since_s = None
        if self.armed and state.on_ground and self.mode is Mode.LAND:
            if self.landed_since_s is None:
                self.landed_since_s = t_s
            elif t_s - self.landed_since_s >= p.auto_disarm_s:
                self.armed = False
                self._event(t_s, "auto-disarmed after landing")
        else:
            self.landed_since_s = None

        if self.mode is Mode.OFFBOARD:
            cmd = self._offboard_command(dt_s)
        elif self.mode is Mode.LAND:
            cmd = self._position_command(state, land=True)
        else:
            cmd = self._position_command(state, land=False)
        self.last_command = cmd
        return cmd

    def _offboard_command(self, dt_s: float) -> AttitudeCommand:
        sp = self._active
        if sp is None:
            return self.last_command
        if not sp.type_mask & TYPEMASK_THROTTLE_IGNORE:
            self._thrust_ref_m_s2 = thrust_from_throttle(sp.throttle, self.params)
        if not sp.type_mask & TYPEMASK_ATTITUDE_IGNORE:
            self._rate_ref = [sp.roll_rad, sp.pitch_rad, sp.yaw_rad]
            # Body rates given with an attitude are feed-forward in PX4: the attitude wins.
            return AttitudeCommand(sp.roll_rad, sp.pitch_rad, sp.yaw_rad, self._thrust_ref_m_s2)
        # Rate setpoints: integrate the references.
        for i, bit in enumerate((TYPEMASK_ROLL_RATE_IGNORE, TYPEMASK_PITCH_RATE_IGNORE,
                                 TYPEMASK_YAW_RATE_IGNORE)):
            if not sp.type_mask & bit:
                self._rate_ref[i] += sp.body_rates_rad_s[i] * dt_s
        lim = 1.0
        self._rate_ref[0] = max(-lim, min(lim, self._rate_ref[0]))
        self._rate_ref[1] = max(-lim, min(lim, self._rate_ref[1]))
        return AttitudeCommand(self._rate_ref[0], self._rate_ref[1], self._rate_ref[2],
                               self._thrust_ref_m_s2)

    def _position_command(self, state: VehicleState, *, land: bool) -> AttitudeCommand:
        p = self.params
        g = p.gravity_m_s2
        if not self.armed:
            return AttitudeCommand(0.0, 0.0, state.yaw_rad, 0.0)
        err = self.hold_pos_ned_m - state.pos_ned_m
        acc = p.hold_kp_per_s2 * err - p.hold_kd_per_s * state.vel_ned_m_s
        acc[2] = p.hold_kp_z_per_s2 * err[2] - p.hold_kd_z_per_s * state.vel_ned_m_s[2]
        if land:
            acc[2] = 2.0 * (p.land_speed_m_s - state.vel_ned_m_s[2])
        lim = g * math.tan(p.hold_max_tilt_rad)
        horiz = math.hypot(acc[0], acc[1])
        if horiz > lim:
            acc[:2] *= lim / horiz
        acc[2] = max(-0.5 * g, min(0.5 * g, acc[2]))
        force = acc + np.asarray(p.drag_per_s) * state.vel_ned_m_s
        force[2] -= g
        roll, pitch, thrust = tilt_from_specific_force(force, state.yaw_rad)
        lim_t = p.hold_max_tilt_rad
        roll = max(-lim_t, min(lim_t, roll)) / p.gain_roll
        pitch = max(-lim_t, min(lim_t, pitch)) / p.gain_pitch
        if land and state.on_ground:
            thrust = 0.0
        self._thrust_ref_m_s2 = thrust
        return AttitudeCommand(roll, pitch, self.hold_yaw_rad, thrust)

    def target_quaternion_and_throttle(self) -> tuple[tuple[float, ...], float]:
        """The attitude target being tracked (for the ATTITUDE_TARGET echo)."""
        c = self.last_command
        return quat_from_euler(c.roll_rad, c.pitch_rad, c.yaw_rad), \
            throttle_from_thrust(c.thrust_m_s2, self.params)
