"""PX4 mode numbers and the typed records."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import (
    CommandDenied,
    CommandTimeout,
    ObstacleMeasurement,
    VehicleState,
    px4_mode_name,
    px4_mode_numbers,
)

CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def custom_mode(main, sub=0):
    return (main << 16) | (sub << 24)


@pytest.mark.parametrize(
    ("main", "sub", "name"),
    [(1, 0, "MANUAL"), (2, 0, "ALTCTL"), (3, 0, "POSCTL"), (4, 3, "AUTO.LOITER"),
     (4, 6, "AUTO.LAND"), (4, 2, "AUTO.TAKEOFF"), (4, 4, "AUTO.MISSION"), (4, 5, "AUTO.RTL"),
     (6, 0, "OFFBOARD"), (7, 0, "STABILIZED"), (5, 0, "ACRO")],
)
def test_px4_custom_mode_names(main, sub, name):
    assert px4_mode_name(CUSTOM, custom_mode(main, sub)) == name
    assert px4_mode_numbers(name) == (main, sub)


def test_mode_aliases_and_unknowns():
    assert px4_mode_numbers("HOLD") == (4, 3)
    assert px4_mode_numbers("LAND") == (4, 6)
    assert px4_mode_numbers("offboard") == (6, 0)
    assert px4_mode_name(0, custom_mode(6)) == "UNKNOWN"  # custom mode flag not set
    assert px4_mode_name(CUSTOM, custom_mode(42)) == "UNKNOWN"
    assert px4_mode_name(CUSTOM, custom_mode(4, 99)) == "AUTO"
    for bad in ("WARP", "AUTO.NOWHERE", "", 6):
        with pytest.raises(ValueError, match="mode"):
            px4_mode_numbers(bad)


@given(st.integers(0, 255), st.integers(0, 2**32 - 1))
def test_any_heartbeat_decodes_to_a_name(base_mode, custom):
    assert isinstance(px4_mode_name(base_mode, custom), str)


def test_command_errors_name_the_command_and_result():
    denied = CommandDenied(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_DENIED)
    assert "MAV_CMD_DO_SET_MODE" in str(denied) and "MAV_RESULT_DENIED" in str(denied)
    assert (denied.command, denied.result) == (176, 2)
    timeout = CommandTimeout(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 3, 0.5)
    assert "3 attempts" in str(timeout) and timeout.attempts == 3


def test_vehicle_state_is_frozen_with_read_only_arrays():
    s = VehicleState(1000, [1, 2, 3], (0, 0, 0), 0.1, 0.2, 0.3, True, "OFFBOARD", False, 5.0)
    assert s.t_s == 1.0 and s.pos_nwu_m.dtype == float
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.mode = "AUTO.LAND"
    with pytest.raises(ValueError):
        s.pos_nwu_m[0] = 0.0
    with pytest.raises(ValueError, match="vel_nwu_m_s"):
        VehicleState(0, [1, 2, 3], [0, 0], 0, 0, 0, False, "UNKNOWN", True, 0.0)


def test_obstacle_measurement_defaults_to_the_sender_clock():
    src = np.array([1.0, 2.0, 3.0])
    m = ObstacleMeasurement(100, 2.5, src, 7.0)
    src[0] = 9.0  # the record keeps its own copy
    assert m.t_vehicle_s == 2.5 and m.pos_nwu_m[0] == 1.0 and not m.from_tracks_link
    assert ObstacleMeasurement(100, 2.5, src, 7.0, t_vehicle_s=4.0).t_vehicle_s == 4.0
