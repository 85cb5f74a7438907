"""PX4 autopilot client: typed decoding, setpoint and command encoding, heartbeats."""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from . import frames
from .commands import AutopilotCommands, CommandChannel
from .link import MavlinkLink
from .plausible import (
    MAX_ABS_POSITION_M,
    MAX_ABS_SPEED_M_S,
    MAX_ACCEL_M_S2,
    MAX_STAMP_LEAP_S,
    REBOOT_STEP_BACK_MS,
    state_jump,
)
from .px4 import (
    px4_mode_name,
)
from .ratelimit import RateLimitedLog
from .rates import MessageRates
from .records import (
    CLIENT_RECORD_FIELDS,
    AttitudeTargetEcho,
    ClientStats,
    ObstacleMeasurement,
    TransportStats,
    VehicleState,
)
from .setpoint import TYPE_MASK_ATTITUDE_THRUST, checked_setpoint
from .signing import SigningKey
from .tracks import MAX_SAMPLE_RATE_HZ, OBSTACLE_COMPONENT, ObstacleIntake

logger = logging.getLogger(__name__)

COMPANION_COMPONENT = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
ECHO_QUEUE_LEN = 256  # ATTITUDE_TARGETs kept between two drains (2.7 s at PX4's 94 Hz)


class AutopilotClient(AutopilotCommands):
    """Talks to one PX4 autopilot over ``link``; obstacle tracks on it or on ``tracks_link``.

    The client takes ownership of the links: ``close()`` closes them. ``system_id`` is the
    autopilot's (None: learned from its first heartbeat); the companion's own frames carry
    the same system id and component 191. Tracks from ``tracks_link`` use the vehicle's
    clock unless ``tracks_clock="foreign"``, where each obstacle system gets an offset
    (smallest receipt time on the vehicle clock minus stamp).
    """

    def __init__(
        self,
        link: MavlinkLink,
        system_id: int | None = None,
        obstacle_sysids: Iterable[int] = range(100, 200),
        *,
        tracks_link: MavlinkLink | None = None,
        tracks_clock: str = "vehicle",
        heartbeat_period_s: float = 1.0,
        obstacle_queue_len: int = 10000,
        obstacle_component: int = OBSTACLE_COMPONENT,
        max_accel_m_s2: float = MAX_ACCEL_M_S2,
        obstacle_max_rate_hz: float = MAX_SAMPLE_RATE_HZ,
    ) -> None:
        if system_id is not None and (not isinstance(system_id, int) or not 1 <= system_id <= 255):
            raise ValueError(f"system_id: expected 1..255 or None, got {system_id!r}")
        if tracks_clock not in ("vehicle", "foreign"):
            raise ValueError(f"tracks_clock: 'vehicle' or 'foreign', got {tracks_clock!r}")
        if not heartbeat_period_s > 0:
            raise ValueError(f"heartbeat_period_s: must be > 0, got {heartbeat_period_s}")
        if not isinstance(obstacle_queue_len, int) or obstacle_queue_len < 1:
            raise ValueError(f"obstacle_queue_len: must be an integer >= 1, "
                             f"got {obstacle_queue_len!r}")
        obstacle_ids = frozenset(obstacle_sysids)
        if not all(isinstance(i, int) and 1 <= i <= 255 for i in obstacle_ids):
            raise ValueError(f"obstacle_sysids: system ids must be integers 1..255, "
                             f"got {sorted(obstacle_ids, key=str)}")
        if isinstance(max_accel_m_s2, bool) or not isinstance(max_accel_m_s2, int | float) \
                or not 0.0 < max_accel_m_s2 < math.inf:
            raise ValueError(f"max_accel_m_s2: must be a positive number, got {max_accel_m_s2!r}")
        self._max_accel_m_s2 = float(max_accel_m_s2)
        self._link = link
        self._tracks_link = tracks_link
        self._obstacle_sysids = obstacle_ids
        self._tracks_clock = tracks_clock
        self._heartbeat_period_s = heartbeat_period_s

        if system_id is None:
            system_id = link.autopilot_system
        if system_id is not None and system_id in obstacle_ids:
            raise ValueError(f"system_id: {system_id} is also in obstacle_sysids")
        self._cond = threading.Condition()
        self._interrupts = 0  # interrupt() calls: each ends the waits running then
        self._powering_off = False  # the autopilot's heartbeat said MAV_STATE_POWEROFF
        self._system_id = system_id
        self._mode = "UNKNOWN"
        self._armed = False
        self._landed = False
        self._thrust_target: float | None = None
        self._target_ms: int | None = None  # stamp of the newest ATTITUDE_TARGET
        self._echoes: deque[AttitudeTargetEcho] = deque(maxlen=ECHO_QUEUE_LEN)
        self._heartbeat_monotonic_s: float | None = None
        self._att: tuple[float, float, float] | None = None
        self._att_ms: int | None = None
        self._rates = MessageRates()
        self._warn = RateLimitedLog(logger)
        self._have_att_quat = False
        self._state: VehicleState | None = None
        self._counts = {k: 0 for k in ClientStats.__dataclass_fields__
                        if k not in CLIENT_RECORD_FIELDS}
        self._intake = ObstacleIntake(queue_len=obstacle_queue_len,
                                      component=obstacle_component,
                                      tracks_clock=tracks_clock, counts=self._counts,
                                      max_rate_hz=obstacle_max_rate_hz)
        self._state_listeners: list[Callable[[VehicleState], None]] = []
        self._commands = CommandChannel(link.send, self._target_system, self._cond,
                                        self._counts)

        if system_id is not None:
            link.expect_autopilot(system_id)
            link.set_source(system_id, COMPANION_COMPONENT)
        link.add_listener(self._on_autopilot_link)
        if tracks_link is not None:
            tracks_link.add_listener(self._on_tracks_link)

        self._stop = threading.Event()
        self._hb_wake = threading.Event()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="mavlink-heartbeat",
                                           daemon=True)
        self._hb_thread.start()

    @classmethod
    def connect(cls, url: str, tracks_url: str | None = None, *,
                signing: SigningKey | None = None, **kwargs: Any) -> AutopilotClient:
        """Open the link(s) from URLs and build a client that owns them; ``signing`` signs
        both links (the tracks link on link id 1)."""
        link = MavlinkLink(url, name="autopilot", signing=signing)
        tracks = None
        try:
            tracks_signing = None if signing is None else dataclasses.replace(
                signing, link_id=1, timestamp_path=None if signing.timestamp_path is None
                else signing.timestamp_path.with_name(signing.timestamp_path.name + ".tracks"))
            tracks = MavlinkLink(tracks_url, name="tracks",
                                 signing=tracks_signing) if tracks_url else None
            return cls(link, tracks_link=tracks, **kwargs)
        except Exception:
            link.close()
            if tracks is not None:
                tracks.close()
            raise

    # -------------------------------------------------------------- telemetry
    @property
    def link(self) -> MavlinkLink:
        return self._link

    @property
    def system_id(self) -> int | None:
        with self._cond:
            return self._system_id

    @property
    def mode(self) -> str:
        with self._cond:
            return self._mode

    @property
    def armed(self) -> bool:
        with self._cond:
            return self._armed

    @property
    def last_heartbeat_monotonic_s(self) -> float | None:
        with self._cond:
            return self._heartbeat_monotonic_s

    @property
    def powering_off(self) -> bool:
        """The autopilot's last heartbeat said MAV_STATE_POWEROFF (it is shutting down;
        a simulator whose run ended says so too)."""
        with self._cond:
            return self._powering_off

    def wait_heartbeat(self, timeout_s: float) -> int | None:
        """Block until the autopilot's heartbeat was seen; its system id, or None on timeout."""
        with self._cond:
            self._wait(lambda: self._heartbeat_monotonic_s is not None, timeout_s)
            return self._system_id if self._heartbeat_monotonic_s is not None else None

    def latest_state(self) -> VehicleState | None:
        with self._cond:
            return self._state

    def wait_state_after(self, time_boot_ms: int, timeout_s: float, *,
                         newest: bool = False) -> VehicleState | None:
        """Block until a state stamped later than ``time_boot_ms`` exists (None on timeout).

        The stamp is the position's (LOCAL_POSITION_NED); with ``newest`` it is the newer of
        the position's and the attitude's (a state is refreshed by every attitude message).
        """
        with self._cond:
            reboots = self._counts["autopilot_reboots"]

        def newer() -> bool:
            st = self._state
            if st is None:
                return False
            if self._counts["autopilot_reboots"] != reboots:
                return True  # a new clock: the caller's stamp means nothing any more
            return (st.newest_ms if newest else st.time_boot_ms) > time_boot_ms

        with self._cond:
            self._wait(newer, timeout_s)
            return self._state if newer() else None

    @property
    def attitude_target_ms(self) -> int | None:
        """Stamp of the newest ATTITUDE_TARGET (None before one)."""
        with self._cond:
            return self._target_ms

    def wait_attitude_target(self, time_boot_ms: int, timeout_s: float) -> bool:
        """Block until an ATTITUDE_TARGET stamped at least ``time_boot_ms`` arrived. PX4 and
        the built-in simulator send it last in a step's telemetry, so in lockstep it marks
        that the step's state is complete."""
        def arrived() -> bool:
            return self._target_ms is not None and self._target_ms >= time_boot_ms

        with self._cond:
            self._wait(arrived, timeout_s)
            return arrived()

    def interrupt(self) -> None:
        """End every wait running now (each returns what it has, as on its timeout): the
        caller knows that nothing more will come, e.g. a simulator that exited."""
        with self._cond:
            self._interrupt_waits()

    def _interrupt_waits(self) -> None:
        """interrupt() with the condition held."""
        self._interrupts += 1
        self._cond.notify_all()

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> None:
        """``wait_for`` on the condition (held by the caller), ended early by interrupt()."""
        start = self._interrupts
        self._cond.wait_for(lambda: predicate() or self._interrupts != start, timeout_s)

    def add_state_listener(self, callback: Callable[[VehicleState], None]) -> None:
        """Call ``callback(state)`` from the reader thread for every new VehicleState."""
        with self._cond:
            self._state_listeners.append(callback)

    def drain_attitude_targets(self) -> list[AttitudeTargetEcho]:
        """The ATTITUDE_TARGETs received since the last call, oldest first (the newest
        ECHO_QUEUE_LEN)."""
        with self._cond:
            out = list(self._echoes)
            self._echoes.clear()
            return out

    def drain_obstacles(self) -> list[ObstacleMeasurement]:
        """All obstacle measurements received since the last call, oldest first."""
        with self._cond:
            return self._intake.drain()

    def wait_obstacles(self, timeout_s: float) -> list[ObstacleMeasurement]:
        """Like drain_obstacles, but first waits up to ``timeout_s`` for one to arrive."""
        with self._cond:
            self._wait(self._intake.pending, timeout_s)
            return self._intake.drain()

    def stats(self) -> ClientStats:
        with self._cond:
            counts = dict(self._counts)
        tl = self._tracks_link

        def streamed(link: MavlinkLink | None) -> TransportStats | None:
            return link.transport_stats() if link is not None and link.url.stream else None

        return ClientStats(link=self._link.stats(), tracks_link=tl.stats() if tl else None,
                           transport=streamed(self._link), tracks_transport=streamed(tl),
                           **counts)

    # --------------------------------------------------------------- commands
    def send_attitude_target(self, time_boot_ms: int, q_wxyz: Any, thrust_norm: float) -> bool:
        """SET_ATTITUDE_TARGET (type_mask 7): q w-x-y-z FRD->NED (unit), thrust 0..1.

        Returns False when there is no autopilot address yet (counted). Bad values raise
        ValueError and nothing is sent.
        """
        stamp, q, thrust = checked_setpoint(time_boot_ms, q_wxyz, thrust_norm)
        target = self._target_system()
        msg = mavlink2.MAVLink_set_attitude_target_message(
            stamp, target, mavlink2.MAV_COMP_ID_AUTOPILOT1, TYPE_MASK_ATTITUDE_THRUST, q,
            0.0, 0.0, 0.0, thrust)
        sent = self._link.send(msg)
        self._count("setpoints_sent" if sent else "setpoints_unsent")
        return sent

    def close(self) -> None:
        """Stop the heartbeat thread and close the links. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._hb_wake.set()
        self._hb_thread.join()
        self._link.close()
        if self._tracks_link is not None:
            self._tracks_link.close()

    def __enter__(self) -> AutopilotClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------- private
    def _count(self, key: str, n: int = 1) -> None:
        with self._cond:
            self._counts[key] += n

    def _target_system(self) -> int:
        sysid = self.system_id
        return sysid if sysid is not None else 1

    def _heartbeat_loop(self) -> None:
        while not self._stop.is_set():
            sysid = self.system_id
            if sysid is not None:
                msg = mavlink2.MAVLink_heartbeat_message(
                    mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                    0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
                if self._link.send(msg):
                    self._count("heartbeats_sent")
            self._hb_wake.wait(self._heartbeat_period_s)
            self._hb_wake.clear()

    def _on_autopilot_link(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        sysid = msg.get_srcSystem()
        mtype = msg.get_type()
        if sysid in self._obstacle_sysids:
            if mtype == "LOCAL_POSITION_NED":
                self._on_obstacle(msg, from_tracks_link=False)
            return
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        with self._cond:
            own = sysid == self._system_id
        if not own or msg.get_srcComponent() != mavlink2.MAV_COMP_ID_AUTOPILOT1:
            if mtype in ("LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION"):
                self._count("ignored_messages")
            return
        if mtype == "LOCAL_POSITION_NED":
            self._on_local_position(msg)
        elif mtype == "ATTITUDE_QUATERNION":
            self._on_attitude_quaternion(msg)
        elif mtype == "ATTITUDE":
            self._on_attitude(msg)
        elif mtype == "ATTITUDE_TARGET":
            thrust = float(msg.thrust)
            thrust_ok = math.isfinite(thrust) and 0.0 <= thrust <= 1.0
            with self._cond:
                if thrust_ok:
                    self._thrust_target = thrust
                else:
                    self._counts["ignored_messages"] += 1
                if self._attitude_stamp_ok(int(msg.time_boot_ms)):
                    self._target_ms = int(msg.time_boot_ms)
                    self._note_rate("ATTITUDE_TARGET", self._target_ms)
                    q = tuple(float(c) for c in msg.q)
                    if thrust_ok and all(math.isfinite(c) for c in q):
                        self._echoes.append(AttitudeTargetEcho(self._target_ms, q, thrust))
                    self._cond.notify_all()
        elif mtype == "EXTENDED_SYS_STATE":
            with self._cond:
                self._landed = msg.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif mtype == "COMMAND_ACK":
            if not self._ack_is_ours(msg):
                self._count("acks_foreign")
                return
            with self._cond:
                self._counts["acks_rx"] += 1
                self._commands.on_ack(msg.command, msg.result)

    def _ack_is_ours(self, msg: mavlink2.MAVLink_message) -> bool:
        """ACKs addressed to our system and component, or broadcast (0; MAVLink 1 ACKs)."""
        ts = getattr(msg, "target_system", 0) or 0
        tc = getattr(msg, "target_component", 0) or 0
        with self._cond:
            own = self._system_id
        return ts in (0, own) and tc in (0, COMPANION_COMPONENT)

    def _on_tracks_link(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if msg.get_srcSystem() in self._obstacle_sysids and msg.get_type() == "LOCAL_POSITION_NED":
            self._on_obstacle(msg, from_tracks_link=True)

    def _on_heartbeat(self, msg: mavlink2.MAVLink_message) -> None:
        if msg.get_srcComponent() != mavlink2.MAV_COMP_ID_AUTOPILOT1:
            return
        sysid = msg.get_srcSystem()
        learned = False
        with self._cond:
            if self._system_id is None:
                if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                    return
                self._system_id = sysid
                learned = True
            if sysid != self._system_id:
                return
            self._counts["heartbeats_rx"] += 1
            mode = px4_mode_name(msg.base_mode, msg.custom_mode)
            armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            if mode != self._mode or armed != self._armed:
                logger.info("autopilot %d: mode %s, %s", sysid, mode,
                            "armed" if armed else "disarmed")
            self._mode, self._armed = mode, armed
            self._heartbeat_monotonic_s = time.monotonic()
            off = msg.system_status == mavlink2.MAV_STATE_POWEROFF
            if off and not self._powering_off:
                logger.info("autopilot %d: powering off", sysid)
                self._interrupt_waits()  # nothing more will come: the waits end now
            self._powering_off = off
            self._cond.notify_all()
        if learned:
            self._link.set_source(sysid, COMPANION_COMPONENT)
            self._hb_wake.set()  # introduce ourselves now, not a period later

    def _on_attitude_quaternion(self, msg: mavlink2.MAVLink_message) -> None:
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        try:
            euler = frames.planner_euler_from_quat_px4(q)
        except ValueError:
            self._count("ignored_messages")
            return
        with self._cond:
            if not self._attitude_stamp_ok(int(msg.time_boot_ms)):
                return
            self._have_att_quat = True
            self._att, self._att_ms = euler, int(msg.time_boot_ms)
            self._note_rate("ATTITUDE_QUATERNION", self._att_ms)
            self._refresh_attitude()

    def _on_attitude(self, msg: mavlink2.MAVLink_message) -> None:
        values = (msg.roll, msg.pitch, msg.yaw)
        if not all(math.isfinite(v) for v in values):
            self._count("ignored_messages")
            return
        with self._cond:
            if not self._attitude_stamp_ok(int(msg.time_boot_ms)):
                return
            self._note_rate("ATTITUDE", int(msg.time_boot_ms))
            if self._have_att_quat:
                return
            self._att = frames.px4_euler_to_planner(*values)
            self._att_ms = int(msg.time_boot_ms)
            self._refresh_attitude()

    def _note_rate(self, name: str, stamp_ms: int) -> None:
        """Count a state message for message_rates_hz (caller holds the lock)."""
        self._rates.note(name, stamp_ms)

    def message_rates_hz(self) -> dict[str, float]:
        """Rates of the state messages received, from their stamps (autopilot clock)."""
        with self._cond:
            return self._rates.rates_hz()

    def _attitude_stamp_ok(self, stamp_ms: int) -> bool:
        """False (counted) for an attitude stamped far ahead of the state (caller holds
        the lock): it would make every real message look old."""
        st = self._state
        if st is None:
            return True
        recv = st.newest_recv_monotonic_s or st.recv_monotonic_s
        if stamp_ms - st.newest_ms > 1000.0 * (time.monotonic() - recv + MAX_STAMP_LEAP_S):
            self._counts["implausible_states"] += 1
            return False
        return True

    @property
    def reboots(self) -> int:
        """How often the autopilot's clock went back (a reboot) since the client started."""
        with self._cond:
            return self._counts["autopilot_reboots"]

    def _refresh_attitude(self) -> None:
        """Newest attitude into the current state (caller holds the lock); wakes waiters."""
        st = self._state
        if st is None or self._att is None or self._att_ms is None:
            return
        roll, pitch, yaw = self._att
        self._state = dataclasses.replace(st, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
                                          attitude_time_boot_ms=self._att_ms,
                                          armed=self._armed, mode=self._mode,
                                          autopilot_thrust_norm=self._thrust_target,
                                          newest_recv_monotonic_s=time.monotonic())
        self._cond.notify_all()

    def _on_local_position(self, msg: mavlink2.MAVLink_message) -> None:
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            self._count("ignored_messages")
            return
        if np.max(np.abs(pos)) > MAX_ABS_POSITION_M or np.max(np.abs(vel)) > MAX_ABS_SPEED_M_S:
            self._count("implausible_states")
            self._warn.warning("absurd", "LOCAL_POSITION_NED refused: position %s m / "
                               "velocity %s m/s out of range", pos.tolist(), vel.tolist())
            return
        now = time.monotonic()
        stamp = int(msg.time_boot_ms)
        with self._cond:
            last = self._state
            if last is not None:
                elapsed_ms = 1000.0 * (now - last.recv_monotonic_s)
                if stamp - last.time_boot_ms > elapsed_ms + 1000.0 * MAX_STAMP_LEAP_S:
                    self._counts["implausible_states"] += 1
                    self._warn.warning("leap", "LOCAL_POSITION_NED refused: stamp %d ms "
                                       "leaps %.0f s ahead", stamp,
                                       (stamp - last.time_boot_ms) / 1000.0)
                    return
                if stamp < last.time_boot_ms - REBOOT_STEP_BACK_MS:
                    self._counts["autopilot_reboots"] += 1
                    self._rates.clear()
                    logger.warning("autopilot clock went back from %d to %d ms: reboot",
                                   last.time_boot_ms, stamp)
                else:
                    jump = state_jump(last, pos, vel, stamp, self._max_accel_m_s2)
                    if jump is not None:
                        self._counts["state_jumps"] += 1
                        self._warn.warning("jump", "LOCAL_POSITION_NED refused: %s", jump)
                        return
            roll, pitch, yaw = self._att if self._att is not None else (0.0, 0.0, 0.0)
            state = VehicleState(
                time_boot_ms=int(msg.time_boot_ms), pos_nwu_m=frames.ned_to_nwu(pos),
                vel_nwu_m_s=frames.ned_to_nwu(vel), roll_rad=roll, pitch_rad=pitch,
                yaw_rad=yaw, armed=self._armed, mode=self._mode, landed=self._landed,
                recv_monotonic_s=now, attitude_time_boot_ms=self._att_ms,
                newest_recv_monotonic_s=now,
                system_id=msg.get_srcSystem(), autopilot_thrust_norm=self._thrust_target)
            self._state = state
            self._note_rate("LOCAL_POSITION_NED", state.time_boot_ms)
            self._counts["states"] += 1
            listeners = tuple(self._state_listeners)
            self._cond.notify_all()
        for callback in listeners:
            try:
                callback(state)
            except Exception:
                logger.exception("state listener failed")

    def _on_obstacle(self, msg: mavlink2.MAVLink_message, *, from_tracks_link: bool) -> None:
        now = time.monotonic()
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        with self._cond:
            st = self._state
            vehicle_now_s = None if st is None else st.newest_ms / 1000.0 + (
                now - (st.newest_recv_monotonic_s or st.recv_monotonic_s))
            if self._intake.accept(msg.get_srcSystem(), msg.get_srcComponent(),
                                   msg.time_boot_ms / 1000.0, pos, now, vehicle_now_s,
                                   from_tracks_link=from_tracks_link):
                self._cond.notify_all()
