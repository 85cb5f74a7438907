"""Heading-frame rotation, world tilt and thrust map of the companion."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.attitude import (
    HoverThrottleEstimator,
    ThrustMap,
    heading_tilt_from_world,
    thrust_direction_nwu,
    world_tilt_from_attitude,
)

angles = st.floats(-0.6, 0.6)
yaws = st.floats(-math.pi, math.pi)


def test_positive_pitch_tilts_thrust_north_and_roll_tilts_it_east():
    d = thrust_direction_nwu(0.0, 0.2)
    assert d[0] > 0.19 and abs(d[1]) < 1e-12  # north
    d = thrust_direction_nwu(0.2, 0.0)
    assert d[1] < -0.19  # -y in NWU is east


def test_heading_rotation_at_90_degrees_swaps_axes():
    # facing west (+90 deg in NWU): a northward world tilt is a roll to the right
    phi_h, theta_h = heading_tilt_from_world(0.0, 0.2, math.pi / 2)
    assert phi_h == pytest.approx(0.2, abs=1e-9)
    assert theta_h == pytest.approx(0.0, abs=1e-9)


@given(angles, angles, yaws)
def test_heading_command_flown_at_yaw_reproduces_world_thrust_axis(phi_w, theta_w, yaw):
    phi_h, theta_h = heading_tilt_from_world(phi_w, theta_w, yaw)
    flown = thrust_direction_nwu(phi_h, theta_h, yaw)
    np.testing.assert_allclose(flown, thrust_direction_nwu(phi_w, theta_w), atol=1e-9)
    # and the measured attitude turns back into the same world tilt
    assert world_tilt_from_attitude(phi_h, theta_h, yaw) == pytest.approx((phi_w, theta_w),
                                                                          abs=1e-9)


def test_thrust_map_hover_and_clipping():
    m = ThrustMap(hover_throttle=0.42)
    assert m.throttle(9.81) == pytest.approx(0.42)
    assert m.throttle(4 * 9.81) == pytest.approx(0.84)
    assert m.throttle(100.0) == 1.0
    assert m.throttle(-3.0) == 0.0
    assert m.thrust(m.throttle(7.0)) == pytest.approx(7.0)
    with pytest.raises(ValueError, match="thrust_m_s2"):
        m.throttle(math.nan)


def test_hover_estimator_converges_to_the_true_hover_throttle():
    """A vehicle that needs 0.6 but is flown with 0.5 is learnt within a few seconds."""
    g, true_h, dt = 9.81, 0.6, 0.05
    est = HoverThrottleEstimator(0.5, time_constant_s=1.0, gravity_m_s2=g, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9)
    vz, t = 0.0, 0.0
    rng = np.random.default_rng(0)
    for _ in range(200):
        T_cmd = g  # the planner asks for hover
        throttle = ThrustMap(est.hover_throttle, g).throttle(T_cmd)
        produced = g * (throttle / true_h) ** 2
        vz += dt * (produced - g - 0.2 * vz)
        t += dt
        est.update(t, vz + rng.normal(0, 0.005), 1.0, T_cmd)
    assert est.hover_throttle == pytest.approx(true_h, abs=0.02)


def test_hover_estimator_is_unbiased_in_a_noisy_closed_loop():
    """A vertical controller on a velocity measured with 5 cm/s of noise at 20 Hz (its
    thrust then follows the noise the estimate reads its acceleration from): the estimate's
    mean stays on the true hover throttle and the height on its reference. With a step
    that was a power of the thrust ratio, the estimate settled 0.8 % high and the vehicle
    8 cm high, as on the PX4-like preset."""
    g, true_h, dt = 9.81, 0.49, 0.05
    est = HoverThrottleEstimator(true_h, time_constant_s=1.5, gravity_m_s2=g, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9)
    rng = np.random.default_rng(4)
    vz = z = 0.0
    thrust = g
    trace = []
    for k in range(6000):
        meas = vz + rng.normal(0.0, 0.05)
        est.update(dt * (k + 1), meas, 1.0, thrust)  # the thrust in force since the last
        thrust = g - 2.0 * meas - 2.0 * z
        produced = g * (ThrustMap(est.hover_throttle, g).throttle(thrust) / true_h) ** 2
        vz += dt * (produced - g - 0.2 * vz)
        z += dt * vz
        trace.append((est.hover_throttle, z))
    h, height = np.mean(trace[500:], axis=0)
    assert h == pytest.approx(true_h, rel=0.002), h
    assert abs(height) < 0.01, height


def test_hover_estimator_learns_from_the_autopilots_own_hover_throttle():
    est = HoverThrottleEstimator(0.5, time_constant_s=1.0, gravity_m_s2=9.81, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9)
    for k in range(40):
        est.observe_autopilot(0.05 * k, 0.62, 0.01, 1.0)
    assert est.hover_throttle == pytest.approx(0.62, abs=0.005)
    # climbing or tilted samples say nothing about hover
    for k in range(40, 80):
        est.observe_autopilot(0.05 * k, 0.9, 1.0, 1.0)
        est.observe_autopilot(0.05 * k + 0.01, 0.9, 0.0, 0.9)
    assert est.hover_throttle == pytest.approx(0.62, abs=0.005)


def test_linear_thrust_curve_and_its_hover_estimate():
    m = ThrustMap(hover_throttle=0.4, exponent=1.0)
    assert m.throttle(2 * 9.81) == pytest.approx(0.8)
    assert m.thrust(0.2) == pytest.approx(9.81 / 2)
    g, true_h, dt = 9.81, 0.55, 0.05
    est = HoverThrottleEstimator(0.4, time_constant_s=1.0, gravity_m_s2=g, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9, exponent=1.0)
    vz = 0.0
    for k in range(200):
        throttle = ThrustMap(est.hover_throttle, g, 1.0).throttle(g)
        vz += dt * (g * throttle / true_h - g - 0.2 * vz)
        est.update(dt * (k + 1), vz, 1.0, g)
    assert est.hover_throttle == pytest.approx(true_h, abs=0.02)


def test_hover_throttle_estimate_moves_at_a_bounded_rate():
    from companion.attitude import (
        AUTOPILOT_HOVER_RATE_MAX_PER_S,
        HOVER_RATE_MAX_PER_S,
        HoverThrottleEstimator,
    )

    est = HoverThrottleEstimator(0.5, time_constant_s=1.5, gravity_m_s2=9.81, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9)
    for k in range(3):  # 0.1 s of an absurd 0.95 throttle from the autopilot's target
        est.observe_autopilot(0.05 * k, 0.95, 0.0, 1.0)
    assert est.hover_throttle == pytest.approx(0.5 + 0.1 * AUTOPILOT_HOVER_RATE_MAX_PER_S)
    for k in range(3, 200):  # a true 0.62 is learnt within the streaming time
        est.observe_autopilot(0.05 * k, 0.62, 0.0, 1.0)
    assert est.hover_throttle == pytest.approx(0.62, abs=1e-3)
    # in flight the estimate comes from accelerations: it moves at the slower rate
    start = est.hover_throttle
    for k in range(11):
        est.update(10.0 + 0.05 * k, 3.0 * k * 0.05, 1.0, 9.81)  # climbing hard on hover thrust
    assert abs(est.hover_throttle - start) <= 0.5 * HOVER_RATE_MAX_PER_S + 1e-9


def test_the_autopilots_hover_throttle_is_learnt_within_the_streaming_time():
    """A vehicle hovering at 0.7 (the default guess 0.5) is known to 1 % when OFFBOARD
    starts, after the config's streaming time."""
    from companion.config import CompanionConfig

    est = HoverThrottleEstimator(0.5, time_constant_s=1.5, gravity_m_s2=9.81, drag_z_per_s=0.2,
                                 minimum=0.15, maximum=0.9)
    dt = 0.05
    for k in range(round(CompanionConfig().safety.offboard_stream_s / dt)):
        est.observe_autopilot(dt * k, 0.7, 0.0, 1.0)
    assert est.hover_throttle == pytest.approx(0.7, abs=0.007)
