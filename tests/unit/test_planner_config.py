"""PlannerConfig: paper defaults, TOML loading, validation naming the field."""

import dataclasses

import pytest

from planner import PlannerConfig


def test_paper_defaults():
    c = PlannerConfig()
    assert c.horizon_steps == 40 and c.ts_s == 0.05 and c.gravity_m_s2 == 9.81
    assert c.q_x == (5, 5, 30, 3, 3, 3, 8, 8) and c.q_u == (5, 10, 10) and c.q_du == (5, 12, 12)
    assert c.u_min == (5.0, -0.35, -0.35) and c.u_max == (13.5, 0.35, 0.35)
    assert c.dphi_max_rad == c.dtheta_max_rad == 0.08
    assert c.drag_1_s == (0.1, 0.1, 0.2) and c.tau_phi_s == c.tau_theta_s == 0.5
    assert c.safety_radius_max_m == 0.2 and c.max_obstacles == 8 and c.deadline_ms == 40.0
    assert c.u_ref == (9.81, 0.0, 0.0) and c.backend == "auto"


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PlannerConfig().ts_s = 0.1  # type: ignore[misc]


def test_from_toml_top_level_and_table(tmp_path):
    a = tmp_path / "a.toml"
    a.write_text("horizon_steps = 20\nu_max = [12.0, 0.3, 0.3]\n")
    c = PlannerConfig.from_toml(a)
    assert c.horizon_steps == 20 and c.u_max == (12.0, 0.3, 0.3)
    b = tmp_path / "b.toml"
    b.write_text("[planner]\ndeadline_ms = 25.0\nbackend = \"ipopt\"\n")
    c = PlannerConfig.from_toml(b)
    assert c.deadline_ms == 25.0 and c.backend == "ipopt"


def test_from_toml_unknown_key(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("horizon = 20\n")
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig.from_toml(f)


@pytest.mark.parametrize(("field", "value"), [
    ("horizon_steps", 1), ("ts_s", 0.0), ("ts_s", float("nan")), ("u_min", (5.0, 0.1, -0.35)),
    ("u_max", (9.0, 0.35, 0.35)), ("q_x", (1.0,) * 7), ("q_u", (-1.0, 1.0, 1.0)),
    ("max_obstacles", 0), ("deadline_ms", -1.0), ("backend", "osqp"),
    ("fallback_backends", ("nope",)), ("safety_radius_max_m", -0.1), ("hpipm_mode", "fast"),
    ("escape_offset_m", -0.1), ("escape_trigger_m", float("nan")),
])
def test_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlannerConfig(**{field: value})


def test_packaged_toml_holds_the_defaults():
    assert PlannerConfig.from_toml(PlannerConfig.default_toml_path()) == PlannerConfig()
