"""Avoidability on the run's own vehicle, and the joint test of several obstacles."""

import dataclasses
import math

import numpy as np
import pytest

from companion.campaign import avoid
from companion.campaign.draw import draw_run
from companion.campaign.spec import load
from sim_bridge.vehicle import VehicleParams

DT_S = 0.005


def _curves(**changes: float) -> avoid.Reach:
    return avoid.reach_curves(dataclasses.replace(VehicleParams(), **changes), 2.0)


def test_the_reach_is_the_vehicles_own():
    model = _curves()
    slow = _curves(tau_roll_s=0.8)
    weak = _curves(gain_roll=0.8)
    lagged = _curves(tau_thrust_s=0.08)
    low_ceiling = _curves(max_thrust_m_s2=11.0)
    t = 0.6
    side = model.at(model.side_m, t)
    assert slow.at(slow.side_m, t) < 0.8 * side
    assert weak.at(weak.side_m, t) < 0.9 * side
    assert lagged.at(lagged.up_m, t) < model.at(model.up_m, t)
    assert low_ceiling.at(low_ceiling.up_m, t) < 0.5 * model.at(model.up_m, t)
    # full thrust while tilting carries the vehicle further sideways than holding altitude
    assert model.at(model.side_full_m, t) > side
    # and the rule's figure follows the vehicle it is given (a falling ball: sideways only)
    assert avoid.reach_m(t, math.pi / 2, slow) < avoid.reach_m(t, math.pi / 2, model)


def test_the_px4_cascade_reaches_sideways_faster_than_the_first_order_model():
    px4 = avoid.reach_curves(VehicleParams.load("px4_sih"), 2.0)
    model = _curves()
    assert px4.at(px4.side_m, 0.5) > model.at(model.side_m, 0.5)


def _pass(offset_m: np.ndarray, t_arrive_s: float, n: int) -> np.ndarray:
    """A path at 4 m/s along x that crosses x = 0 at t_arrive_s, offset by offset_m."""
    t = np.arange(n) * DT_S
    x = 4.0 * (t - t_arrive_s)
    return np.stack([x, np.zeros(n), np.zeros(n)], axis=1) + offset_m


def test_two_obstacles_from_both_sides_cover_what_one_leaves_open():
    hold = np.zeros(3)
    reach = _curves()
    n = round(2.0 / DT_S)
    # each sphere (0.4 m) passes 0.25 m to one side of the hold point at 1.0 s; the
    # vehicle can act from 0.5 s on, so it can move about 0.1 m by then
    left = _pass(np.array((0.0, 0.25, 0.0)), 1.0, n)
    right = _pass(np.array((0.0, -0.25, 0.0)), 1.0, n)
    above = _pass(np.array((0.0, 0.0, -0.25)), 1.0, n)
    below = _pass(np.array((0.0, 0.0, 0.25)), 1.0, n)
    r = np.full(4, 0.4)
    one = avoid.covered_at_s(left[None], r[:1], hold, 0.5, reach, DT_S)
    assert one is None  # one sphere leaves the other side open
    four = avoid.covered_at_s(np.stack([left, right, above, below]), r, hold, 0.5, reach,
                              DT_S)
    assert four is not None and four == pytest.approx(1.0, abs=0.1)
    # the same four a second later leave the vehicle time to climb out of the way
    late = [_pass(p[0] - left[0], 2.0, round(2.5 / DT_S))
            for p in (left, right, above, below)]
    late_reach = _curves()
    assert avoid.covered_at_s(np.stack(late), r, hold, 0.5, late_reach, DT_S) is None


def test_a_covered_run_is_not_avoidable_whatever_the_single_obstacle_rule_says():
    case = avoid.ObstacleCase(r_obs_m=0.4, miss_m=0.25, time_to_arrival_s=1.0)
    assert avoid.assess([case, case], 0.3).avoidable
    joint = avoid.assess([case, case], 0.3, covered_s=1.0)
    assert not joint.avoidable and joint.covered_at_s == 1.0


def test_draws_judge_avoidability_on_the_drawn_vehicle():
    spec, _ = load("mismatched")
    for seed in range(1, 40):
        d = draw_run(spec, seed)
        if d.family == "throw" and d.vehicle["tau_roll_s"] > 0.6:
            break
    vp = VehicleParams(**{k: tuple(v) if isinstance(v, list) else v
                          for k, v in d.vehicle.items()})
    latency = vp.command_latency_ms + d.link["to_vehicle.latency_ms"] \
        + d.link["from_vehicle.latency_ms"]
    reaction = avoid.reaction_s(rate_hz=d.tracking["rate_hz"],
                                dropout=d.tracking["dropout"], latency_ms=latency)
    cases = [avoid.ObstacleCase(o.r_obs_m, o.miss_m, o.time_to_arrival_s,
                                o.path_elevation_rad) for o in d.obstacles]
    own = avoid.assess(cases, reaction, avoid.reach_curves(vp, 3.0))
    model = avoid.assess(cases, reaction)
    assert d.avoidability.reach_m == pytest.approx(own.reach_m, rel=1e-9)
    assert abs(own.reach_m - model.reach_m) > 1e-3


def test_the_paper_throw_is_avoidable_at_100_ms_and_not_at_150():
    """The bound of the demo's projectile (r_obs 0.4) falls with the link latency and crosses
    r_obs between 100 and 150 ms each way; a slower vehicle keeps less."""
    from sim_bridge.scenario import load_scenario

    sc = load_scenario("projectile")
    bounds = [avoid.scenario_bounds_m(sc, None, lat)[100] for lat in (0.0, 50.0, 100.0, 150.0)]
    assert bounds == sorted(bounds, reverse=True)
    assert bounds[2] >= 0.4 > bounds[3]
    slow = dataclasses.replace(VehicleParams(), tau_roll_s=0.8, tau_pitch_s=0.8,
                               tau_thrust_s=0.08, command_latency_ms=50.0)
    assert avoid.scenario_bounds_m(sc, slow, 100.0)[100] < bounds[2]
    # a static obstacle has no arrival: no bound
    assert set(avoid.scenario_bounds_m(load_scenario("static"), None, 0.0).values()) == {None}
