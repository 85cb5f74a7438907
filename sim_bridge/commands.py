"""COMMAND_LONG handling and the message-stream schedule, as PX4 answers them."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.autopilot import MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED
from sim_bridge.core import SimCore
from sim_bridge.telemetry import AutopilotEncoder

logger = logging.getLogger(__name__)

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_ATTITUDE = 30
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_ATTITUDE_TARGET = 83
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
VEHICLE_STREAMS = (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED,
                   MSG_ATTITUDE_TARGET)  # the order they go out in when due together
# In lockstep these go out at every step end, stamped t_k (the handshake), whatever their rate.
HANDSHAKE_STREAMS = (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE)
OBSTACLE_HEARTBEAT = "obstacle_heartbeat"
MOCAP = "mocap"
# Lockstep: ATTITUDE_TARGET asked for at a rate also streams within the step at its own
# phase, as PX4 streams it whatever the commands do (the step-end one stays: the handshake)
ATTITUDE_TARGET_STREAM = "attitude_target_stream"


class StreamSchedule:
    """Periodic outputs on the simulated clock (microseconds); 0 disables a stream.

    Vehicle messages go at ``telemetry_rate_hz`` unless ``vehicle_rates_hz`` gives a
    message its own rate (0: none). In lockstep a vehicle message without its own
    rate goes out once per control step (:meth:`per_step`), and so do the handshake
    messages, whatever their rate; SET_MESSAGE_INTERVAL does not change those.
    """

    def __init__(self, *, telemetry_rate_hz: float, mocap_rate_hz: float, lockstep: bool,
                 min_period_us: int, vehicle_rates_hz: Mapping[int, float] | None = None
                 ) -> None:
        self.defaults_us: dict[object, int] = {
            MSG_HEARTBEAT: 1_000_000, MSG_SYS_STATUS: 1_000_000,
            MSG_EXTENDED_SYS_STATE: 200_000, MSG_GLOBAL_POSITION_INT: 100_000,
            MSG_HOME_POSITION: 1_000_000, OBSTACLE_HEARTBEAT: 1_000_000,
            MOCAP: round(1e6 / mocap_rate_hz),
        }
        rates = dict(vehicle_rates_hz or {})
        unknown = set(rates) - set(VEHICLE_STREAMS)
        if unknown:
            raise ValueError(f"vehicle_rates_hz: not vehicle streams: {sorted(unknown)}")
        for mid in VEHICLE_STREAMS:
            rate = rates.get(mid, 0.0)
            if not (math.isfinite(rate) and rate >= 0):
                raise ValueError(f"vehicle_rates_hz[{mid}] must be >= 0, got {rate!r}")
            if lockstep and (mid in HANDSHAKE_STREAMS or rate == 0):
                continue  # once per control step instead
            self.defaults_us[mid] = max(round(1e6 / (rate or telemetry_rate_hz)), min_period_us)
        if lockstep:
            self.defaults_us[ATTITUDE_TARGET_STREAM] = 0  # until asked for
        self.lockstep = lockstep
        self.min_period_us = min_period_us
        self.periods_us = dict(self.defaults_us)
        self._next_due = dict.fromkeys(self.periods_us, 0)
        self._earliest_us = 0

    def due(self, t_us: int) -> list[object]:
        """Streams due at ``t_us``, in a fixed order; advances their schedule."""
        if t_us < self._earliest_us:
            return []
        out = []
        for key, period in self.periods_us.items():
            if period <= 0 or self._next_due[key] > t_us:
                continue
            nxt = self._next_due[key] + period
            self._next_due[key] = nxt if nxt > t_us else t_us + period
            out.append(key)
        self._update_earliest()
        return out

    def per_step(self) -> tuple[int, ...]:
        """Vehicle messages sent at each lockstep step end (empty in real time)."""
        if not self.lockstep:
            return ()
        return tuple(m for m in VEHICLE_STREAMS
                     if m in HANDSHAKE_STREAMS or m not in self.periods_us)

    @property
    def handshake_msg_id(self) -> int:
        """The last state message of a lockstep step: its stamp t_k asks for an answer."""
        return MSG_LOCAL_POSITION_NED if MSG_LOCAL_POSITION_NED in self.per_step() \
            else MSG_ATTITUDE

    def _update_earliest(self) -> None:
        active = [self._next_due[k] for k, p in self.periods_us.items() if p > 0]
        self._earliest_us = min(active) if active else 2**62

    def set_interval(self, msg_id_f: float, interval_us_f: float, t_us: int) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default."""
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us_f)):
            return MAV_RESULT_UNSUPPORTED
        key: object = int(msg_id_f)
        if self.lockstep and key == MSG_ATTITUDE_TARGET:
            key = ATTITUDE_TARGET_STREAM
        elif key in self.per_step():
            return MAV_RESULT_ACCEPTED  # fixed by the lockstep handshake
        if key not in self.defaults_us:
            return MAV_RESULT_UNSUPPORTED
        interval = int(interval_us_f)
        if interval == 0:
            self.periods_us[key] = self.defaults_us[key]
        elif interval < 0:
            self.periods_us[key] = 0
        else:
            self.periods_us[key] = max(interval, self.min_period_us)
        self._next_due[key] = t_us
        self._update_earliest()
        logger.debug("message %s interval %d us -> period %d us", key, interval,
                     self.periods_us[key])
        return MAV_RESULT_ACCEPTED


def requested_message(msg_id: int, core: SimCore, enc: AutopilotEncoder) -> bytes | None:
    ap = core.autopilot
    if msg_id == MSG_AUTOPILOT_VERSION:
        return enc.autopilot_version()
    if msg_id == MSG_HOME_POSITION:
        return enc.home_position()
    if msg_id == MSG_EXTENDED_SYS_STATE:
        return enc.extended_sys_state(ap, core.state)
    if msg_id == MSG_SYS_STATUS:
        return enc.sys_status(0)
    if msg_id == MSG_HEARTBEAT:
        return enc.heartbeat(ap)
    return None


def handle_command(msg, core: SimCore, enc: AutopilotEncoder,
                   schedule: StreamSchedule) -> tuple[int, list[bytes]]:
    """Result of a COMMAND_LONG and the messages to send after its ACK."""
    ap = core.autopilot
    t = core.t_s
    cmd = msg.command
    if cmd == mavlink2.MAV_CMD_DO_SET_MODE:
        return ap.set_mode_command(t, core.state, msg.param1, msg.param2, msg.param3), []
    if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
        return ap.arm_command(t, core.state, msg.param1, msg.param2), []
    if cmd == mavlink2.MAV_CMD_NAV_LAND:
        return ap.land_command(t, core.state), []
    if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
        mid = int(msg.param1) if math.isfinite(msg.param1) else -1
        data = requested_message(mid, core, enc)
        return (MAV_RESULT_ACCEPTED, [data]) if data else (MAV_RESULT_UNSUPPORTED, [])
    if cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return MAV_RESULT_ACCEPTED, [enc.autopilot_version()]
    if cmd == mavlink2.MAV_CMD_GET_HOME_POSITION:
        return MAV_RESULT_ACCEPTED, [enc.home_position()]
    if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
        return schedule.set_interval(msg.param1, msg.param2, core.t_us), []
    return MAV_RESULT_UNSUPPORTED, []
