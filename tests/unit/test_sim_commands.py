"""Stream schedule and SET_MESSAGE_INTERVAL semantics."""

import math

from sim_bridge.autopilot import MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED
from sim_bridge.commands import (
    MOCAP,
    MSG_ATTITUDE_QUATERNION,
    MSG_EXTENDED_SYS_STATE,
    MSG_HEARTBEAT,
    StreamSchedule,
)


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
    assert s.set_interval(32, 10, 0) == MAV_RESULT_ACCEPTED  # LOCAL_POSITION_NED group
    assert s.periods_us[MSG_ATTITUDE_QUATERNION] == 5000  # not faster than the physics
    assert s.set_interval(24, 1e5, 0) == MAV_RESULT_UNSUPPORTED  # GPS_RAW_INT: not simulated
    assert s.set_interval(math.nan, 1e5, 0) == MAV_RESULT_UNSUPPORTED
