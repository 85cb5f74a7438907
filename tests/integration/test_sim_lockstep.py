"""Simulator and a scripted pymavlink client over real loopback UDP, in lockstep."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.link import FaultConfig
from sim_bridge.scenario import SCENARIO_NAMES, load_scenario
from sim_bridge.scripted import ScriptedClient, fly_in_process
from sim_bridge.server import ServerConfig, SimServer
from sim_bridge.vehicle import VehicleParams
from tests.helpers import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
VOLATILE = {"wall_time_s", "link"}  # out_sent counts the wall-clock repeats


class ServerThread:
    """A simulator serving in a thread of the test process."""

    def __init__(self, scenario: str, target_port: int, **config) -> None:
        config.setdefault("lockstep", True)
        cfg = ServerConfig(bind=("127.0.0.1", 0), target=("127.0.0.1", target_port), **config)
        self.server = SimServer(load_scenario(scenario), VehicleParams.from_toml(), cfg)
        self.summary: dict = {}
        self._thread = threading.Thread(target=lambda: self.summary.update(self.server.run()),
                                        daemon=True)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> ServerThread:
        self._thread.start()
        return self

    def join(self, timeout_s: float = 30.0) -> None:
        self._thread.join(timeout=timeout_s)

    def __exit__(self, *exc) -> None:
        self.server.stop()
        self._thread.join(timeout=10)
        self.server.close()


def stable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in VOLATILE}


def test_lockstep_is_deterministic_for_a_seed():
    a, ca = fly_in_process("projectile", seed=7)
    b, cb = fly_in_process("projectile", seed=7)
    _, cc = fly_in_process("projectile", seed=8)
    assert a["offboard_engaged"] and a["duration_s"] == 4.0
    assert a["lockstep_timeouts"] == 0
    assert stable(a) == stable(b)
    assert ca.log.pos_ned_m == cb.log.pos_ned_m and ca.log.stamps_ms == cb.log.stamps_ms
    assert ca.log.pos_ned_m != cc.log.pos_ned_m  # sensor noise follows the seed
    # Steps are exactly one control period apart.
    assert set(np.diff(ca.log.stamps_ms)) == {50}
    # The hover client does not dodge: the default throw hits it.
    (obs,) = a["obstacles"]
    assert obs["id"] == 100 and obs["r_obs_m"] == 0.4
    assert obs["min_distance_m"] < 0.2 and obs["collisions"] == 1
    assert a["frames"]["rejected"] == 0 and a["frames"]["setpoints_rejected"] == 0


def test_a_command_sent_after_the_setpoint_lands_on_the_next_step_every_time():
    kwargs = {"offboard_after_steps": 10, "command_first": False}
    runs = [fly_in_process("projectile", seed=9, duration_s=1.5, client_kwargs=kwargs)[0]
            for _ in range(3)]
    assert all(r["events"] == ["0.550 mode AUTO.LOITER -> OFFBOARD (commanded)"] for r in runs)
    assert stable(runs[0]) == stable(runs[1]) == stable(runs[2])
    first, _ = fly_in_process("projectile", seed=9, duration_s=1.5,
                              client_kwargs={"offboard_after_steps": 10})
    assert first["events"] == ["0.500 mode AUTO.LOITER -> OFFBOARD (commanded)"]


def test_step_order_obstacles_then_attitude_then_position():
    summary, c = fly_in_process("multiple", seed=2, duration_s=1.0, trace=True,
                                client_kwargs={"offboard_after_steps": 5})
    assert summary["offboard_engaged"]
    lpn = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    att_q = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    vehicle_idx = [i for i, (s, _, m, _) in enumerate(c.trace) if s == 1 and m == lpn]
    assert len(vehicle_idx) > 20
    obstacle = [(i, t) for i, (s, comp, m, t) in enumerate(c.trace)
                if s in (100, 101) and m == lpn]
    assert all(comp == 25 for s, comp, m, _ in c.trace if s in (100, 101))
    for i in vehicle_idx[1:]:
        stamp = c.trace[i][3]
        # Every obstacle sample stamped <= t_k arrived before the vehicle state t_k ...
        assert all(j < i for j, t in obstacle if t <= stamp and t > stamp - 50)
        # ... and none stamped later than t_k did.
        assert all(t <= stamp for j, t in obstacle if j < i)
        # ATTITUDE_QUATERNION of the same stamp comes right before.
        before = [(m, t) for (s, _, m, t) in c.trace[max(0, i - 3):i] if s == 1]
        assert (att_q, stamp) in before
    # Mocap rate: 100 Hz per obstacle -> 5 samples per 50 ms step.
    per_obstacle = sum(1 for s, _, m, _ in c.trace if s == 100 and m == lpn)
    assert per_obstacle >= 5 * (len(vehicle_idx) - 2)


def test_failsafe_on_setpoint_loss_in_lockstep():
    # The client stops answering 1 s after OFFBOARD; the simulator waits 0.2 s of wall time,
    # then runs on by itself, so the failsafe plays out.
    summary, client = fly_in_process(
        "hover", seed=3, duration_s=5.0, lockstep_timeout_s=0.2,
        client_kwargs={"offboard_after_steps": 20, "stop_after_ms": 2000,
                       "idle_timeout_s": 1.0})
    events = summary["events"]
    assert any("OFFBOARD -> AUTO.LOITER (failsafe" in e for e in events), events
    assert any("AUTO.LOITER -> AUTO.LAND (failsafe" in e for e in events), events
    assert summary["final_mode"] == "AUTO.LAND"
    assert summary["lockstep_timeouts"] == 1
    t_loss = float(next(e for e in events if "setpoints lost" in e).split()[0])
    t_last = 1.95  # the client's last stamp was 1950 ms... plus 1 s timeout
    assert math.isclose(t_loss, t_last + 1.0, abs_tol=0.06)
    assert client.custom_mode in (4 << 16 | 6 << 24, 4 << 16 | 3 << 24)


def test_bad_input_on_the_wire_is_counted_and_the_run_goes_on():
    client = ScriptedClient()
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    with ServerThread("projectile", client.port, duration_s=2.0, seed=4) as sim:
        addr = ("127.0.0.1", sim.server.port)
        rng = np.random.default_rng(0)
        for _ in range(20):
            size = int(rng.integers(1, 120))
            rogue.sendto(rng.integers(0, 256, size, dtype=np.uint8).tobytes(), addr)
        good = mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
        good = bytes(good.pack(mav))
        rogue.sendto(good[:12], addr)  # truncated
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0x55
        rogue.sendto(bytes(bad_crc), addr)
        nan_q = mav.set_attitude_target_encode(0, 1, 1, 7, [math.nan, 0, 0, 0], 0, 0, 0, 0.5)
        rogue.sendto(bytes(nan_q.pack(mav)), addr)
        big = mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 1.7)
        rogue.sendto(bytes(big.pack(mav)), addr)
        client.fly_lockstep(offboard_after_steps=10, until=lambda: not sim.alive)
        sim.join()
    client.close()
    rogue.close()
    out = sim.summary
    frames = out["frames"]
    assert out["offboard_engaged"] and out["duration_s"] == 2.0
    assert frames["rejected"] >= 3  # garbage, truncated, CRC
    assert frames["setpoint_reject_reasons"] == {"q_not_finite": 1, "thrust_out_of_range": 1}
    assert frames["setpoints_rejected"] == 2
    assert abs(out["final_pos_ned_m"][2] + 1.0) < 0.1  # the 1.7 thrust was never applied


def test_link_faults_are_seeded_and_counted_in_sim_time():
    faults = FaultConfig(loss=0.05, latency_ms=20.0, jitter_ms=10.0)
    a, ca = fly_in_process("projectile", seed=11, faults=faults, duration_s=2.0)
    b, cb = fly_in_process("projectile", seed=11, faults=faults, duration_s=2.0)
    assert a["link"]["out_dropped"] > 0 and a["link"]["in_dropped"] >= 0
    assert stable(a) == stable(b)
    assert ca.log.stamps_ms == cb.log.stamps_ms
    assert a["offboard_engaged"] and a["lockstep_timeouts"] == 0
    # Delay means some steps deliver no new state: gaps of more than one period appear.
    assert max(np.diff(ca.log.stamps_ms)) > 50



def test_cli_lockstep_summary_and_separate_tracks_link(tmp_path):
    tracks = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tracks.bind(("127.0.0.1", 0))
    tracks.settimeout(0.0)
    client = ScriptedClient()
    summary_path = tmp_path / "summary.json"
    log_path = tmp_path / "truth.csv"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--lockstep", "--scenario", "bounce",
         "--bind", "127.0.0.1:0", "--target", f"127.0.0.1:{client.port}",
         "--tracks-target", f"127.0.0.1:{tracks.getsockname()[1]}", "--seed", "5",
         "--duration", "2.0", "--summary-json", str(summary_path), "--log", str(log_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    out = _fly_until_exit(client, proc, offboard_after_steps=10)
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1
    printed = json.loads(lines[0])
    assert printed == json.loads(summary_path.read_text())
    for key in ("scenario", "seed", "duration_s", "lockstep", "collisions", "radius_violations",
                "obstacles", "frames", "final_mode", "offboard_time_s"):
        assert key in printed
    assert set(printed["frames"]) >= {"received", "rejected", "setpoints_applied",
                                      "setpoints_rejected"}
    assert set(printed["obstacles"][0]) == {"id", "r_obs_m", "min_distance_m",
                                            "radius_violations", "collisions"}
    assert printed["scenario"] == "bounce" and printed["seed"] == 5 and printed["lockstep"]
    assert client.log.obstacle_samples == 0  # obstacles went to the tracks link instead
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    kinds = set()
    while True:
        try:
            data = tracks.recv(65535)
        except BlockingIOError:
            break
        for m in parser.parse_buffer(data) or []:
            kinds.add((m.get_srcSystem(), m.get_srcComponent(), m.get_type()))
    tracks.close()
    assert kinds == {(100, 25, "HEARTBEAT"), (100, 25, "LOCAL_POSITION_NED")}
    header = log_path.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t_s", "x_ned_m", "y_ned_m", "z_ned_m"] and "obs100_x_ned_m" in header


def test_cli_rejects_bad_arguments():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "sim_bridge", "--scenario", "nope"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=30)
    assert proc.returncode == 2 and "scenario" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "sim_bridge", "--loss", "2"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=30)
    assert proc.returncode == 2 and "loss" in proc.stderr


def test_cli_exits_with_a_summary_at_the_wall_limit_without_offboard():
    port = free_udp_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge", "--bind", "127.0.0.1:0", "--target",
         f"127.0.0.1:{port}", "--max-wall-s", "1.0", "--scenario", "static"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=30)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip())
    assert not summary["offboard_engaged"] and summary["final_mode"] == "AUTO.LOITER"
    assert summary["obstacles"][0]["min_distance_m"] > 0.9
    assert time.monotonic() - t0 < 10


def test_a_late_client_gets_the_repeated_telemetry_and_takes_over():
    port = free_udp_port()
    with ServerThread("hover", port, duration_s=1.0) as sim:
        time.sleep(0.7)  # nobody listening yet: the first step's telemetry is lost
        client = ScriptedClient(bind_port=port)
        t0 = time.monotonic()
        assert client.poll(0.5)
        assert time.monotonic() - t0 < 0.45  # repeated every 0.2 s of wall time
        assert client.last_stamp_ms == 0 and client.custom_mode == 4 << 16 | 3 << 24
        client.fly_lockstep(offboard_after_steps=5, until=lambda: not sim.alive)
        sim.join()
    client.close()
    out = sim.summary
    assert out["offboard_engaged"] and out["lockstep_timeouts"] == 0


def test_a_stalled_client_is_waited_for_then_lockstep_resumes():
    summary, client = fly_in_process(
        "hover", seed=1, duration_s=1.0, lockstep_timeout_s=0.3,
        client_kwargs={"offboard_after_steps": 5, "pause_at_ms": 400, "pause_s": 0.5})
    assert summary["lockstep_timeouts"] == 1
    assert 1 <= summary["free_run_steps"] <= 8  # ~0.2 s of real-time pacing, then back
    stamps = client.log.stamps_ms
    after = [s for s in stamps if s > 750]
    assert len(after) >= 8 and set(np.diff(after)) == {50}
    assert summary["offboard_engaged"]


def test_commands_are_answered_like_px4_in_lockstep():
    client = ScriptedClient()
    client.keep_trace = True
    with ServerThread("hover", client.port, duration_s=0.5, max_wall_s=20) as sim:
        assert client.poll(1.0)
        nan = math.nan
        cmd = client.command
        # OFFBOARD without a setpoint stream is refused.
        assert cmd(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink2.MAV_RESULT_DENIED
        # MAVSDK's requests, with NaN in the unused parameters.
        assert cmd(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148, nan, nan, nan, nan, nan, nan) == 0
        assert cmd(mavlink2.MAV_CMD_REQUEST_MESSAGE, 242, nan, nan, nan, nan, nan, nan) == 0
        assert cmd(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 1e6, nan) == 0
        assert cmd(mavlink2.MAV_CMD_REQUEST_MESSAGE, 999, nan) == mavlink2.MAV_RESULT_UNSUPPORTED
        assert cmd(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, 2.0) == \
            mavlink2.MAV_RESULT_UNSUPPORTED
        assert cmd(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert cmd(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink2.MAV_RESULT_DENIED
        client.send(client.mav.command_int_encode(1, 1, 0, 31000, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        client.send(client.mav.timesync_encode(0, 12345))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and 31000 not in dict(client.log.acks):
            client.poll(0.02)
        client.poll(0.05)
        assert dict(client.log.acks)[31000] == mavlink2.MAV_RESULT_UNSUPPORTED
        kinds = {(s, comp, m) for s, comp, m, _ in client.trace}
        assert (1, 1, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION) in kinds
        assert (1, 1, mavlink2.MAVLINK_MSG_ID_HOME_POSITION) in kinds
        assert (1, 1, mavlink2.MAVLINK_MSG_ID_TIMESYNC) in kinds
        # None of that advanced the simulated clock: only setpoints do.
        assert client.last_stamp_ms == 0
        client.fly_lockstep(offboard_after_steps=3, until=lambda: not sim.alive)
        sim.join()
    client.close()
    assert sim.summary["offboard_engaged"]


def test_real_time_mode_streams_at_px4_like_rates():
    client = ScriptedClient()
    client.keep_trace = True
    with ServerThread("static", client.port, lockstep=False, max_wall_s=1.5) as sim:
        while sim.alive:
            client.poll(0.05)
        client.poll(0.05)
    client.close()
    out = sim.summary
    counts: dict[tuple[int, str], int] = {}
    for s, _, m, _ in client.trace:
        name = mavlink2.mavlink_map[m].msgname
        counts[(s, name)] = counts.get((s, name), 0) + 1
    wall = out["wall_time_s"]
    assert abs(out["sim_time_s"] - wall) < 0.1  # real time
    assert counts[(1, "LOCAL_POSITION_NED")] / wall > 40
    assert counts[(1, "ATTITUDE_QUATERNION")] / wall > 40
    assert counts[(1, "ATTITUDE_TARGET")] / wall > 40
    assert counts[(100, "LOCAL_POSITION_NED")] / wall > 80  # mocap rate
    assert 1 <= counts[(1, "HEARTBEAT")] <= 3 and counts[(100, "HEARTBEAT")] >= 1
    assert counts[(1, "SYS_STATUS")] >= 1 and counts[(1, "EXTENDED_SYS_STATE")] >= 5
    assert not out["offboard_engaged"] and out["final_mode"] == "AUTO.LOITER"


def test_cli_telemetry_cut_mismatched_vehicle_and_mocap_rate(tmp_path):
    vehicle = tmp_path / "heavy.toml"
    vehicle.write_text("[dynamics]\nhover_throttle = 0.55\n")  # the client assumes 0.5
    client = ScriptedClient()
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--lockstep", "--scenario", "static",
         "--bind", "127.0.0.1:0", "--target", f"127.0.0.1:{client.port}", "--duration", "1.5",
         "--telemetry-cut-s", "1.0", "--vehicle", str(vehicle), "--log", str(tmp_path / "t.npz"),
         "--mocap-rate-hz", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    out = _fly_until_exit(client, proc, offboard_after_steps=5)
    summary = json.loads(out.strip())
    engaged_ms = 5 * 50 - 50  # OFFBOARD went in on the 5th answered step
    assert max(client.log.stamps_ms) <= engaged_ms + 1000 + 50
    assert summary["duration_s"] == 1.5 and summary["lockstep_timeouts"] == 0
    assert summary["final_pos_ned_m"][2] > -0.99  # the heavier plant sagged below the point
    steps = len(client.log.stamps_ms)
    assert abs(client.log.obstacle_samples - 2.5 * steps) <= 3  # 50 Hz tracks, 20 Hz steps
    log = np.load(tmp_path / "t.npz")
    assert log["vehicle"].shape[1] == 10 and len(log["t_s"]) == len(log["mode"])


def test_every_scenario_plays_back_and_the_paper_ones_threaten_a_hovering_vehicle():
    for name in SCENARIO_NAMES:
        scenario = load_scenario(name)
        summary, _ = fly_in_process(name, seed=0, client_kwargs={"offboard_after_steps": 3})
        assert summary["scenario"] == name
        assert summary["duration_s"] == pytest.approx(scenario.duration_s)
        assert [(o["id"], o["r_obs_m"]) for o in summary["obstacles"]] == \
            [(o.id, o.r_obs_m) for o in scenario.obstacles]
        if name in ("projectile", "pedestrian", "bounce", "multiple"):
            for o in summary["obstacles"]:
                assert o["min_distance_m"] < o["r_obs_m"], (name, o)
                assert o["radius_violations"] >= 1
        elif name == "static":
            assert summary["obstacles"][0]["min_distance_m"] == pytest.approx(1.0, abs=0.05)
            assert summary["radius_violations"] == 0
        assert summary["final_mode"] == "OFFBOARD" and summary["lockstep_timeouts"] == 0


def _fly_until_exit(client, proc, *, offboard_after_steps):
    """Fly the scripted client until the simulator exits; its stdout, after a clean exit."""
    try:
        client.fly_lockstep(offboard_after_steps=offboard_after_steps,
                            until=lambda: proc.poll() is not None)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()
    assert proc.returncode == 0, err
    return out


def test_px4_preset_lockstep_paces_on_attitude_with_position_on_its_own_rate():
    params = VehicleParams.from_preset("px4_sih")
    summary, c = fly_in_process("hover", seed=5, duration_s=2.0, trace=True, params=params,
                                client_kwargs={"offboard_after_steps": 5})
    assert summary["offboard_engaged"] and summary["lockstep_timeouts"] == 0
    assert summary["free_run_steps"] == 0 and summary["frames"]["setpoints_rejected"] == 0
    assert c.pace_msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE
    assert set(np.diff(c.log.stamps_ms)) == {50}  # one handshake per 50 ms step
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE
    att_q = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    lpn = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    vehicle = [(m, t) for s, _, m, t in c.trace if s == 1 and m in (att, att_q, lpn)]
    att_stamps = [t for m, t in vehicle if m == att]
    assert att_stamps == [t for m, t in vehicle if m == att_q]  # the pair, once per step
    pos_stamps = [t for m, t in vehicle if m == lpn]
    span_s = (pos_stamps[-1] - pos_stamps[0]) / 1000.0
    assert (len(pos_stamps) - 1) / span_s == pytest.approx(30.0, abs=1.0)
    assert set(np.diff(pos_stamps)) <= {30, 35}
    # Positions carry their own stamps; at every other handshake the newest is older.
    newest_pos, older = -1, 0
    for m, t in vehicle:
        if m == lpn:
            newest_pos = t
        elif m == att:
            assert newest_pos <= t  # nothing from the future
            older += newest_pos < t
    assert older >= len(att_stamps) // 2 - 1 and older > 10
    x, y, z = summary["final_pos_ned_m"]
    assert math.hypot(x, y) < 0.2 and abs(z + 1.0) < 0.3


def test_cli_vehicle_takes_a_preset_name_or_a_file(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "sim_bridge", "--vehicle", "px4_si"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=30)
    assert proc.returncode == 2 and "px4_si" in proc.stderr and "px4_sih" in proc.stderr
    port = free_udp_port()
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge", "--bind", "127.0.0.1:0", "--target",
         f"127.0.0.1:{port}", "--max-wall-s", "0.5", "--lockstep", "--vehicle", "px4_sih"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip())["final_mode"] == "AUTO.LOITER"
