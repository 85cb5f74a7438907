"""MAVLink v2 encoders for what the simulated autopilot and obstacles publish."""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge import fastpack
from sim_bridge.autopilot import Autopilot, Mode
from sim_bridge.rotation import quat_from_euler
from sim_bridge.vehicle import VehicleState

logger = logging.getLogger(__name__)

AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = 1
OBSTACLE_COMPID = 25
# PX4 SITL's default home (Zurich), for the global messages.
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6_378_137.0
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 official
CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


class AutopilotEncoder:
    """Packs the autopilot's messages (system 1, component 1)."""

    def __init__(self) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=AUTOPILOT_SYSID, srcComponent=AUTOPILOT_COMPID)

    def _pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(data)

    def heartbeat(self, ap: Autopilot, *, powering_off: bool = False) -> bytes:
        """The autopilot's HEARTBEAT; ``powering_off``: MAV_STATE_POWEROFF (the run ended:
        no more telemetry will come)."""
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode is not Mode.OFFBOARD:
            base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink2.MAV_STATE_ACTIVE if ap.armed else mavlink2.MAV_STATE_STANDBY
        if powering_off:
            status = mavlink2.MAV_STATE_POWEROFF
        return self._pack(self.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
            ap.mode.custom_mode, status, 3))

    def _fast(self, spec, *values) -> bytes:
        mav = self.mav
        data = fastpack.frame(spec, mav.seq, mav.srcSystem, mav.srcComponent, *values)
        mav.seq = (mav.seq + 1) % 256
        return data

    def attitude_quaternion(self, t_ms: int, rpy: tuple[float, float, float],
                            rates: tuple[float, float, float]) -> bytes:
        q = quat_from_euler(*rpy)
        return self._fast(fastpack.ATTITUDE_QUATERNION, t_ms, *q, *rates, 0.0, 0.0, 0.0, 0.0)

    def attitude(self, t_ms: int, rpy: tuple[float, float, float],
                 rates: tuple[float, float, float]) -> bytes:
        return self._fast(fastpack.ATTITUDE, t_ms, *rpy, *rates)

    def local_position(self, t_ms: int, pos, vel) -> bytes:
        return self._fast(fastpack.LOCAL_POSITION_NED, t_ms, *(float(v) for v in pos),
                          *(float(v) for v in vel))

    def global_position(self, t_ms: int, pos, vel, yaw_rad: float) -> bytes:
        lat = HOME_LAT_DEG + math.degrees(float(pos[0]) / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(
            float(pos[1]) / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        hdg = round(math.degrees(yaw_rad) % 360.0 * 100) % 36000
        return self._pack(self.mav.global_position_int_encode(
            t_ms, round(lat * 1e7), round(lon * 1e7), round((HOME_ALT_M - float(pos[2])) * 1000),
            round(-float(pos[2]) * 1000), *(max(-32767, min(32767, round(float(v) * 100)))
                                            for v in vel), hdg))

    def attitude_target(self, t_ms: int, ap: Autopilot) -> bytes:
        q, throttle = ap.target_quaternion_and_throttle()
        return self._fast(fastpack.ATTITUDE_TARGET, t_ms, *q, 0.0, 0.0, 0.0, float(throttle), 7)

    def extended_sys_state(self, ap: Autopilot, state: VehicleState) -> bytes:
        if ap.landed(state):
            landed = mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif ap.mode is Mode.LAND:
            landed = mavlink2.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink2.MAV_LANDED_STATE_IN_AIR
        return self._pack(self.mav.extended_sys_state_encode(
            mavlink2.MAV_VTOL_STATE_UNDEFINED, landed))

    def sys_status(self, drop_rate_comm: int) -> bytes:
        return self._pack(self.mav.sys_status_encode(
            SENSORS, SENSORS, SENSORS, 100, 4000, 200, 90, drop_rate_comm, 0, 0, 0, 0, 0))

    def home_position(self) -> bytes:
        return self._pack(self.mav.home_position_encode(
            round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7), round(HOME_ALT_M * 1000),
            0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0))

    def autopilot_version(self) -> bytes:
        return self._pack(self.mav.autopilot_version_encode(
            CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011,
            0x5157_4221))

    def command_ack(self, command: int, result: int, target_system: int,
                    target_component: int) -> bytes:
        return self._pack(self.mav.command_ack_encode(
            command, result, 0, 0, target_system, target_component))

    def timesync(self, tc1: int, ts1: int) -> bytes:
        return self._pack(self.mav.timesync_encode(tc1, ts1))


class ObstacleEncoder:
    """Packs one obstacle's messages (its own system id, component 25)."""

    def __init__(self, system_id: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=OBSTACLE_COMPID)

    def _pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(data)

    def heartbeat(self) -> bytes:
        return self._pack(self.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def local_position(self, t_ms: int, pos) -> bytes:
        mav = self.mav
        data = fastpack.frame(fastpack.LOCAL_POSITION_NED, mav.seq, mav.srcSystem,
                              mav.srcComponent, t_ms, *(float(v) for v in pos), 0.0, 0.0, 0.0)
        mav.seq = (mav.seq + 1) % 256
        return data
