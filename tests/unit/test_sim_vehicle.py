"""Plant dynamics: hover equilibrium, tilt directions in NED, ground contact, params."""

import math

import numpy as np
import pytest

from sim_bridge.rotation import (
    body_down_axis_ned,
    euler_from_quat,
    quat_from_euler,
    tilt_from_specific_force,
    wrap_pi,
)
from sim_bridge.vehicle import (
    AttitudeCommand,
    VehicleParams,
    VehicleState,
    step_vehicle,
    throttle_from_thrust,
    thrust_from_throttle,
)

P = VehicleParams.from_toml()
DT = 1.0 / P.physics_rate_hz


def run(state, cmd, seconds, params=P):
    for _ in range(round(seconds / DT)):
        state = step_vehicle(state, cmd, params, DT)
    return state


def hover_state(z=-1.0):
    return VehicleState(pos_ned_m=np.array([0.0, 0.0, z]), thrust_m_s2=P.gravity_m_s2)


def test_defaults_are_the_papers_crazyflie():
    assert P.tau_roll_s == P.tau_pitch_s == 0.5
    assert P.drag_per_s == (0.1, 0.1, 0.2)
    assert P.hover_throttle == 0.5
    assert P.physics_rate_hz >= 200


def test_thrust_curve_is_inverse_of_quadratic_map():
    assert thrust_from_throttle(0.5, P) == pytest.approx(P.gravity_m_s2)
    for t in (5.0, 9.81, 13.5):
        assert thrust_from_throttle(throttle_from_thrust(t, P), P) == pytest.approx(t)
    assert thrust_from_throttle(0.0, P) == 0.0
    params = VehicleParams(hover_throttle=0.3)
    assert thrust_from_throttle(0.3, params) == pytest.approx(9.81)


def test_hover_equilibrium_holds_still():
    s = run(hover_state(), AttitudeCommand(0.0, 0.0, 0.0, thrust_from_throttle(0.5, P)), 5.0)
    np.testing.assert_allclose(s.pos_ned_m, [0.0, 0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(s.vel_ned_m_s, 0.0, atol=1e-9)
    assert not s.on_ground


def test_more_throttle_climbs_less_descends():
    up = run(hover_state(), AttitudeCommand(thrust_m_s2=thrust_from_throttle(0.55, P)), 1.0)
    down = run(hover_state(), AttitudeCommand(thrust_m_s2=thrust_from_throttle(0.45, P)), 1.0)
    assert up.pos_ned_m[2] < -1.05 and up.vel_ned_m_s[2] < 0  # NED: up is negative z
    assert down.pos_ned_m[2] > -0.95 and down.vel_ned_m_s[2] > 0


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw", "axis", "sign"),
    [
        (0.0, -0.2, 0.0, 0, +1),  # nose down accelerates north
        (0.0, 0.2, 0.0, 0, -1),  # nose up accelerates south
        (0.2, 0.0, 0.0, 1, +1),  # right wing down accelerates east
        (-0.2, 0.0, 0.0, 1, -1),
        (0.0, -0.2, math.pi / 2, 1, +1),  # heading east, nose down: east
        (0.2, 0.0, math.pi / 2, 0, -1),  # heading east, right wing down: south
    ],
)
def test_tilt_accelerates_the_right_way_in_ned(roll, pitch, yaw, axis, sign):
    s = hover_state()
    s.roll_rad, s.pitch_rad, s.yaw_rad = roll, pitch, yaw
    s = run(s, AttitudeCommand(roll, pitch, yaw, P.gravity_m_s2), 0.5)
    assert sign * s.vel_ned_m_s[axis] > 0.3
    other = 1 - axis
    assert abs(s.vel_ned_m_s[other]) < 0.05 * abs(s.vel_ned_m_s[axis])


def test_first_order_attitude_response():
    s = run(hover_state(z=-100.0), AttitudeCommand(0.2, -0.1, 0.0, P.gravity_m_s2), P.tau_roll_s)
    assert s.roll_rad == pytest.approx(0.2 * (1 - math.exp(-1)), rel=0.02)
    assert s.pitch_rad == pytest.approx(-0.1 * (1 - math.exp(-1)), rel=0.02)
    s = run(s, AttitudeCommand(0.2, -0.1, 0.0, P.gravity_m_s2), 5.0)
    assert s.roll_rad == pytest.approx(0.2, abs=1e-3)


def test_yaw_tracks_reference_the_short_way_round():
    s = hover_state()
    s.yaw_rad = 3.0
    s = run(s, AttitudeCommand(0.0, 0.0, -3.0, P.gravity_m_s2), 0.05)
    assert s.yaw_rad > 3.0 or s.yaw_rad < -3.0  # went across +-pi, not through zero
    s = run(s, AttitudeCommand(0.0, 0.0, -3.0, P.gravity_m_s2), 3.0)
    assert s.yaw_rad == pytest.approx(-3.0, abs=1e-3)


def test_drag_gives_terminal_velocity():
    s = hover_state(z=-1000.0)
    pitch = -0.2
    s.pitch_rad = pitch
    thrust = P.gravity_m_s2 / math.cos(pitch)
    s = run(s, AttitudeCommand(0.0, pitch, 0.0, thrust), 60.0)
    expected = thrust * math.sin(-pitch) / P.drag_per_s[0]
    assert s.vel_ned_m_s[0] == pytest.approx(expected, rel=5e-3)
    assert abs(s.vel_ned_m_s[2]) < 1e-3


def test_ground_contact_rests_and_reports_on_ground():
    s = run(hover_state(z=-0.5), AttitudeCommand(0.0, 0.0, 0.0, 0.0), 2.0)
    assert s.on_ground
    assert s.pos_ned_m[2] == 0.0
    np.testing.assert_array_equal(s.vel_ned_m_s, 0.0)
    s = run(s, AttitudeCommand(0.0, 0.0, 0.0, 0.0), 1.0)
    assert s.on_ground and s.pos_ned_m[2] == 0.0
    s = run(s, AttitudeCommand(0.0, 0.0, 0.0, thrust_from_throttle(0.6, P)), 1.0)
    assert not s.on_ground and s.pos_ned_m[2] < -0.1


def test_motors_off_falls():
    s = hover_state()
    for _ in range(40):
        s = step_vehicle(s, AttitudeCommand(thrust_m_s2=P.gravity_m_s2), P, DT, motors_on=False)
    assert s.vel_ned_m_s[2] == pytest.approx(P.gravity_m_s2 * 40 * DT, rel=0.05)


def test_motor_lag_when_configured():
    params = VehicleParams(tau_thrust_s=0.05)
    s = VehicleState(pos_ned_m=np.array([0.0, 0.0, -1.0]), thrust_m_s2=0.0)
    s = step_vehicle(s, AttitudeCommand(thrust_m_s2=10.0), params, DT)
    assert 0.0 < s.thrust_m_s2 < 10.0


def test_quaternion_round_trip_and_axes():
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, p, y = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        q = quat_from_euler(r, p, y)
        assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-12)
        r2, p2, y2 = euler_from_quat(q)
        assert wrap_pi(r2 - r) == pytest.approx(0.0, abs=1e-9)
        assert p2 == pytest.approx(p, abs=1e-9)
        assert wrap_pi(y2 - y) == pytest.approx(0.0, abs=1e-9)
    # Pure yaw of +90 deg about down.
    np.testing.assert_allclose(quat_from_euler(0, 0, math.pi / 2),
                               [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(body_down_axis_ned(0, 0, 1.0), [0, 0, 1], atol=1e-12)


def test_tilt_from_specific_force_inverts_the_thrust_direction():
    rng = np.random.default_rng(2)
    for _ in range(100):
        roll, pitch, yaw = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3)
        force = -11.0 * body_down_axis_ned(roll, pitch, yaw)
        r2, p2, t2 = tilt_from_specific_force(force, yaw)
        assert (r2, p2, t2) == pytest.approx((roll, pitch, 11.0), abs=1e-9)


def test_params_validation_names_the_field(tmp_path):
    with pytest.raises(ValueError, match="hover_throttle"):
        VehicleParams(hover_throttle=1.2)
    with pytest.raises(ValueError, match="tau_roll_s"):
        VehicleParams(tau_roll_s=float("nan"))
    bad = tmp_path / "v.toml"
    bad.write_text("[dynamics]\ntau_rol_s = 0.3\n")
    with pytest.raises(ValueError, match="tau_rol_s"):
        VehicleParams.from_toml(bad)
    good = tmp_path / "g.toml"
    good.write_text("[dynamics]\ntau_roll_s = 0.3\ndrag_per_s = [0.0, 0.0, 0.0]\n")
    params = VehicleParams.from_toml(good)
    assert params.tau_roll_s == 0.3 and params.drag_per_s == (0.0, 0.0, 0.0)


def test_published_rates_are_body_rates():
    s = hover_state()
    s = step_vehicle(s, AttitudeCommand(0.0, 0.0, 0.0, P.gravity_m_s2, yaw_rate_rad_s=0.5), P, DT)
    np.testing.assert_allclose(s.rates_rad_s, [0.0, 0.0, 0.5], atol=1e-9)
    s = hover_state(z=-100.0)
    s.roll_rad = math.pi / 2 - 1e-9  # knife edge: yawing shows up on the body pitch axis
    s = step_vehicle(s, AttitudeCommand(s.roll_rad, 0.0, 0.0, 0.0, yaw_rate_rad_s=0.5), P, DT)
    assert s.rates_rad_s[1] == pytest.approx(0.5, abs=1e-3)
    assert abs(s.rates_rad_s[2]) < 1e-3


def test_thrust_curve_exponent_is_honoured_and_inverted():
    from sim_bridge.vehicle import VehicleParams, throttle_from_thrust, thrust_from_throttle

    p = VehicleParams(hover_throttle=0.6, thrust_exponent=1.5)
    assert thrust_from_throttle(0.6, p) == pytest.approx(p.gravity_m_s2)
    assert thrust_from_throttle(0.3, p) == pytest.approx(p.gravity_m_s2 * 0.5 ** 1.5)
    assert throttle_from_thrust(thrust_from_throttle(0.45, p), p) == pytest.approx(0.45)
    with pytest.raises(ValueError, match="thrust_exponent"):
        VehicleParams(thrust_exponent=0.0)


# ---------------------------------------------------------------- cascaded attitude model
CASCADE = VehicleParams.from_preset("px4_sih")


def step_response(params, target=0.2, seconds=2.0):
    s = hover_state(z=-100.0)
    out = []
    for _ in range(round(seconds / DT)):
        s = step_vehicle(s, AttitudeCommand(target, 0.0, 0.0, P.gravity_m_s2), params, DT)
        out.append(s.roll_rad / target)
    return np.array(out), s


def crossing_s(y, level):
    return (int(np.argmax(y >= level)) + 1) * DT


def test_cascaded_step_is_second_order_well_damped_with_unit_gain():
    y, s = step_response(CASCADE)
    t10, t50, t90 = (crossing_s(y, v) for v in (0.1, 0.5, 0.9))
    overshoot = y.max() - 1.0
    assert y[-1] == pytest.approx(1.0, abs=1e-3)  # unit gain at steady state
    assert 0.0 <= overshoot < 0.05
    assert 0.12 < t50 < 0.25 and 0.2 < t90 - t10 < 0.45
    # Second order: it starts with zero slope (S-shaped), unlike the first-order lag,
    # which has covered 1 - exp(-dt/tau) after one step.
    assert y[0] < 0.002 < 1 - math.exp(-DT / P.tau_roll_s)
    curvature = np.diff(y, 2)
    assert curvature[:10].min() > 0 and curvature[60:].max() < 1e-6
    first, _ = step_response(P)
    assert first[0] == pytest.approx(DT / P.tau_roll_s, rel=1e-6)
    assert np.diff(first, 2).max() <= 1e-12  # first order: concave from the start
    assert s.roll_rate_rad_s == pytest.approx(0.0, abs=1e-4)


def test_cascaded_gain_scales_the_steady_state():
    import dataclasses

    params = dataclasses.replace(CASCADE, gain_roll=0.8)
    y, _ = step_response(params, seconds=3.0)
    assert y[-1] == pytest.approx(0.8, abs=1e-3)


def test_cascaded_rate_limit_bounds_large_steps():
    import dataclasses

    def peak_rate(params):
        y, _ = step_response(params, target=2.0, seconds=1.5)
        assert y[-1] == pytest.approx(1.0, abs=0.01)
        return float(np.max(np.diff(y) * 2.0 / DT))

    unlimited = peak_rate(dataclasses.replace(CASCADE, max_rate_rad_s=100.0))
    limited = peak_rate(CASCADE)
    assert unlimited > 1.3 * CASCADE.max_rate_rad_s
    assert 0.8 * CASCADE.max_rate_rad_s < limited <= CASCADE.max_rate_rad_s * 1.001


@pytest.mark.parametrize("roll", [3.0, -3.0, 1e3])
def test_cascaded_extreme_commands_stay_finite(roll):
    s = hover_state(z=-1e6)
    for i in range(round(5.0 / DT)):
        sign = 1.0 if (i // 20) % 2 == 0 else -1.0  # bang-bang at 5 Hz
        cmd = AttitudeCommand(sign * roll, -sign * 1.5, 0.0, CASCADE.max_thrust_m_s2 * 2)
        s = step_vehicle(s, cmd, CASCADE, DT)
        assert abs(s.roll_rate_rad_s) <= CASCADE.max_rate_rad_s * 1.2
        assert abs(s.roll_acc_rad_s2) <= CASCADE.max_ang_acc_rad_s2 + 1e-9
    values = [s.roll_rad, s.pitch_rad, s.pitch_rate_rad_s, *s.pos_ned_m, *s.vel_ned_m_s]
    assert all(math.isfinite(v) for v in values)


def test_cascaded_ground_contact_resets_the_loop_state():
    s = hover_state(z=-0.01)
    s = step_vehicle(s, AttitudeCommand(0.3, 0.3, 0.0, 0.0), CASCADE, DT)
    for _ in range(100):
        s = step_vehicle(s, AttitudeCommand(0.3, 0.3, 0.0, 0.0), CASCADE, DT)
    assert s.on_ground and s.roll_rad == 0.0 and s.roll_rate_rad_s == 0.0
    assert s.pitch_acc_rad_s2 == 0.0


@pytest.mark.parametrize(("field", "value"), [
    ("attitude_model", "second_order"), ("att_p_per_s", 0.0), ("rate_p_per_s", math.nan),
    ("tau_torque_s", -0.01), ("max_rate_rad_s", math.inf), ("max_ang_acc_rad_s2", 0.0),
    ("rate_d", -1.0), ("attitude_rate_hz", -1.0), ("local_position_rate_hz", math.nan),
])
def test_cascade_and_telemetry_params_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


def test_an_unstable_discretisation_is_refused():
    with pytest.raises(ValueError, match=r"rate_p_per_s.*unstable"):
        VehicleParams(attitude_model="cascaded", rate_p_per_s=5000.0, tau_torque_s=0.01)
    # The same gains are fine for the first-order model, which does not use them ...
    VehicleParams(rate_p_per_s=5000.0, tau_torque_s=0.01)
    # ... and with a fast enough physics loop.
    VehicleParams(attitude_model="cascaded", rate_p_per_s=5000.0, tau_torque_s=0.01,
                  physics_rate_hz=2000.0)


def test_a_steady_wind_carries_the_vehicle_at_its_speed():
    """Drag acts on the velocity through the air: a level hover drifts until it moves with
    the wind, at first accelerating by drag * wind."""
    params = VehicleParams(wind_ned_m_s=(3.0, -2.0, 0.0))
    s = run(hover_state(z=-100.0), AttitudeCommand(0.0, 0.0, 0.0, P.gravity_m_s2), 0.1, params)
    np.testing.assert_allclose(s.vel_ned_m_s[:2] / 0.1, [0.3, -0.2], rtol=0.02)
    s = run(s, AttitudeCommand(0.0, 0.0, 0.0, P.gravity_m_s2), 60.0, params)
    np.testing.assert_allclose(s.vel_ned_m_s, [3.0, -2.0, 0.0], atol=0.01)


def test_a_thrust_trim_pushes_the_vehicle_while_it_reports_level():
    """An IMU off level: at a level command the attitude reads level, the thrust is tilted
    (roll right pushes east, pitch up pushes south, as a commanded tilt would)."""
    params = VehicleParams(thrust_trim_rad=(0.05, 0.03), drag_per_s=(0.0, 0.0, 0.0))
    s = run(hover_state(z=-100.0), AttitudeCommand(0.0, 0.0, 0.0, P.gravity_m_s2), 1.0, params)
    assert s.roll_rad == 0.0 and s.pitch_rad == 0.0
    acc = s.vel_ned_m_s / 1.0
    assert acc[1] == pytest.approx(P.gravity_m_s2 * math.sin(0.05), rel=0.02)
    assert acc[0] == pytest.approx(-P.gravity_m_s2 * math.sin(0.03) * math.cos(0.05), rel=0.02)


@pytest.mark.parametrize("field, value", [
    ("wind_ned_m_s", (1.0, float("nan"), 0.0)), ("wind_ned_m_s", (50.0, 0.0, 0.0)),
    ("wind_ned_m_s", (1.0, 0.0)), ("thrust_trim_rad", (0.5, 0.0)),
    ("thrust_trim_rad", (0.0, 0.0, 0.0))])
def test_disturbance_params_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})
