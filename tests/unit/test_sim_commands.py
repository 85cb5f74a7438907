"""Stream schedule and SET_MESSAGE_INTERVAL semantics."""

import math

import pytest

from sim_bridge.autopilot import MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED
from sim_bridge.commands import (
    ATTITUDE_TARGET_STREAM,
    MOCAP,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_ATTITUDE_TARGET,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    StreamSchedule,
)

PX4_RATES = {MSG_ATTITUDE_QUATERNION: 100.0, MSG_ATTITUDE: 100.0, MSG_LOCAL_POSITION_NED: 30.0}


def count(schedule, key, seconds, dt_us=5000):
    return sum(key in schedule.due(t) for t in range(0, round(seconds * 1e6), dt_us))


def test_default_rates_real_time_and_lockstep():
    rt = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=False,
                        min_period_us=5000)
    assert count(rt, MSG_ATTITUDE_QUATERNION, 1.0) == 50
    rt2 = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=False,
                         min_period_us=5000)
    assert count(rt2, MOCAP, 1.0) == 100
    ls = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=True,
                        min_period_us=5000)
    assert count(ls, MSG_ATTITUDE_QUATERNION, 1.0) == 0  # once per control step instead
    ls2 = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=True,
                         min_period_us=5000)
    assert count(ls2, MSG_HEARTBEAT, 3.0) == 3


def test_set_message_interval_disable_default_and_clamp():
    s = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=False,
                       min_period_us=5000)
    assert s.set_interval(MSG_EXTENDED_SYS_STATE, 1e6, 0) == MAV_RESULT_ACCEPTED
    assert s.periods_us[MSG_EXTENDED_SYS_STATE] == 1_000_000
    assert s.set_interval(MSG_EXTENDED_SYS_STATE, -1, 0) == MAV_RESULT_ACCEPTED
    assert count(s, MSG_EXTENDED_SYS_STATE, 2.0) == 0
    assert s.set_interval(MSG_EXTENDED_SYS_STATE, 0, 0) == MAV_RESULT_ACCEPTED
    assert s.periods_us[MSG_EXTENDED_SYS_STATE] == s.defaults_us[MSG_EXTENDED_SYS_STATE]
    assert s.set_interval(32, 10, 0) == MAV_RESULT_ACCEPTED  # LOCAL_POSITION_NED alone
    assert s.periods_us[MSG_LOCAL_POSITION_NED] == 5000  # not faster than the physics
    assert s.periods_us[MSG_ATTITUDE_QUATERNION] == 20_000
    assert s.set_interval(24, 1e5, 0) == MAV_RESULT_UNSUPPORTED  # GPS_RAW_INT: not simulated
    assert s.set_interval(math.nan, 1e5, 0) == MAV_RESULT_UNSUPPORTED


def px4_schedule(lockstep):
    return StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=lockstep,
                          min_period_us=5000, vehicle_rates_hz=PX4_RATES)


def test_per_message_vehicle_rates_in_real_time():
    s = px4_schedule(False)
    counts = dict.fromkeys((MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED,
                            MSG_ATTITUDE_TARGET), 0)
    for t in range(0, 1_000_000, 5000):
        for key in s.due(t):
            if key in counts:
                counts[key] += 1
    assert counts == {MSG_ATTITUDE_QUATERNION: 100, MSG_ATTITUDE: 100,
                      MSG_LOCAL_POSITION_NED: 30, MSG_ATTITUDE_TARGET: 50}
    assert s.per_step() == ()


def test_lockstep_keeps_the_handshake_per_step_and_position_on_its_own_rate():
    s = px4_schedule(True)
    assert s.per_step() == (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_ATTITUDE_TARGET)
    assert s.handshake_msg_id == MSG_ATTITUDE
    assert count(s, MSG_LOCAL_POSITION_NED, 1.0) == 30
    # The default vehicle: everything per step, the position closes the step.
    d = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=True,
                       min_period_us=5000)
    assert d.per_step() == (MSG_ATTITUDE_QUATERNION, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED,
                            MSG_ATTITUDE_TARGET)
    assert d.handshake_msg_id == MSG_LOCAL_POSITION_NED


def test_set_message_interval_changes_one_vehicle_rate():
    s = px4_schedule(False)
    assert s.set_interval(MSG_LOCAL_POSITION_NED, 1e6 / 10, 0) == MAV_RESULT_ACCEPTED
    assert s.set_interval(MSG_ATTITUDE, 1e6 / 20, 0) == MAV_RESULT_ACCEPTED
    seen = {MSG_LOCAL_POSITION_NED: 0, MSG_ATTITUDE: 0, MSG_ATTITUDE_QUATERNION: 0}
    for t in range(0, 1_000_000, 5000):
        for key in s.due(t):
            if key in seen:
                seen[key] += 1
    assert seen == {MSG_LOCAL_POSITION_NED: 10, MSG_ATTITUDE: 20, MSG_ATTITUDE_QUATERNION: 100}
    assert s.set_interval(MSG_LOCAL_POSITION_NED, 0, 0) == MAV_RESULT_ACCEPTED
    assert s.periods_us[MSG_LOCAL_POSITION_NED] == round(1e6 / 30)  # the vehicle's default


def test_set_message_interval_in_lockstep():
    s = px4_schedule(True)
    # The handshake messages stay once per step, whatever is asked.
    assert s.set_interval(MSG_ATTITUDE_QUATERNION, 1e6, 0) == MAV_RESULT_ACCEPTED
    assert s.set_interval(MSG_ATTITUDE, -1, 0) == MAV_RESULT_ACCEPTED
    assert MSG_ATTITUDE in s.per_step() and MSG_ATTITUDE_QUATERNION in s.per_step()
    # The position follows its own schedule; -1 stops it, 0 restores 30 Hz.
    assert s.set_interval(MSG_LOCAL_POSITION_NED, 1e5, 0) == MAV_RESULT_ACCEPTED
    assert count(s, MSG_LOCAL_POSITION_NED, 1.0) == 10
    assert s.set_interval(MSG_LOCAL_POSITION_NED, -1, 0) == MAV_RESULT_ACCEPTED
    assert count(s, MSG_LOCAL_POSITION_NED, 1.0) == 0
    assert MSG_LOCAL_POSITION_NED not in s.per_step()
    assert s.set_interval(MSG_LOCAL_POSITION_NED, 0, 0) == MAV_RESULT_ACCEPTED
    assert count(s, MSG_LOCAL_POSITION_NED, 1.0) == 30
    # Per-step messages stay per step (the default vehicle's position among them); a rate
    # asked for ATTITUDE_TARGET adds its stream within the step, as PX4 streams it.
    assert count(s, ATTITUDE_TARGET_STREAM, 1.0) == 0  # not before it is asked for
    assert s.set_interval(MSG_ATTITUDE_TARGET, 2e4, 0) == MAV_RESULT_ACCEPTED
    assert MSG_ATTITUDE_TARGET in s.per_step()
    assert count(s, ATTITUDE_TARGET_STREAM, 1.0) == 50
    assert s.set_interval(MSG_ATTITUDE_TARGET, -1, 0) == MAV_RESULT_ACCEPTED
    assert count(s, ATTITUDE_TARGET_STREAM, 1.0) == 0 and MSG_ATTITUDE_TARGET in s.per_step()
    d = StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=True,
                       min_period_us=5000)
    assert d.set_interval(MSG_LOCAL_POSITION_NED, 2e4, 0) == MAV_RESULT_ACCEPTED
    assert count(d, MSG_LOCAL_POSITION_NED, 1.0) == 0
    assert d.handshake_msg_id == MSG_LOCAL_POSITION_NED


def test_vehicle_rates_are_validated():
    with pytest.raises(ValueError, match="vehicle_rates_hz"):
        StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=False,
                       min_period_us=5000, vehicle_rates_hz={MSG_HEARTBEAT: 1.0})
    with pytest.raises(ValueError, match="vehicle_rates_hz"):
        StreamSchedule(telemetry_rate_hz=50, mocap_rate_hz=100, lockstep=False,
                       min_period_us=5000, vehicle_rates_hz={MSG_ATTITUDE: -1.0})
