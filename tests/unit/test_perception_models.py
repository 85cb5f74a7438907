"""Motion models, filter matrices and configuration of the perception package."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise

from perception import TrackerConfig
from perception.classes import (
    ProjectileModel,
    drag_transition,
    free_flight,
    linear_states,
    projectile_at,
    projectile_positions,
    projectile_states,
    static_states,
    white_noise_q,
)

G = 9.81


def test_white_noise_q_matches_filterpy_block_layout():
    for dt, var in ((0.01, 4.0), (0.033, 16.0), (0.2, 1.0)):
        ref = Q_discrete_white_noise(2, dt, var, block_size=3, order_by_dim=False)
        np.testing.assert_allclose(white_noise_q(dt, var), ref, rtol=1e-12, atol=0)


def test_free_flight_without_drag_is_the_parabola():
    x0 = np.array([0.0, 1.0, 2.0, 3.0, -1.0, 4.0])
    tau = np.linspace(0.0, 1.0, 11)
    out = free_flight(x0, tau, G, np.zeros(3))
    np.testing.assert_allclose(out[:, 0], 3.0 * tau)
    np.testing.assert_allclose(out[:, 2], 2.0 + 4.0 * tau - 0.5 * G * tau**2)
    np.testing.assert_allclose(out[:, 5], 4.0 - G * tau)


def test_drag_solution_satisfies_the_ode():
    drag = np.array([0.3, 0.1, 0.2])
    x0 = np.array([0.0, 0.0, 5.0, 4.0, 1.0, 3.0])
    tau = np.linspace(0.0, 1.5, 3001)
    out = free_flight(x0, tau, G, drag)
    acc = np.gradient(out[:, 3:], tau, axis=0)
    expect = -drag * out[:, 3:] - np.array([0.0, 0.0, G])
    np.testing.assert_allclose(acc[5:-5], expect[5:-5], atol=1e-4)
    vel = np.gradient(out[:, :3], tau, axis=0)
    np.testing.assert_allclose(vel[5:-5], out[5:-5, 3:], atol=1e-4)


def test_kf_transition_equals_closed_form():
    drag = np.array([0.1, 0.2, 0.3])
    x0 = np.array([1.0, 2.0, 3.0, 0.5, -2.0, 6.0])
    f, b = drag_transition(0.04, drag, G)
    np.testing.assert_allclose(f @ x0 + b @ np.array([0.0, 0.0, -G]),
                               free_flight(x0, np.array([0.04]), G, drag)[0], rtol=1e-12)


def test_static_and_linear_states():
    x0 = np.array([1.0, 2.0, 3.0, 1.0, 0.0, -1.0])
    tau = np.array([0.0, -0.1, -0.2])
    np.testing.assert_allclose(static_states(x0, tau)[:, :3], np.tile(x0[:3], (3, 1)))
    assert not static_states(x0, tau)[:, 3:].any()
    np.testing.assert_allclose(linear_states(x0, tau)[:, 0], 1.0 + tau)


def test_bounce_reflects_with_restitution_on_the_plane():
    m = ProjectileModel(drag_per_s=(0.0, 0.0, 0.0), plane_z_m=0.1, restitution=0.7,
                        restitution_tangential=0.9)
    x0 = np.array([0.0, 0.0, 1.0, 2.0, 0.0, 0.0])
    t_c = np.sqrt(2 * 0.9 / G)
    tau = np.array([t_c - 1e-3, t_c + 1e-3])
    out, t_b = projectile_states(x0, tau, m)
    assert t_b == pytest.approx(t_c, abs=1e-9)
    assert out[0, 5] == pytest.approx(-G * (t_c - 1e-3), rel=1e-6)
    assert out[1, 5] == pytest.approx(0.7 * G * t_c - G * 1e-3, rel=1e-4)
    assert out[1, 3] == pytest.approx(0.9 * 2.0)
    assert out[:, 2].min() >= 0.1 - 1e-9


def test_backward_inverts_forward_across_a_bounce():
    m = ProjectileModel(drag_per_s=(0.1, 0.1, 0.1), plane_z_m=0.1, restitution=0.7)
    x0 = np.array([0.0, 0.0, 0.8, 3.0, 0.5, 1.0])
    fwd, t_b = projectile_states(x0, np.array([0.0, 0.9]), m)
    assert t_b is not None and 0.0 < t_b < 0.9
    back, t_bb = projectile_states(fwd[1], np.array([-0.9]), m)
    assert t_bb is not None
    np.testing.assert_allclose(back[0], x0, atol=1e-8)


def test_ball_comes_to_rest_on_the_plane():
    m = ProjectileModel(plane_z_m=0.1, restitution=0.5)
    x0 = np.array([0.0, 0.0, 0.6, 1.0, 0.0, 0.0])
    out, _ = projectile_states(x0, np.linspace(0.0, 4.0, 81), m)
    assert out[-1, 2] == pytest.approx(0.1)
    assert out[-1, 5] == 0.0
    assert out[:, 2].min() >= 0.1 - 1e-9


def test_positions_twin_and_float_path_agree_with_states():
    m = ProjectileModel(plane_z_m=0.1)
    rng = np.random.default_rng(3)
    tau = np.arange(41) * 0.05
    for _ in range(200):
        x0 = np.r_[rng.uniform(-1, 1, 2), rng.uniform(0.1, 2.0), rng.uniform(-5, 5, 3)]
        states, t_b = projectile_states(x0, tau, m)
        pos, t_b2, _ = projectile_positions(x0, tau, m)
        np.testing.assert_allclose(pos, states[:, :3], atol=1e-9)
        assert (t_b is None) == (t_b2 is None)
        if t_b is not None:
            assert t_b == pytest.approx(t_b2, abs=1e-9)
        back = -np.array([0.01, 0.03, 0.05])
        fl = projectile_at(tuple(x0), back.tolist(), m)
        if fl is not None:
            np.testing.assert_allclose(np.array(fl), projectile_states(x0, back, m)[0],
                                       atol=1e-12)


def test_config_defaults_are_the_paper_values():
    cfg = TrackerConfig()
    assert (cfg.ts_s, cfg.horizon_steps, cfg.window_m) == (0.05, 40, 5)
    assert cfg.safety_radius_max_m == 0.2 and cfg.default_radius_m == 0.4
    assert cfg.floor_z_m == 0.0 and cfg.cov_margin_max_m > 0.0
    assert cfg.bounce_plane_z_m(7) == pytest.approx(cfg.floor_z_m + cfg.body_radius_m)


@pytest.mark.parametrize("field, value", [
    ("ts_s", 0.0), ("window_m", 1), ("meas_noise_m", float("nan")), ("restitution", 1.5),
    ("drag_per_s", (0.1, 0.1)), ("radius_by_id", {1: -0.1}), ("horizon_steps", 2.5),
    ("radius_by_class", {"bouncy": 0.3}), ("gate_sigma", -1.0),
    ("cov_inflation_k_sigma_by_class", {"static": 1.0, "linear": 1.0}),
    ("cov_inflation_k_sigma_by_class", {"static": 1.0, "linear": -1.0, "projectile": 1.0}),
    ("cov_margin_max_m", -0.1), ("inflight_speed_sigma", float("inf")), ("fresh_samples", 1),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    name = field.split("_by_")[0] if field.startswith("radius_by") else field
    with pytest.raises(ValueError, match=name):
        TrackerConfig(**{field: value})


def test_config_from_toml(tmp_path):
    path = tmp_path / "tracker.toml"
    path.write_text(
        "[tracker]\nwindow_m = 7\ndrag_per_s = [0.2, 0.2, 0.3]\nfloor_z_m = -0.5\n"
        "[tracker.radius_by_id]\n\"101\" = 0.6\n"
        "[tracker.radius_by_class]\nlinear = 0.6\n")
    cfg = TrackerConfig.from_toml(path)
    assert cfg.window_m == 7 and cfg.drag_per_s == (0.2, 0.2, 0.3)
    assert cfg.radius_by_id[101] == 0.6 and cfg.radius_by_class["linear"] == 0.6
    path.write_text("window_m = 5\nwindw = 3\n")
    with pytest.raises(ValueError, match="windw"):
        TrackerConfig.from_toml(path)


def test_packaged_default_toml_matches_defaults():
    from importlib.resources import files

    cfg = TrackerConfig.from_toml(files("perception") / "tracker.toml")
    assert cfg == TrackerConfig()


def test_bench_json_shape():
    from perception.bench import run

    out = run(seeds=1, timing_repeats=1)
    assert set(out["classification"]) == {"static", "pedestrian", "thrown", "bounce", "jump"}
    thrown = out["classification"]["thrown"]
    assert {"fraction_correct_mean", "flips_total", "samples_to_projectile"} <= set(thrown)
    assert {"0.5s", "1s", "2s"} <= set(out["prediction_error_m"]["bounce"])
    for k in ("tracks_1", "tracks_8"):
        assert {"median", "p99"} == set(out["timing_ms"][k]["per_track_ms"])


def _explicit_drag(t: float, b: float, p0: float, v0: float, c: float) -> tuple[float, float]:
    """dv/dt = c - b v integrated by hand: (position, velocity) at t."""
    if b == 0.0:
        return p0 + v0 * t + 0.5 * c * t * t, v0 + c * t
    e = math.exp(-b * t)
    return (p0 + v0 * (1.0 - e) / b + c * (t / b - (1.0 - e) / (b * b)),
            v0 * e + c * (1.0 - e) / b)


@pytest.mark.parametrize("b", [0.0, 0.05, 0.1, 0.7, 3.0])
def test_drag_kernels_equal_the_explicit_solution(b):
    from perception.classes import drag_terms, phi_psi, phi_psi_scalar

    taus = np.array([-0.9, -0.03, 0.0, 0.011, 0.05, 0.4, 2.0])
    vec = phi_psi(taus, np.array([b, 0.0, 2.0 * b]))
    for i, t in enumerate(taus):
        decay, phi, psi = drag_terms(float(t), b)
        p_ref, v_ref = _explicit_drag(float(t), b, 0.3, -1.7, -9.81)
        assert 0.3 + phi * -1.7 + psi * -9.81 == pytest.approx(p_ref, rel=1e-9, abs=1e-12)
        assert decay * -1.7 + phi * -9.81 == pytest.approx(v_ref, rel=1e-9, abs=1e-12)
        for k, bk in enumerate((b, 0.0, 2.0 * b)):
            one = drag_terms(float(t), bk)
            np.testing.assert_allclose([vec[0][i, k], vec[1][i, k], vec[2][i, k]], one,
                                       rtol=1e-13, atol=1e-15)
        trip = phi_psi_scalar(float(t), (b, 0.0, 2.0 * b))
        np.testing.assert_allclose(np.array(trip), np.array([v[i] for v in vec]),
                                   rtol=1e-13, atol=1e-15)


def test_drag_kernel_is_continuous_at_zero_drag():
    from perception.classes import drag_terms

    np.testing.assert_allclose(drag_terms(0.8, 1e-6), drag_terms(0.8, 0.0), rtol=1e-6)
