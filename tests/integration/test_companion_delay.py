"""Delay compensation flown end to end: the prediction over the delay against the plant."""

from pathlib import Path

import numpy as np
import pytest

from companion import config as cfgmod
from companion import flightlog
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.report import IDENT_WAYPOINTS_NED_M
from companion.safety import FlightState

VEHICLE = Path(__file__).resolve().parents[1] / "data" / "latency_vehicle.toml"


def _vehicle(tmp_path: Path, latency_ms: float) -> Path:
    text = Path(VEHICLE).read_text(encoding="utf-8").replace(
        "command_latency_ms = 100.0", f"command_latency_ms = {latency_ms}")
    out = tmp_path / f"vehicle_{latency_ms:.0f}.toml"
    out.write_text(text, encoding="utf-8")
    return out


def _waypoint_flight(tmp_path, planner, *, latency_ms: float, delay: dict) -> np.ndarray:
    # the prior is the plant's own model (the planner's): what is compared is the prediction
    cfg = cfgmod.replace(CompanionConfig(), delay=delay, identification={"prior_tau_s": 0.0},
                         mission={"waypoints_ned_m": ((0.0, 0.0, -1.0), (0.8, -0.5, -1.3))})
    s = fly(load_scenario("hover"), cfg, out_dir=tmp_path / f"d{latency_ms:.0f}",
            planner=planner, sim_args=("--vehicle", str(_vehicle(tmp_path, latency_ms))))
    log = flightlog.load(s["log"])
    return log[log["safety_state"] == int(FlightState.OFFBOARD)]


def test_prediction_over_the_delay_matches_the_plant(tmp_path, shared_planner):
    """x0 (the state the plan starts from) is the state the plant reaches a delay later."""
    log = _waypoint_flight(tmp_path, shared_planner, latency_ms=100.0,
                           delay={"latency_ms": 100.0})
    assert np.allclose(log["delay_ms"], 100.0)
    lag = 2  # 100 ms = two 50 ms cycles in lockstep
    t = log["time_s"]
    assert np.allclose(t[lag:] - t[:-lag], 0.1, atol=1e-3)
    pred = np.stack([log["x0_n_m"], log["x0_e_m"], log["x0_d_m"]], axis=1)[:-lag]
    meas = np.stack([log["pos_n_m"], log["pos_e_m"], log["pos_d_m"]], axis=1)
    err = np.linalg.norm(pred - meas[lag:], axis=1)
    stale = np.linalg.norm(meas[:-lag] - meas[lag:], axis=1)
    moving = stale > 0.02  # where the vehicle moves, not using the prediction costs a lot
    assert moving.sum() > 10, "the waypoint leg moves the vehicle"
    # position noise is 2 mm per axis on both ends of the comparison
    assert np.max(err) < 0.02 and np.median(err) < 0.006, (np.max(err), np.median(err))
    assert np.median(err[moving]) < 0.2 * np.median(stale[moving])
    # world-frame pitch (planner) = -PX4 pitch at yaw 0
    tilt_err = np.abs(log["x0_theta_rad"][:-lag] + log["pitch_rad"][lag:])
    assert np.max(tilt_err) < 0.01, np.max(tilt_err)


HOVER_LONG = Path(__file__).resolve().parents[1] / "data" / "hover_long.toml"
MISMATCHED = Path(__file__).resolve().parents[1] / "data" / "mismatched_vehicle.toml"


def _offboard(s: dict) -> np.ndarray:
    log = flightlog.load(s["log"])
    return log[log["safety_state"] == int(FlightState.OFFBOARD)]


@pytest.mark.parametrize("latency_ms", [0.0, 50.0, 100.0, 150.0])
def test_online_delay_estimate_converges(tmp_path, shared_planner, latency_ms):
    """Waypoint legs excite the attitude; the logged estimate ends within 20 ms of the truth."""
    cfg = cfgmod.replace(CompanionConfig(), mission={"waypoints_ned_m": IDENT_WAYPOINTS_NED_M,
                                                     "waypoint_acceptance_m": 0.2})
    s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=tmp_path / "wp", planner=shared_planner,
            sim_args=("--vehicle", str(_vehicle(tmp_path, latency_ms))))
    log = _offboard(s)
    est = log["delay_ms"]
    assert np.all((est >= 0.0) & (est <= 400.0))  # bounded all along
    assert abs(est[-1] - latency_ms) <= 20.0, (latency_ms, est[-1])
    # the matched plant: the identified attitude response is the model's own
    assert abs(log["tau_phi_s"][-1] - 0.5) < 0.1 and abs(log["k_phi"][-1] - 1.0) < 0.1


def test_compensation_removes_the_ringing_of_a_delayed_vehicle(tmp_path, shared_planner):
    """Mismatched vehicle behind 2 x 150 ms of link: it rings without compensation; with the
    online estimate (the default) the ringing stops once the delay is identified."""
    from companion.metrics import ringing_std_rad

    ring, delay = {}, {}
    for name, changes in (("off", {"compensate": False}), ("online", {})):
        cfg = cfgmod.replace(CompanionConfig(), delay=changes)
        s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=tmp_path / name,
                planner=shared_planner,
                sim_args=("--vehicle", str(MISMATCHED), "--latency-ms", "150"))
        log = _offboard(s)
        late = log["time_s"] > log["time_s"][-1] - 5.0
        ring[name] = ringing_std_rad(log["time_s"][late], log["cmd_roll_rad"][late])[0]
        delay[name] = log["delay_ms"][-1]
    # truth: 150 ms each way on the link plus the vehicle's own 40 ms
    assert abs(delay["online"] - 340.0) <= 20.0, delay
    assert ring["off"] > 0.05, ring
    assert ring["online"] < 0.3 * ring["off"], ring


@pytest.mark.parametrize("name", ["projectile", "bounce", "multiple", "pedestrian", "static"])
def test_every_scenario_keeps_r_obs_with_150_ms_of_latency(name, tmp_path, shared_planner):
    """Defaults only: the delay is unknown at the start and estimated in flight."""
    s = fly(load_scenario(name), CompanionConfig(), out_dir=tmp_path / name,
            planner=shared_planner, sim_args=("--vehicle", str(_vehicle(tmp_path, 150.0))))
    assert s["collisions"] == 0 and s["radius_violations"] == 0, s["obstacles"]
    for o in s["obstacles"]:
        assert o["min_distance_m"] >= o["r_obs_m"], o


@pytest.mark.parametrize(("link_ms", "vehicle_ms"), [(0.0, 0.0), (100.0, 0.0), (0.0, 150.0),
                                                     (50.0, 70.0)])
def test_the_echo_gives_the_delay_in_a_hover_at_once(tmp_path, shared_planner, link_ms,
                                                     vehicle_ms):
    """A hover excites nothing, so the attitude fit says nothing; the ATTITUDE_TARGET echo
    gives the delay within 20 ms (the simulator streams it at the 50 Hz asked for, at its
    own phase within the lockstep step) half a second into OFFBOARD (before it the echo is
    the autopilot's own setpoint), and it is the delay compensated until the fit is
    accepted."""
    s = fly(load_scenario("hover"), CompanionConfig(), out_dir=tmp_path / "h",
            planner=shared_planner,
            sim_args=("--vehicle", str(_vehicle(tmp_path, vehicle_ms)),
                      "--latency-ms", str(link_ms)))
    log = _offboard(s)
    truth = 2.0 * link_ms + vehicle_ms
    t = log["time_s"] - log["time_s"][0]
    echo = log["echo_delay_ms"]
    later = t > 0.5 + truth / 1000.0
    assert later.sum() > 20 and np.all(np.isfinite(echo[later]))
    assert np.all(np.abs(echo[later] - truth) <= 20.0), (truth, echo[later][[0, -1]])
    assert np.allclose(log["delay_ms"][later], echo[later])


def test_the_echo_stops_the_ringing_before_the_fit_is_accepted(tmp_path, shared_planner):
    """Mismatched vehicle behind 2 x 150 ms of link, a plain hover (the fit never accepts
    a delay), under the paper's slow attitude prior: without the echo the command rings from
    the start; with it, it does not."""
    from companion.metrics import ringing_std_rad

    ring = {}
    for name, changes in (("echo", {}), ("no_echo", {"echo": False})):
        cfg = cfgmod.replace(CompanionConfig(), delay=changes,
                             identification={"prior_tau_s": 0.0})
        s = fly(load_scenario("hover"), cfg, out_dir=tmp_path / name, planner=shared_planner,
                sim_args=("--vehicle", str(MISMATCHED), "--latency-ms", "150"))
        log = _offboard(s)
        t = log["time_s"] - log["time_s"][0]
        early = (t >= 0.5) & (t < 4.0)
        ring[name] = ringing_std_rad(log["time_s"][early], log["cmd_roll_rad"][early])[0]
    assert ring["no_echo"] > 0.05, ring
    assert ring["echo"] < 0.3 * ring["no_echo"], ring


def test_the_companion_flies_px4s_rates_in_lockstep_with_the_echo_streamed(tmp_path,
                                                                          shared_planner):
    """px4_sih: position at its own rate within the step, the ATTITUDE_TARGET stream asked
    for at 50 Hz on top of the step's own. Every step is answered (no lockstep timeout, no
    free run), a cycle every 50 ms, and the echo gives the preset's command latency (its
    setpoint path; the link is clean) within 20 ms."""
    from sim_bridge.vehicle import VehicleParams

    truth_ms = VehicleParams.from_preset("px4_sih").command_latency_ms
    s = fly(load_scenario("projectile"), CompanionConfig(), out_dir=tmp_path / "p",
            planner=shared_planner, sim_args=("--vehicle", "px4_sih"))
    sim = s["sim"]
    assert sim["lockstep_timeouts"] == 0 and sim["free_run_steps"] == 0, sim
    # the run ends when the simulator says it powers off (its scenario is over)
    assert s["end"] == "autopilot powering off" and s["cycle_period_ms"]["max"] == 50.0, s
    assert s["state_rates_hz"]["ATTITUDE_TARGET"] > 40.0  # the stream, not one per step
    log = _offboard(s)
    later = log["time_s"] - log["time_s"][0] > 0.5
    assert np.all(np.abs(log["echo_delay_ms"][later] - truth_ms) <= 20.0)
    assert s["collisions"] == 0 and s["radius_violations"] == 0
