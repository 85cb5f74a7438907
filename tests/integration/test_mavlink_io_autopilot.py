"""AutopilotClient against a fake PX4 autopilot written with raw pymavlink, over loopback UDP."""

import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import (
    AutopilotClient,
    CommandDenied,
    CommandTimeout,
    MavlinkLink,
    frames,
)
from tests.helpers import wait_until

pytestmark = pytest.mark.timeout(30)

PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
PX4_AUTO_LAND = (4 << 16) | (6 << 24)
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class Endpoint:
    """A raw MAVLink 2 UDP endpoint with its own identity; records what it receives."""

    def __init__(self, target, system=1, component=1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.target = target
        self.mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received = []  # (monotonic, msg)
        self.ack_policy = {}  # command -> result, or None for silence
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.target)
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data):
        self.sock.sendto(data, self.target)

    def heartbeat(self, custom_mode=PX4_AUTO_LOITER, base_mode=ARMED,
                  autopilot=mavlink2.MAV_AUTOPILOT_PX4, mav_type=mavlink2.MAV_TYPE_QUADROTOR,
                  status=mavlink2.MAV_STATE_ACTIVE):
        self.send(mavlink2.MAVLink_heartbeat_message(mav_type, autopilot, base_mode,
                                                     custom_mode, status, 3))

    def local_position(self, t_ms, pos_ned, vel_ned=(0.0, 0.0, 0.0)):
        self.send(mavlink2.MAVLink_local_position_ned_message(t_ms, *pos_ned, *vel_ned))

    def attitude_quaternion(self, t_ms, q):
        self.send(mavlink2.MAVLink_attitude_quaternion_message(t_ms, *q, 0.0, 0.0, 0.0))

    def messages(self, mtype):
        with self.lock:
            return [(t, m) for t, m in self.received if m.get_type() == mtype]

    def wait_for(self, mtype, count=1, timeout_s=3.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msgs = self.messages(mtype)
            if len(msgs) >= count:
                return msgs
            time.sleep(0.01)
        raise AssertionError(f"no {count} x {mtype} within {timeout_s} s: {self.messages(mtype)}")

    def _run(self):
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            for msg in self.parser.parse_buffer(data) or []:
                with self.lock:
                    self.received.append((time.monotonic(), msg))
                if msg.get_type() == "COMMAND_LONG":
                    result = self.ack_policy.get(msg.command, mavlink2.MAV_RESULT_ACCEPTED)
                    for r in result if isinstance(result, list) else [result]:
                        if isinstance(r, float):  # a pause between answers, in seconds
                            time.sleep(r)
                        elif r is not None:
                            self.send(mavlink2.MAVLink_command_ack_message(msg.command, r))

    def close(self):
        self.stop.set()
        self.thread.join()
        self.sock.close()


@pytest.fixture
def rig():
    link = MavlinkLink("udpin:127.0.0.1:0", name="test")
    client = AutopilotClient(link)
    target = ("127.0.0.1", link.local_address[1])
    ap = Endpoint(target)
    ap.heartbeat()
    assert client.wait_heartbeat(2.0) == 1
    yield client, ap, target
    client.close()
    ap.close()


def test_state_decoding_in_planner_frame(rig):
    client, ap, _ = rig
    q = frames.quat_from_euler_zyx(0.1, -0.2, math.pi / 2)  # PX4 euler: nose down, facing east
    ap.attitude_quaternion(990, q)
    ap.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR))
    ap.local_position(1000, (1.0, 2.0, -3.0), (0.5, -0.25, 0.1))
    state = client.wait_state_after(0, 2.0)
    assert state is not None and state.time_boot_ms == 1000
    np.testing.assert_allclose(state.pos_nwu_m, [1.0, -2.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(state.vel_nwu_m_s, [0.5, 0.25, -0.1], atol=1e-6)
    assert state.roll_rad == pytest.approx(0.1, abs=1e-6)
    assert state.pitch_rad == pytest.approx(0.2, abs=1e-6)
    assert state.yaw_rad == pytest.approx(-math.pi / 2, abs=1e-6)
    assert state.attitude_time_boot_ms == 990
    assert state.armed and state.mode == "AUTO.LOITER" and not state.landed
    assert state.recv_monotonic_s <= time.monotonic()
    with pytest.raises(ValueError):
        state.pos_nwu_m[0] = 5.0  # records are frozen, arrays too


def test_attitude_quaternion_preferred_over_attitude(rig):
    client, ap, _ = rig
    ap.send(mavlink2.MAVLink_attitude_message(10, 0.3, 0.0, 0.0, 0, 0, 0))
    ap.local_position(20, (0, 0, -1))
    s = client.wait_state_after(0, 2.0)
    assert s.roll_rad == pytest.approx(0.3, abs=1e-6)
    ap.attitude_quaternion(30, frames.quat_from_euler_zyx(-0.1, 0.0, 0.0))
    ap.send(mavlink2.MAVLink_attitude_message(40, 0.3, 0.0, 0.0, 0, 0, 0))
    ap.local_position(50, (0, 0, -1))
    s = client.wait_state_after(20, 2.0)
    assert s.roll_rad == pytest.approx(-0.1, abs=1e-6) and s.attitude_time_boot_ms == 30


@pytest.mark.parametrize(
    ("custom_mode", "base_mode", "mode", "armed"),
    [
        (PX4_OFFBOARD, ARMED, "OFFBOARD", True),
        (PX4_AUTO_LAND, ARMED, "AUTO.LAND", True),
        (PX4_POSCTL, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, "POSCTL", False),
        ((4 << 16) | (2 << 24), ARMED, "AUTO.TAKEOFF", True),
        (1 << 16, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, "MANUAL", False),
        (2 << 16, ARMED, "ALTCTL", True),
        (PX4_OFFBOARD, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, "UNKNOWN", True),
    ],
)
def test_modes_armed_and_landed(rig, custom_mode, base_mode, mode, armed):
    client, ap, _ = rig
    ap.heartbeat(custom_mode=custom_mode, base_mode=base_mode)
    ap.send(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_ON_GROUND))
    assert wait_until(lambda: client.mode == mode and client.armed == armed)
    ap.local_position(100, (0, 0, 0))
    s = client.wait_state_after(0, 2.0)
    assert (s.mode, s.armed, s.landed) == (mode, armed, True)


def test_obstacles_are_separated_from_the_vehicle(rig):
    client, ap, target = rig
    obstacle = Endpoint(target, system=100, component=25)
    stranger = Endpoint(target, system=42, component=1)
    try:
        obstacle.heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
                           mav_type=mavlink2.MAV_TYPE_GENERIC)
        obstacle.local_position(500, (4.0, 1.0, -2.0), (9.0, 9.0, 9.0))
        stranger.heartbeat()
        stranger.local_position(600, (7.0, 7.0, 7.0))
        ap.local_position(700, (0.0, 0.0, -1.0))
        state = client.wait_state_after(0, 2.0)
        assert wait_until(lambda: client.stats().obstacles == 1)
        np.testing.assert_allclose(state.pos_nwu_m, [0.0, 0.0, 1.0])
        (meas,) = client.drain_obstacles()
        assert meas.obstacle_id == 100 and meas.stamp_s == pytest.approx(0.5)
        assert meas.t_vehicle_s == pytest.approx(0.5)
        np.testing.assert_allclose(meas.pos_nwu_m, [4.0, -1.0, 2.0])
        assert client.drain_obstacles() == []
        # obstacle and stranger never became the vehicle, nor the reply address
        assert client.latest_state().time_boot_ms == 700 and client.system_id == 1
        assert client.link.peer_address == ("127.0.0.1", ap.port)
        assert client.mode == "AUTO.LOITER"
        assert client.stats().ignored_messages >= 1
    finally:
        obstacle.close()
        stranger.close()


@pytest.fixture
def foreign_rig():
    """A client with a separate tracks link on the tracker's own clock; the vehicle at 20 s."""
    link = MavlinkLink("udpin:127.0.0.1:0")
    tracks = MavlinkLink("udpin:127.0.0.1:0")
    client = AutopilotClient(link, tracks_link=tracks, tracks_clock="foreign")
    ap = Endpoint(("127.0.0.1", link.local_address[1]))
    tracker = Endpoint(("127.0.0.1", tracks.local_address[1]), system=150, component=25)
    ap.heartbeat()
    ap.local_position(20_000, (0, 0, -1))
    assert client.wait_state_after(0, 2.0) is not None
    yield client, tracker
    client.close()
    ap.close()
    tracker.close()


def test_tracks_link_feeds_the_same_queue_with_foreign_clock_offset(foreign_rig):
    client, tracker = foreign_rig
    tracker.local_position(3_000, (1.0, 1.0, -1.0))
    assert wait_until(lambda: client.stats().obstacles == 1)
    (m1,) = client.drain_obstacles()
    assert m1.obstacle_id == 150 and m1.from_tracks_link and m1.stamp_s == 3.0
    assert m1.t_vehicle_s == pytest.approx(20.0, abs=0.2)  # mapped onto the vehicle clock
    time.sleep(0.15)  # slower than the stamps advance: the offset stays the smallest
    tracker.local_position(3_100, (1.0, 1.0, -1.0))
    assert wait_until(lambda: client.stats().obstacles == 2)
    (m2,) = client.drain_obstacles()
    assert m2.t_vehicle_s - m1.t_vehicle_s == pytest.approx(0.1, abs=1e-9)
    assert client.stats().tracks_link.frames_rx == 2


def test_malformed_bytes_are_counted_and_the_link_keeps_working(rig):
    client, ap, _ = rig
    rng = np.random.default_rng(5)
    good = mavlink2.MAVLink_local_position_ned_message(1, 0, 0, 0, 0, 0, 0).pack(
        mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))
    corrupted = bytearray(good)
    corrupted[-1] ^= 0xFF  # bad CRC
    ap.send_raw(bytes(corrupted))
    ap.send_raw(good[:7])  # truncated
    ap.send_raw(bytes([0xFD]) + bytes(rng.integers(0, 256, 40, dtype=np.uint8)))
    for _ in range(20):
        ap.send_raw(bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)))
    ap.local_position(2000, (1.0, 0.0, 0.0))
    state = client.wait_state_after(1500, 2.0)
    assert state is not None and state.time_boot_ms == 2000
    stats = client.stats().link
    assert stats.bad_frames >= 3
    assert stats.datagrams_rx >= 24
    ap.heartbeat(custom_mode=PX4_OFFBOARD)
    assert wait_until(lambda: client.mode == "OFFBOARD")


def test_wait_state_after_blocks_until_a_newer_state(rig):
    client, ap, _ = rig
    ap.local_position(1000, (0, 0, 0))
    assert client.wait_state_after(0, 2.0).time_boot_ms == 1000
    t0 = time.monotonic()
    assert client.wait_state_after(1000, 0.2) is None
    assert time.monotonic() - t0 >= 0.19
    timer = threading.Timer(0.3, ap.local_position, args=(1050, (0, 0, 0)))
    timer.start()
    t0 = time.monotonic()
    state = client.wait_state_after(1000, 3.0)
    waited = time.monotonic() - t0
    timer.join()
    assert state.time_boot_ms == 1050
    assert 0.25 <= waited < 1.5


def test_set_mode_and_arm_are_acknowledged(rig):
    client, ap, _ = rig
    client.set_mode("OFFBOARD")
    client.set_mode("HOLD")
    client.set_mode("LAND")
    client.arm()
    client.disarm()
    cmds = [m for _, m in ap.wait_for("COMMAND_LONG", 5)]
    modes = [(c.param1, c.param2, c.param3) for c in cmds[:3]]
    assert modes == [(129.0, 6.0, 0.0), (129.0, 4.0, 3.0), (129.0, 4.0, 6.0)]  # armed: |128
    assert all(c.command == mavlink2.MAV_CMD_DO_SET_MODE for c in cmds[:3])
    assert [(c.command, c.param1) for c in cmds[3:]] == [
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)]
    assert all((c.target_system, c.target_component, c.confirmation) == (1, 1, 0) for c in cmds)
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 191) for m in cmds)
    assert client.stats().acks_rx == 5
    with pytest.raises(ValueError, match="mode"):
        client.set_mode("WARP")


def test_set_mode_when_disarmed_sends_param1_one(rig):
    client, ap, _ = rig
    ap.heartbeat(base_mode=mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    assert wait_until(lambda: not client.armed)
    client.set_mode("OFFBOARD")
    (_, cmd), = ap.wait_for("COMMAND_LONG")
    assert cmd.param1 == 1.0


@pytest.mark.parametrize("result", [mavlink2.MAV_RESULT_DENIED, mavlink2.MAV_RESULT_FAILED,
                                    mavlink2.MAV_RESULT_UNSUPPORTED])
def test_refused_command_raises_command_denied_at_once(rig, result):
    client, ap, _ = rig
    ap.ack_policy[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = result
    t0 = time.monotonic()
    with pytest.raises(CommandDenied) as info:
        client.arm(timeout_s=1.0)
    assert time.monotonic() - t0 < 0.9
    assert (info.value.command, info.value.result) == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                                       result)
    assert len(ap.messages("COMMAND_LONG")) == 1


def test_silence_is_retried_then_command_timeout(rig):
    client, ap, _ = rig
    ap.ack_policy[mavlink2.MAV_CMD_DO_SET_MODE] = None
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout):
        client.set_mode("OFFBOARD", timeout_s=0.2)
    assert 0.55 <= time.monotonic() - t0 < 1.5
    cmds = [m for _, m in ap.wait_for("COMMAND_LONG", 3)]
    assert [c.confirmation for c in cmds] == [0, 1, 2]
    assert client.stats().command_retries == 2


def test_attitude_target_round_trip(rig):
    client, ap, _ = rig
    q = frames.quat_px4_from_planner_euler(0.1, 0.2, -0.5)
    assert client.send_attitude_target(1234, q, 0.55)
    (_, msg), = ap.wait_for("SET_ATTITUDE_TARGET")
    assert msg.type_mask == 7 and msg.time_boot_ms == 1234
    assert (msg.target_system, msg.target_component) == (1, 1)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191)
    np.testing.assert_allclose(msg.q, q, atol=1e-6)
    assert msg.thrust == pytest.approx(0.55)
    assert frames.planner_euler_from_quat_px4(msg.q) == pytest.approx((0.1, 0.2, -0.5), abs=1e-5)


@pytest.mark.parametrize(
    ("q", "thrust", "field"),
    [
        ([math.nan, 0, 0, 1], 0.5, "q_wxyz"),
        ([1.0, 0.1, 0, 0], 0.5, "q_wxyz"),
        ([1.0, 0, 0], 0.5, "q_wxyz"),
        ([1.0, 0, 0, 0], 1.2, "thrust_norm"),
        ([1.0, 0, 0, 0], -0.01, "thrust_norm"),
        ([1.0, 0, 0, 0], math.inf, "thrust_norm"),
    ],
)
def test_bad_setpoints_are_refused(rig, q, thrust, field):
    client, ap, _ = rig
    with pytest.raises(ValueError, match=field):
        client.send_attitude_target(10, q, thrust)
    with pytest.raises(ValueError, match="time_boot_ms"):
        client.send_attitude_target(-1, [1.0, 0, 0, 0], 0.5)
    time.sleep(0.05)
    assert ap.messages("SET_ATTITUDE_TARGET") == []


def test_heartbeat_rate_and_identity(rig):
    _, ap, _ = rig
    time.sleep(2.3)
    beats = ap.messages("HEARTBEAT")
    assert 2 <= len(beats) <= 4
    periods = np.diff([t for t, _ in beats])
    assert np.all((periods > 0.7) & (periods < 1.4))
    for _, hb in beats:
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
        assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
        assert hb.get_msgbuf()[0] == mavlink2.PROTOCOL_MARKER_V2  # MAVLink 2 framing


def test_replies_go_only_to_the_autopilot_heartbeat_address():
    link = MavlinkLink("udpin:127.0.0.1:0")
    client = AutopilotClient(link)
    target = ("127.0.0.1", link.local_address[1])
    obstacle = Endpoint(target, system=100, component=25)
    ap = Endpoint(target)
    try:
        obstacle.heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_INVALID)
        time.sleep(0.1)
        assert not client.send_attitude_target(1, [1.0, 0, 0, 0], 0.5)  # no autopilot yet
        assert client.stats().setpoints_unsent == 1
        ap.heartbeat()
        assert client.wait_heartbeat(2.0) == 1
        obstacle.heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_INVALID)
        obstacle.local_position(5, (0, 0, 0))
        time.sleep(0.1)
        assert client.send_attitude_target(2, [1.0, 0, 0, 0], 0.5)
        ap.wait_for("SET_ATTITUDE_TARGET")
        time.sleep(0.1)
        assert obstacle.messages("SET_ATTITUDE_TARGET") == []
        assert obstacle.messages("HEARTBEAT") == []
    finally:
        client.close()
        ap.close()
        obstacle.close()


def test_udpout_sends_to_the_target():
    ap = Endpoint(("127.0.0.1", 1))  # its target is fixed below, after the link exists
    client = AutopilotClient.connect(f"udpout:127.0.0.1:{ap.port}", system_id=7)
    try:
        ap.target = ("127.0.0.1", client.link.local_address[1])
        assert client.send_attitude_target(3, [1.0, 0, 0, 0], 0.4)
        (_, msg), = ap.wait_for("SET_ATTITUDE_TARGET")
        assert msg.target_system == 7 and msg.get_srcSystem() == 7
        ap.mav.srcSystem = 7
        ap.local_position(9, (1, 2, 3))
        assert client.wait_state_after(0, 2.0).time_boot_ms == 9
    finally:
        client.close()
        ap.close()


def test_interrupt_ends_the_waits_running_and_no_later_one():
    """A caller that knows nothing more will come (its simulator exited) ends the waits
    at once; each returns what it has, as on its timeout, and a later wait waits."""
    client = AutopilotClient.connect("udpin:127.0.0.1:0")
    try:
        got: dict[str, object] = {}

        def wait(name, fn):
            t0 = time.monotonic()
            got[name] = (fn(), time.monotonic() - t0)

        waits = [threading.Thread(target=wait, args=(n, f)) for n, f in (
            ("state", lambda: client.wait_state_after(0, 10.0)),
            ("heartbeat", lambda: client.wait_heartbeat(10.0)),
            ("target", lambda: client.wait_attitude_target(0, 10.0)),
            ("obstacles", lambda: client.wait_obstacles(10.0)))]
        for t in waits:
            t.start()
        time.sleep(0.2)
        client.interrupt()
        for t in waits:
            t.join(5.0)
        assert {n: v[0] for n, v in got.items()} == {
            "state": None, "heartbeat": None, "target": False, "obstacles": []}
        assert all(v[1] < 2.0 for v in got.values()), got
        t0 = time.monotonic()
        assert client.wait_state_after(0, 0.3) is None
        assert time.monotonic() - t0 >= 0.29  # an interrupt before a wait does not end it
    finally:
        client.close()


def test_an_autopilot_powering_off_ends_the_waits(rig):
    client, ap, target = rig
    other = Endpoint(target, system=9)  # another system (and address) saying it powers off
    other.heartbeat(status=mavlink2.MAV_STATE_POWEROFF)
    ap.heartbeat()
    assert client.wait_heartbeat(1.0) == 1
    time.sleep(0.1)
    other.close()
    assert not client.powering_off
    got: list = []
    waiting = threading.Thread(target=lambda: got.append(client.wait_state_after(0, 10.0)))
    t0 = time.monotonic()
    waiting.start()
    time.sleep(0.1)
    ap.heartbeat(status=mavlink2.MAV_STATE_POWEROFF)
    waiting.join(5.0)
    assert got == [None] and time.monotonic() - t0 < 2.0
    assert client.powering_off
    ap.heartbeat()  # back (a reboot): it is no longer powering off
    assert wait_until(lambda: not client.powering_off, 2.0)


def test_close_joins_threads():
    before = threading.active_count()
    client = AutopilotClient.connect("udpin:127.0.0.1:0",
                                     tracks_url="udpin:127.0.0.1:0")
    assert threading.active_count() == before + 3
    client.close()
    client.close()
    assert threading.active_count() == before



def test_message_interval_request(rig):
    client, ap, _ = rig
    client.set_message_interval(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
    (_, cmd), = ap.wait_for("COMMAND_LONG")
    assert cmd.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert (cmd.param1, cmd.param2) == (32.0, 20000.0)


def test_client_option_checks():
    with MavlinkLink("udpin:127.0.0.1:0") as link:
        for kwargs in ({"system_id": 0}, {"system_id": 150}, {"tracks_clock": "gps"},
                       {"obstacle_sysids": [100, 300]}, {"heartbeat_period_s": 0}):
            with pytest.raises(ValueError, match=next(iter(kwargs))):
                AutopilotClient(link, **kwargs)


def test_temporarily_rejected_is_retried_then_denied(rig):
    client, ap, _ = rig
    ap.ack_policy[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = (
        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
    with pytest.raises(CommandDenied) as info:
        client.arm(timeout_s=0.3)
    assert info.value.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert [m.confirmation for _, m in ap.messages("COMMAND_LONG")] == [0, 1, 2]


def test_ack_from_another_system_is_not_taken(rig):
    client, ap, target = rig
    ap.ack_policy[mavlink2.MAV_CMD_DO_SET_MODE] = None
    other = Endpoint(target, system=2)
    try:
        timer = threading.Timer(0.05, other.send, args=(mavlink2.MAVLink_command_ack_message(
            mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_ACCEPTED),))
        timer.start()
        with pytest.raises(CommandTimeout):
            client.set_mode("HOLD", timeout_s=0.15, attempts=1)
        timer.join()
    finally:
        other.close()


def test_in_progress_extends_the_wait(rig):
    client, ap, _ = rig
    in_progress = mavlink2.MAV_RESULT_IN_PROGRESS
    ap.ack_policy[mavlink2.MAV_CMD_COMPONENT_ARM_DISARM] = [
        in_progress, 0.2, in_progress, 0.2, mavlink2.MAV_RESULT_ACCEPTED]
    t0 = time.monotonic()
    client.arm(timeout_s=0.3, attempts=1)  # accepted 0.4 s later, past one timeout
    assert time.monotonic() - t0 >= 0.35
    assert len(ap.messages("COMMAND_LONG")) == 1


def test_autopilot_throttle_from_attitude_target(rig):
    client, ap, _ = rig
    ap.local_position(100, (0.0, 0.0, -1.0))
    first = client.wait_state_after(0, 2.0)
    assert first is not None and first.autopilot_thrust_norm is None
    q = [1.0, 0.0, 0.0, 0.0]
    ap.send(mavlink2.MAVLink_attitude_target_message(150, 7, q, 0.0, 0.0, 0.0, 0.61))
    ap.send(mavlink2.MAVLink_attitude_target_message(160, 7, q, 0.0, 0.0, 0.0, float("nan")))
    ap.local_position(200, (0.0, 0.0, -1.0))
    state = client.wait_state_after(100, 2.0)
    assert state is not None
    assert state.autopilot_thrust_norm == pytest.approx(0.61, abs=1e-6)  # NaN one ignored


def test_an_ack_addressed_to_another_system_does_not_complete_a_command(rig):
    client, ap, _ = rig
    ap.ack_policy[mavlink2.MAV_CMD_DO_SET_MODE] = None  # the real autopilot stays silent

    def foreign_acks():
        ap.wait_for("COMMAND_LONG")
        for _ in range(3):
            ap.send(mavlink2.MAVLink_command_ack_message(
                mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, 42, 191))
            time.sleep(0.02)

    spoofer = threading.Thread(target=foreign_acks)
    spoofer.start()
    with pytest.raises(CommandTimeout):
        client.set_mode("OFFBOARD", timeout_s=0.3, attempts=1)
    spoofer.join()
    assert client.stats().acks_foreign >= 1


def test_an_ack_to_us_or_broadcast_completes_a_command(rig):
    client, _, _ = rig
    client.set_mode("OFFBOARD", timeout_s=0.5, attempts=1)  # the rig ACKs with target 0
    assert client.stats().acks_foreign == 0


@pytest.mark.parametrize("pos,vel", [((3e38, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                     ((0.0, 0.0, -1.0), (0.0, 500.0, 0.0))])
def test_absurd_states_are_refused(rig, pos, vel):
    client, ap, _ = rig
    ap.local_position(1000, (0.0, 0.0, -1.0))
    assert client.wait_state_after(0, 2.0) is not None
    ap.local_position(1050, pos, vel)
    assert client.wait_state_after(1000, 0.3) is None
    assert client.stats().implausible_states == 1
    assert client.latest_state().time_boot_ms == 1000


@pytest.mark.parametrize("pos,vel,why", [((3.0, 0.0, -1.0), (0.0, 0.0, 0.0), "position"),
                                         ((0.0, 0.0, -1.0), (0.0, 6.0, 0.0), "velocity")])
def test_a_state_jump_beyond_the_vehicle_is_refused_until_it_could_be_there(rig, pos, vel,
                                                                            why):
    """3 m (or 6 m/s) in 50 ms needs 2,400 (or 100) m/s^2; the same state 0.5 s later is
    within 4 g of the last accepted one and flies."""
    client, ap, _ = rig
    ap.local_position(1000, (0.0, 0.0, -1.0))
    assert client.wait_state_after(0, 2.0) is not None
    ap.local_position(1050, pos, vel)
    assert client.wait_state_after(1000, 0.3) is None
    assert client.stats().state_jumps == 1
    ap.local_position(1500, pos, vel)
    state = client.wait_state_after(1000, 2.0)
    assert state is not None and state.time_boot_ms == 1500
    assert client.stats().state_jumps == 1


def test_a_stamp_far_in_the_future_is_refused_and_later_states_still_count(rig):
    client, ap, _ = rig
    ap.local_position(1000, (0.0, 0.0, -1.0))
    assert client.wait_state_after(0, 2.0) is not None
    ap.local_position(0xFFFFFFFF, (0.0, 0.0, -1.0))
    ap.attitude_quaternion(0xFFFFFFFF, (1.0, 0.0, 0.0, 0.0))
    ap.local_position(1050, (0.1, 0.0, -1.0))
    state = client.wait_state_after(1000, 2.0, newest=True)
    assert state is not None and state.time_boot_ms == 1050 and state.newest_ms == 1050
    assert client.stats().implausible_states == 2


def test_a_clock_going_back_is_a_reboot_and_wakes_the_waiter(rig):
    client, ap, _ = rig
    ap.local_position(50_000, (0.0, 0.0, -1.0))
    assert client.wait_state_after(0, 2.0) is not None
    timer = threading.Timer(0.2, ap.local_position, args=(120, (0.0, 0.0, 0.0)))
    timer.start()
    state = client.wait_state_after(50_000, 3.0)  # no stamp will pass the old clock
    timer.join()
    assert state is not None and state.time_boot_ms == 120
    assert client.reboots == 1 and client.stats().autopilot_reboots == 1


def test_obstacle_frames_from_another_component_are_dropped(rig):
    client, _, target = rig
    rogue = Endpoint(target, system=100, component=1)
    try:
        rogue.local_position(500, (4.0, 1.0, -2.0))
        assert wait_until(lambda: client.stats().obstacles_wrong_component == 1)
        assert client.drain_obstacles() == []
    finally:
        rogue.close()


def test_an_obstacle_stamped_far_in_the_future_is_refused(rig):
    client, ap, target = rig
    obstacle = Endpoint(target, system=100, component=25)
    try:
        ap.local_position(1000, (0.0, 0.0, -1.0))
        assert client.wait_state_after(0, 2.0) is not None
        obstacle.local_position(60_000, (4.0, 1.0, -2.0))  # a minute ahead
        obstacle.local_position(1040, (4.0, 1.0, -2.0))  # the next step: fine
        assert wait_until(lambda: client.stats().obstacles == 1)
        assert client.stats().obstacles_future == 1
        (meas,) = client.drain_obstacles()
        assert meas.stamp_s == pytest.approx(1.04)
    finally:
        obstacle.close()


def test_foreign_clock_offset_is_relearnt_after_the_tracker_restarts(foreign_rig):
    client, tracker = foreign_rig
    tracker.local_position(300_000, (1.0, 1.0, -1.0))
    assert wait_until(lambda: client.stats().obstacles == 1)
    tracker.local_position(200, (1.0, 1.0, -1.0))  # restarted: its clock is back at 0.2 s
    assert wait_until(lambda: client.stats().obstacles == 2)
    _, m2 = client.drain_obstacles()
    assert m2.t_vehicle_s == pytest.approx(20.0, abs=0.3)  # not 300 s in the past
