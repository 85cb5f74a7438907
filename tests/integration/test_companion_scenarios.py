"""The paper's scenarios flown end to end: simulator process + companion over loopback UDP."""

from pathlib import Path

import numpy as np
import pytest

from companion import flightlog
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.safety import FlightState


def _fly(name, tmp_path, planner, **kw):
    return fly(load_scenario(name), CompanionConfig(), out_dir=tmp_path / name, planner=planner,
               **kw)


@pytest.mark.parametrize("name", ["static", "projectile", "pedestrian", "bounce", "multiple"])
def test_scenario_flown_without_collision(name, tmp_path, shared_planner):
    s = _fly(name, tmp_path, shared_planner)
    assert s["collisions"] == 0, s
    assert s["obstacles"], "the scenario has obstacles and the simulator reports them"
    for o in s["obstacles"]:
        assert o["min_distance_m"] >= 0.95 * o["r_obs_m"], o
    assert s["solve_ms"]["median"] is not None
    log = flightlog.load(s["log"])
    offboard = log["safety_state"] == int(FlightState.OFFBOARD)
    assert offboard.sum() > 40, "the flight ran in OFFBOARD"
    # the tracker saw every obstacle of the scenario
    ids = {int(v) for k in range(4) for v in log[f"obs{k}_id"] if v >= 0}
    assert ids == {o["id"] for o in s["obstacles"]}


def test_hover_holds_within_a_decimetre(tmp_path, shared_planner):
    s = _fly("hover", tmp_path, shared_planner)
    log = flightlog.load(s["log"])
    sc = load_scenario("hover")
    offboard = np.flatnonzero(log["safety_state"] == int(FlightState.OFFBOARD))
    assert offboard.size > 40
    settled = offboard[20:]  # one second after engagement
    pos = np.stack([log["pos_n_m"], log["pos_e_m"], log["pos_d_m"]], axis=1)[settled]
    err = np.linalg.norm(pos - np.asarray(sc.hold_ned_m), axis=1)
    assert err.max() < 0.1, err.max()


MISMATCHED = str(Path(__file__).parent.parent / "data" / "mismatched_vehicle.toml")


@pytest.mark.parametrize("name", ["hover", "projectile", "multiple"])
def test_mismatched_vehicle_with_latency(name, tmp_path, shared_planner):
    """Another plant than the planner's model: the hold and the avoidance still work."""
    s = _fly(name, tmp_path, shared_planner, sim_args=("--vehicle", MISMATCHED))
    assert s["collisions"] == 0, s
    for o in s["obstacles"]:
        assert o["min_distance_m"] >= 0.95 * o["r_obs_m"], o
    log = flightlog.load(s["log"])
    offboard = np.flatnonzero(log["safety_state"] == int(FlightState.OFFBOARD))
    # the hover throttle was learnt before OFFBOARD from the autopilot's own throttle
    assert log["hover_throttle"][offboard[0]] == pytest.approx(0.62, abs=0.03)
    if name == "hover":
        pos = np.stack([log["pos_n_m"], log["pos_e_m"], log["pos_d_m"]], axis=1)
        err = np.linalg.norm(pos[offboard[20:]] - np.asarray(load_scenario(name).hold_ned_m),
                             axis=1)
        assert err.max() < 0.15, err.max()


def test_waypoint_mission_is_flown_in_order(tmp_path, shared_planner):
    from companion import config as cfgmod

    wps = ((0.0, 0.0, -1.0), (0.8, 0.0, -1.0), (0.8, -0.6, -1.3))
    cfg = cfgmod.replace(CompanionConfig(), mission={"waypoints_ned_m": wps})
    s = fly(load_scenario("hover"), cfg, out_dir=tmp_path, planner=shared_planner,
            sim_args=("--duration", "8"))
    log = flightlog.load(s["log"])
    ref = np.stack([log["ref_n_m"], log["ref_e_m"], log["ref_d_m"]], axis=1)
    pos = np.stack([log["pos_n_m"], log["pos_e_m"], log["pos_d_m"]], axis=1)
    # references visit the waypoints in order (up to the bounded integrator offset)
    order = [int(np.argmin(np.linalg.norm(np.asarray(wps) - r, axis=1))) for r in ref]
    assert order == sorted(order) and order[-1] == 2
    assert np.linalg.norm(pos[-1] - wps[-1]) < 0.1
