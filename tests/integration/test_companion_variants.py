"""Every variant flies the projectile end to end; config and CLI selection of the variant."""

import numpy as np
import pytest

from companion import config as cfgmod
from companion import flightlog
from companion.cli import build_parser, config_from_args
from companion.config import VARIANTS, CompanionConfig, ConfigError
from companion.controller import Controller
from companion.demo import fly, load_scenario
from companion.safety import FlightState
from planner import ApfPlanner, NoAvoidancePlanner, StaticObstaclePlanner

KINDS = {"nmpc-static": StaticObstaclePlanner, "hover": NoAvoidancePlanner, "apf": ApfPlanner}


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_flies_the_projectile_inside_the_input_box(variant, tmp_path, shared_planner):
    cfg = cfgmod.replace(CompanionConfig(), variant=variant)
    s = fly(load_scenario("projectile"), cfg, out_dir=tmp_path, planner=shared_planner)
    assert s["obstacles"] and s["cycles"] > 60, s
    log = flightlog.load(s["log"])
    offboard = log["safety_state"] == int(FlightState.OFFBOARD)
    assert offboard.sum() > 40, "the flight ran in OFFBOARD"
    pcfg = shared_planner.cfg
    u = np.stack([log["u_thrust_m_s2"], log["u_phi_rad"], log["u_theta_rad"]], axis=1)
    assert np.isfinite(u).all()
    assert np.all(u >= np.array(pcfg.u_min) - 1e-9) and np.all(u <= np.array(pcfg.u_max) + 1e-9)
    assert np.all((log["cmd_throttle"] >= 0.0) & (log["cmd_throttle"] <= 1.0))
    assert (log["plan_status"][offboard] == 0).mean() > 0.9  # the variant's plans are ok
    if variant == "nmpc":
        for o in s["obstacles"]:
            assert o["min_distance_m"] >= 0.95 * o["r_obs_m"], o
    if variant == "apf":  # no hover fallback interrupted it: every tilt step in the window
        steps = np.abs(np.diff(u[offboard][:, 1:], axis=0))
        assert steps.max() <= pcfg.dphi_max_rad + 1e-6


def test_controller_builds_the_variant_on_the_shared_nmpc(shared_planner):
    for variant in VARIANTS:
        c = Controller(cfgmod.replace(CompanionConfig(), variant=variant), planner=shared_planner)
        try:
            if variant == "nmpc":
                assert c.planner is shared_planner
            else:
                assert isinstance(c.planner, KINDS[variant])
                assert getattr(c.planner, "nmpc", shared_planner) is shared_planner
            assert c.pcfg is shared_planner.cfg
        finally:
            c.close()


def test_apf_controller_builds_no_nmpc():
    c = Controller(cfgmod.replace(CompanionConfig(), variant="apf"))
    try:
        assert isinstance(c.planner, ApfPlanner)
    finally:
        c.close()


def test_variant_in_config_toml_and_replace(tmp_path):
    assert CompanionConfig().variant == "nmpc"
    p = tmp_path / "c.toml"
    p.write_text('variant = "apf"\n[mission]\nhold_ned_m = [0.0, 0.0, -1.5]\n')
    assert cfgmod.load(p).variant == "apf"
    assert cfgmod.replace(CompanionConfig(), variant="hover").variant == "hover"
    with pytest.raises(ConfigError) as exc:
        cfgmod.replace(CompanionConfig(), variant="rrt")
    assert exc.value.field == "variant"
    p.write_text('variant = "pid"\n')
    with pytest.raises(ConfigError, match="variant"):
        cfgmod.load(p)


@pytest.mark.parametrize("command", ["demo", "run"])
def test_planner_flag_sets_the_variant(command, tmp_path):
    args = build_parser().parse_args([command, "--planner", "nmpc-static"])
    assert config_from_args(args).variant == "nmpc-static"
    p = tmp_path / "c.toml"
    p.write_text('variant = "apf"\n')
    assert config_from_args(build_parser().parse_args([command, "--config", str(p)])
                            ).variant == "apf"
    assert config_from_args(build_parser().parse_args(
        [command, "--config", str(p), "--planner", "hover"])).variant == "hover"
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--planner", "rrt"])
    assert exc.value.code == 2
