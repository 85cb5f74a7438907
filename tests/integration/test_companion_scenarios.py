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
    assert s["collisions"] == 0 and s["radius_violations"] == 0, s["obstacles"]
    assert s["obstacles"], "the scenario has obstacles and the simulator reports them"
    for o in s["obstacles"]:
        assert o["min_distance_m"] >= o["r_obs_m"], o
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


@pytest.mark.parametrize(("name", "yaw_ned_rad"), [("hover", 1.2), ("projectile", -1.57)])
def test_flown_at_another_heading(name, yaw_ned_rad, tmp_path, shared_planner):
    """The world-frame plan is rotated into the heading frame: a wrong sign would diverge."""
    from companion import config as cfgmod

    cfg = cfgmod.replace(CompanionConfig(), mission={"yaw_ned_rad": yaw_ned_rad})
    s = fly(load_scenario(name), cfg, out_dir=tmp_path, planner=shared_planner)
    assert s["collisions"] == 0
    for o in s["obstacles"]:
        assert o["min_distance_m"] >= 0.95 * o["r_obs_m"], o
    log = flightlog.load(s["log"])
    assert abs(log["yaw_rad"][-1] - yaw_ned_rad) < 0.05
    if name == "hover":
        pos = np.stack([log["pos_n_m"], log["pos_e_m"], log["pos_d_m"]], axis=1)
        assert np.linalg.norm(pos[-20:] - np.asarray(load_scenario(name).hold_ned_m),
                              axis=1).max() < 0.1


def test_demo_json_summary_and_plots(tmp_path):
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "companion", "demo", "static", "--json",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("scenario", "collisions", "radius_violations", "obstacles", "solve_ms",
                "sim_time_s", "wall_time_s"):
        assert key in s
    assert set(s["solve_ms"]) >= {"median", "p99", "max"}
    assert {"id", "r_obs_m", "min_distance_m"} <= set(s["obstacles"][0])
    assert s["scenario"] == "static" and s["collisions"] == 0
    for png in ("paths.png", "distances.png", "solve_time.png", "e_traj.png"):
        assert (tmp_path / png).stat().st_size > 10_000


def test_a_simulator_that_cannot_start_is_a_clear_error(tmp_path, shared_planner):
    from companion.demo import DemoError

    bad = tmp_path / "vehicle.toml"
    bad.write_text("[dynamics]\nhover_throttle = 7.0\n")
    with pytest.raises(DemoError, match="exited before its first heartbeat") as exc:
        _fly("hover", tmp_path, shared_planner, sim_args=("--vehicle", str(bad)))
    assert "hover_throttle" in str(exc.value)  # the simulator's own reason is passed on


def test_a_static_obstacle_on_the_path_to_a_waypoint_is_flown_around(tmp_path, shared_planner,
                                                                     monkeypatch):
    """The straight line from the hover point to the waypoint runs through the obstacle.
    Every clearance the planner is given keeps the user's r_obs as its floor, and r_obs +
    r_s at the horizon's end (r_s grows to safety_radius_max)."""
    from companion import config as cfgmod

    scen = load_scenario(str(Path(__file__).parent.parent / "data" / "static_on_path.toml"))
    cfg = cfgmod.replace(CompanionConfig(), mission={
        "waypoints_ned_m": ((0.0, 0.0, -1.0), (2.5, 0.0, -1.0)), "waypoint_acceptance_m": 0.2})
    given: list[np.ndarray] = []
    solve = shared_planner.solve

    def spy(x0, u_prev, x_ref, obs, clr, active, **kw):
        given.append(np.asarray(clr)[np.asarray(active, dtype=bool)].copy())
        return solve(x0, u_prev, x_ref, obs, clr, active, **kw)

    monkeypatch.setattr(shared_planner, "solve", spy)
    s = fly(scen, cfg, out_dir=tmp_path / "on_path", planner=shared_planner)
    r_obs = scen.radii_m[100]
    clr = np.concatenate([g for g in given if g.size])
    assert len(clr) > 50, "the obstacle reached the planner"
    assert clr.min() >= r_obs - 1e-9
    assert clr[:, -1].min() >= r_obs + cfg.obstacles.safety_radius_max_m - 1e-9
    (o,) = s["obstacles"]
    assert s["collisions"] == 0 and o["radius_violations"] == 0, o
    assert o["min_distance_m"] >= o["r_obs_m"], o
    log = flightlog.load(s["log"])
    assert log["pos_n_m"].max() > 2.0, "it got past the obstacle towards the waypoint"


DIVE = Path(__file__).parent.parent / "data"


@pytest.mark.parametrize("floor", [None, 0.4])
def test_escaping_throws_never_dives_into_the_floor(floor, tmp_path, shared_planner):
    """Without a floor the escape of this campaign case is a dive into the ground (a crash on
    any real vehicle; whether the ball then passes inside r_obs turns on millimetres); with
    safety.min_altitude_m the vehicle stays above it and clear."""
    from companion import config as cfgmod

    # under the paper's attitude prior, with which the case was drawn (with the companion's
    # faster prior it sinks to 0.10 m without the floor: close, but no dive to test)
    cfg = cfgmod.replace(CompanionConfig(), safety={"min_altitude_m": floor},
                         identification={"prior_tau_s": 0.0})
    s = fly(load_scenario(str(DIVE / "dive_to_floor.toml")), cfg, out_dir=tmp_path / "dive",
            planner=shared_planner,
            sim_args=("--vehicle", str(DIVE / "dive_to_floor_vehicle.toml")))
    log = flightlog.load(s["log"])
    lowest_m = float(-log["pos_d_m"].max())
    if floor is None:
        assert lowest_m < 0.05, "the case no longer dives: it does not test the floor"
    else:
        assert lowest_m > floor - 0.1, lowest_m
        assert s["collisions"] == 0 and s["radius_violations"] == 0, s["obstacles"]
        for o in s["obstacles"]:
            assert o["min_distance_m"] >= o["r_obs_m"], o


def test_the_plot_worker_draws_a_log_and_falls_back_to_this_process(tmp_path, monkeypatch):
    import subprocess

    import companion.plot_worker as pw

    s = fly(load_scenario("hover"), CompanionConfig(), out_dir=tmp_path / "flight")
    log = Path(s["log"])
    names = {"paths.png", "distances.png", "solve_time.png", "e_traj.png", "attitude.png"}
    written = pw.PlotWorker().plot(log, tmp_path / "child")
    assert {p.name for p in written} == names and all(p.stat().st_size > 10_000
                                                      for p in written)
    with pytest.raises(ValueError, match="not a flight log"):
        pw.PlotWorker().plot(tmp_path / "flight" / "sim.log", tmp_path / "bad")

    def no_child(*args, **kw):
        raise OSError("no interpreter")

    monkeypatch.setattr(subprocess, "Popen", no_child)
    written = pw.PlotWorker().plot(log, tmp_path / "here")
    assert {p.name for p in written} == names


def test_the_log_shows_the_tracking_noise_each_track_measured(tmp_path, shared_planner):
    """A 2 cm tracking system (twice the configured floor): the log's per-track noise
    starts at the unverified assumption or above the floor, and settles at the
    simulator's noise."""
    s = _fly("projectile", tmp_path, shared_planner, sim_args=("--mocap-noise-m", "0.02"))
    log = flightlog.load(s["log"])
    noise = log["obs0_noise_m"][log["obs0_id"] >= 0]
    ob = CompanionConfig().obstacles
    assert noise.size > 40 and np.all(np.isfinite(noise))
    assert noise[0] == pytest.approx(ob.tracking_noise_unverified_m)
    assert np.all(noise >= ob.tracking_noise_m)
    assert np.abs(noise[-20:] - 0.02).max() < 0.006
