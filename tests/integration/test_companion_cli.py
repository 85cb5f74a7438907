"""`companion run` as a user runs it: a process facing the simulator, stopped by a signal."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion import flightlog
from companion.safety import FlightState
from tests.helpers import free_udp_port


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_asks_for_hold_and_closes_the_log(tmp_path, sig):
    port = free_udp_port()
    log = tmp_path / "flight.csv"
    summary = tmp_path / "sim.json"
    comp = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
         "--hold", "0.5,0,-1.2", "--log", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--scenario", "hover", "--duration", "60",
         "--bind", str(free_udp_port()), "--target", f"127.0.0.1:{port}",
         "--summary-json", str(summary)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        offboard_rows = 0
        while time.monotonic() < deadline and offboard_rows < 40:
            time.sleep(0.5)
            if log.is_file() and log.stat().st_size > 0:
                codes = [line.split(",")[1] for line in log.read_text().splitlines()[1:]
                         if line.count(",") > 2]
                offboard_rows = sum(c == str(int(FlightState.OFFBOARD)) for c in codes)
        assert offboard_rows >= 40, comp.stderr.read() if comp.poll() is not None else "slow"
        comp.send_signal(sig)  # Ctrl-C, or the terminal closing
        _, err = comp.communicate(timeout=15)
        assert comp.returncode == 0, err
        assert "asked the autopilot for HOLD" in err
    finally:
        if comp.poll() is None:
            comp.kill()
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=15)
    meta = json.loads((tmp_path / "flight.csv.json").read_text())
    assert meta["transitions"][-1]["to"] == "STOPPED"
    data = flightlog.load(log)
    assert data.size == meta["rows"]
    # it flew to the --hold point given in NED
    last = np.array([data["pos_n_m"][-1], data["pos_e_m"][-1], data["pos_d_m"][-1]])
    assert np.linalg.norm(last - [0.5, 0.0, -1.2]) < 0.15
    assert json.loads(summary.read_text())["final_mode"] == "AUTO.LOITER"
