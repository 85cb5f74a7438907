"""The simulator forked from a preloaded server flies as the one started as a fresh
interpreter, and reports its errors the same way (companion.sim_process)."""

import signal
import subprocess

import pytest

from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.sim_process import forked_sim, popen_sim


def test_a_forked_simulator_flies_the_same_flight(tmp_path):
    sc = load_scenario("projectile")
    a = fly(sc, CompanionConfig(), out_dir=tmp_path / "popen", launch_sim=popen_sim)
    b = fly(sc, CompanionConfig(), out_dir=tmp_path / "forked", launch_sim=forked_sim)
    assert b["obstacles"] == a["obstacles"] and b["collisions"] == 0
    assert b["sim"]["final_pos_ned_m"] == a["sim"]["final_pos_ned_m"]
    assert b["sim"]["offboard_engaged"]


@pytest.mark.parametrize("launch", [popen_sim, forked_sim])
def test_bad_arguments_exit_2_with_the_reason_in_the_log(tmp_path, launch):
    log = tmp_path / "sim.log"
    proc = launch(["--scenario", "nope"], log)
    assert proc.wait(timeout=60) == 2 and proc.returncode == 2
    assert "scenario" in log.read_text()


def test_a_forked_simulator_stops_on_sigint_and_times_out_like_popen(tmp_path):
    log = tmp_path / "sim.log"
    proc = forked_sim(["--scenario", "hover", "--bind", "127.0.0.1:0", "--target",
                       "127.0.0.1:9", "--summary-json", str(tmp_path / "s.json")], log)
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(timeout=0.5)  # running on the wall clock, nobody flying it
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) is not None
    assert (tmp_path / "s.json").is_file()  # it wrote its summary on the way out
