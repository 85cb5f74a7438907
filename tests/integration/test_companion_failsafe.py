"""Link-loss behaviour on both sides of the loopback link."""

import subprocess
import sys
import threading
import time

from companion.config import CompanionConfig
from companion.controller import Controller
from companion.demo import fly, load_scenario
from companion.runner import Runner
from companion.safety import FlightState
from mavlink_io.autopilot import AutopilotClient
from tests.helpers import free_udp_port


def test_telemetry_loss_stops_commanding_and_asks_for_hold(tmp_path, shared_planner):
    s = fly(load_scenario("hover"), CompanionConfig(), out_dir=tmp_path, planner=shared_planner,
            sim_args=("--telemetry-cut-s", "1.0"), sim_grace_s=1.0)
    assert s["end"].startswith("vehicle state stale")
    assert s["hold_requested_after_s"] is not None
    assert s["hold_requested_after_s"] <= 0.5
    # the simulator received the request while it still listened: the hold was ours, not its
    # own offboard-loss failsafe
    events = s["sim"]["events"]
    assert any("-> AUTO.LOITER (commanded)" in e for e in events), events
    first_hold = next(e for e in events if "-> AUTO.LOITER" in e)
    assert "(commanded)" in first_hold, events



def test_setpoint_loss_hands_over_to_the_simulator_failsafe(shared_planner):
    """Real time: the companion goes silent in OFFBOARD; the autopilot holds by itself."""
    client = AutopilotClient.connect("udpin:127.0.0.1:0")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--scenario", "hover", "--duration", "30",
         "--bind", str(free_udp_port()), "--target", f"127.0.0.1:{client.link.local_address[1]}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        runner = Runner(Controller(CompanionConfig(), planner=shared_planner), client)
        stop = threading.Event()
        thread = threading.Thread(target=runner.run, kwargs={"stop": stop, "hold_on_stop": False})
        thread.start()
        deadline = time.monotonic() + 20.0
        while runner.safety.state != FlightState.OFFBOARD and time.monotonic() < deadline:
            time.sleep(0.05)
        assert runner.safety.state == FlightState.OFFBOARD
        time.sleep(1.0)
        assert client.latest_state().mode == "OFFBOARD"
        stop.set()  # silence, no hold request
        thread.join(timeout=5.0)
        t_silent = time.monotonic()
        while client.latest_state().mode == "OFFBOARD" and time.monotonic() - t_silent < 5.0:
            time.sleep(0.02)
        took_s = time.monotonic() - t_silent
        assert client.latest_state().mode in ("AUTO.LOITER", "AUTO.LAND")
        assert 0.8 <= took_s <= 2.5, took_s  # PX4's offboard loss timeout is 1 s
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        client.close()
