"""A small scripted MAVLink client: hover controller for benchmarks and tests.

It plays the companion's part of the lockstep handshake over its own UDP
socket: stream setpoints, switch to OFFBOARD, answer each new stamp of the
pacing message (the step's last state message: LOCAL_POSITION_NED, or ATTITUDE
when the position has its own rate) with a SET_ATTITUDE_TARGET stamped with it.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.rotation import quat_from_euler, tilt_from_specific_force

logger = logging.getLogger(__name__)


_UNUSED_MSG_IDS = frozenset((
    mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT))


@dataclass
class ClientLog:
    stamps_ms: list[int] = field(default_factory=list)  # of the pacing message
    pos_ned_m: list[tuple[float, float, float]] = field(default_factory=list)
    pos_stamps_ms: list[int] = field(default_factory=list)
    acks: list[tuple[int, int]] = field(default_factory=list)
    modes: list[int] = field(default_factory=list)
    obstacle_samples: int = 0


class ScriptedClient:
    """Hover-at-a-point attitude controller speaking MAVLink to the simulator."""

    def __init__(self, sim_addr: tuple[str, int] | None = None, *, bind_port: int = 0,
                 hold_ned_m=(0.0, 0.0, -1.0), hover_throttle: float = 0.5,
                 gravity_m_s2: float = 9.81,
                 pace_msg_id: int = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sim_addr = sim_addr
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.hold = np.asarray(hold_ned_m, dtype=float)
        self.hover_throttle = hover_throttle
        self.g = gravity_m_s2
        self.log = ClientLog()
        self.last_stamp_ms = -1
        self.last_pos_stamp_ms = -1
        self.pace_msg_id = pace_msg_id
        self._skip_ids = _UNUSED_MSG_IDS - {pace_msg_id}
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.custom_mode = 0
        self._acks: dict[int, int] = {}
        self.trace: list[tuple[int, int, int, int]] = []  # (sysid, compid, msgid, stamp_ms)
        self.keep_trace = False

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        if self.sim_addr is None:
            return  # not heard from the simulator yet
        self.sock.sendto(bytes(msg.pack(self.mav)), self.sim_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def poll(self, timeout_s: float) -> bool:
        """Read until a new pacing stamp arrived (True) or ``timeout_s`` passed."""
        new = False
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            wait = 0.0 if new else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                return new
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                continue
            if self.sim_addr is None:
                self.sim_addr = addr
            if not self.keep_trace and len(data) > 10 and data[0] == 0xFD and not data[8]:
                # A hover controller needs only the vehicle's position: skip the rest unparsed.
                if data[5] != 1 and data[7] == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    self.log.obstacle_samples += 1
                    continue
                if data[7] in self._skip_ids:
                    continue
            for m in self.parser.parse_buffer(data) or []:
                new |= self._on(m)

    def _on(self, m) -> bool:
        mid = m.get_msgId()
        if self.keep_trace:
            self.trace.append((m.get_srcSystem(), m.get_srcComponent(), mid,
                               int(getattr(m, "time_boot_ms", -1))))
        new = False
        if mid == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if m.get_srcSystem() != 1:
                self.log.obstacle_samples += 1
                return False
            if m.time_boot_ms > self.last_pos_stamp_ms:
                self.last_pos_stamp_ms = m.time_boot_ms
                self.pos = np.array([m.x, m.y, m.z])
                self.vel = np.array([m.vx, m.vy, m.vz])
                self.log.pos_stamps_ms.append(m.time_boot_ms)
                self.log.pos_ned_m.append((m.x, m.y, m.z))
        if mid == self.pace_msg_id and m.get_srcSystem() == 1 \
                and m.time_boot_ms > self.last_stamp_ms:
            self.last_stamp_ms = m.time_boot_ms
            self.log.stamps_ms.append(m.time_boot_ms)
            new = True
        if mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT and m.get_srcSystem() == 1:
            self.custom_mode = m.custom_mode
            self.log.modes.append(m.custom_mode)
        elif mid == mavlink2.MAVLINK_MSG_ID_COMMAND_ACK:
            self._acks[m.command] = m.result
            self.log.acks.append((m.command, m.result))
        return new

    def setpoint(self) -> tuple[tuple[float, ...], float]:
        """PD hover controller -> (q, throttle)."""
        acc = 2.0 * (self.hold - self.pos) - 2.2 * self.vel
        force = acc + np.array([0.1, 0.1, 0.2]) * self.vel
        force[2] -= self.g
        roll, pitch, thrust = tilt_from_specific_force(force, 0.0)
        roll = max(-0.35, min(0.35, roll))
        pitch = max(-0.35, min(0.35, pitch))
        throttle = min(1.0, self.hover_throttle * math.sqrt(max(thrust, 0.0) / self.g))
        return quat_from_euler(roll, pitch, 0.0), throttle

    def send_setpoint(self, stamp_ms: int, q=None, throttle: float | None = None) -> None:
        if q is None or throttle is None:
            q, throttle = self.setpoint()
        self.send(self.mav.set_attitude_target_encode(
            stamp_ms, 1, 1, 7, list(q), 0.0, 0.0, 0.0, float(throttle)))

    def command(self, command: int, *params: float, timeout_s: float = 0.5,
                retries: int = 3) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(command, None)
        for attempt in range(retries):
            self.send(self.mav.command_long_encode(1, 1, command, attempt, *p))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.poll(0.01)
                if command in self._acks:
                    return self._acks[command]
        return None

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                            mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4))

    def fly_lockstep(self, *, offboard_after_steps: int = 25, stop_after_ms: int | None = None,
                     max_wall_s: float = 60.0, idle_timeout_s: float = 2.0,
                     until=None, pause_at_ms: int | None = None,
                     pause_s: float = 0.0, command_first: bool = True) -> None:
        """Answer each new stamp; engage OFFBOARD after some steps; stop at ``stop_after_ms``."""
        steps = 0
        offboard = False
        answered_ms = -1
        t_end = time.monotonic() + max_wall_s
        last_new = time.monotonic()
        while time.monotonic() < t_end and not (until is not None and until()):
            if self.last_stamp_ms <= answered_ms and not self.poll(0.02):
                if time.monotonic() - last_new > idle_timeout_s:
                    return  # the simulator has finished
                continue
            last_new = time.monotonic()
            answered_ms = self.last_stamp_ms
            if stop_after_ms is not None and self.last_stamp_ms >= stop_after_ms:
                continue
            if pause_at_ms is not None and self.last_stamp_ms >= pause_at_ms:
                pause_at_ms = None
                time.sleep(pause_s)  # a stalled companion
                self.poll(0.0)
                answered_ms = self.last_stamp_ms
            engage = not offboard and steps >= offboard_after_steps
            if engage and command_first:
                # Sent while the simulator waits for this step's setpoint: handled at t_k.
                offboard = self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0) == 0
            self.send_setpoint(self.last_stamp_ms)
            if engage and not command_first:
                # Sent after the answer: the simulator handles it on the next step.
                offboard = self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0) == 0
            steps += 1
            if steps % 20 == 0:
                self.heartbeat()


def fly_in_process(scenario: str = "projectile", *, seed: int = 0,
                   client_kwargs: dict | None = None, faults=None, params=None,
                   trace: bool = False, **config_kwargs) -> tuple[dict, ScriptedClient]:
    """Lockstep run with the server in a thread of this process and the scripted client.

    The client paces on ATTITUDE when the vehicle gives the position its own rate.
    Returns the server's summary and the client (with its log).
    """
    import threading

    from sim_bridge.link import FaultConfig
    from sim_bridge.scenario import load_scenario
    from sim_bridge.server import ServerConfig, SimServer
    from sim_bridge.vehicle import VehicleParams

    params = params or VehicleParams.from_toml()
    client = ScriptedClient(
        pace_msg_id=mavlink2.MAVLINK_MSG_ID_ATTITUDE if params.local_position_rate_hz > 0
        else mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    client.keep_trace = trace
    faults = faults or FaultConfig()
    cfg = ServerConfig(bind=("127.0.0.1", 0), target=("127.0.0.1", client.port),
                       lockstep=True, seed=seed, out_faults=faults, in_faults=faults,
                       **config_kwargs)
    server = SimServer(load_scenario(scenario), params, cfg)
    out: dict = {}
    thread = threading.Thread(target=lambda: out.update(server.run()), daemon=True)
    thread.start()
    try:
        client.fly_lockstep(**(client_kwargs or {}), until=lambda: not thread.is_alive())
        thread.join(timeout=60)
        client.poll(0.05)  # what the simulator sent last
    finally:
        server.stop()
        thread.join(timeout=5)
        server.close()
        client.close()
    return out, client
