"""Modes, arming, offboard gating, setpoint validation and the loss failsafe."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.autopilot import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    Autopilot,
    Mode,
)
from sim_bridge.core import AttitudeSetpoint, SimCore
from sim_bridge.rotation import euler_from_quat, quat_from_euler
from sim_bridge.scenario import load_scenario
from sim_bridge.vehicle import VehicleParams, VehicleState

P = VehicleParams.from_toml()
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


def make_core(name="hover"):
    return SimCore(load_scenario(name), P, seed=1)


def feed(core, seconds, q=LEVEL_Q, throttle=0.5, every_s=0.05):
    """Stream setpoints every ``every_s`` while stepping; returns the core."""
    steps = round(seconds / every_s)
    for _ in range(steps):
        assert core.step(every_s, AttitudeSetpoint(q, throttle)) is True
    return core


def test_custom_mode_encoding_is_px4s():
    assert Mode.HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert Mode.LAND.custom_mode == (4 << 16) | (6 << 24)
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.from_main_sub(4, 3) is Mode.HOLD
    assert Mode.from_main_sub(6, 0) is Mode.OFFBOARD
    assert Mode.from_main_sub(3, 0) is None  # POSCTL: not simulated


def test_starts_armed_airborne_in_hold_and_holds_the_point():
    core = make_core()
    ap = core.autopilot
    assert ap.armed and ap.mode is Mode.HOLD
    core.step(5.0)
    np.testing.assert_allclose(core.state.pos_ned_m, [0.0, 0.0, -1.0], atol=0.01)
    assert not ap.landed(core.state)


def test_hold_recovers_from_an_offset():
    core = make_core()
    core.state.pos_ned_m = np.array([0.4, -0.3, -1.3])
    core.step(10.0)
    np.testing.assert_allclose(core.state.pos_ned_m, [0.0, 0.0, -1.0], atol=0.03)


def test_offboard_refused_without_recent_setpoints():
    core = make_core()
    ap = core.autopilot
    assert ap.set_mode_command(core.t_s, core.state, 1, 6, 0) == MAV_RESULT_DENIED
    feed(core, 0.5)
    core.step(1.2)  # setpoints now 1.2 s old
    assert ap.set_mode_command(core.t_s, core.state, 1, 6, 0) == MAV_RESULT_DENIED
    feed(core, 0.3)
    # MAVSDK sends 129 (custom mode | armed) and NaN for the unused sub mode.
    assert ap.set_mode_command(core.t_s, core.state, 129, 6, math.nan) == MAV_RESULT_ACCEPTED
    assert ap.mode is Mode.OFFBOARD and ap.offboard_engaged_s == pytest.approx(core.t_s)


def test_set_mode_without_custom_flag_or_unknown_mode_is_unsupported():
    core = make_core()
    ap = core.autopilot
    assert ap.set_mode_command(0.0, core.state, 0, 4, 6) == MAV_RESULT_UNSUPPORTED
    assert ap.set_mode_command(0.0, core.state, 1, 3, 0) == MAV_RESULT_UNSUPPORTED
    assert ap.set_mode_command(0.0, core.state, 1, 4, 6) == MAV_RESULT_ACCEPTED
    assert ap.mode is Mode.LAND


def test_offboard_applies_the_commanded_attitude():
    core = make_core()
    feed(core, 0.2)
    core.autopilot.set_mode_command(core.t_s, core.state, 1, 6, 0)
    q = quat_from_euler(0.0, -0.15, 0.3)
    throttle = 0.5 / math.sqrt(math.cos(0.15))
    feed(core, 2.0, q=q, throttle=throttle)
    s = core.state
    assert s.pitch_rad == pytest.approx(-0.15, abs=0.02)
    assert s.yaw_rad == pytest.approx(0.3, abs=0.01)
    heading = np.array([math.cos(0.3), math.sin(0.3)])
    v = s.vel_ned_m_s[:2]
    assert v @ heading > 0.8  # flies along its nose
    assert abs(heading[0] * v[1] - heading[1] * v[0]) < 0.05
    assert abs(s.vel_ned_m_s[2]) < 0.1


def test_setpoint_loss_goes_hold_then_land_then_disarms():
    core = make_core()
    ap = core.autopilot
    feed(core, 0.5)
    ap.set_mode_command(core.t_s, core.state, 1, 6, 0)
    feed(core, 1.0)
    t_last = ap.last_setpoint_s
    core.step(0.9)
    assert ap.mode is Mode.OFFBOARD
    core.step(0.2)
    assert ap.mode is Mode.HOLD
    loss_t = next(t for t, e in ap.events if "setpoints lost" in e)
    assert loss_t - t_last == pytest.approx(P.setpoint_timeout_s, abs=0.01)
    core.step(P.failsafe_hold_s - 0.3)
    assert ap.mode is Mode.HOLD
    core.step(0.2)
    assert ap.mode is Mode.LAND
    core.step(1.0 / P.land_speed_m_s + 1.0)
    assert core.state.on_ground and ap.landed(core.state)
    core.step(P.auto_disarm_s + 0.1)
    assert not ap.armed


def test_commanded_hold_is_not_a_failsafe():
    core = make_core()
    ap = core.autopilot
    feed(core, 0.5)
    ap.set_mode_command(core.t_s, core.state, 1, 6, 0)
    feed(core, 0.5)
    assert ap.set_mode_command(core.t_s, core.state, 1, 4, 3) == MAV_RESULT_ACCEPTED
    core.step(P.failsafe_hold_s + 2.0)
    assert ap.mode is Mode.HOLD


def test_arm_disarm_rules():
    core = make_core()
    ap = core.autopilot
    assert ap.arm_command(0.0, core.state, 0, 0) == MAV_RESULT_DENIED  # in the air
    assert ap.armed
    assert ap.arm_command(0.0, core.state, 0, 21196) == MAV_RESULT_ACCEPTED  # forced
    assert not ap.armed
    core.step(1.0)
    assert core.state.vel_ned_m_s[2] > 5.0 or core.state.on_ground  # falling
    core.step(1.0)
    assert core.state.on_ground
    assert ap.arm_command(0.0, core.state, 1, math.nan) == MAV_RESULT_ACCEPTED
    assert ap.armed
    assert ap.arm_command(0.0, core.state, 0, math.nan) == MAV_RESULT_ACCEPTED  # on ground


@pytest.mark.parametrize(
    ("q", "thrust", "mask", "reason"),
    [
        ((math.nan, 0.0, 0.0, 0.0), 0.5, 7, "q_not_finite"),
        ((0.0, 0.0, 0.0, 0.0), 0.5, 7, "q_not_unit"),
        ((3.0, 0.0, 0.0, 0.0), 0.5, 7, "q_not_unit"),
        (LEVEL_Q, 1.5, 7, "thrust_out_of_range"),
        (LEVEL_Q, -0.1, 7, "thrust_out_of_range"),
        (LEVEL_Q, math.inf, 7, "thrust_out_of_range"),
        (LEVEL_Q, math.nan, 7, "thrust_out_of_range"),
    ],
)
def test_bad_setpoints_are_ignored_and_counted(q, thrust, mask, reason):
    ap = Autopilot(P, [0.0, 0.0, -1.0])
    assert ap.handle_setpoint(0.0, mask, q, (0.0, 0.0, 0.0), thrust) is False
    assert ap.setpoints_rejected == 1 and ap.reject_reasons == {reason: 1}
    assert ap.last_setpoint_s is None  # a rejected setpoint does not feed OFFBOARD


def test_rejected_setpoint_never_applied_in_offboard():
    core = make_core()
    ap = core.autopilot
    feed(core, 0.3)
    ap.set_mode_command(core.t_s, core.state, 1, 6, 0)
    feed(core, 0.3)
    before = ap.setpoints_applied
    ap.handle_setpoint(core.t_s, 7, LEVEL_Q, (0, 0, 0), 2.0)  # would be a huge climb
    core.step(0.3)
    assert ap.setpoints_applied == before
    assert ap.last_command.thrust_m_s2 == pytest.approx(P.gravity_m_s2)


def test_type_mask_ignores_fields():
    core = make_core()
    ap = core.autopilot
    # Thrust ignored (bit 6): NaN thrust is fine, the previous thrust stays.
    assert ap.handle_setpoint(0.0, 7 | 64, LEVEL_Q, (0, 0, 0), math.nan)
    # Attitude ignored (bit 7): NaN quaternion is fine, body rates used instead.
    assert ap.handle_setpoint(0.0, 128, (math.nan,) * 4, (0.0, 0.2, 0.0), 0.5)
    feed(core, 0.2)
    ap.set_mode_command(core.t_s, core.state, 1, 6, 0)
    for _ in range(10):
        ap.handle_setpoint(core.t_s, 128 | 1 | 4, (math.nan,) * 4, (0.0, 0.2, 0.0), 0.5)
        core.step(0.05)
    assert ap.last_command.pitch_rad == pytest.approx(0.1, abs=0.02)


def test_attitude_target_echo_matches_command():
    ap = Autopilot(P, [0.0, 0.0, -1.0])
    state = VehicleState(pos_ned_m=np.array([0.0, 0.0, -1.0]))
    ap.update(0.0, 0.005, state)
    q, throttle = ap.target_quaternion_and_throttle()
    assert throttle == pytest.approx(0.5, abs=1e-6)
    assert euler_from_quat(q) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_command_latency_delays_application():
    params = VehicleParams(command_latency_ms=100.0)
    core = SimCore(load_scenario("hover"), params)
    ap = core.autopilot
    feed(core, 0.2)
    ap.set_mode_command(core.t_s, core.state, 1, 6, 0)
    t0 = core.t_s
    ap.handle_setpoint(t0, 7, quat_from_euler(0.3, 0.0, 0.0), (0, 0, 0), 0.5)
    core.step(0.05)
    assert ap.last_command.roll_rad == 0.0
    core.step(0.1)
    assert ap.last_command.roll_rad == pytest.approx(0.3)


@settings(max_examples=300, deadline=None)
@given(
    q=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=4,
               max_size=4),
    thrust=st.floats(allow_nan=True, allow_infinity=True, width=32),
    mask=st.integers(0, 255),
)
def test_any_setpoint_is_either_applied_valid_or_rejected_and_counted(q, thrust, mask):
    ap = Autopilot(P, [0.0, 0.0, -1.0])
    ok = ap.handle_setpoint(0.0, mask, q, (0.0, 0.0, 0.0), thrust)
    assert ap.setpoints_applied + ap.setpoints_rejected == 1
    if ok and not mask & 64:
        assert 0.0 <= thrust <= 1.0
    if ok and not mask & 128:
        assert all(math.isfinite(c) for c in q)
    state = VehicleState(pos_ned_m=np.array([0.0, 0.0, -1.0]))
    ap.mode = Mode.OFFBOARD
    cmd = ap.update(0.0, 0.005, state)
    assert all(math.isfinite(v) for v in (cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad,
                                          cmd.thrust_m_s2))


def test_step_reports_a_rejected_command_and_validates_dt():
    core = make_core()
    assert core.step(0.05, AttitudeSetpoint(LEVEL_Q, 1.2)) is False
    assert core.step(0.05) is None
    with pytest.raises(ValueError, match="dt_s"):
        core.step(-1.0)
