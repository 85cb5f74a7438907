"""Companion configuration: frozen records, TOML loading and validation.

Points in the configuration are in PX4's local NED frame in metres, as a PX4
user reads them in a ground station. Every invalid value raises ConfigError
naming the key (or CLI flag) and the reason.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.delay import DelayConfig, EstimatorConfig, MarginConfig
from companion.disturbance import DisturbanceConfig
from companion.identification import IdentificationConfig
from mavlink_io.link import LinkUrl
from mavlink_io.plausible import MAX_ACCEL_M_S2
from mavlink_io.tracks import MAX_SAMPLE_RATE_HZ
from planner.baselines import VARIANTS

MOTION_CLASSES = ("static", "linear", "projectile")
FAILSAFE_MODES = ("HOLD", "LAND")
TRACK_CLOCKS = ("vehicle", "foreign")
CYCLE_CLOCKS = ("wall", "vehicle")
THRUST_CURVES = {"quadratic": 2.0, "linear": 1.0}


class ConfigError(ValueError):
    """An invalid configuration value; `field` names the key or flag."""

    def __init__(self, field_name: str, reason: str) -> None:
        super().__init__(f"{field_name}: {reason}")
        self.field = field_name
        self.reason = reason


@dataclass(frozen=True)
class LinkConfig:
    connect: str = "udpin:0.0.0.0:14540"
    tracks: str | None = None
    obstacle_sysid_min: int = 100
    obstacle_sysid_max: int = 199
    # Stamps of a separate tracks link: "vehicle" = already on the autopilot's clock,
    # "foreign" = the tracker's own clock, mapped by a per-system offset.
    tracks_clock: str = "vehicle"
    heartbeat_timeout_s: float = 30.0
    # "wall": a cycle every Ts on the companion's clock with the newest state (real flight);
    # "vehicle": a cycle when the autopilot's clock passed the next Ts (lockstep simulation).
    cycle_clock: str = "wall"
    # SET_MESSAGE_INTERVAL asked at start (0: ask nothing); what arrives is logged.
    position_rate_hz: float = 50.0
    attitude_rate_hz: float = 100.0
    attitude_target_rate_hz: float = 50.0  # the echo's period bounds the echo delay's error
    # MAVLink 2 signing on both links: a file with the passphrase (MAVProxy / QGroundControl
    # key format) or 64 hex digits; unsigned and badly signed frames are then dropped
    signing_key_file: str | None = None


@dataclass(frozen=True)
class MissionConfig:
    hold_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0)
    waypoints_ned_m: tuple[tuple[float, float, float], ...] = ()
    waypoint_acceptance_m: float = 0.15
    yaw_ned_rad: float = 0.0


@dataclass(frozen=True)
class ObstacleConfig:
    default_radius_m: float = 0.4
    radius_by_id: Mapping[int, float] = field(default_factory=dict)
    radius_by_class: Mapping[str, float] = field(default_factory=dict)
    safety_radius_max_m: float = 0.2
    track_timeout_s: float = 0.5
    # clearance grows by k_class sigma of each track's predicted position (perception's
    # calibrated k per class), capped; false: r_obs + r_s only
    uncertainty_margins: bool = True
    uncertainty_margin_max_m: float = 0.4
    # tracks kept at once; when full, a new id nearer the vehicle replaces the farthest
    max_tracks: int = 32
    # per obstacle id: samples closer together than 1 / this are coalesced at intake (0: all)
    max_sample_rate_hz: float = MAX_SAMPLE_RATE_HZ
    # the tracking system's position noise (m, standard deviation): the least the tracker
    # assumes; with tracking_noise_adaptive it measures the noise and uses it when larger
    tracking_noise_m: float = 0.01
    tracking_noise_adaptive: bool = True
    # with tracking_noise_adaptive, the noise a track assumes until it has measured its own
    tracking_noise_unverified_m: float = 0.03


@dataclass(frozen=True)
class ThrustConfig:
    """Map from model thrust (m/s^2) to PX4 throttle: hover * (T / g)^(1/p).

    curve "quadratic" (p = 2, thrust quadratic in throttle) or "linear" (p = 1).
    """

    hover_throttle: float = 0.5
    curve: str = "quadratic"
    estimate_hover: bool = True
    estimator_time_constant_s: float = 1.5
    hover_throttle_min: float = 0.15
    hover_throttle_max: float = 0.9


@dataclass(frozen=True)
class SafetyConfig:
    stale_state_s: float = 0.3
    max_nonok_plans: int = 5
    offboard_stream_s: float = 1.2
    failsafe_mode: str = "HOLD"
    position_integrator_gain: float = 0.15
    position_integrator_limit_m: float = 0.3
    # the autopilot's HEARTBEAT (1 Hz) older than this: failsafe
    stale_heartbeat_s: float = 3.0
    # the vehicle outside this box (PX4 local NED, m): failsafe
    geofence_min_ned_m: tuple[float, float, float] = (-50.0, -50.0, -30.0)
    geofence_max_ned_m: tuple[float, float, float] = (50.0, 50.0, 1.0)
    # the planner keeps the vehicle this high above the local origin (NED z = 0, PX4's
    # origin is where the estimator started, usually the ground); None: no floor
    min_altitude_m: float | None = 0.4
    # a state further from the last than this acceleration allows is refused (a jump)
    max_acceleration_m_s2: float = MAX_ACCEL_M_S2


@dataclass(frozen=True)
class CompanionConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    obstacles: ObstacleConfig = field(default_factory=ObstacleConfig)
    thrust: ThrustConfig = field(default_factory=ThrustConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    delay: DelayConfig = field(default_factory=DelayConfig)
    margins: MarginConfig = field(default_factory=MarginConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    planner: Mapping[str, Any] = field(default_factory=dict)
    log_path: str | None = None
    arm: bool = False
    # what flies: the product "nmpc" or a baseline ("nmpc-static", "apf", "hover")
    variant: str = "nmpc"

    def validated(self) -> CompanionConfig:
        validate(self)
        return self


def client_options(cfg: CompanionConfig) -> dict[str, Any]:
    """The AutopilotClient keywords that come from the config (besides the links)."""
    return {"max_accel_m_s2": cfg.safety.max_acceleration_m_s2,
            "obstacle_max_rate_hz": cfg.obstacles.max_sample_rate_hz}


def _finite(name: str, value: float, *, minimum: float | None = None,
            maximum: float | None = None, strict_min: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(name, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(name, f"must be finite, got {value!r}")
    if minimum is not None:
        if strict_min and value <= minimum:
            raise ConfigError(name, f"must be > {minimum}, got {value!r}")
        if not strict_min and value < minimum:
            raise ConfigError(name, f"must be >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ConfigError(name, f"must be <= {maximum}, got {value!r}")


def _point(name: str, value: Any) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ConfigError(name, f"expected three numbers N,E,D in metres, got {value!r}")
    for v in value:
        _finite(name, v)
    return (float(value[0]), float(value[1]), float(value[2]))


def validate(cfg: CompanionConfig) -> None:
    """Raise ConfigError for the first invalid value."""
    if cfg.variant not in VARIANTS:
        raise ConfigError("variant", f"must be one of {', '.join(VARIANTS)}, got {cfg.variant!r}")
    lk = cfg.link
    for name, url in (("link.connect", lk.connect), ("link.tracks", lk.tracks)):
        if url is None and name == "link.tracks":
            continue
        try:
            LinkUrl.parse(url)
        except ValueError as exc:
            raise ConfigError(name, str(exc).removeprefix("url: ")) from None
    if not 1 <= lk.obstacle_sysid_min <= lk.obstacle_sysid_max <= 255:
        raise ConfigError("link.obstacle_sysid_min", "obstacle system ids must be 1..255, min<=max")
    if lk.tracks_clock not in TRACK_CLOCKS:
        raise ConfigError("link.tracks_clock", f"must be one of {TRACK_CLOCKS}")
    _finite("link.heartbeat_timeout_s", lk.heartbeat_timeout_s, minimum=0.0, strict_min=True)
    if lk.cycle_clock not in CYCLE_CLOCKS:
        raise ConfigError("link.cycle_clock", f"must be one of {CYCLE_CLOCKS}")
    if lk.signing_key_file is not None and not Path(str(lk.signing_key_file)).is_file():
        raise ConfigError("link.signing_key_file", f"file not found: {lk.signing_key_file}")
    _finite("link.position_rate_hz", lk.position_rate_hz, minimum=0.0, maximum=1000.0)
    _finite("link.attitude_rate_hz", lk.attitude_rate_hz, minimum=0.0, maximum=1000.0)
    _finite("link.attitude_target_rate_hz", lk.attitude_target_rate_hz, minimum=0.0,
            maximum=1000.0)

    ms = cfg.mission
    _point("mission.hold_ned_m", ms.hold_ned_m)
    for wp in ms.waypoints_ned_m:
        _point("mission.waypoints_ned_m", wp)
    _finite("mission.waypoint_acceptance_m", ms.waypoint_acceptance_m, minimum=0.0,
            strict_min=True)
    _finite("mission.yaw_ned_rad", ms.yaw_ned_rad, minimum=-math.pi, maximum=math.pi)

    ob = cfg.obstacles
    _finite("obstacles.default_radius_m", ob.default_radius_m, minimum=0.0, strict_min=True)
    for oid, r in ob.radius_by_id.items():
        if not isinstance(oid, int) or not 0 <= oid <= 255:
            raise ConfigError("obstacles.radius_by_id", f"obstacle id must be 0..255, got {oid!r}")
        _finite(f"obstacles.radius_by_id[{oid}]", r, minimum=0.0, strict_min=True)
    for cls, r in ob.radius_by_class.items():
        if cls not in MOTION_CLASSES:
            raise ConfigError("obstacles.radius_by_class",
                              f"unknown class {cls!r}; known: {', '.join(MOTION_CLASSES)}")
        _finite(f"obstacles.radius_by_class[{cls}]", r, minimum=0.0, strict_min=True)
    _finite("obstacles.safety_radius_max_m", ob.safety_radius_max_m, minimum=0.0, maximum=2.0)
    _finite("obstacles.track_timeout_s", ob.track_timeout_s, minimum=0.0, strict_min=True)
    if not isinstance(ob.uncertainty_margins, bool):
        raise ConfigError("obstacles.uncertainty_margins", "must be true or false")
    _finite("obstacles.uncertainty_margin_max_m", ob.uncertainty_margin_max_m, minimum=0.0,
            maximum=2.0)
    if isinstance(ob.max_tracks, bool) or not isinstance(ob.max_tracks, int) \
            or not 1 <= ob.max_tracks <= 256:
        raise ConfigError("obstacles.max_tracks", "must be an integer in 1..256")
    _finite("obstacles.max_sample_rate_hz", ob.max_sample_rate_hz, minimum=0.0, maximum=10_000.0)
    _finite("obstacles.tracking_noise_m", ob.tracking_noise_m, minimum=0.0, maximum=1.0,
            strict_min=True)
    if not isinstance(ob.tracking_noise_adaptive, bool):
        raise ConfigError("obstacles.tracking_noise_adaptive", "must be true or false")
    _finite("obstacles.tracking_noise_unverified_m", ob.tracking_noise_unverified_m,
            minimum=0.0, maximum=1.0)

    th = cfg.thrust
    if th.curve not in THRUST_CURVES:
        raise ConfigError("thrust.curve", f"must be one of {tuple(THRUST_CURVES)}")
    _finite("thrust.hover_throttle", th.hover_throttle, minimum=0.05, maximum=0.95)
    _finite("thrust.estimator_time_constant_s", th.estimator_time_constant_s, minimum=0.1)
    if not 0.0 < th.hover_throttle_min <= th.hover_throttle <= th.hover_throttle_max < 1.0:
        raise ConfigError("thrust.hover_throttle",
                          "need 0 < hover_throttle_min <= hover_throttle <= hover_throttle_max < 1")

    sf = cfg.safety
    _finite("safety.stale_state_s", sf.stale_state_s, minimum=0.05, maximum=5.0)
    if not isinstance(sf.max_nonok_plans, int) or sf.max_nonok_plans < 1:
        raise ConfigError("safety.max_nonok_plans", "must be an integer >= 1")
    _finite("safety.offboard_stream_s", sf.offboard_stream_s, minimum=1.0, maximum=10.0)
    if sf.failsafe_mode not in FAILSAFE_MODES:
        raise ConfigError("safety.failsafe_mode", f"must be one of {FAILSAFE_MODES}")
    _finite("safety.position_integrator_gain", sf.position_integrator_gain, minimum=0.0)
    _finite("safety.position_integrator_limit_m", sf.position_integrator_limit_m, minimum=0.0)
    _finite("safety.stale_heartbeat_s", sf.stale_heartbeat_s, minimum=1.5, maximum=30.0)
    if sf.min_altitude_m is not None:
        _finite("safety.min_altitude_m", sf.min_altitude_m, minimum=-100.0, maximum=100.0)
        points = [("mission.hold_ned_m", cfg.mission.hold_ned_m)] + [
            ("mission.waypoints_ned_m", w) for w in cfg.mission.waypoints_ned_m]
        for name, point in points:
            if -float(point[2]) < sf.min_altitude_m:
                raise ConfigError(name, f"{tuple(point)} lies below the floor, "
                                  f"safety.min_altitude_m = {sf.min_altitude_m} m above the "
                                  "origin (NED z <= -min_altitude_m); raise the point or "
                                  "lower the floor")
    _finite("safety.max_acceleration_m_s2", sf.max_acceleration_m_s2, minimum=5.0,
            maximum=200.0)
    lo = _point("safety.geofence_min_ned_m", sf.geofence_min_ned_m)
    hi = _point("safety.geofence_max_ned_m", sf.geofence_max_ned_m)
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise ConfigError("safety.geofence_min_ned_m", "must be below geofence_max_ned_m "
                                                        "in every axis")


_SECTIONS: dict[str, type] = {
    "link": LinkConfig,
    "mission": MissionConfig,
    "obstacles": ObstacleConfig,
    "thrust": ThrustConfig,
    "safety": SafetyConfig,
    "delay": DelayConfig,
    "margins": MarginConfig,
    "estimator": EstimatorConfig,
    "disturbance": DisturbanceConfig,
    "identification": IdentificationConfig,
}


def _coerce_section(section: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(section, "expected a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(f"{section}.{key}", f"unknown key; known: {', '.join(known)}")
        name = f"{section}.{key}"
        if key in ("hold_ned_m", "geofence_min_ned_m", "geofence_max_ned_m"):
            value = _point(name, value)
        elif key == "waypoints_ned_m":
            if not isinstance(value, list):
                raise ConfigError(name, "expected a list of [N, E, D] points")
            value = tuple(_point(name, wp) for wp in value)
        elif key == "radius_by_id":
            if not isinstance(value, dict):
                raise ConfigError(name, "expected a table of id = radius")
            try:
                value = {int(k): v for k, v in value.items()}
            except ValueError as exc:
                raise ConfigError(name, f"obstacle ids must be integers ({exc})") from None
        elif key == "radius_by_class" and not isinstance(value, dict):
            raise ConfigError(name, "expected a table of class = radius")
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except ValueError as exc:  # the records' own checks name section.key
        name, _, reason = str(exc).partition(": ")
        raise ConfigError(name if reason else section, reason or str(exc)) from None


def from_mapping(data: Mapping[str, Any]) -> CompanionConfig:
    """Build and validate a config from a parsed TOML document."""
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in _SECTIONS:
            kwargs[key] = _coerce_section(key, _SECTIONS[key], value)
        elif key == "planner":
            if not isinstance(value, dict):
                raise ConfigError("planner", "expected a table")
            kwargs["planner"] = dict(value)
        elif key == "variant":
            kwargs["variant"] = value
        elif key == "log":
            if not isinstance(value, dict) or set(value) - {"path"}:
                raise ConfigError("log", "expected a table with key 'path'")
            kwargs["log_path"] = value.get("path")
        else:
            raise ConfigError(key, "unknown section; known: "
                                   f"{', '.join(_SECTIONS)}, planner, log, variant")
    return CompanionConfig(**kwargs).validated()


def load(path: str | Path) -> CompanionConfig:
    """Load a TOML config file; missing file or bad TOML raise ConfigError."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError("--config", f"file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError("--config", f"{p}: invalid TOML ({exc})") from None
    return from_mapping(data)


def replace(cfg: CompanionConfig, **sections: Mapping[str, Any]) -> CompanionConfig:
    """Return cfg with fields of the named sections replaced, validated."""
    out = cfg
    for section, changes in sections.items():
        if section in _SECTIONS:
            try:
                new = dataclasses.replace(getattr(out, section), **changes)
            except ValueError as exc:
                name, _, reason = str(exc).partition(": ")
                raise ConfigError(name if reason else section, reason or str(exc)) from None
            out = dataclasses.replace(out, **{section: new})
        else:
            out = dataclasses.replace(out, **{section: changes})
    return out.validated()
