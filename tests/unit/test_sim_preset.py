"""The PX4 SIH preset: loading, its attitude response against the logged PX4 figures, its
telemetry rates and SET_MESSAGE_INTERVAL on the server."""

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.metrics import HOLD_BAND_HZ, lag_and_gain
from sim_bridge.cli import build_parser
from sim_bridge.commands import (
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_ATTITUDE_TARGET,
    MSG_LOCAL_POSITION_NED,
)
from sim_bridge.core import AttitudeSetpoint, SimCore
from sim_bridge.rotation import quat_from_euler
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig, SimServer
from sim_bridge.vehicle import VehicleParams, preset_names, throttle_from_thrust

PX4 = VehicleParams.from_preset("px4_sih")
VEHICLE_IDS = (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED,
               MSG_ATTITUDE_TARGET)


def test_preset_loads_by_name_and_by_path(tmp_path):
    assert "px4_sih" in preset_names()
    assert VehicleParams.load("px4_sih") == PX4
    assert PX4.attitude_model == "cascaded" and PX4.command_latency_ms > 0
    assert PX4.attitude_rate_hz == 100.0 and PX4.local_position_rate_hz == 30.0
    assert 0.45 <= PX4.hover_throttle <= 0.6
    copy = tmp_path / "mine.toml"
    copy.write_text("[dynamics]\nattitude_model = 'cascaded'\nhover_throttle = 0.55\n")
    mine = VehicleParams.load(copy)
    assert mine.attitude_model == "cascaded" and mine.hover_throttle == 0.55
    assert VehicleParams.load(None) == VehicleParams.from_toml()
    with pytest.raises(ValueError, match="nope"):
        VehicleParams.from_preset("nope")
    with pytest.raises(ValueError, match="neither a preset"):
        VehicleParams.load(tmp_path / "missing.toml")
    assert build_parser().parse_args(["--vehicle", "px4_sih"]).vehicle == "px4_sih"


def drive(params, t_s, roll_cmd, pitch_cmd):
    """Fly OFFBOARD with one setpoint per row (at the row times); the roll at each row."""
    scen = dataclasses.replace(load_scenario("hover"), vehicle_pos_ned_m=(0.0, 0.0, -500.0))
    core = SimCore(scen, params, seed=0)
    g = params.gravity_m_s2
    level = AttitudeSetpoint(quat_from_euler(0.0, 0.0, 0.0), throttle_from_thrust(g, params))
    core.step(0.1, level)
    assert core.autopilot.set_mode_command(core.t_s, core.state, 1, 6, 0) == 0
    core.step(0.5, level)
    base_us = core.t_us
    rows_us = np.round((t_s - t_s[0]) * 1e6 / core.dt_us).astype(int) * core.dt_us
    roll, pitch = [], []
    for k, row_us in enumerate(rows_us):
        while core.t_us < base_us + row_us:
            core.substep()
        roll.append(core.state.roll_rad)
        pitch.append(core.state.pitch_rad)
        thrust = g / (math.cos(roll_cmd[k]) * math.cos(pitch_cmd[k]))
        core.step(0.0, AttitudeSetpoint(quat_from_euler(roll_cmd[k], pitch_cmd[k], 0.0),
                                        throttle_from_thrust(thrust, params)))
    return np.array(roll), np.array(pitch)


def hold_like_command(seconds=40.0, seed=4):
    """Rows at the companion's irregular ~20 Hz; a command ringing like the PX4 holds."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.choice([0.032, 0.04, 0.064], size=round(seconds / 0.048)))
    roll = (0.02 * np.sin(2 * np.pi * 0.25 * t) + 0.03 * np.sin(2 * np.pi * 0.8 * t + 1.0)
            + 0.06 * np.sin(2 * np.pi * 1.5 * t + 2.0))
    pitch = 0.5 * np.roll(roll, 40)
    return t, roll, pitch


def test_preset_follows_like_px4_sih_about_250_ms_late_at_0_6_in_the_hold_band():
    t, roll_cmd, pitch_cmd = hold_like_command()
    roll, pitch = drive(PX4, t, roll_cmd, pitch_cmd)
    for cmd, meas in ((roll_cmd, roll), (pitch_cmd, pitch)):
        lag, gain = lag_and_gain(t, cmd, meas)
        band_lag, band_gain = lag_and_gain(t, cmd, meas, band_hz=HOLD_BAND_HZ)
        assert 0.22 < lag < 0.28 and 0.22 < band_lag < 0.28
        assert 0.5 < gain < 0.7 and 0.5 < band_gain < 0.75
    # The Crazyflie default is a different vehicle: shorter lag, higher gain at 1.5 Hz.
    roll_cf, _ = drive(VehicleParams.from_toml(), t, roll_cmd, pitch_cmd)
    lag_cf, gain_cf = lag_and_gain(t, roll_cmd, roll_cf)
    assert lag_cf < 0.2 and gain_cf < 0.45


def test_preset_delays_the_setpoint_by_its_command_latency():
    t = np.arange(0.0, 1.0, 0.05)
    roll_cmd = np.where(t >= 0.2, 0.2, 0.0)
    roll, _ = drive(PX4, t, roll_cmd, np.zeros_like(t))
    after = roll[t >= 0.2]
    assert after[0] == 0.0 and after[1] == pytest.approx(0.0, abs=2e-4)  # 50 ms < latency
    assert roll[-1] == pytest.approx(0.2, abs=0.01)


def test_preset_hold_recovers_from_an_offset():
    scen = dataclasses.replace(load_scenario("hover"), vehicle_pos_ned_m=(0.0, 0.0, -5.0))
    core = SimCore(scen, PX4, seed=0)
    core.state.pos_ned_m[:2] = (1.0, -1.0)
    core.step(20.0)
    assert np.hypot(*core.state.pos_ned_m[:2]) < 0.05
    assert core.state.pos_ned_m[2] == pytest.approx(-5.0, abs=0.05)


# ------------------------------------------------------------------------- telemetry
@pytest.fixture
def server():
    made = []

    def make(params=PX4, **config):
        cfg = ServerConfig(bind=("127.0.0.1", 0), target=("127.0.0.1", 9), **config)
        srv = SimServer(load_scenario("hover"), params, cfg)
        srv.sent = []
        srv._enqueue = lambda data, tracks=False: srv.sent.append(data)
        srv._reply = lambda data, addr: srv.sent.append(data)
        made.append(srv)
        return srv

    yield make
    for srv in made:
        srv.close()


def vehicle_counts(frames):
    counts = dict.fromkeys(VEHICLE_IDS, 0)
    for data in frames:
        if data[5] == 1 and data[7] in counts:
            counts[data[7]] += 1
    return counts


def run_real_time(srv, seconds, warm_up_s=0.5):
    """Vehicle messages per id over ``seconds`` of simulated time, after a warm-up."""
    for _ in range(round(warm_up_s * 1e6 / srv.core.dt_us)):
        srv._substep()
    start = len(srv.sent)
    for _ in range(round(seconds * 1e6 / srv.core.dt_us)):
        srv._substep()
    return vehicle_counts(srv.sent[start:])


def test_preset_streams_at_px4_rates_over_a_simulated_second(server):
    srv = server(PX4)
    assert run_real_time(srv, 1.0) == {MSG_ATTITUDE_QUATERNION: 100, MSG_ATTITUDE: 100,
                                       MSG_LOCAL_POSITION_NED: 30, MSG_ATTITUDE_TARGET: 50}
    crazyflie = server(VehicleParams.from_toml())
    assert set(run_real_time(crazyflie, 1.0).values()) == {50}


def test_set_message_interval_is_acked_and_changes_the_rate(server):
    srv = server(PX4)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    parser = mavlink2.MAVLink(None)
    frame = mav.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                    MSG_LOCAL_POSITION_NED, 1e5, 0, 0, 0, 0, 0).pack(mav)
    (msg,) = parser.parse_buffer(bytes(frame))
    srv._handle(msg, ("127.0.0.1", 9))
    (ack,) = parser.parse_buffer(srv.sent[-1])
    assert ack.get_type() == "COMMAND_ACK"
    assert ack.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    counts = run_real_time(srv, 1.0)
    assert counts[MSG_LOCAL_POSITION_NED] == 10 and counts[MSG_ATTITUDE] == 100
