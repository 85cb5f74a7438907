"""Avoidability: could the planner's model, at its input limits, get clear of an obstacle?

Rule, per obstacle with a time to arrival (static obstacles count as avoidable):

- need_m = max(0, r_obs - miss_m): how far the vehicle must move sideways, miss_m being
  the obstacle's closest approach to the hold point with the vehicle held still;
- time_s = time_to_arrival - reaction, reaction being the time before the vehicle can act
  on the obstacle's motion: the classification window (perception's ``window_m`` samples
  at the tracking rate thinned by dropout), one control period, the command latency of the
  simulated vehicle, the link latency both ways, and for a first detection in flight the
  detection delay after launch;
- reach_m(time_s): the larger of the sideways displacement of the planner's model
  (``planner.model.euler_np`` with the companion's PlannerConfig) from hover with the tilt
  reference ramped at its rate limit to u_max and the thrust that holds altitude, and the
  vertical displacement at full or least thrust (times the cosine of the obstacle's path
  elevation, the part of it that is sideways to the path).

A run is avoidable when every obstacle has reach_m >= need_m. The bound is optimistic
(it knows the throw at once and moves along one axis at full authority) and ignores that
several obstacles may ask for opposite moves; a run just past it is not proof of an
unavoidable case, only one the model could not escape on one axis.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

HORIZON_S = 10.0  # the reach curves are computed this far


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


@functools.lru_cache(maxsize=1)
def _reach_curves() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times and the sideways (tilt) and vertical (thrust) reach of the planner's model."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from planner.model import euler_np

    cfg = planner_config(CompanionConfig())
    g, ts = cfg.gravity_m_s2, cfg.ts_s
    n = round(HORIZON_S / ts)
    tilt_max, rate = cfg.u_max[1], cfg.dphi_max_rad
    side = np.zeros(n + 1)
    x = np.zeros(8)
    phi_ref = 0.0
    for k in range(n):
        phi_ref = min(tilt_max, phi_ref + rate)
        thrust = min(cfg.u_max[0], g / max(math.cos(x[6]), 1e-3))
        x = euler_np(x, np.array([thrust, -phi_ref, 0.0]), cfg=cfg)  # -phi: towards +y
        side[k + 1] = abs(x[1])
    vert = np.zeros(n + 1)
    for thrust in (cfg.u_max[0], cfg.u_min[0]):
        x = np.zeros(8)
        for k in range(n):
            x = euler_np(x, np.array([thrust, 0.0, 0.0]), cfg=cfg)
            vert[k + 1] = max(vert[k + 1], abs(x[2]))
    return np.arange(n + 1) * ts, side, vert


def reach_m(time_s: float, path_elevation_rad: float = 0.0) -> float:
    """Largest sideways displacement the model reaches in ``time_s`` (one axis)."""
    if time_s <= 0.0:
        return 0.0
    t, side, vert = _reach_curves()
    s = float(np.interp(time_s, t, side))
    v = float(np.interp(time_s, t, vert)) * abs(math.cos(path_elevation_rad))
    return max(s, v)


def reaction_s(*, rate_hz: float, dropout: float, latency_ms: float) -> float:
    """Time from an obstacle's launch until the vehicle can act on it (first detection
    at rest): classification window, one control period, latencies."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from perception.config import TrackerConfig

    ts = planner_config(CompanionConfig()).ts_s
    window = TrackerConfig().window_m / (rate_hz * (1.0 - dropout))
    return window + ts + latency_ms / 1000.0


def assess(cases: list[ObstacleCase], reaction_time_s: float) -> Avoidability:
    """The rule of the module docstring over the obstacles of one run."""
    worst = Avoidability(True, 0.0, math.inf, math.inf)
    for c in cases:
        if c.time_to_arrival_s is None:
            continue
        need = max(0.0, c.r_obs_m - c.miss_m)
        left = c.time_to_arrival_s - reaction_time_s - c.detection_delay_s
        reach = reach_m(left, c.path_elevation_rad)
        if reach - need < worst.slack_m:  # avoidable iff the smallest slack is >= 0
            worst = Avoidability(reach >= need, need, reach, reach - need)
    return worst
