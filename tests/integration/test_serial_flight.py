"""The companion on a serial line: a pty between it and the simulator, as on a TELEM port."""

import json
import os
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
        assert link.stats().bad_frames == 1  # the cut frame
        time.sleep(0.5)  # a few reconnect attempts against a missing device
        assert link.transport_stats().connect_failures >= 1

        pty.plug()
        assert wait_until(lambda: link.transport_stats().connects == 2, 10.0)
        os.write(pty.master, frame)
        assert wait_until(lambda: link.stats().frames_rx == 2, 5.0)
        assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
        assert [m.get_type() for m in pty.read_frames()] == ["SYSTEM_TIME"]
    pty.unplug()


class Flight:
    """The lockstep simulator (a process) behind a serial relay, and the companion."""

    def __init__(self, tmp_path, planner, duration_s):
        self.summary_path = tmp_path / "sim.json"
        sim_port = free_udp_port()
        self.relay = SerialRelay(("127.0.0.1", sim_port), tmp_path / "ttySIM").start()
        self.client = AutopilotClient.connect(f"serial:{self.relay.link}:921600")
        cfg = cfgmod.replace(CompanionConfig(), mission={"hold_ned_m": HOLD_NED_M},
                             link={"cycle_clock": "vehicle"})
        self.controller = Controller(cfg, planner=planner)
        self.runner = Runner(self.controller, self.client)
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge", "--scenario", "hover", "--lockstep",
             "--duration", str(duration_s), "--bind", str(sim_port),
             "--target", f"127.0.0.1:{self.relay.port}", "--summary-json",
             str(self.summary_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.finished = threading.Event()
        threading.Thread(target=lambda: (self.sim.wait(), self.finished.set()),
                         daemon=True).start()
        self.result = None

    def fly(self):
        self.result = self.runner.run(sim_finished=self.finished)
        return self.result

    def close(self):
        if self.sim.poll() is None:
            self.sim.terminate()
            self.sim.wait(timeout=10)
        self.controller.close()
        self.client.close()
        self.relay.stop()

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
    assert result.reason == "stop requested"  # the simulator finished; nothing failed
    sim = flight.sim_summary()
    assert sim["offboard_engaged"] and sim["offboard_time_s"] >= 5.9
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
        flight.relay.unplug()
        thread.join(timeout=30.0)
        assert not thread.is_alive()
        assert flight.result.reason.startswith("vehicle state stale"), flight.result.reason
        assert flight.runner.safety.state == FlightState.STOPPED
        assert link.transport_stats().outages == 1
        frames_before = link.stats().frames_rx
        flight.relay.plug()
        assert wait_until(lambda: link.transport_stats().connects == 2, 15.0)
        # the simulator's telemetry flows again over the new device
        assert wait_until(lambda: link.stats().frames_rx > frames_before + 20, 15.0)
    finally:
        thread.join(timeout=30.0)
        flight.close()
