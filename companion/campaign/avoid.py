"""Avoidability: could the vehicle of the run, at the planner's input limits, get clear?

Two tests, both optimistic about what the vehicle knows (every throw at once, its thrust
map exact); a run is avoidable when it passes both. The per-obstacle test is not a bound on
what the vehicle can do (one axis at a time, a pessimistic reaction time): a flight may
keep more than its closest approach plus reach (docs/campaign.md).

Per obstacle with a time to arrival (static obstacles count as avoidable):

- need_m = max(0, r_obs - miss_m): how far the vehicle must move sideways, miss_m being
  the obstacle's closest approach to the hold point with the vehicle held still;
- time_s = time_to_arrival - reaction, reaction being the time before the vehicle can act
  on the obstacle's motion: the classification window (perception's ``window_m`` samples
  at the tracking rate thinned by dropout), one control period, the command latency of the
  simulated vehicle, the link latency both ways, and for a first detection in flight the
  detection delay after launch;
- reach_m(time_s): the larger of the sideways displacement with the tilt reference ramped
  at the planner's rate limit to its bound and the thrust that holds altitude, and the
  vertical displacement at full or least thrust (times the cosine of the obstacle's path
  elevation, the part of it that is sideways to the path). The curves are flown on the
  run's own vehicle (``sim_bridge.vehicle.step_vehicle``: its attitude response, gains,
  motor lag and thrust limit), from hover, commands held for a control period.

Jointly (several obstacles may ask for opposite moves): from the first reaction on, the
vehicle's reachable set at time t lies in a box about the hold point, as wide as the
sideways reach at full thrust and as tall as the vertical reach up and down. If at some
time every point of a grid over that box is inside an obstacle's r_obs, no path gets
clear: the run is unavoidable (``Avoidability.covered_at_s``). The test is necessary, not
sufficient: a run that passes it may still have no path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

HORIZON_S = 10.0  # the reach curves are computed this far
COVER_GRID = 9  # points per axis of the reachable box in the joint test
COVER_DT_S = 0.01  # the joint test's time step
FLIGHT_ALTITUDE_M = 1.0e4  # where the curves are flown


@dataclass(frozen=True)
class ObstacleCase:
    """What the rule needs about one obstacle (times in s from its launch)."""

    r_obs_m: float
    miss_m: float
    time_to_arrival_s: float | None  # None: static
    path_elevation_rad: float = 0.0
    detection_delay_s: float = 0.0


@dataclass(frozen=True)
class Avoidability:
    avoidable: bool
    need_m: float  # of the most demanding obstacle (the smallest slack)
    reach_m: float
    slack_m: float  # reach - need (inf without a moving obstacle)
    covered_at_s: float | None = None  # the joint test: when the reachable box was covered


@dataclass(frozen=True)
class Reach:
    """Displacement curves of one vehicle from hover (m), every ``dt_s`` from 0."""

    dt_s: float
    side_m: np.ndarray  # tilt ramped, thrust holding altitude
    side_full_m: np.ndarray  # tilt ramped at full thrust (bounds the sideways reach)
    up_m: np.ndarray
    down_m: np.ndarray

    def at(self, curve: np.ndarray, time_s: float | np.ndarray) -> np.ndarray:
        # the curves are on a uniform grid: interpolate in step units, no time axis built
        k = np.minimum(np.maximum(np.asarray(time_s, dtype=float), 0.0) / self.dt_s,
                       len(curve) - 1)
        lo = np.floor(k).astype(int)
        hi = np.minimum(lo + 1, len(curve) - 1)
        return curve[lo] + (k - lo) * (curve[hi] - curve[lo])


def _fly(vehicle: Any, tilt_max_rad: float, thrust_of: Any, n: int, ts_s: float,
         rate_rad: float) -> np.ndarray:
    """|displacement| (m) every physics step, sideways when tilting, else vertical: roll
    reference ramped by ``rate_rad`` per control period to ``tilt_max_rad``;
    thrust_of(state) the commanded thrust (m/s^2)."""
    from sim_bridge.vehicle import AttitudeCommand, VehicleState, step_vehicle

    dt = 1.0 / vehicle.physics_rate_hz
    per_cycle = max(1, round(ts_s / dt))
    start = np.array((0.0, 0.0, -FLIGHT_ALTITUDE_M))  # far above the simulator's floor
    state = VehicleState(pos_ned_m=start.copy(), thrust_m_s2=vehicle.gravity_m_s2)
    axis = 1 if tilt_max_rad else 2
    out = np.zeros(n + 1)
    roll_ref, thrust = 0.0, vehicle.gravity_m_s2
    for k in range(n):
        if k % per_cycle == 0:  # a new command each control period
            roll_ref = min(tilt_max_rad, roll_ref + rate_rad) if tilt_max_rad else 0.0
            thrust = thrust_of(state)
        state = step_vehicle(state, AttitudeCommand(roll_rad=roll_ref, thrust_m_s2=thrust),
                             vehicle, dt)
        out[k + 1] = abs(float(state.pos_ned_m[axis] - start[axis]))
    return out


@functools.lru_cache(maxsize=64)
def reach_curves(vehicle: Any = None, horizon_s: float = HORIZON_S) -> Reach:
    """Reach of ``vehicle`` (sim_bridge VehicleParams; None: the planner's own model, the
    simulator's default vehicle) under the default companion's planner limits."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from sim_bridge.vehicle import VehicleParams, throttle_from_thrust, thrust_from_throttle

    vp = VehicleParams() if vehicle is None else vehicle
    cfg = planner_config(CompanionConfig())
    g, ts = cfg.gravity_m_s2, cfg.ts_s

    def sent(thrust: float) -> float:  # what the vehicle makes of a thrust command
        return thrust_from_throttle(throttle_from_thrust(thrust, vp), vp)

    t_max, t_min = sent(cfg.u_max[0]), sent(cfg.u_min[0])
    n = round(horizon_s * vp.physics_rate_hz)
    fly = functools.partial(_fly, vp, n=n, ts_s=ts, rate_rad=cfg.dphi_max_rad)
    tilt = cfg.u_max[1]
    return Reach(
        dt_s=1.0 / vp.physics_rate_hz,
        side_m=fly(tilt, lambda s: min(t_max, g / max(math.cos(s.roll_rad), 1e-3))),
        side_full_m=fly(tilt, lambda s: t_max),
        up_m=fly(0.0, lambda s: t_max),
        down_m=fly(0.0, lambda s: t_min))


def reach_m(time_s: float, path_elevation_rad: float = 0.0, reach: Reach | None = None
            ) -> float:
    """Largest displacement sideways to the path the vehicle reaches in ``time_s``
    (``reach``: its curves; None: the planner's model's)."""
    if time_s <= 0.0:
        return 0.0
    r = reach_curves() if reach is None else reach
    s = float(r.at(r.side_m, time_s))
    v = float(max(r.at(r.up_m, time_s), r.at(r.down_m, time_s)))
    return max(s, v * abs(math.cos(path_elevation_rad)))


def obstacle_path(spec: Any, dt_s: float, t_end_s: float) -> np.ndarray:
    """Positions of a sim_bridge ObstacleSpec from its launch on, every dt_s, as the
    simulator integrates them (NED, m)."""
    from sim_bridge.scenario import ObstacleState, step_obstacle

    obs = ObstacleState.initial(dataclasses.replace(spec, launch_s=0.0))
    out = [obs.pos_ned_m.copy()]
    for k in range(round(t_end_s / dt_s)):
        step_obstacle(obs, k * dt_s, dt_s)
        out.append(obs.pos_ned_m.copy())
    return np.array(out)


def closest_approach(path_m: np.ndarray, hold_m: np.ndarray, dt_s: float
                     ) -> tuple[float, float, float, float]:
    """Miss distance, time to it, speed and path elevation there (held-still vehicle)."""
    d = np.linalg.norm(path_m - hold_m, axis=1)
    k = int(np.argmin(d))
    k0, k1 = max(k - 1, 0), min(k + 1, len(path_m) - 1)
    vel = (path_m[k1] - path_m[k0]) / (dt_s * max(k1 - k0, 1))
    speed = float(np.linalg.norm(vel))
    elev = math.asin(max(-1.0, min(1.0, -vel[2] / speed))) if speed > 0 else 0.0
    return float(d[k]), k * dt_s, speed, elev


def reaction_s(*, rate_hz: float, dropout: float, latency_ms: float) -> float:
    """Time from an obstacle's launch until the vehicle can act on it (first detection
    at rest): classification window, one control period, latencies."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from perception.config import TrackerConfig

    ts = planner_config(CompanionConfig()).ts_s
    window = TrackerConfig().window_m / (rate_hz * (1.0 - dropout))
    return window + ts + latency_ms / 1000.0


def covered_at_s(paths_m: np.ndarray, r_obs_m: np.ndarray, hold_m: np.ndarray,
                 start_s: float, reach: Reach, dt_s: float) -> float | None:
    """The joint test: the first time the reachable box is inside the obstacles' spheres.

    ``paths_m`` (obstacles, times, 3) NED every ``dt_s`` from 0, ``start_s`` when the
    vehicle can first act; the box is the hold point before it.
    """
    n_t = paths_m.shape[1]
    step = max(1, round(COVER_DT_S / dt_s))
    ks = np.arange(0, n_t, step)
    times = ks * dt_s
    ahead = times - start_s
    # the box holds the hold point: only times when a sphere does can be covered, and
    # only as far as the reach curves go (beyond, the box would be too small)
    hold_in = np.any(np.linalg.norm(paths_m[:, ks] - hold_m, axis=2) < r_obs_m[:, None],
                     axis=0)
    span_s = (len(reach.side_full_m) - 1) * reach.dt_s
    unit = np.linspace(-1.0, 1.0, COVER_GRID)
    gx, gy, gz = (a.ravel() for a in np.meshgrid(unit, unit, unit, indexing="ij"))
    for j in np.flatnonzero(hold_in & (ahead <= span_s)):
        side = float(reach.at(reach.side_full_m, ahead[j]))
        up, down = float(reach.at(reach.up_m, ahead[j])), float(reach.at(reach.down_m, ahead[j]))
        zs = np.where(gz < 0.0, gz * up, gz * down)  # NED: up is -z
        pts = hold_m + np.stack([gx * side, gy * side, zs], axis=1)
        d = np.linalg.norm(pts[None, :, :] - paths_m[:, ks[j], None, :], axis=2)
        if np.all(np.any(d < r_obs_m[:, None], axis=0)):
            return float(times[j])
    return None


def assess(cases: list[ObstacleCase], reaction_time_s: float, reach: Reach | None = None,
           covered_s: float | None = None) -> Avoidability:
    """Both tests of the module docstring over the obstacles of one run: ``reach`` the
    vehicle's curves (None: the planner's model's), ``covered_s`` the joint test's result
    (:func:`covered_at_s`)."""
    worst = Avoidability(True, 0.0, math.inf, math.inf)
    for c in cases:
        if c.time_to_arrival_s is None:
            continue
        need = max(0.0, c.r_obs_m - c.miss_m)
        left = c.time_to_arrival_s - reaction_time_s - c.detection_delay_s
        got = reach_m(left, c.path_elevation_rad, reach)
        if got - need < worst.slack_m:  # avoidable iff the smallest slack is >= 0
            worst = Avoidability(got >= need, need, got, got - need)
    if covered_s is None:
        return worst
    return Avoidability(False, worst.need_m, worst.reach_m, worst.slack_m, covered_s)


def scenario_bounds_m(scenario: Any, vehicle: Any = None, link_latency_ms: float = 0.0
                      ) -> dict[int, float | None]:
    """Per obstacle of a sim_bridge Scenario flown as a hold: the closest approach the rule
    lets the vehicle keep at best, miss + reach (None: static). Above r_obs, the obstacle
    is avoidable by the per-obstacle test; ``link_latency_ms`` is each way."""
    from sim_bridge.vehicle import VehicleParams

    vp = VehicleParams() if vehicle is None else vehicle
    dt_s = 1.0 / vp.physics_rate_hz
    hold = np.asarray(scenario.vehicle_pos_ned_m, dtype=float)
    reaction = reaction_s(rate_hz=scenario.mocap_rate_hz, dropout=scenario.mocap_dropout,
                          latency_ms=vp.command_latency_ms + 2.0 * link_latency_ms)
    reach = reach_curves(vp, math.ceil(scenario.duration_s) + 1.0)
    out: dict[int, float | None] = {}
    for o in scenario.obstacles:
        if o.motion == "static":
            out[o.id] = None
            continue
        path = obstacle_path(o, dt_s, scenario.duration_s)
        miss, tta, _, elev = closest_approach(path, hold, dt_s)
        late = 0.0 if o.first_detection_s is None else max(0.0, o.first_detection_s
                                                             - o.launch_s)
        out[o.id] = miss + reach_m(tta - reaction - late, elev, reach)
    return out
