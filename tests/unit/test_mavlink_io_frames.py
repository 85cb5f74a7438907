"""NED/FRD <-> NWU/FLU conversions pinned against PX4's sign conventions."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavlink_io import frames

G = 9.81


def rotate(q_wxyz, v):
    """Rotate v by the unit quaternion q (Hamilton, w-x-y-z): q v q*."""
    w, x, y, z = q_wxyz
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def axis_quat(axis, angle):
    axis = np.asarray(axis, dtype=float)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def thrust_accel_ned(q_wxyz, thrust=G):
    """Specific force of the rotors in NED: thrust along body -z (FRD)."""
    return rotate(q_wxyz, [0.0, 0.0, -thrust])


def planner_accel_nwu(phi, theta, T=G):
    """The contract's model: R(phi, theta) @ [0, 0, T] with R = Ry(theta) Rx(phi)."""
    return np.array([T * math.cos(phi) * math.sin(theta), -T * math.sin(phi),
                     T * math.cos(phi) * math.cos(theta)])


def test_positions_and_velocities_flip_y_and_z():
    p_ned = np.array([1.0, 2.0, -3.0])
    np.testing.assert_allclose(frames.ned_to_nwu(p_ned), [1.0, -2.0, 3.0])
    np.testing.assert_allclose(frames.nwu_to_ned([1.0, -2.0, 3.0]), p_ned)
    batch = np.arange(12.0).reshape(4, 3)
    np.testing.assert_allclose(frames.nwu_to_ned(frames.ned_to_nwu(batch)), batch)


def test_bad_vector_shape_is_a_value_error():
    with pytest.raises(ValueError, match="vec_ned"):
        frames.ned_to_nwu([1.0, 2.0])
    with pytest.raises(ValueError, match="q_wxyz"):
        frames.euler_zyx_from_quat([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="q_wxyz"):
        frames.euler_zyx_from_quat([0.0, 0.0, 0.0, 0.0])


def test_nose_down_px4_pitch_accelerates_north_and_is_positive_planner_pitch():
    # Nose down in FRD: rotation about body y (right) by a negative angle.
    q = axis_quat([0, 1, 0], -0.2)
    np.testing.assert_allclose(q, frames.quat_from_euler_zyx(0.0, -0.2, 0.0), atol=1e-12)
    accel = thrust_accel_ned(q)
    assert accel[0] > 0.1 * G  # towards north
    phi, theta, psi = frames.planner_euler_from_quat_px4(q)
    assert theta == pytest.approx(0.2) and phi == pytest.approx(0.0) and psi == pytest.approx(0)
    np.testing.assert_allclose(frames.ned_to_nwu(accel), planner_accel_nwu(phi, theta),
                               atol=1e-12)


def test_right_roll_accelerates_east_and_is_positive_planner_roll():
    q = axis_quat([1, 0, 0], 0.3)  # right wing down in FRD
    accel = thrust_accel_ned(q)
    assert accel[1] > 0.1 * G  # east
    phi, theta, _ = frames.planner_euler_from_quat_px4(q)
    assert phi == pytest.approx(0.3) and theta == pytest.approx(0.0)
    accel_nwu = frames.ned_to_nwu(accel)
    assert accel_nwu[1] < 0  # east is -y in NWU
    np.testing.assert_allclose(accel_nwu, planner_accel_nwu(phi, theta), atol=1e-12)


def test_yaw_east_in_ned_is_minus_90_deg_in_planner_frame():
    q = axis_quat([0, 0, 1], math.pi / 2)  # NED z is down: +90 deg turns north to east
    np.testing.assert_allclose(rotate(q, [1, 0, 0]), [0, 1, 0], atol=1e-12)  # nose east
    _, _, psi = frames.planner_euler_from_quat_px4(q)
    assert psi == pytest.approx(-math.pi / 2)
    assert frames.px4_euler_to_planner(0.0, 0.0, math.pi / 2)[2] == pytest.approx(-math.pi / 2)


def test_euler_sign_map():
    assert frames.px4_euler_to_planner(0.1, 0.2, 0.3) == pytest.approx((0.1, -0.2, -0.3))
    assert frames.planner_euler_to_px4(0.1, 0.2, 0.3) == pytest.approx((0.1, -0.2, -0.3))


def test_quaternion_is_zyx_composition():
    roll, pitch, yaw = 0.3, -0.4, 1.1
    expected = qmul(qmul(axis_quat([0, 0, 1], yaw), axis_quat([0, 1, 0], pitch)),
                    axis_quat([1, 0, 0], roll))
    np.testing.assert_allclose(frames.quat_from_euler_zyx(roll, pitch, yaw), expected,
                               atol=1e-12)


angle = st.floats(-1.2, 1.2)
yaw_angle = st.floats(-math.pi + 1e-6, math.pi - 1e-6)


@given(angle, angle, yaw_angle)
def test_euler_quaternion_round_trip(roll, pitch, yaw):
    q = frames.quat_from_euler_zyx(roll, pitch, yaw)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    back = frames.euler_zyx_from_quat(q)
    np.testing.assert_allclose(back, (roll, pitch, yaw), atol=1e-9)
    phi, theta, psi = frames.planner_euler_from_quat_px4(
        frames.quat_px4_from_planner_euler(roll, pitch, yaw))
    np.testing.assert_allclose((phi, theta, psi), (roll, pitch, yaw), atol=1e-9)


@given(angle, angle, yaw_angle, st.floats(1.0, 20.0))
def test_px4_thrust_equals_planner_model_thrust(phi, theta, psi, T):
    """Any planner attitude sent through the PX4 quaternion yields the model's force."""
    q = frames.quat_px4_from_planner_euler(phi, theta, psi)
    accel_nwu = frames.ned_to_nwu(thrust_accel_ned(q, T))
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(accel_nwu, Rz @ planner_accel_nwu(phi, theta, T), atol=1e-9)
    # and the NWU quaternion rotates FLU thrust (+z) the same way
    q_nwu = frames.quat_ned_to_nwu(q)
    np.testing.assert_allclose(rotate(q_nwu, [0, 0, T]), accel_nwu, atol=1e-9)
    np.testing.assert_allclose(frames.quat_nwu_to_ned(q_nwu), q)


@given(st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
def test_vector_round_trip(v):
    np.testing.assert_array_equal(frames.nwu_to_ned(frames.ned_to_nwu(v)), v)
