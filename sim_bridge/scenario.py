"""Scenarios: initial vehicle state, obstacles with their own physics, ground truth."""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

SCENARIO_NAMES = ("hover", "static", "projectile", "pedestrian", "bounce", "multiple")
MOTIONS = ("ballistic", "constant_velocity", "static")


def _vec3(raw: object, name: str) -> tuple[float, float, float]:
    if not isinstance(raw, list | tuple) or len(raw) != 3:
        raise ValueError(f"{name} must be a list of 3 numbers, got {raw!r}")
    vals = tuple(float(v) for v in raw)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name} must be finite, got {raw!r}")
    return vals  # type: ignore[return-value]


@dataclass(frozen=True)
class ObstacleSpec:
    """One obstacle of a scenario (NED, launch time from OFFBOARD engagement)."""

    id: int
    r_obs_m: float
    body_radius_m: float
    launch_s: float
    pos0_ned_m: tuple[float, float, float]
    vel0_ned_m_s: tuple[float, float, float]
    motion: str = "ballistic"
    drag_per_m: float = 0.0  # quadratic drag: a = -drag_per_m * |v| v
    restitution: float = 0.7
    ground_friction: float = 0.85  # horizontal speed kept at a bounce
    rest_speed_m_s: float = 0.3  # below this vertical speed a bounce becomes rolling
    rolling_decel_m_s2: float = 0.5
    # Tracking sees the obstacle from this scenario time on (None: from the start); before it
    # no position samples are sent (a late first detection, or one in flight).
    first_detection_s: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.id <= 255 or self.id == 1:
            raise ValueError(f"obstacles.id must be a MAVLink system id 2..255, got {self.id}")
        if self.motion not in MOTIONS:
            raise ValueError(f"obstacles.motion must be one of {MOTIONS}, got {self.motion!r}")
        for name in ("r_obs_m", "body_radius_m", "launch_s", "drag_per_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"obstacles.{name} must be finite and >= 0, got {value!r}")
        if not 0.0 <= self.restitution <= 1.0:
            raise ValueError(f"obstacles.restitution must be in [0, 1], got {self.restitution}")
        fd = self.first_detection_s
        if fd is not None and not (isinstance(fd, int | float) and math.isfinite(fd)
                                   and fd >= 0.0):
            raise ValueError(f"obstacles.first_detection_s must be finite and >= 0, got {fd!r}")


@dataclass(frozen=True)
class Scenario:
    """A scenario file, validated."""

    name: str
    duration_s: float
    vehicle_radius_m: float
    vehicle_pos_ned_m: tuple[float, float, float]
    vehicle_yaw_rad: float
    obstacles: tuple[ObstacleSpec, ...]
    mocap_rate_hz: float = 100.0
    mocap_noise_m: float = 0.003
    mocap_dropout: float = 0.0  # probability that one track sample is lost (seeded)
    description: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.mocap_rate_hz) and 0 < self.mocap_rate_hz <= 1000):
            raise ValueError(f"mocap_rate_hz must be in (0, 1000], got {self.mocap_rate_hz!r}")
        if not (math.isfinite(self.mocap_dropout) and 0.0 <= self.mocap_dropout < 1.0):
            raise ValueError(f"mocap_dropout must be in [0, 1), got {self.mocap_dropout!r}")
        ids = [o.id for o in self.obstacles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"obstacles.id must be unique, got {ids}")

    @classmethod
    def from_dict(cls, raw: dict) -> Scenario:
        vehicle = raw.get("vehicle", {})
        obstacles = []
        for i, o in enumerate(raw.get("obstacles", [])):
            o = dict(o)
            try:
                o["pos0_ned_m"] = _vec3(o.get("pos0_ned_m"), f"obstacles[{i}].pos0_ned_m")
                o["vel0_ned_m_s"] = _vec3(o.get("vel0_ned_m_s", [0.0, 0.0, 0.0]),
                                          f"obstacles[{i}].vel0_ned_m_s")
                o.setdefault("launch_s", 0.0)
                o.setdefault("body_radius_m", 0.1)
                obstacles.append(ObstacleSpec(**o))
            except TypeError as exc:
                raise ValueError(f"obstacles[{i}]: {exc}") from exc
        known = {"name", "duration_s", "vehicle_radius_m", "vehicle", "obstacles",
                 "mocap_rate_hz", "mocap_noise_m", "mocap_dropout", "description"}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"unknown scenario key(s): {sorted(unknown)}")
        return cls(
            name=str(raw.get("name", "unnamed")),
            duration_s=float(raw.get("duration_s", 5.0)),
            vehicle_radius_m=float(raw.get("vehicle_radius_m", 0.1)),
            vehicle_pos_ned_m=_vec3(vehicle.get("pos_ned_m", [0.0, 0.0, -1.0]),
                                    "vehicle.pos_ned_m"),
            vehicle_yaw_rad=float(vehicle.get("yaw_rad", 0.0)),
            obstacles=tuple(obstacles),
            mocap_rate_hz=float(raw.get("mocap_rate_hz", 100.0)),
            mocap_noise_m=float(raw.get("mocap_noise_m", 0.003)),
            mocap_dropout=float(raw.get("mocap_dropout", 0.0)),
            description=str(raw.get("description", "")),
        )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a packaged scenario by name or a TOML file by path."""
    text_name = str(name_or_path)
    if text_name in SCENARIO_NAMES:
        text = (resources.files("sim_bridge") / "scenarios" / f"{text_name}.toml").read_text()
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(f"scenario must be one of {SCENARIO_NAMES} or a TOML file, "
                             f"got {text_name!r}")
        text = path.read_text()
    return Scenario.from_dict(tomllib.loads(text))


@dataclass
class ObstacleState:
    """Simulated obstacle: its spec and true state."""

    spec: ObstacleSpec
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    launched: bool = False
    bounces: int = 0
    rolling: bool = False

    @classmethod
    def initial(cls, spec: ObstacleSpec) -> ObstacleState:
        return cls(spec, np.array(spec.pos0_ned_m, dtype=float), np.zeros(3))


def step_obstacle(obs: ObstacleState, scenario_t_s: float | None, dt_s: float,
                  gravity_m_s2: float = 9.81) -> None:
    """Advance one obstacle in place. ``scenario_t_s`` is None before OFFBOARD."""
    spec = obs.spec
    if not obs.launched:
        if scenario_t_s is None or scenario_t_s + 1e-9 < spec.launch_s:
            return  # held still at the start point
        obs.launched = True
        obs.vel_ned_m_s = np.array(spec.vel0_ned_m_s, dtype=float)
    if spec.motion == "static":
        return
    if spec.motion == "constant_velocity":
        obs.pos_ned_m = obs.pos_ned_m + dt_s * obs.vel_ned_m_s
        return
    v = obs.vel_ned_m_s
    floor_z = -spec.body_radius_m
    if obs.rolling:
        speed = math.hypot(v[0], v[1])
        if speed > 0:
            new_speed = max(0.0, speed - spec.rolling_decel_m_s2 * dt_s)
            v = v * (new_speed / speed)
        v[2] = 0.0
        obs.vel_ned_m_s = v
        obs.pos_ned_m = obs.pos_ned_m + dt_s * v
        obs.pos_ned_m[2] = floor_z
        return
    vx, vy, vz = v.tolist()
    k = spec.drag_per_m * math.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx - dt_s * k * vx, vy - dt_s * k * vy, vz + dt_s * (gravity_m_s2 - k * vz)
    px, py, pz = obs.pos_ned_m.tolist()
    px, py, pz = px + dt_s * vx, py + dt_s * vy, pz + dt_s * vz
    if pz > floor_z and vz > 0.0:
        pz = floor_z - spec.restitution * (pz - floor_z)
        vx, vy, vz = vx * spec.ground_friction, vy * spec.ground_friction, -spec.restitution * vz
        obs.bounces += 1
        if abs(vz) < spec.rest_speed_m_s:
            vz = 0.0
            pz = floor_z
            obs.rolling = True
    obs.pos_ned_m = np.array((px, py, pz))
    obs.vel_ned_m_s = np.array((vx, vy, vz))


@dataclass
class GroundTruth:
    """Per obstacle: minimum centre distance, radius-violation and collision episodes."""

    r_obs_m: float
    collision_distance_m: float
    min_distance_m: float = math.inf
    radius_violations: int = 0
    collisions: int = 0
    _in_violation: bool = False
    _in_collision: bool = False
    first_violation_s: float | None = None
    first_collision_s: float | None = None

    def update(self, t_s: float, distance_m: float) -> None:
        self.min_distance_m = min(self.min_distance_m, distance_m)
        inside = distance_m < self.r_obs_m
        if inside and not self._in_violation:
            self.radius_violations += 1
            if self.first_violation_s is None:
                self.first_violation_s = t_s
        self._in_violation = inside
        touching = distance_m < self.collision_distance_m
        if touching and not self._in_collision:
            self.collisions += 1
            if self.first_collision_s is None:
                self.first_collision_s = t_s
        self._in_collision = touching


@dataclass
class TruthLog:
    """True states sampled at a fixed simulated rate."""

    t_s: list[float] = field(default_factory=list)
    vehicle: list[list[float]] = field(default_factory=list)
    obstacles: list[list[float]] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)

    def write(self, path: str | Path, obstacle_ids: list[int]) -> None:
        path = Path(path)
        t = np.asarray(self.t_s)
        veh = np.asarray(self.vehicle).reshape(len(t), -1)
        obs = np.asarray(self.obstacles).reshape(len(t), -1)
        if path.suffix == ".npz":
            np.savez(path, t_s=t, vehicle=veh, obstacles=obs, obstacle_ids=np.asarray(obstacle_ids),
                     mode=np.asarray(self.mode))
            return
        header = ["t_s", "x_ned_m", "y_ned_m", "z_ned_m", "vx_ned_m_s", "vy_ned_m_s",
                  "vz_ned_m_s", "roll_rad", "pitch_rad", "yaw_rad", "thrust_m_s2"]
        for oid in obstacle_ids:
            header += [f"obs{oid}_x_ned_m", f"obs{oid}_y_ned_m", f"obs{oid}_z_ned_m"]
        header.append("mode")
        with path.open("w") as fh:
            fh.write(",".join(header) + "\n")
            for i in range(len(t)):
                row = [f"{t[i]:.3f}"] + [f"{v:.5f}" for v in veh[i]]
                row += [f"{v:.5f}" for v in obs[i]] + [self.mode[i]]
                fh.write(",".join(row) + "\n")
