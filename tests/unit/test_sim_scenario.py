"""Scenario files, obstacle physics, playback from OFFBOARD engagement, ground truth."""

import numpy as np
import pytest

from sim_bridge.core import SimCore
from sim_bridge.scenario import (
    SCENARIO_NAMES,
    GroundTruth,
    ObstacleSpec,
    ObstacleState,
    Scenario,
    load_scenario,
    step_obstacle,
)
from sim_bridge.vehicle import VehicleParams

P = VehicleParams.from_toml()
DT = 0.005


def fly(spec, seconds):
    obs = ObstacleState.initial(spec)
    track = []
    for k in range(round(seconds / DT)):
        step_obstacle(obs, k * DT, DT)
        track.append(obs.pos_ned_m.copy())
    return obs, np.array(track)


def test_all_scenarios_load_with_the_papers_radii():
    radii = {name: [o.r_obs_m for o in load_scenario(name).obstacles] for name in SCENARIO_NAMES}
    assert radii == {"hover": [], "static": [0.4], "projectile": [0.4], "pedestrian": [0.6],
                     "bounce": [0.4], "multiple": [0.4, 0.4]}
    for name in SCENARIO_NAMES:
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.vehicle_pos_ned_m == (0.0, 0.0, -1.0)
        assert all(100 <= o.id < 200 for o in sc.obstacles)


def test_default_projectile_is_the_planner_benchmark_throw():
    (o,) = load_scenario("projectile").obstacles
    assert o.pos0_ned_m == (3.0, -0.1, -1.2) and o.vel0_ned_m_s == (-4.0, 0.0, -3.41)
    _, track = fly(o, o.launch_s + 1.5)
    d = np.linalg.norm(track - np.array([0.0, 0.0, -1.0]), axis=1)
    assert d.min() < 0.2  # aimed at the hovering vehicle
    assert d.min() < o.r_obs_m


def test_bounce_hits_after_exactly_one_bounce():
    (o,) = load_scenario("bounce").obstacles
    obs = ObstacleState.initial(o)
    best, bounces_at_best = 1e9, None
    lowest = -np.inf
    for k in range(round((o.launch_s + 2.0) / DT)):
        step_obstacle(obs, k * DT, DT)
        d = np.linalg.norm(obs.pos_ned_m - np.array([0.0, 0.0, -1.0]))
        lowest = max(lowest, obs.pos_ned_m[2])
        if d < best:
            best, bounces_at_best = d, obs.bounces
    assert bounces_at_best == 1 and best < 0.2
    assert lowest <= -o.body_radius_m + 1e-9  # the floor is z=0 minus the ball's radius


def test_pedestrian_walks_at_the_vehicle():
    (o,) = load_scenario("pedestrian").obstacles
    assert o.motion == "constant_velocity" and np.linalg.norm(o.vel0_ned_m_s) == 1.2
    _, track = fly(o, 6.0)
    d = np.linalg.norm(track - np.array([0.0, 0.0, -1.0]), axis=1)
    assert d.min() < 0.1
    assert np.ptp(track[:, 2]) == 0.0  # walks level


def test_multiple_has_a_uav_on_collision_course_and_a_projectile():
    uav, ball = load_scenario("multiple").obstacles
    assert uav.motion == "constant_velocity" and ball.motion == "ballistic"
    for spec in (uav, ball):
        _, track = fly(spec, 4.0)
        d = np.linalg.norm(track - np.array([0.0, 0.0, -1.0]), axis=1)
        assert d.min() < 0.2


def test_quadratic_drag_slows_a_ball_more_than_a_vacuum():
    base = dict(id=100, r_obs_m=0.4, body_radius_m=0.1, launch_s=0.0,
                pos0_ned_m=(0.0, 0.0, -50.0), vel0_ned_m_s=(10.0, 0.0, 0.0))
    vac, _ = fly(ObstacleSpec(**base), 1.0)
    air, _ = fly(ObstacleSpec(**base, drag_per_m=0.05), 1.0)
    assert vac.vel_ned_m_s[0] == pytest.approx(10.0)
    assert air.vel_ned_m_s[0] < 9.6 and air.vel_ned_m_s[2] < vac.vel_ned_m_s[2]


def test_ball_settles_and_rolls_on_the_floor():
    spec = ObstacleSpec(id=100, r_obs_m=0.4, body_radius_m=0.1, launch_s=0.0,
                        pos0_ned_m=(0.0, 0.0, -1.0), vel0_ned_m_s=(1.0, 0.0, 0.0),
                        restitution=0.5)
    obs, track = fly(spec, 8.0)
    assert obs.bounces >= 2 and obs.rolling
    assert track[:, 2].max() <= -0.1 + 1e-9
    assert obs.vel_ned_m_s[0] == pytest.approx(0.0, abs=1e-9)  # rolling friction stopped it


def test_obstacles_wait_for_offboard_then_launch_on_time():
    core = SimCore(load_scenario("projectile"), P, seed=0)
    start = np.array(core.scenario.obstacles[0].pos0_ned_m)
    core.step(3.0)  # hold, no OFFBOARD yet: the ball sits in the thrower's hand
    np.testing.assert_array_equal(core.obstacles[0].pos_ned_m, start)
    core.autopilot.handle_setpoint(core.t_s, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
    core.autopilot.set_mode_command(core.t_s, core.state, 1, 6, 0)
    engaged = core.t_s
    while core.scenario_time_s < 0.99:
        core.autopilot.handle_setpoint(core.t_s, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
        core.step(0.05)
    np.testing.assert_array_equal(core.obstacles[0].pos_ned_m, start)
    core.step(0.1)
    assert core.obstacles[0].launched
    assert core.obstacles[0].pos_ned_m[0] < start[0] - 0.2
    assert core.autopilot.offboard_engaged_s == engaged


def test_playback_is_identical_for_a_seed_and_noise_differs_across_seeds():
    def run(seed):
        core = SimCore(load_scenario("projectile"), P, seed=seed)
        core.autopilot.handle_setpoint(0.0, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
        core.autopilot.set_mode_command(0.0, core.state, 1, 6, 0)
        meas = []
        for _ in range(60):
            core.autopilot.handle_setpoint(core.t_s, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
            core.step(0.05)
            meas.append(core.measured_obstacle(0))
        return core, np.array(meas)

    a, ma = run(3)
    b, mb = run(3)
    c, mc = run(4)
    np.testing.assert_array_equal(a.obstacles[0].pos_ned_m, b.obstacles[0].pos_ned_m)
    np.testing.assert_array_equal(ma, mb)
    np.testing.assert_array_equal(a.obstacles[0].pos_ned_m, c.obstacles[0].pos_ned_m)
    assert not np.array_equal(ma, mc)
    rec = a.obstacle_records()[0]
    assert rec["id"] == 100 and rec["min_distance_m"] < 0.4
    assert rec["radius_violations"] == 1 and rec["collisions"] == 1


def test_ground_truth_counts_episodes_not_samples():
    gt = GroundTruth(r_obs_m=0.4, collision_distance_m=0.2)
    for t, d in enumerate([1.0, 0.39, 0.3, 0.1, 0.15, 0.5, 0.35, 0.6]):
        gt.update(float(t), d)
    assert gt.min_distance_m == 0.1
    assert gt.radius_violations == 2 and gt.collisions == 1
    assert gt.first_violation_s == 1.0 and gt.first_collision_s == 3.0


def test_bad_scenarios_raise_value_errors_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match="motion"):
        Scenario.from_dict({"obstacles": [{"id": 100, "r_obs_m": 0.4,
                                           "pos0_ned_m": [0, 0, 0], "motion": "teleport"}]})
    with pytest.raises(ValueError, match="pos0_ned_m"):
        Scenario.from_dict({"obstacles": [{"id": 100, "r_obs_m": 0.4, "pos0_ned_m": [0, 0]}]})
    with pytest.raises(ValueError, match="duraton_s"):
        Scenario.from_dict({"duraton_s": 3})
    with pytest.raises(ValueError, match="unique"):
        o = {"id": 100, "r_obs_m": 0.4, "pos0_ned_m": [1, 0, -1]}
        Scenario.from_dict({"obstacles": [o, o]})
    with pytest.raises(ValueError, match="scenario"):
        load_scenario(tmp_path / "missing.toml")
    f = tmp_path / "mine.toml"
    f.write_text('name = "mine"\nduration_s = 2.0\n[vehicle]\npos_ned_m = [1.0, 2.0, -3.0]\n')
    sc = load_scenario(f)
    assert sc.name == "mine" and sc.vehicle_pos_ned_m == (1.0, 2.0, -3.0)
