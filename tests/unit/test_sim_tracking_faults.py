"""Tracking faults (first detection, sample dropout) and per-direction link faults."""

import dataclasses

import numpy as np
import pytest

from sim_bridge.cli import build_parser, fault_configs
from sim_bridge.core import SimCore
from sim_bridge.link import FaultConfig
from sim_bridge.scenario import Scenario, load_scenario
from sim_bridge.vehicle import VehicleParams

P = VehicleParams.from_toml()


def _engaged(scenario, seed=3):
    core = SimCore(scenario, P, seed=seed)
    core.autopilot.handle_setpoint(0.0, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
    core.autopilot.set_mode_command(0.0, core.state, 1, 6, 0)
    return core


def _samples(core, steps, dt=0.01):
    out = []
    for _ in range(steps):
        core.autopilot.handle_setpoint(core.t_s, 7, (1, 0, 0, 0), (0, 0, 0), 0.5)
        core.step(dt)
        out.append(core.tracked_obstacle(0))
    return out


def _with_obstacle(scenario, **changes):
    obs = dataclasses.replace(scenario.obstacles[0], **changes)
    return dataclasses.replace(scenario, obstacles=(obs,))


def test_no_samples_before_first_detection_then_every_sample():
    scen = _with_obstacle(load_scenario("projectile"), first_detection_s=1.2)
    core = _engaged(scen)
    got = _samples(core, 200)
    times = [0.01 * (k + 1) for k in range(200)]
    seen = [t for t, s in zip(times, got, strict=True) if s is not None]
    assert seen and min(seen) == pytest.approx(1.2, abs=0.011)
    assert all(s is not None for t, s in zip(times, got, strict=True) if t > 1.21)


def test_first_detection_does_not_shift_the_noise_stream():
    base = load_scenario("projectile")
    a = _samples(_engaged(base), 150)
    b = _samples(_engaged(_with_obstacle(base, first_detection_s=1.0)), 150)
    for sa, sb in zip(a, b, strict=True):
        if sb is not None:
            assert sa == sb


def test_dropout_rate_is_seeded_and_close_to_the_setting():
    scen = dataclasses.replace(load_scenario("projectile"), mocap_dropout=0.3)
    a = _samples(_engaged(scen, seed=5), 2000)
    b = _samples(_engaged(scen, seed=5), 2000)
    assert [s is None for s in a] == [s is None for s in b]
    lost = np.mean([s is None for s in a])
    assert 0.25 < lost < 0.35


def test_scenario_fields_are_validated():
    raw = {"obstacles": [{"id": 100, "r_obs_m": 0.4, "pos0_ned_m": [1, 0, -1],
                          "first_detection_s": -1.0}]}
    with pytest.raises(ValueError, match="first_detection_s"):
        Scenario.from_dict(raw)
    with pytest.raises(ValueError, match="mocap_dropout"):
        Scenario.from_dict({"mocap_dropout": 1.0})
    ok = Scenario.from_dict({"mocap_dropout": 0.1, "obstacles": [
        {"id": 100, "r_obs_m": 0.4, "pos0_ned_m": [1, 0, -1], "first_detection_s": 0.5}]})
    assert ok.mocap_dropout == 0.1 and ok.obstacles[0].first_detection_s == 0.5


def test_per_direction_flags_override_the_symmetric_ones():
    args = build_parser().parse_args(["--loss", "0.1", "--latency-ms", "20",
                                      "--latency-ms-in", "80", "--jitter-ms-out", "5"])
    out, inn = fault_configs(args)
    assert out == FaultConfig(loss=0.1, latency_ms=20.0, jitter_ms=5.0)
    assert inn == FaultConfig(loss=0.1, latency_ms=80.0, jitter_ms=0.0)
    plain = fault_configs(build_parser().parse_args([]))
    assert plain == (FaultConfig(), FaultConfig())
