"""Safety state machine and the last command check."""

import math

import numpy as np
import pytest

from companion.safety import FlightState, SafetyStateMachine, command_problem

U_MIN = np.array([5.0, -0.35, -0.35])
U_MAX = np.array([13.5, 0.35, 0.35])
Q_LEVEL = (1.0, 0.0, 0.0, 0.0)


def test_transitions_are_recorded_with_reasons_and_illegal_ones_refused():
    sm = SafetyStateMachine()
    sm.to(FlightState.STREAMING, "state received", 10)
    assert sm.commanding
    sm.to(FlightState.OFFBOARD, "accepted", 1300)
    sm.to(FlightState.FAILSAFE, "stale", 1500)
    assert not sm.commanding
    assert [t.reason for t in sm.transitions] == ["state received", "accepted", "stale"]
    with pytest.raises(RuntimeError, match="FAILSAFE -> OFFBOARD"):
        sm.to(FlightState.OFFBOARD, "again")


@pytest.mark.parametrize(("q", "thrust", "u", "why"), [
    ((math.nan, 0, 0, 0), 0.5, [9.81, 0, 0], "quaternion"),
    ((0.5, 0, 0, 0), 0.5, [9.81, 0, 0], "unit"),
    (Q_LEVEL, 1.2, [9.81, 0, 0], "throttle"),
    (Q_LEVEL, math.inf, [9.81, 0, 0], "throttle"),
    (Q_LEVEL, 0.5, [9.81, 0.5, 0], "outside box"),
    (Q_LEVEL, 0.5, [math.nan, 0, 0], "non-finite input"),
])
def test_bad_commands_are_named(q, thrust, u, why):
    assert why in command_problem(q, thrust, np.array(u), U_MIN, U_MAX)


def test_good_command_passes():
    assert command_problem(Q_LEVEL, 0.5, np.array([9.81, 0.1, -0.2]), U_MIN, U_MAX) is None


@pytest.mark.parametrize(("q", "thrust", "u", "bad"), [
    ((1.002, 0, 0, 0), 0.5, [9.81, 0, 0], True),  # just past the unit-norm tolerance
    ((0.998, 0, 0, 0), 0.5, [9.81, 0, 0], True),
    ((1.0009, 0, 0, 0), 0.5, [9.81, 0, 0], False),  # just inside it
    (Q_LEVEL, 1.01, [9.81, 0, 0], True),  # just past full throttle
    (Q_LEVEL, -0.01, [9.81, 0, 0], True),  # negative throttle
    (Q_LEVEL, 1.0, [9.81, 0, 0], False),
    (Q_LEVEL, 0.0, [9.81, 0, 0], False),
    (Q_LEVEL, 0.5, [13.5 + 1e-4, 0, 0], True),  # just outside the input box
    (Q_LEVEL, 0.5, [9.81, -0.35 - 1e-4, 0], True),
])
def test_the_gate_at_its_limits(q, thrust, u, bad):
    assert (command_problem(q, thrust, np.array(u), U_MIN, U_MAX) is not None) == bad
