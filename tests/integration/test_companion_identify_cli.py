"""`companion identify` as a user runs it: CSV and ULog in, report and TOML config out."""

import dataclasses
import json
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion import config as cfgmod
from companion.controller import planner_config
from companion.identify import IdentifyError, load_log, series_from_ulog
from mavlink_io import frames
from tests.unit.test_identify import excitation, plant, stamps

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "px4-sih-throw-excerpt.csv"


def identify(*args):
    return subprocess.run([sys.executable, "-m", "companion", "identify", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_px4_log_excerpt_gives_a_config_the_companion_loads(tmp_path):
    out = tmp_path / "identified.toml"
    res = identify(EXCERPT, "--out", out)
    assert res.returncode == 0, res.stderr
    assert "roll" in res.stdout and "delay" in res.stdout
    doc = tomllib.loads(out.read_text())
    assert 80.0 <= doc["delay"]["initial_latency_ms"] <= 200.0  # PX4 SITL: about 0.12 s
    assert 0.3 <= doc["planner"]["k_phi"] <= 1.5
    assert 0.45 <= doc["thrust"]["hover_throttle"] <= 0.55
    # companion.config has no [delay] section yet: load the rest.
    rest = {k: v for k, v in doc.items() if k != "delay"}
    cfg = cfgmod.from_mapping(rest)
    pcfg = planner_config(cfg)
    assert pcfg.tau_phi_s == doc["planner"]["tau_phi_s"]
    assert tuple(pcfg.drag_1_s) == tuple(doc["planner"]["drag_1_s"])
    assert cfg.thrust.hover_throttle == doc["thrust"]["hover_throttle"]
    if "delay" in {f.name for f in dataclasses.fields(cfgmod.CompanionConfig)}:
        assert cfgmod.load(out).delay.initial_latency_ms == doc["delay"]["initial_latency_ms"]


def test_json_report(tmp_path):
    res = identify(EXCERPT, "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["identified"]["roll"] and rep["identified"]["pitch"]
    assert rep["roll"]["r2"] > 0.9 and rep["roll"]["rms_rad"] < 0.02
    assert set(rep["config"]) == {"planner", "thrust", "delay"}


@pytest.mark.parametrize("case", ["missing", "columns", "no_offboard", "garbage", "json"])
def test_bad_input_exits_2_with_one_line(tmp_path, case):
    log = tmp_path / "log.csv"
    if case == "columns":
        log.write_text("time_s,safety_state\n0.0,2\n0.05,2\n")
    elif case == "no_offboard":
        lines = EXCERPT.read_text().splitlines()
        cols = lines[0].split(",")
        k = cols.index("safety_state")
        rows = [",".join("1" if i == k else v for i, v in enumerate(r.split(",")))
                for r in lines[1:]]
        log.write_text("\n".join([lines[0], *rows]) + "\n")
    elif case == "garbage":
        log.write_bytes(b"ULog\x01\x12\x35 this is not a ulog")
    elif case == "json":
        log.write_text(json.dumps({"rows": 3, "codes": {"a": 1, "b": 2}}, indent=2))
    res = identify(log, "--out", tmp_path / "x.toml")
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "LOG" in res.stderr
    assert not (tmp_path / "x.toml").exists()


# -- ULog: a minimal writer of the format pyulog reads ----------------------------------------

def _msg(kind, payload):
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path, topics):
    """topics: {name: (format list [(type, field)], rows of tuples)}; first field timestamp."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    codes = {"uint64_t": "Q", "float": "f", "uint8_t": "B"}
    packers = {}
    for name, (fields, _) in topics.items():
        fmt = "".join(f"{t} {f};" for t, f in fields)
        out += _msg("F", f"{name}:{fmt}".encode())
    items = []
    for msg_id, (name, (fields, rows)) in enumerate(topics.items()):
        out += _msg("A", struct.pack("<BH", 0, msg_id) + name.encode())
        code = "<" + "".join(codes[t.split("[")[0]] * (int(t.split("[")[1][:-1]) if "[" in t
                                                       else 1) for t, _ in fields)
        packers[name] = code
        for row in rows:
            items.append((row[0], _msg("D", struct.pack("<H", msg_id)
                                       + struct.pack(code, *row))))
    for _, b in sorted(items, key=lambda x: x[0]):
        out += b
    Path(path).write_bytes(bytes(out))


def synthetic_ulog(path, *, delay_s, nav_state=14):
    t = stamps(20.0, seed=21) + 1.0
    roll_cmd, pitch_cmd = excitation(t, seed=21), excitation(t, seed=22)
    roll = plant(t, roll_cmd, delay_s=delay_s, tau_s=0.2, gain=0.8, seed=21)
    pitch = plant(t, pitch_cmd, delay_s=delay_s, tau_s=0.2, gain=0.8, seed=22)
    us = (t * 1e6).astype(np.int64)
    q_d = [frames.quat_from_euler_zyx(r, p, 0.0) for r, p in zip(roll_cmd, pitch_cmd, strict=True)]
    q = [frames.quat_from_euler_zyx(r, p, 0.0) for r, p in zip(roll, pitch, strict=True)]
    topics = {
        "vehicle_attitude": ([("uint64_t", "timestamp"), ("float[4]", "q")],
                             [(int(u), *map(float, qi)) for u, qi in zip(us, q, strict=True)]),
        "vehicle_attitude_setpoint": (
            [("uint64_t", "timestamp"), ("float[4]", "q_d"), ("float[3]", "thrust_body")],
            [(int(u), *map(float, qi), 0.0, 0.0, -0.5) for u, qi in zip(us, q_d, strict=True)]),
        "vehicle_local_position": (
            [("uint64_t", "timestamp"), ("float", "vx"), ("float", "vy"), ("float", "vz")],
            [(int(u), 0.0, 0.0, 0.0) for u in us]),
        "vehicle_status": ([("uint64_t", "timestamp"), ("uint8_t", "nav_state")],
                           [(int(us[0]) - 1000, nav_state)]),
    }
    write_ulog(path, topics)
    return roll_cmd, pitch_cmd


def test_ulog_loader_reads_attitude_in_the_planner_frame(tmp_path):
    path = tmp_path / "flight.ulg"
    roll_cmd, pitch_cmd = synthetic_ulog(path, delay_s=0.1)
    series = load_log(path)
    assert series.source == "PX4 ULog"
    # Planner pitch is minus PX4's; roll is the same (yaw is zero here).
    np.testing.assert_allclose(series.cmd_phi_rad, roll_cmd, atol=1e-5)
    np.testing.assert_allclose(series.cmd_theta_rad, -pitch_cmd, atol=1e-5)
    np.testing.assert_allclose(series.throttle, 0.5)


def test_ulog_identify_recovers_the_delay(tmp_path):
    path = tmp_path / "flight.ulg"
    synthetic_ulog(path, delay_s=0.1)
    res = identify(path, "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["config"]["delay"]["initial_latency_ms"] == pytest.approx(100.0, abs=20.0)
    assert rep["config"]["planner"]["k_phi"] == pytest.approx(0.8, rel=0.1)


def test_ulog_without_offboard_is_an_error(tmp_path):
    path = tmp_path / "flight.ulg"
    synthetic_ulog(path, delay_s=0.1, nav_state=4)
    res = identify(path)
    assert res.returncode == 2 and "no OFFBOARD part" in res.stderr


def test_ulog_loader_on_an_object_with_pyulogs_interface():
    class Topic:
        def __init__(self, name, data):
            self.name, self.data, self.multi_id = name, data, 0

    class Log:
        def __init__(self):
            self.data_list = [Topic("vehicle_attitude", {"timestamp": np.array([0, 1])})]

    with pytest.raises(IdentifyError, match="vehicle_attitude_setpoint"):
        series_from_ulog(Log())
