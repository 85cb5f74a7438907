"""Config loading and CLI value errors: exit code 2 and one line naming the flag."""

import subprocess
import sys

import pytest

from companion import config as cfgmod
from companion.cli import build_parser, config_from_args, main
from companion.config import CompanionConfig, ConfigError


def _run_args(*argv):
    return config_from_args(build_parser().parse_args(["run", *argv]))


def _usage_error(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_flags_override_defaults_in_ned():
    cfg = _run_args("--hold", "1,2,-1.5", "--radius", "101=0.6", "--radius-class",
                    "projectile=0.3", "--obstacle-radius", "0.5", "--hover-throttle", "0.45",
                    "--safety-radius-max", "0", "--arm")
    assert cfg.mission.hold_ned_m == (1.0, 2.0, -1.5)
    assert cfg.obstacles.radius_by_id == {101: 0.6}
    assert cfg.obstacles.radius_by_class == {"projectile": 0.3}
    assert cfg.obstacles.default_radius_m == 0.5
    assert cfg.obstacles.safety_radius_max_m == 0.0
    assert cfg.thrust.hover_throttle == 0.45
    assert cfg.arm is True


def test_defaults_do_not_arm():
    assert _run_args().arm is False


@pytest.mark.parametrize(("argv", "flag"), [
    (["--hold", "1,2"], "--hold"),
    (["--hold", "a,b,c"], "--hold"),
    (["--hold", "0,0,nan"], "--hold"),
    (["--obstacle-radius", "-0.4"], "--obstacle-radius"),
    (["--radius", "101=-1"], "--radius"),
    (["--radius", "x=0.4"], "--radius"),
    (["--radius", "101"], "--radius"),
    (["--radius-class", "rocket=0.4"], "--radius-class"),
    (["--hover-throttle", "1.5"], "--hover-throttle"),
    (["--safety-radius-max", "inf"], "--safety-radius-max"),
    (["--config", "/nonexistent/c.toml"], "--config"),
    (["--connect", "tcp:1.2.3.4:5"], "--connect"),
])
def test_bad_values_exit_2_naming_the_flag(capsys, argv, flag):
    err = _usage_error(capsys, "run", *argv)
    assert flag in err


def test_bad_toml_values_name_the_key(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text("[obstacles]\ndefault_radius_m = -1\n")
    assert "obstacles.default_radius_m" in _usage_error(capsys, "run", "--config", str(p))
    p.write_text("[obstacles]\nradius_by_class = { rocket = 0.4 }\n")
    assert "rocket" in _usage_error(capsys, "run", "--config", str(p))
    p.write_text("[mission]\nhold_ned_m = [0, 0]\n")
    assert "mission.hold_ned_m" in _usage_error(capsys, "run", "--config", str(p))
    p.write_text("[mision]\n")
    assert "unknown section" in _usage_error(capsys, "run", "--config", str(p))
    p.write_text("this is = = not toml")
    assert "invalid TOML" in _usage_error(capsys, "run", "--config", str(p))


def test_toml_config_round_trip(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("""
[link]
connect = "udpin:0.0.0.0:14550"
[mission]
hold_ned_m = [1.0, 0.0, -2.0]
waypoints_ned_m = [[0, 0, -1], [2, 0, -1]]
yaw_ned_rad = 0.5
[obstacles]
radius_by_id = { 100 = 0.4, 101 = 0.6 }
[thrust]
hover_throttle = 0.35
""")
    cfg = cfgmod.load(p)
    assert cfg.link.connect == "udpin:0.0.0.0:14550"
    assert cfg.mission.waypoints_ned_m == ((0.0, 0.0, -1.0), (2.0, 0.0, -1.0))
    assert cfg.obstacles.radius_by_id == {100: 0.4, 101: 0.6}
    # flags still override the file
    cfg2 = _run_args("--config", str(p), "--hover-throttle", "0.4")
    assert cfg2.thrust.hover_throttle == 0.4 and cfg2.mission.yaw_ned_rad == 0.5


def test_validate_refuses_inconsistent_records():
    with pytest.raises(ConfigError, match=r"thrust\.hover_throttle"):
        cfgmod.replace(CompanionConfig(),
                       thrust={"hover_throttle": 0.95, "hover_throttle_max": 0.9})


def test_help_teaches_the_tool():
    out = subprocess.run([sys.executable, "-m", "companion", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for word in ("demo", "run", "plot", "NED", "OFFBOARD"):
        assert word in out


def test_shipped_default_config_is_valid_and_holds_the_paper_defaults():
    from importlib.resources import files

    cfg = cfgmod.load(str(files("companion") / "default.toml"))
    assert cfg == CompanionConfig(planner=cfg.planner)
    assert cfg.planner["horizon_steps"] == 40 and cfg.planner["dphi_max_rad"] == 0.08


def test_plot_of_a_missing_or_empty_log_exits_2(tmp_path, capsys):
    assert "file not found" in _usage_error(capsys, "plot", str(tmp_path / "none.csv"))
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,solve_ms\n")
    assert "not a flight log" in _usage_error(capsys, "plot", str(bad))


def test_unknown_demo_scenario_exits_2(capsys):
    assert "unknown scenario" in _usage_error(capsys, "demo", "volcano")


@pytest.mark.parametrize(("argv", "flag"), [(["--loss", "2"], "--loss"),
                                            (["--latency-ms", "soon"], "--latency-ms"),
                                            (["--vehicle", "/nonexistent.toml"], "--vehicle")])
def test_bad_demo_fault_flags_exit_2(capsys, argv, flag):
    assert flag in _usage_error(capsys, "demo", "hover", *argv)


def test_unknown_thrust_curve_is_refused(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text('[thrust]\ncurve = "cubic"\n')
    assert "thrust.curve" in _usage_error(capsys, "run", "--config", str(p))


@pytest.mark.parametrize("value", ["0", "1e9", "nan"])
def test_an_implausible_acceleration_limit_is_refused(tmp_path, capsys, value):
    p = tmp_path / "c.toml"
    p.write_text(f"[safety]\nmax_acceleration_m_s2 = {value}\n")
    assert "safety.max_acceleration_m_s2" in _usage_error(capsys, "run", "--config", str(p))
