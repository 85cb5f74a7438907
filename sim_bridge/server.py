"""MAVLink server around the simulation: real-time and lockstep loops."""

from __future__ import annotations

import heapq
import logging
import math
import select
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.autopilot import MAV_RESULT_UNSUPPORTED
from sim_bridge.commands import (
    ATTITUDE_TARGET_STREAM,
    MOCAP,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_ATTITUDE_TARGET,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_SYS_STATUS,
    OBSTACLE_HEARTBEAT,
    VEHICLE_STREAMS,
    StreamSchedule,
    handle_command,
)
from sim_bridge.core import SimCore
from sim_bridge.link import (
    Address,
    FaultConfig,
    InboundFaults,
    LinkStats,
    MavlinkDecoder,
    OutboundQueue,
    make_socket,
    send_datagram,
)
from sim_bridge.scenario import Scenario
from sim_bridge.signing import Signer
from sim_bridge.telemetry import AutopilotEncoder, ObstacleEncoder
from sim_bridge.vehicle import VehicleParams

logger = logging.getLogger(__name__)

MAX_PEERS = 8


@dataclass(frozen=True)
class ServerConfig:
    """Transport, timing and fault settings of one run."""

    bind: Address = ("0.0.0.0", 14580)
    target: Address = ("127.0.0.1", 14540)
    tracks_target: Address | None = None
    lockstep: bool = False
    seed: int = 0
    duration_s: float | None = None
    control_period_s: float = 0.05
    telemetry_rate_hz: float = 50.0
    lockstep_timeout_s: float = 5.0
    repeat_period_s: float = 0.2
    telemetry_cut_s: float | None = None
    max_wall_s: float = 300.0
    out_faults: FaultConfig = field(default_factory=FaultConfig)
    in_faults: FaultConfig = field(default_factory=FaultConfig)
    # MAVLink 2 signing: every frame out is signed, unsigned or badly signed frames in refused
    signing_secret: bytes | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_wall_s) and self.max_wall_s >= 0):
            raise ValueError(f"max_wall_s must be >= 0 (0: no limit), got {self.max_wall_s!r}")
        for name in ("control_period_s", "telemetry_rate_hz", "lockstep_timeout_s",
                     "repeat_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s!r}")


class SimServer:
    """Speaks MAVLink like PX4 for one :class:`SimCore`."""

    def __init__(self, scenario: Scenario, params: VehicleParams, config: ServerConfig) -> None:
        self.config = config
        self.core = SimCore(scenario, params, config.seed)
        self.duration_s = config.duration_s or scenario.duration_s
        self.stats = LinkStats()
        self.sock = make_socket(config.bind)
        self.tracks_sock = make_socket(("0.0.0.0", 0)) if config.tracks_target else None
        self._socks = [self.sock] + ([self.tracks_sock] if self.tracks_sock else [])
        self.out = OutboundQueue(config.out_faults, config.seed, self.stats)
        self.in_faults = InboundFaults(config.in_faults, config.seed)
        self._reply_rng_queue = OutboundQueue(
            FaultConfig(loss=config.out_faults.loss), config.seed + 7919, self.stats)
        self.decoder = MavlinkDecoder(self.stats, config.signing_secret)
        self._signers = None if config.signing_secret is None else {
            id(self.sock): Signer(config.signing_secret, 0)}
        if self._signers is not None and self.tracks_sock is not None:
            self._signers[id(self.tracks_sock)] = Signer(config.signing_secret, 1)
        self.enc = AutopilotEncoder()
        self.obs_enc = [ObstacleEncoder(o.id) for o in scenario.obstacles]
        self.peers: list[Address] = [config.target]
        self._inbound: list[tuple[int, int, object, Address]] = []
        self._in_seq = 0
        dt_us = self.core.dt_us
        self.schedule = StreamSchedule(
            telemetry_rate_hz=config.telemetry_rate_hz, mocap_rate_hz=scenario.mocap_rate_hz,
            lockstep=config.lockstep, min_period_us=dt_us, vehicle_rates_hz={
                MSG_ATTITUDE_QUATERNION: params.attitude_rate_hz,
                MSG_ATTITUDE: params.attitude_rate_hz,
                MSG_LOCAL_POSITION_NED: params.local_position_rate_hz})
        self._answered = False
        self._setpoint_seen = False
        self._last_vehicle_frames: dict[int, bytes] = {}  # newest sent, per message id
        self._sample_t_us = -1
        self._sample: tuple = ()
        self._delivered_stamp_ms = -1
        self._awaited_stamp_ms = -1
        self.lockstep_timeouts = 0
        self.free_run_steps = 0
        self.stopped = False
        self.wall_start = time.monotonic()
        self.wall_s = 0.0
        if dt_us <= 0:
            raise ValueError("physics_rate_hz too high")
        logger.info("sim_bridge bound to %s:%d, target %s", *self.sock.getsockname(),
                    config.target)

    # ------------------------------------------------------------------ info
    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        for s in self._socks:
            s.close()

    def _telemetry_cut(self) -> bool:
        cut = self.config.telemetry_cut_s
        st = self.core.scenario_time_s
        return cut is not None and st is not None and st >= cut

    # ---------------------------------------------------------------- output
    def _enqueue(self, data: bytes, *, tracks: bool = False) -> None:
        if tracks and self.tracks_sock is not None:
            assert self.config.tracks_target is not None
            self.out.push(self.core.t_us, self.tracks_sock, data, (self.config.tracks_target,))
        else:
            self.out.push(self.core.t_us, self.sock, data, tuple(self.peers))

    def _flush(self) -> None:
        handshake = self.schedule.handshake_msg_id
        frames = self._last_vehicle_frames
        for sock, data, addrs in self.out.pop_due(self.core.t_us):
            self._send(sock, data, addrs)
            if sock is not self.sock or len(data) < 10 or data[5] != 1 or data[8] or data[9]:
                continue
            mid = data[7]
            if mid == handshake:  # time_boot_ms is the first payload field
                stamp = int.from_bytes(data[10:14], "little")
                self._delivered_stamp_ms = max(self._delivered_stamp_ms, stamp)
            if mid in VEHICLE_STREAMS:
                frames.pop(mid, None)
                frames[mid] = data  # keeps the order they went out in

    def _send(self, sock, data: bytes, addrs) -> None:
        """One frame out, signed when the link has a key."""
        if self._signers is not None:
            data = self._signers[id(sock)].sign(data)
        send_datagram(sock, data, addrs, self.stats)

    def _reply(self, data: bytes, addr: Address) -> None:
        """Command answers: sent at once (lockstep) or after the link delay (real time)."""
        if self.config.lockstep:
            if self.config.out_faults.loss > 0.0:
                self._reply_rng_queue.push(0, self.sock, data, (addr,))
                for sock, d, addrs in self._reply_rng_queue.pop_due(0):
                    self._send(sock, d, addrs)
            else:
                self._send(self.sock, data, (addr,))
        else:
            self.out.push(self.core.t_us, self.sock, data, (addr,))

    def _emit_vehicle(self, msg_ids) -> None:
        """The vehicle messages ``msg_ids`` (sent in VEHICLE_STREAMS order), one sample."""
        if self._telemetry_cut():
            self._last_vehicle_frames.clear()
            return
        core = self.core
        if self._sample_t_us != core.t_us:  # one measurement per instant, shared
            self._sample = core.measured_vehicle()
            self._sample_t_us = core.t_us
        pos, vel, rpy, rates = self._sample
        t_ms = core.time_boot_ms
        for mid in VEHICLE_STREAMS:
            if mid not in msg_ids:
                continue
            if mid == MSG_ATTITUDE_QUATERNION:
                self._enqueue(self.enc.attitude_quaternion(t_ms, rpy, rates))
            elif mid == MSG_ATTITUDE:
                self._enqueue(self.enc.attitude(t_ms, rpy, rates))
            elif mid == MSG_LOCAL_POSITION_NED:
                self._enqueue(self.enc.local_position(t_ms, pos, vel))
            elif mid == MSG_ATTITUDE_TARGET:
                self._enqueue(self.enc.attitude_target(t_ms, core.autopilot))

    def _emit_periodic(self, *, step_end: bool = False) -> None:
        vehicle = []
        for key in self.schedule.due(self.core.t_us):
            if key in VEHICLE_STREAMS:
                vehicle.append(key)
            else:
                self._emit_stream(key, step_end=step_end)
        if vehicle:
            self._emit_vehicle(vehicle)

    def _emit_stream(self, key: object, *, step_end: bool = False) -> None:
        core = self.core
        ap = core.autopilot
        if key == MSG_HEARTBEAT:
            self._enqueue(self.enc.heartbeat(ap))
        elif key == MSG_SYS_STATUS:
            self._enqueue(self.enc.sys_status(0))
        elif key == MSG_EXTENDED_SYS_STATE:
            self._enqueue(self.enc.extended_sys_state(ap, core.state))
        elif key == MSG_HOME_POSITION:
            self._enqueue(self.enc.home_position())
        elif key == MSG_GLOBAL_POSITION_INT:
            if not self._telemetry_cut():
                s = core.state
                self._enqueue(self.enc.global_position(core.time_boot_ms, s.pos_ned_m,
                                                       s.vel_ned_m_s, s.yaw_rad))
        elif key == ATTITUDE_TARGET_STREAM:
            # at a step end the step's own ATTITUDE_TARGET follows the state: it must stay
            # the step's last message (the handshake)
            if not self._telemetry_cut() and not step_end:
                self._enqueue(self.enc.attitude_target(core.time_boot_ms, ap))
        elif key == OBSTACLE_HEARTBEAT:
            for enc in self.obs_enc:
                self._enqueue(enc.heartbeat(), tracks=True)
        elif key == MOCAP:
            if self._telemetry_cut():
                return
            t_ms = core.time_boot_ms
            for i, enc in enumerate(self.obs_enc):
                sample = core.tracked_obstacle(i)
                if sample is not None:
                    self._enqueue(enc.local_position(t_ms, sample), tracks=True)

    def _substep(self, *, step_end: bool = False) -> None:
        self.core.substep()
        self._emit_periodic(step_end=step_end)

    # ----------------------------------------------------------------- input
    def _receive(self, *, until_answer: bool = False) -> None:
        """Read what is waiting. ``until_answer`` stops right after the step's answer, so
        whatever the peer sent after it is handled on the next step, not by chance now."""
        for sock in self._socks:
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:  # ICMP port unreachable surfaces here on Linux
                    logger.debug("recv error: %s", exc)
                    break
                for msg in self.decoder.decode(data):
                    self._accept(msg, addr)
                if until_answer and self._answered:
                    return

    def _accept(self, msg, addr: Address) -> None:
        if addr not in self.peers and len(self.peers) < MAX_PEERS:
            self.peers.append(addr)
            logger.info("new peer %s (sys %d comp %d)", addr, msg.get_srcSystem(),
                        msg.get_srcComponent())
        is_setpoint = (msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
                       and msg.target_system in (0, 1))
        if is_setpoint:
            self._setpoint_seen = True
        is_answer = is_setpoint and msg.time_boot_ms >= self._awaited_stamp_ms
        delay = self.in_faults.delay_us(msg)
        if delay and self.config.lockstep \
                and msg.get_msgId() != mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            delay = 0  # lockstep answers commands at once; delay only shifts setpoints
        if is_answer:
            self._answered = True
        if delay is None:
            self.stats.in_dropped += 1
            return
        if delay == 0:
            self._handle(msg, addr)
        else:
            self._in_seq += 1
            heapq.heappush(self._inbound, (self.core.t_us + delay, self._in_seq, msg, addr))

    def _process_inbound_due(self) -> None:
        while self._inbound and self._inbound[0][0] <= self.core.t_us:
            _, _, msg, addr = heapq.heappop(self._inbound)
            self._handle(msg, addr)

    def _handle(self, msg, addr: Address) -> None:
        mid = msg.get_msgId()
        core = self.core
        ap = core.autopilot
        if mid == mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if msg.target_system not in (0, 1):
                self.stats.reject("setpoint_wrong_target")
                return
            ap.handle_setpoint(core.t_s, msg.type_mask, msg.q,
                               (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                               msg.thrust)
        elif mid == mavlink2.MAVLINK_MSG_ID_COMMAND_LONG:
            if msg.target_system not in (0, 1):
                return
            result, extra = handle_command(msg, core, self.enc, self.schedule)
            logger.debug("COMMAND_LONG %d (%s) from %s -> result %d", msg.command,
                         [msg.param1, msg.param2, msg.param3], addr, result)
            self._reply(self.enc.command_ack(msg.command, result, msg.get_srcSystem(),
                                             msg.get_srcComponent()), addr)
            for data in extra:
                self._reply(data, addr)
        elif mid == mavlink2.MAVLINK_MSG_ID_COMMAND_INT:
            if msg.target_system in (0, 1):
                self._reply(self.enc.command_ack(msg.command, MAV_RESULT_UNSUPPORTED,
                                                 msg.get_srcSystem(), msg.get_srcComponent()),
                            addr)
        elif mid == mavlink2.MAVLINK_MSG_ID_TIMESYNC and msg.tc1 == 0:
            self._reply(self.enc.timesync(core.t_us * 1000 + 1, msg.ts1), addr)

    # ------------------------------------------------------------------ loops
    def _wall_exceeded(self) -> bool:
        limit = self.config.max_wall_s
        return limit > 0 and time.monotonic() - self.wall_start > limit

    def stop(self) -> None:
        self.stopped = True

    def run(self) -> dict:
        """Run until ``duration_s`` after OFFBOARD engagement (or the wall limit)."""
        self.wall_start = time.monotonic()
        try:
            if self.config.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.wall_s = time.monotonic() - self.wall_start
        self._announce_power_off()
        return self.summary()

    def _announce_power_off(self) -> None:
        """A HEARTBEAT with MAV_STATE_POWEROFF: the run is over, so a companion waiting for
        the next step stops now rather than when its state goes stale."""
        try:
            self._send(self.sock, self.enc.heartbeat(self.core.autopilot, powering_off=True),
                       tuple(self.peers))
        except OSError as exc:  # a peer gone already: nothing to tell
            logger.debug("power-off heartbeat not sent: %s", exc)

    def _run_realtime(self) -> None:
        core = self.core
        wall0 = time.monotonic()
        sim0_us = core.t_us
        dt_us = core.dt_us
        while not self.stopped and not core.done(self.duration_s) and not self._wall_exceeded():
            target_us = sim0_us + (time.monotonic() - wall0) * 1e6
            behind = 0
            while core.t_us + dt_us <= target_us and behind < 50:
                self._process_inbound_due()
                self._substep()
                self._flush()
                behind += 1
            if core.t_us + dt_us <= target_us - 200_000:
                logger.warning("real-time loop fell behind; resynchronising the clock")
                wall0, sim0_us = time.monotonic(), core.t_us
            timeout = wall0 + (core.t_us + dt_us - sim0_us) * 1e-6 - time.monotonic()
            select.select(self._socks, [], [], max(0.0, timeout))
            self._receive()
            self._process_inbound_due()

    def _repeat_last(self) -> None:
        """Re-send the heartbeat and the newest vehicle telemetry (no faults applied)."""
        self._send(self.sock, self.enc.heartbeat(self.core.autopilot), tuple(self.peers))
        for data in list(self._last_vehicle_frames.values()):
            self._send(self.sock, data, tuple(self.peers))

    def _wait_answer(self, wait_s: float, *, repeat: bool, any_setpoint: bool = False) -> bool:
        """Wait for the step's answer (or, with ``any_setpoint``, any setpoint at all)."""
        now = time.monotonic()
        deadline = now + wait_s
        next_repeat = now + self.config.repeat_period_s
        while not (self._answered or (any_setpoint and self._setpoint_seen)) \
                and not self.stopped:
            now = time.monotonic()
            if now >= deadline:
                return False
            if repeat and now >= next_repeat:
                self._repeat_last()
                next_repeat = now + self.config.repeat_period_s
            wake = min(deadline, next_repeat) if repeat else deadline
            readable, _, _ = select.select(self._socks, [], [], max(0.0, wake - now))
            if readable:
                self._receive(until_answer=True)
        return self._answered or (any_setpoint and self._setpoint_seen)

    def _run_lockstep(self) -> None:
        core = self.core
        cfg = self.config
        n_sub = max(1, round(cfg.control_period_s * 1e6 / core.dt_us))
        step_wall = n_sub * core.dt_us * 1e-6
        self._emit_periodic()
        self._emit_vehicle(self.schedule.per_step())
        self._flush()
        free_run = False
        last_step_wall = time.monotonic()
        while not self.stopped and not core.done(self.duration_s) and not self._wall_exceeded():
            new_state = self._delivered_stamp_ms > self._awaited_stamp_ms
            if new_state:
                self._awaited_stamp_ms = self._delivered_stamp_ms
                self._answered = False
                self._setpoint_seen = False
                self._receive(until_answer=True)  # an answer already queued counts
                if free_run:
                    # Paced at real time; any setpoint shows the peer is back: lockstep again.
                    if self._wait_answer(max(0.0, step_wall - (time.monotonic()
                                                               - last_step_wall)),
                                         repeat=False, any_setpoint=True):
                        free_run = False
                        logger.info("lockstep: commands are back at t=%.3f", core.t_s)
                    else:
                        self.free_run_steps += 1
                elif not self._wait_answer(cfg.lockstep_timeout_s, repeat=True):
                    self.lockstep_timeouts += 1
                    free_run = True
                    logger.warning("lockstep: no command for %.1f s at t=%.3f; free-running",
                                   cfg.lockstep_timeout_s, core.t_s)
            elif self._telemetry_cut():
                self._receive()
                remaining = step_wall - (time.monotonic() - last_step_wall)
                if remaining > 0:
                    select.select(self._socks, [], [], remaining)
                self._receive()
            else:
                self._receive()
            last_step_wall = time.monotonic()
            self._process_inbound_due()
            for i in range(n_sub):
                self._substep(step_end=i == n_sub - 1)
                self._process_inbound_due()
            self._emit_vehicle(self.schedule.per_step())
            self._flush()

    # ---------------------------------------------------------------- summary
    def summary(self) -> dict:
        core = self.core
        ap = core.autopilot
        obstacles = core.obstacle_records()
        st = core.scenario_time_s
        return {
            "scenario": core.scenario.name,
            "seed": self.config.seed,
            "duration_s": round(min(st, self.duration_s), 3) if st is not None else 0.0,
            "lockstep": self.config.lockstep,
            "collisions": sum(o["collisions"] for o in obstacles),
            "radius_violations": sum(o["radius_violations"] for o in obstacles),
            "obstacles": obstacles,
            "frames": {
                "received": self.stats.received,
                "rejected": self.stats.rejected,
                "setpoints_applied": ap.setpoints_applied,
                "setpoints_rejected": ap.setpoints_rejected,
                "rejected_reasons": dict(self.stats.rejected_reasons),
                "setpoint_reject_reasons": dict(ap.reject_reasons),
            },
            "final_mode": ap.mode_name,
            "armed": ap.armed,
            "landed": ap.landed(core.state),
            "offboard_engaged": ap.offboard_engaged_s is not None,
            "offboard_time_s": round(ap.offboard_time_s, 3),
            "sim_time_s": round(core.t_s, 3),
            "wall_time_s": round(self.wall_s, 3),
            "final_pos_ned_m": [round(float(v), 4) for v in core.state.pos_ned_m],
            "link": {"out_sent": self.stats.out_sent, "out_dropped": self.stats.out_dropped,
                     "in_dropped": self.stats.in_dropped},
            "lockstep_timeouts": self.lockstep_timeouts,
            "free_run_steps": self.free_run_steps,
            "events": [f"{t:.3f} {e}" for t, e in ap.events],
        }
