"""The companion on a serial line: a pty between it and the simulator, as on a TELEM port."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tty

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.controller import Controller
from companion.runner import Runner
from companion.safety import FlightState
from mavlink_io import AutopilotClient, MavlinkLink
from sim_bridge.serial_relay import SerialRelay
from tests.helpers import free_udp_port, wait_until

pytestmark = pytest.mark.timeout(240)

HOLD_NED_M = (0.5, 0.0, -1.2)


def heartbeat():
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR,
                                              mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


class Pty:
    """A pty pair in raw mode whose slave is reachable at ``link`` (the 'device')."""

    def __init__(self, link):
        self.link = link
        self.master = self.slave = None
        self.plug()

    def plug(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.link.unlink(missing_ok=True)
        self.link.symlink_to(os.ttyname(self.slave))

    def unplug(self):
        self.link.unlink()
        os.close(self.master)
        os.close(self.slave)

    def read_frames(self, timeout_s=5.0):
        parser = mavlink2.MAVLink(None)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            chunk = os.read(self.master, 4096) if _readable(self.master) else b""
            msgs = parser.parse_buffer(chunk) or []
            if msgs:
                return msgs
        return []


def _readable(fd):
    import select

    return bool(select.select([fd], [], [], 0.05)[0])


def test_the_link_recovers_when_the_device_goes_away_and_comes_back(tmp_path):
    pty = Pty(tmp_path / "ttyFC")
    frame = heartbeat().pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))
    with MavlinkLink(f"serial:{pty.link}:921600", source_system=1) as link:
        assert link.peer_address == (str(pty.link), 921600)
        for i in range(0, len(frame), 3):  # a frame dribbling in over a slow line
            os.write(pty.master, frame[i:i + 3])
            time.sleep(0.002)
        assert wait_until(lambda: link.stats().frames_rx == 1, 5.0)
        assert link.autopilot_system == 1
        assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
        assert [m.get_type() for m in pty.read_frames()] == ["SYSTEM_TIME"]

        os.write(pty.master, frame[:7])  # unplugged mid-frame
        time.sleep(0.2)
        pty.unplug()
        assert wait_until(lambda: link.transport_stats().outages == 1, 5.0)
        assert link.peer_address is None
        assert not link.send(mavlink2.MAVLink_system_time_message(0, 0))
        assert link.stats().tx_no_peer == 1
        assert wait_until(lambda: link.stats().bad_frames == 1, 5.0)  # the cut frame
        # reconnect attempts against a missing device
        assert wait_until(lambda: link.transport_stats().connect_failures >= 2, 5.0)

        pty.plug()
        assert wait_until(lambda: link.transport_stats().connects == 2, 10.0)
        os.write(pty.master, frame)
        assert wait_until(lambda: link.stats().frames_rx == 2, 5.0)
        assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
        assert [m.get_type() for m in pty.read_frames()] == ["SYSTEM_TIME"]
    pty.unplug()


class Flight:
    """The lockstep simulator behind a serial relay (two processes), and the companion."""

    def __init__(self, tmp_path, planner, duration_s):
        self.summary_path = tmp_path / "sim.json"
        self.link_path = tmp_path / "ttySIM"
        sim_port, relay_port = free_udp_port(), free_udp_port()
        self.relay_log = (tmp_path / "relay.log").open("w")
        self.relay = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.serial_relay", "--sim",
             f"127.0.0.1:{sim_port}", "--bind", str(relay_port), "--link", str(self.link_path)],
            stdout=subprocess.DEVNULL, stderr=self.relay_log)
        assert wait_until(self.link_path.exists, 30.0), "the relay made no device"
        self.client = AutopilotClient.connect(f"serial:{self.link_path}:921600")
        cfg = cfgmod.replace(CompanionConfig(), mission={"hold_ned_m": HOLD_NED_M},
                             link={"cycle_clock": "vehicle"})
        self.controller = Controller(cfg, planner=planner)
        self.runner = Runner(self.controller, self.client)
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge", "--scenario", "hover", "--lockstep",
             "--duration", str(duration_s), "--bind", str(sim_port),
             "--target", f"127.0.0.1:{relay_port}", "--summary-json",
             str(self.summary_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.finished = threading.Event()
        threading.Thread(target=lambda: (self.sim.wait(), self.finished.set()),
                         daemon=True).start()
        self.result = None

    def unplug(self):
        self.relay.send_signal(signal.SIGUSR1)

    def plug(self):
        self.relay.send_signal(signal.SIGUSR2)

    def fly(self):
        self.result = self.runner.run(ended=self.finished.is_set)
        return self.result

    def close(self):
        if self.sim.poll() is None:
            self.sim.terminate()
            self.sim.wait(timeout=10)
        self.controller.close()
        self.client.close()
        self.relay.terminate()
        self.relay.wait(timeout=10)
        self.relay_log.close()

    def sim_summary(self):
        return json.loads(self.summary_path.read_text())


def test_a_hold_flight_over_a_serial_line(tmp_path, shared_planner):
    flight = Flight(tmp_path, shared_planner, duration_s=6.0)
    try:
        result = flight.fly()
        assert flight.finished.wait(30.0)
    finally:
        flight.close()
    states = [t.target for t in result.transitions]
    assert FlightState.OFFBOARD in states, result.reason
    sim = flight.sim_summary()
    # held in OFFBOARD the whole flight (the companion may see the state go stale only
    # once the simulator has finished)
    assert sim["offboard_engaged"] and sim["offboard_time_s"] >= 5.9, (result.reason, sim)
    assert sim["final_mode"] == "OFFBOARD", sim["events"]
    assert sim["lockstep_timeouts"] == 0  # every step was answered over the pty
    assert sim["frames"]["rejected"] == 0 and sim["frames"]["setpoints_applied"] > 100
    assert np.linalg.norm(np.array(sim["final_pos_ned_m"]) - HOLD_NED_M) < 0.15
    stats = flight.client.link.stats()
    assert stats.bad_frames == 0 and stats.frames_rx > 500


def test_unplugged_in_flight_the_companion_fails_safe_and_the_link_comes_back(
        tmp_path, shared_planner):
    flight = Flight(tmp_path, shared_planner, duration_s=60.0)
    link = flight.client.link
    thread = threading.Thread(target=flight.fly)
    thread.start()
    try:
        assert wait_until(lambda: flight.runner.safety.state == FlightState.OFFBOARD, 60.0)
        time.sleep(0.5)
        flight.unplug()
        thread.join(timeout=30.0)
        assert not thread.is_alive()
        assert flight.result.reason.startswith("vehicle state stale"), flight.result.reason
        assert flight.runner.safety.state == FlightState.STOPPED
        assert wait_until(lambda: link.transport_stats().outages == 1, 5.0)
        frames_before = link.stats().frames_rx
        flight.plug()
        assert wait_until(lambda: link.transport_stats().connects == 2, 15.0)
        # the simulator's telemetry flows again over the new device
        assert wait_until(lambda: link.stats().frames_rx > frames_before + 20, 15.0)
    finally:
        thread.join(timeout=30.0)
        flight.close()


def test_a_stalled_line_fails_sends_instead_of_blocking_the_loop(tmp_path):
    pty = Pty(tmp_path / "ttyFC")
    with MavlinkLink(f"serial:{pty.link}:921600") as link:
        msg = mavlink2.MAVLink_system_time_message(0, 0)
        # nobody reads the other end: the pty's buffer fills and a write times out
        for _ in range(100_000):
            if not link.send(msg):
                break
        assert link.stats().tx_errors == 1
        while _readable(pty.master):  # the line drains
            os.read(pty.master, 65536)
        assert link.send(msg)
        assert link.stats().frames_tx > 100  # it failed on a full line, not at once
    pty.unplug()


def test_the_relay_carries_frames_both_ways_and_unplugs(tmp_path):
    import socket

    sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim.bind(("127.0.0.1", 0))
    sim.settimeout(5.0)
    relay = SerialRelay(sim.getsockname(), tmp_path / "ttySIM").start()
    try:
        with MavlinkLink(f"serial:{relay.link}:921600", source_system=1) as link:
            frame = heartbeat().pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))
            sim.sendto(frame + frame, ("127.0.0.1", relay.port))
            assert wait_until(lambda: link.stats().frames_rx == 2, 5.0)
            assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
            assert link.send(mavlink2.MAVLink_system_time_message(1, 0))
            data = [sim.recvfrom(512)[0] for _ in range(2)]  # one datagram per frame
            parser = mavlink2.MAVLink(None)
            assert [[m.time_unix_usec for m in parser.parse_buffer(d)] for d in data] \
                == [[0], [1]]
            relay.unplug()
            assert not relay.link.exists()
            assert wait_until(lambda: link.transport_stats().outages == 1, 5.0)
            relay.plug()
            assert wait_until(lambda: link.transport_stats().connects == 2, 10.0)
            sim.sendto(frame, ("127.0.0.1", relay.port))
            assert wait_until(lambda: link.stats().frames_rx == 3, 5.0)
    finally:
        relay.stop()
        sim.close()
    assert not relay.link.exists()
