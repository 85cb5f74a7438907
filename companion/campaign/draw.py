"""One run drawn from (spec, seed): scenario and vehicle files, link flags, avoidability.

Each spec section draws from its own stream (SeedSequence([seed, k])), so two specs that
share a section draw the same values for a seed there. Throws and bounces are aimed by
shooting with the simulator's own obstacle integrator (``sim_bridge.scenario.step_obstacle``,
a pure function), so the aim point and time hold in the flight up to the last step.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.campaign import avoid
from companion.campaign.spec import CampaignSpec, vehicle_params

OBSTACLE_ID0 = 100
_STREAMS = {"scenario": 1, "vehicle": 2, "link": 3, "tracking": 4}
_G_NED = np.array((0.0, 0.0, 9.81))
REACH_SPARE_S = 0.5  # reach curves flown this far past the last arrival


@dataclass(frozen=True)
class ObstacleDraw:
    """One obstacle: its scenario table and what the vehicle held still would see."""

    id: int
    kind: str  # throw, pedestrian, bounce, linear, static
    table: dict[str, Any]
    r_obs_m: float
    miss_m: float  # closest approach to the hold point
    time_to_arrival_s: float | None  # launch to closest approach (None: static)
    rel_speed_m_s: float | None  # obstacle speed there
    path_elevation_rad: float = 0.0


@dataclass(frozen=True)
class RunDraw:
    seed: int
    family: str
    scenario: dict[str, Any]
    vehicle: dict[str, Any]
    vehicle_preset: str
    sim_args: tuple[str, ...]
    waypoints_ned_m: tuple[tuple[float, float, float], ...]
    obstacles: tuple[ObstacleDraw, ...]
    avoidability: avoid.Avoidability
    params: dict[str, Any] = field(default_factory=dict)  # every drawn value, by dotted key
    link: dict[str, float] = field(default_factory=dict)
    tracking: dict[str, Any] = field(default_factory=dict)


def _rng(seed: int, section: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, _STREAMS[section]]))


def _draw_all(sub: Any, rng: np.random.Generator, prefix: str,
              params: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(sub):
        out[f.name] = getattr(sub, f.name).draw(rng)
        params[f"{prefix}.{f.name}"] = out[f.name]
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _heading(az_deg: float) -> np.ndarray:
    a = math.radians(az_deg)
    return np.array((math.cos(a), math.sin(a), 0.0))


def _path(table: dict[str, Any], dt_s: float, t_end_s: float) -> np.ndarray:
    """Positions from launch on, every dt_s, as the simulator integrates them."""
    from sim_bridge.scenario import ObstacleSpec

    return avoid.obstacle_path(ObstacleSpec(**{
        **table, "first_detection_s": None, "pos0_ned_m": tuple(table["pos0_ned_m"]),
        "vel0_ned_m_s": tuple(table["vel0_ned_m_s"])}), dt_s, t_end_s)


def _shoot(table: dict[str, Any], target: np.ndarray, t_s: float, dt_s: float) -> list[float]:
    """Initial velocity that puts the obstacle on ``target`` at ``t_s`` after launch
    (Newton on the simulator's integrator, finite-difference Jacobian)."""
    v = np.asarray(table["vel0_ned_m_s"], dtype=float)
    n = round(t_s / dt_s)
    for _ in range(6):
        p = _path({**table, "vel0_ned_m_s": v.tolist()}, dt_s, n * dt_s)[-1]
        err = target - p
        if np.linalg.norm(err) < 1e-5:
            break
        jac = np.empty((3, 3))
        for i in range(3):
            dv = v.copy()
            dv[i] += 1e-4
            jac[:, i] = (_path({**table, "vel0_ned_m_s": dv.tolist()}, dt_s, n * dt_s)[-1]
                         - p) / 1e-4
        v = v + np.linalg.solve(jac, err)
    return v.tolist()


def _ball_table(oid: int, p: dict[str, Any], launch_s: float, dt_s: float) -> dict[str, Any]:
    return {"id": oid, "r_obs_m": p["r_obs_m"], "body_radius_m": p["body_radius_m"],
            "launch_s": launch_s, "motion": "ballistic", "drag_per_m": p["drag_per_m"],
            "pos0_ned_m": [0.0, 0.0, 0.0], "vel0_ned_m_s": [0.0, 0.0, 0.0]}


def _aim_point(hold: np.ndarray, towards: np.ndarray, offset_m: float,
               angle_deg: float) -> np.ndarray:
    """hold + offset_m across the line of flight ``towards``, at ``angle_deg`` about it."""
    d = _unit(towards)
    side = np.cross(d, (0.0, 0.0, 1.0))
    side = _unit(side) if np.linalg.norm(side) > 1e-6 else np.array((0.0, 1.0, 0.0))
    up = np.cross(side, d)
    a = math.radians(angle_deg)
    return hold + offset_m * (math.cos(a) * side + math.sin(a) * up)


def _throw(oid: int, p: dict[str, Any], hold: np.ndarray, launch_s: float,
           dt_s: float) -> dict[str, Any]:
    el = math.radians(p["elevation_deg"])
    release = hold + p["distance_m"] * (math.cos(el) * _heading(p["azimuth_deg"])
                                        + np.array((0.0, 0.0, -math.sin(el))))
    target = _aim_point(hold, hold - release, p["aim_offset_m"], p["aim_angle_deg"])
    t = p["time_to_arrival_s"]
    table = _ball_table(oid, p, launch_s, dt_s)
    table["pos0_ned_m"] = release.tolist()
    table["vel0_ned_m_s"] = ((target - release) / t - 0.5 * _G_NED * t).tolist()
    table["vel0_ned_m_s"] = _shoot(table, target, t, dt_s)
    return table


def _bounce(oid: int, p: dict[str, Any], hold: np.ndarray, launch_s: float,
            dt_s: float) -> dict[str, Any]:
    from sim_bridge.scenario import ObstacleSpec

    t = p["time_to_arrival_s"]
    t1, t2 = p["bounce_at"] * t, (1.0 - p["bounce_at"]) * t
    floor = np.array((hold[0], hold[1], -p["body_radius_m"]))
    bounce = floor + p["bounce_distance_m"] * _heading(p["azimuth_deg"])
    target = _aim_point(hold, hold - bounce, p["aim_offset_m"], p["aim_angle_deg"])
    friction = ObstacleSpec.__dataclass_fields__["ground_friction"].default
    after = (target - bounce) / t2 - 0.5 * _G_NED * t2
    before = np.array((after[0] / friction, after[1] / friction, -after[2] / p["restitution"]))
    release = bounce - before * t1 + 0.5 * _G_NED * t1 ** 2
    table = _ball_table(oid, p, launch_s, dt_s)
    table.update(restitution=p["restitution"], pos0_ned_m=release.tolist(),
                 vel0_ned_m_s=(before - _G_NED * t1).tolist())
    table["vel0_ned_m_s"] = _shoot(table, target, t, dt_s)
    return table


def _crossing(oid: int, p: dict[str, Any], hold: np.ndarray, launch_s: float,
              r_obs_m: float, body_m: float) -> dict[str, Any]:
    """Constant velocity across the hold point (pedestrian, or a drone in ``multiple``)."""
    come = _heading(p["angle_deg"])
    side = np.array((-come[1], come[0], 0.0))
    target = hold + p["aim_offset_m"] * side + np.array((0.0, 0.0, -p["height_offset_m"]))
    start = target + p["speed_m_s"] * p["time_to_arrival_s"] * come
    return {"id": oid, "r_obs_m": r_obs_m, "body_radius_m": body_m, "launch_s": launch_s,
            "motion": "constant_velocity", "pos0_ned_m": start.tolist(),
            "vel0_ned_m_s": (-p["speed_m_s"] * come).tolist()}


def _snap(t_s: float, dt_s: float) -> float:
    """A launch time on the physics grid (the simulator launches at the next step)."""
    return round(t_s / dt_s) * dt_s


def _obstacles(spec: CampaignSpec, family: str, rng: np.random.Generator, hold: np.ndarray,
               dt_s: float, params: dict[str, Any]
               ) -> tuple[list[dict[str, Any]], list[str], tuple[tuple[float, ...], ...]]:
    sc = spec.scenario
    oid = OBSTACLE_ID0
    if family == "static":
        p = _draw_all(sc.static, rng, "static", params)
        h = _heading(p["heading_deg"])
        goal = hold + p["waypoint_distance_m"] * h
        pos = hold + p["obstacle_at"] * p["waypoint_distance_m"] * h \
            + p["lateral_offset_m"] * np.array((-h[1], h[0], 0.0))
        table = {"id": oid, "r_obs_m": p["r_obs_m"], "body_radius_m": p["body_radius_m"],
                 "launch_s": 0.0, "motion": "static", "pos0_ned_m": pos.tolist(),
                 "vel0_ned_m_s": [0.0, 0.0, 0.0]}
        return [table], ["static"], (tuple(goal.tolist()),)
    if family in ("throw", "bounce", "pedestrian"):
        p = _draw_all(getattr(sc, family), rng, family, params)
        launch = _snap(p["launch_s"], dt_s)
        if family == "throw":
            return [_throw(oid, p, hold, launch, dt_s)], ["throw"], ()
        if family == "bounce":
            return [_bounce(oid, p, hold, launch, dt_s)], ["bounce"], ()
        return [_crossing(oid, p, hold, launch, p["r_obs_m"], p["body_radius_m"])], \
            ["pedestrian"], ()
    ms = sc.multiple
    m = {}
    for name in ("count", "launch_s", "stagger_s", "linear_r_obs_m", "linear_body_radius_m"):
        m[name] = params[f"multiple.{name}"] = getattr(ms, name).draw(rng)
    tables, kinds = [], []
    for k in range(int(m["count"])):
        kind = params[f"obs{k}.kind"] = ms.kind.draw(rng)
        launch = _snap(m["launch_s"] + k * m["stagger_s"], dt_s)
        if kind == "throw":
            p = _draw_all(sc.throw, rng, f"obs{k}", params)
            tables.append(_throw(oid + k, p, hold, launch, dt_s))
        else:
            p = {"height_offset_m": 0.0}
            for name in ("speed_m_s", "angle_deg", "time_to_arrival_s", "aim_offset_m"):
                p[name] = params[f"obs{k}.{name}"] = getattr(ms, f"linear_{name}").draw(rng)
            tables.append(_crossing(oid + k, p, hold, launch, m["linear_r_obs_m"],
                                    m["linear_body_radius_m"]))
        kinds.append(kind)
    return tables, kinds, ()


def draw_run(spec: CampaignSpec, seed: int) -> RunDraw:
    """Everything that defines run ``seed`` of ``spec`` (deterministic)."""
    params: dict[str, Any] = {}
    # vehicle
    rv = _rng(seed, "vehicle")
    preset = spec.vehicle.preset.draw(rv)
    values = tuple((k, float(d.draw(rv))) for k, d in spec.vehicle.overrides)
    params["vehicle.preset"] = preset
    params.update({f"vehicle.{k}": v for k, v in values})
    vp = vehicle_params(preset, values)
    vehicle = {f.name: getattr(vp, f.name) for f in dataclasses.fields(vp)}
    dt_s = 1.0 / vp.physics_rate_hz
    # link
    rl = _rng(seed, "link")
    link = {}
    sim_args: list[str] = []
    for direction, flag in (("to_vehicle", "in"), ("from_vehicle", "out")):
        sub = getattr(spec.link, direction)
        for name in ("loss", "latency_ms", "jitter_ms"):
            v = float(getattr(sub, name).draw(rl))
            link[f"{direction}.{name}"] = v
            if v > 0.0:
                sim_args += [f"--{name.replace('_', '-')}-{flag}", repr(v)]
    params.update({f"link.{k}": v for k, v in link.items()})
    # tracking
    tracking = _draw_all(spec.tracking, _rng(seed, "tracking"), "tracking", params)
    # scenario
    rs = _rng(seed, "scenario")
    family = spec.scenario.family.draw(rs)
    params["family"] = family
    hold = np.asarray(spec.scenario.hold_ned_m, dtype=float)
    tables, kinds, waypoints = _obstacles(spec, family, rs, hold, dt_s, params)
    in_flight = tracking["first_detection"] == "in_flight"
    obstacles = []
    horizon = spec.duration_s + 1.0
    n_steps = round(horizon / dt_s)
    paths, radii, starts = [], [], []
    latency = vp.command_latency_ms + link["to_vehicle.latency_ms"] \
        + link["from_vehicle.latency_ms"]
    reaction = avoid.reaction_s(rate_hz=tracking["rate_hz"], dropout=tracking["dropout"],
                                latency_ms=latency)
    delay = tracking["detection_delay_s"] if in_flight else 0.0
    for table, kind in zip(tables, kinds, strict=True):
        if in_flight:
            table["first_detection_s"] = table["launch_s"] + tracking["detection_delay_s"]
        if kind == "static":
            miss = float(np.linalg.norm(np.asarray(table["pos0_ned_m"]) - hold))
            obstacles.append(ObstacleDraw(table["id"], kind, table, table["r_obs_m"], miss,
                                          None, None))
            continue
        path = _path(table, dt_s, horizon - table["launch_s"])
        miss, tta, speed, elev = avoid.closest_approach(path, hold, dt_s)
        obstacles.append(ObstacleDraw(table["id"], kind, table, table["r_obs_m"], miss, tta,
                                      speed, elev))
        # on the run's clock: at its release point until launch
        wait = round(table["launch_s"] / dt_s)
        paths.append(np.concatenate([np.repeat(path[:1], wait, axis=0), path])[:n_steps + 1])
        radii.append(table["r_obs_m"])
        starts.append(table["launch_s"] + reaction + delay)
    # the curves as far as the last arrival, on the run's clock from the first launch
    arrivals = [o.table["launch_s"] + o.time_to_arrival_s for o in obstacles
                if o.time_to_arrival_s is not None]
    launches = [o.table["launch_s"] for o in obstacles if o.time_to_arrival_s is not None]
    reach = avoid.reach_curves(vp, math.ceil(2.0 * (max(arrivals) - min(launches))) / 2.0
                               + REACH_SPARE_S) if arrivals else None
    covered = None
    if paths and not waypoints:  # the joint test is about the hold point
        covered = avoid.covered_at_s(np.stack(paths), np.asarray(radii), hold, min(starts),
                                     reach, dt_s)
    avoidability = avoid.assess([avoid.ObstacleCase(o.r_obs_m, o.miss_m, o.time_to_arrival_s,
                                                    o.path_elevation_rad, delay)
                                 for o in obstacles], reaction, reach, covered)
    scenario = {
        "name": f"{spec.name}-{seed}", "description": f"campaign {spec.name}, seed {seed}",
        "duration_s": spec.duration_s, "vehicle_radius_m": spec.scenario.vehicle_radius_m,
        "mocap_rate_hz": tracking["rate_hz"], "mocap_noise_m": tracking["noise_m"],
        "mocap_dropout": tracking["dropout"],
        "vehicle": {"pos_ned_m": hold.tolist(), "yaw_rad": 0.0},
        "obstacles": tables,
    }
    return RunDraw(seed=seed, family=family, scenario=scenario, vehicle=vehicle,
                   vehicle_preset=preset, sim_args=tuple(sim_args), waypoints_ned_m=waypoints,
                   obstacles=tuple(obstacles), avoidability=avoidability, params=params,
                   link=link, tracking=tracking)


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of a scenario or vehicle table (floats as repr: they read back exactly)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"not a finite number: {v!r}")
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list | tuple):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines, tables, arrays = [], [], []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {value(v)}")
    for k, t in tables:
        lines += ["", f"[{k}]"] + [f"{a} = {value(b)}" for a, b in t.items() if b is not None]
    for k, items in arrays:
        for t in items:
            lines += ["", f"[[{k}]]"] + [f"{a} = {value(b)}" for a, b in t.items()
                                         if b is not None]
    return "\n".join(lines) + "\n"
