# ruff: noqa: RUF009  (the defaults are frozen Dist records: sharing them is safe)
"""Campaign spec: run count, seeds and the distributions every run is drawn from.

A spec is a TOML file (see ``companion/campaign/specs/*.toml``). Every key is optional;
its default is the value below. Positions are PX4 local NED in metres, angles in degrees.
Unknown keys and out-of-range values raise SpecError naming the dotted key. The hash
covers the resolved distributions (defaults included), not the file's text or comments.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from companion.campaign.dist import Dist, SpecError, choice, fixed, parse, uniform

FAMILIES = ("throw", "pedestrian", "bounce", "multiple", "static")
DETECTIONS = ("at_rest", "in_flight")
MULTI_KINDS = ("throw", "linear")
DRAG_AXES = ("drag_x_per_s", "drag_y_per_s", "drag_z_per_s")
# drawn one component at a time: key -> (VehicleParams tuple field, index)
VECTOR_KEYS = {
    **{axis: ("drag_per_s", i) for i, axis in enumerate(DRAG_AXES)},
    "wind_n_m_s": ("wind_ned_m_s", 0), "wind_e_m_s": ("wind_ned_m_s", 1),
    "wind_d_m_s": ("wind_ned_m_s", 2),
    "thrust_trim_roll_rad": ("thrust_trim_rad", 0),
    "thrust_trim_pitch_rad": ("thrust_trim_rad", 1),
}
PRESET_DEFAULT = "default"  # the simulator's packaged vehicle.toml
HASHED = ("duration_s", "scenario", "vehicle", "link", "tracking", "companion")


def _p(default: Dist, lo: float | None = None, hi: float | None = None, *,
       kind: type = float, options: tuple[str, ...] | None = None) -> Any:
    return field(default=default, metadata={"lo": lo, "hi": hi, "options": options,
                                            "kind": str if options else kind})


@dataclass(frozen=True)
class ThrowSpec:
    """A ball thrown at the vehicle: from where, how fast (time to arrival), how close."""

    azimuth_deg: Dist = _p(uniform(-180, 180), -360, 360)  # where it comes from, from north
    elevation_deg: Dist = _p(uniform(-5, 35), -60, 80)  # of the release point, seen from hold
    distance_m: Dist = _p(uniform(2.5, 4.5), 0.5, 20)  # release point to the hold point
    time_to_arrival_s: Dist = _p(uniform(0.6, 1.6), 0.1, 10)  # release to closest approach
    aim_offset_m: Dist = _p(uniform(0.0, 0.2), 0, 5)  # aim point's distance from hold
    aim_angle_deg: Dist = _p(uniform(0, 360), -360, 360)  # around the line of flight
    launch_s: Dist = _p(uniform(0.8, 1.5), 0, 60)  # after OFFBOARD engagement
    r_obs_m: Dist = _p(fixed(0.4), 0.05, 5)
    body_radius_m: Dist = _p(fixed(0.1), 0, 2)
    drag_per_m: Dist = _p(fixed(0.01), 0, 1)


@dataclass(frozen=True)
class PedestrianSpec:
    """Someone walking across the hold point at a speed and from an angle."""

    speed_m_s: Dist = _p(uniform(0.8, 1.8), 0.1, 10)
    angle_deg: Dist = _p(uniform(-180, 180), -360, 360)  # where they come from, from north
    time_to_arrival_s: Dist = _p(uniform(2.0, 3.5), 0.1, 60)  # start to closest approach
    aim_offset_m: Dist = _p(uniform(0.0, 0.2), 0, 5)  # horizontal, sideways
    height_offset_m: Dist = _p(fixed(0.0), -2, 2)  # of the path, above the hold point
    launch_s: Dist = _p(uniform(0.3, 0.8), 0, 60)
    r_obs_m: Dist = _p(fixed(0.6), 0.05, 5)
    body_radius_m: Dist = _p(fixed(0.3), 0, 2)


@dataclass(frozen=True)
class BounceSpec:
    """A ball that bounces on the floor before it reaches the vehicle."""

    azimuth_deg: Dist = _p(uniform(-180, 180), -360, 360)
    time_to_arrival_s: Dist = _p(uniform(0.8, 1.6), 0.2, 10)  # release to closest approach
    bounce_at: Dist = _p(uniform(0.45, 0.7), 0.1, 0.9)  # share of that time before the bounce
    bounce_distance_m: Dist = _p(uniform(0.8, 2.0), 0.2, 10)  # bounce point from hold, horiz.
    aim_offset_m: Dist = _p(uniform(0.0, 0.2), 0, 5)
    aim_angle_deg: Dist = _p(uniform(0, 360), -360, 360)
    launch_s: Dist = _p(uniform(0.8, 1.5), 0, 60)
    restitution: Dist = _p(uniform(0.6, 0.85), 0.2, 1)
    r_obs_m: Dist = _p(fixed(0.4), 0.05, 5)
    body_radius_m: Dist = _p(fixed(0.1), 0.01, 2)
    drag_per_m: Dist = _p(fixed(0.01), 0, 1)


@dataclass(frozen=True)
class MultipleSpec:
    """2-4 obstacles at once, launched ``stagger_s`` apart: throws (aimed as drawn from
    [scenario.throw], launch time from here) and drones crossing at constant velocity."""

    count: Dist = _p(choice(2, 3, 4), 1, 4, kind=int)
    kind: Dist = _p(choice("throw", "linear", weights=(0.7, 0.3)), options=MULTI_KINDS)
    launch_s: Dist = _p(uniform(0.8, 1.3), 0, 60)  # of the first obstacle
    stagger_s: Dist = _p(uniform(0.0, 0.4), 0, 10)  # launch of each after the one before
    linear_speed_m_s: Dist = _p(uniform(1.0, 2.0), 0.1, 20)
    linear_angle_deg: Dist = _p(uniform(-180, 180), -360, 360)  # where it comes from
    linear_time_to_arrival_s: Dist = _p(uniform(1.0, 2.0), 0.1, 60)
    linear_aim_offset_m: Dist = _p(uniform(0.0, 0.2), 0, 5)
    linear_r_obs_m: Dist = _p(fixed(0.4), 0.05, 5)
    linear_body_radius_m: Dist = _p(fixed(0.1), 0, 2)


@dataclass(frozen=True)
class StaticSpec:
    """A static obstacle on the straight path to a waypoint."""

    heading_deg: Dist = _p(uniform(-180, 180), -360, 360)
    waypoint_distance_m: Dist = _p(uniform(2.0, 3.0), 0.5, 20)
    obstacle_at: Dist = _p(uniform(0.4, 0.6), 0.1, 0.9)  # share of the path
    lateral_offset_m: Dist = _p(uniform(0.0, 0.15), 0, 5)
    r_obs_m: Dist = _p(fixed(0.4), 0.05, 5)
    body_radius_m: Dist = _p(fixed(0.1), 0, 2)


@dataclass(frozen=True)
class ScenarioSpec:
    family: Dist = _p(choice(*FAMILIES, weights=(0.4, 0.15, 0.2, 0.15, 0.1)), options=FAMILIES)
    hold_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0)
    vehicle_radius_m: float = 0.1
    throw: ThrowSpec = field(default_factory=ThrowSpec)
    pedestrian: PedestrianSpec = field(default_factory=PedestrianSpec)
    bounce: BounceSpec = field(default_factory=BounceSpec)
    multiple: MultipleSpec = field(default_factory=MultipleSpec)
    static: StaticSpec = field(default_factory=StaticSpec)


@dataclass(frozen=True)
class LinkDirectionSpec:
    loss: Dist = _p(fixed(0.0), 0, 0.9)
    latency_ms: Dist = _p(fixed(0.0), 0, 1000)
    jitter_ms: Dist = _p(fixed(0.0), 0, 1000)


@dataclass(frozen=True)
class LinkSpec:
    """Faults per direction: to_vehicle (setpoints), from_vehicle (telemetry, tracks)."""

    to_vehicle: LinkDirectionSpec = field(default_factory=LinkDirectionSpec)
    from_vehicle: LinkDirectionSpec = field(default_factory=LinkDirectionSpec)


@dataclass(frozen=True)
class TrackingSpec:
    """The obstacle tracking system: noise (1 sigma), rate, sample dropout, first detection
    (at rest before launch, or only in flight: ``detection_delay_s`` after launch)."""

    noise_m: Dist = _p(fixed(0.003), 0, 1)
    rate_hz: Dist = _p(fixed(100.0), 5, 1000)
    dropout: Dist = _p(fixed(0.0), 0, 0.9)
    first_detection: Dist = _p(fixed("at_rest"), options=DETECTIONS)
    detection_delay_s: Dist = _p(fixed(0.0), 0, 5)


@dataclass(frozen=True)
class VehicleSpec:
    """The simulated vehicle: a preset ("default" or a sim_bridge preset such as px4_sih)
    and distributions for any scalar field of sim_bridge's VehicleParams (plus the three
    drag axes); keys not given keep the preset's value."""

    preset: Dist = fixed(PRESET_DEFAULT)
    overrides: tuple[tuple[str, Dist], ...] = ()


@dataclass(frozen=True)
class CampaignSpec:
    name: str = "campaign"
    description: str = ""
    runs: int = 100
    base_seed: int = 1
    duration_s: float = 5.0  # flight after OFFBOARD engagement
    wall_limit_s: float = 60.0  # per run; past it the run is ended and becomes a row
    scenario: ScenarioSpec = field(default_factory=ScenarioSpec)
    vehicle: VehicleSpec = field(default_factory=VehicleSpec)
    link: LinkSpec = field(default_factory=LinkSpec)
    tracking: TrackingSpec = field(default_factory=TrackingSpec)
    # a companion config (TOML tables as in companion/default.toml) every run starts from,
    # as canonical JSON so the record stays hashable
    companion: str = "{}"

    @property
    def seeds(self) -> range:
        return range(self.base_seed, self.base_seed + self.runs)

    def as_json(self) -> dict[str, Any]:
        return _to_json(self)

    @property
    def hash(self) -> str:
        """Of what defines the flight of a seed (not the run count, names or limits)."""
        flight = {k: v for k, v in self.as_json().items() if k in HASHED}
        text = json.dumps(flight, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _to_json(obj: Any) -> Any:
    if isinstance(obj, Dist):
        return obj.as_json()
    if isinstance(obj, VehicleSpec):
        return {"preset": obj.preset.as_json(), **{k: d.as_json() for k, d in obj.overrides}}
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_json(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return list(obj)
    return obj


def _section(cls: type, raw: Any, path: str) -> Any:
    if not isinstance(raw, dict):
        raise SpecError(path, "expected a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise SpecError(f"{path}.{unknown[0]}", f"unknown key; known: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        f, key = fields[name], f"{path}.{name}"
        if dataclasses.is_dataclass(f.default_factory if f.default_factory
                                    is not dataclasses.MISSING else None):
            kwargs[name] = _section(f.default_factory, value, key)  # type: ignore[arg-type]
        elif "kind" in f.metadata:
            m = f.metadata
            kwargs[name] = parse(key, value, m["kind"], lo=m["lo"], hi=m["hi"],
                                 options=m["options"])
        elif name == "hold_ned_m":
            if not isinstance(value, list) or len(value) != 3:
                raise SpecError(key, f"expected [N, E, D] in metres, got {value!r}")
            vals = tuple(parse(key, v, float).values[0] for v in value)
            if vals[2] >= 0:
                raise SpecError(key, f"D must be < 0 (above the floor), got {vals[2]}")
            kwargs[name] = vals
        else:
            kwargs[name] = parse(key, value, float, lo=0.01, hi=2).values[0]
    return cls(**kwargs)


def _vehicle(raw: Any) -> VehicleSpec:
    from sim_bridge.vehicle import VehicleParams, preset_names

    if not isinstance(raw, dict):
        raise SpecError("vehicle", "expected a table")
    presets = (PRESET_DEFAULT, *preset_names())
    preset = parse("vehicle.preset", raw.get("preset", PRESET_DEFAULT), str, options=presets)
    scalar = {f.name for f in dataclasses.fields(VehicleParams) if f.type in ("float", float)}
    known = sorted(scalar | set(VECTOR_KEYS))
    overrides = []
    for key, value in raw.items():
        if key == "preset":
            continue
        if key not in known:
            raise SpecError(f"vehicle.{key}", f"unknown key; known: preset, {', '.join(known)}")
        overrides.append((key, parse(f"vehicle.{key}", value, float)))
    # every value at its range ends must make a valid vehicle on every preset
    for name in preset.values:
        base = vehicle_params(name, ())
        for key, dist in overrides:
            for v in (dist.low, dist.high):
                try:
                    vehicle_params_from(base, ((key, v),))
                except ValueError as exc:
                    raise SpecError(f"vehicle.{key}", str(exc)) from None
    return VehicleSpec(preset=preset, overrides=tuple(overrides))


def vehicle_params(preset: str, values: tuple[tuple[str, float], ...]) -> Any:
    """sim_bridge VehicleParams of a preset with drawn values applied (ValueError if bad)."""
    from sim_bridge.vehicle import VehicleParams

    base = VehicleParams.load(None if preset == PRESET_DEFAULT else preset)
    return vehicle_params_from(base, values)


def vehicle_params_from(base: Any, values: tuple[tuple[str, float], ...]) -> Any:
    changes: dict[str, Any] = {k: v for k, v in values if k not in VECTOR_KEYS}
    for key, v in values:
        if key in VECTOR_KEYS:
            name, i = VECTOR_KEYS[key]
            vec = list(changes.get(name, getattr(base, name)))
            vec[i] = v
            changes[name] = tuple(vec)
    return dataclasses.replace(base, **changes)


def from_mapping(raw: dict[str, Any]) -> CampaignSpec:
    """Validate a parsed TOML document into a CampaignSpec (SpecError names the key)."""
    top = {f.name: f for f in dataclasses.fields(CampaignSpec)}
    unknown = sorted(set(raw) - set(top))
    if unknown:
        raise SpecError(unknown[0], f"unknown key; known: {', '.join(top)}")
    kw: dict[str, Any] = {}
    for key in ("name", "description"):
        if key in raw:
            kw[key] = parse(key, raw[key], str).values[0]
    for key, lo, hi in (("runs", 1, 10_000_000), ("base_seed", 0, 2**31 - 1)):
        if key in raw:
            v = parse(key, raw[key], int).values[0]
            if not lo <= v <= hi:
                raise SpecError(key, f"must be within {lo}..{hi}, got {v}")
            kw[key] = v
    for key, lo, hi in (("duration_s", 1.0, 120.0), ("wall_limit_s", 5.0, 3600.0)):
        if key in raw:
            kw[key] = parse(key, raw[key], float, lo=lo, hi=hi).values[0]
    for key, cls in (("scenario", ScenarioSpec), ("link", LinkSpec), ("tracking", TrackingSpec)):
        if key in raw:
            kw[key] = _section(cls, raw[key], key)
    if "vehicle" in raw:
        kw["vehicle"] = _vehicle(raw["vehicle"])
    if "companion" in raw:
        kw["companion"] = _companion(raw["companion"])
    spec = CampaignSpec(**kw)
    _check_timing(spec)
    return spec


def _companion(raw: Any) -> str:
    """A [companion] table: validated as a companion config now, kept as canonical JSON."""
    from companion import config as cfgmod

    if not isinstance(raw, dict):
        raise SpecError("companion", "expected a table of companion config sections")
    try:
        cfgmod.from_mapping(raw)
    except cfgmod.ConfigError as exc:
        raise SpecError(f"companion.{exc.field}", exc.reason) from None
    return json.dumps(raw, sort_keys=True, separators=(",", ":"))


def _check_timing(spec: CampaignSpec) -> None:
    """Every obstacle must arrive at least 0.5 s before the flight ends, and every release
    point must be above the floor."""
    sc = spec.scenario
    end = spec.duration_s - 0.5
    families = set(sc.family.values)
    for fam in ("throw", "pedestrian", "bounce"):
        if fam not in families:
            continue
        sub = getattr(sc, fam)
        latest = sub.launch_s.high + sub.time_to_arrival_s.high
        if latest > end:
            raise SpecError(f"scenario.{fam}.time_to_arrival_s",
                            f"launch_s + time_to_arrival_s reaches {latest:.2f} s; must end "
                            f"by duration_s - 0.5 = {end:.2f} s")
    if "multiple" in families:
        m = sc.multiple
        tta = max(m.linear_time_to_arrival_s.high if "linear" in m.kind.values else 0.0,
                  sc.throw.time_to_arrival_s.high if "throw" in m.kind.values else 0.0)
        latest = m.launch_s.high + (m.count.high - 1) * m.stagger_s.high + tta
        if latest > end:
            raise SpecError("scenario.multiple.stagger_s",
                            f"the last obstacle arrives up to {latest:.2f} s after engagement; "
                            f"must be by duration_s - 0.5 = {end:.2f} s")
        families.add("throw")
    if "throw" in families:
        th = sc.throw
        lowest = -sc.hold_ned_m[2] + th.distance_m.high * math.sin(
            math.radians(min(th.elevation_deg.low, 0.0)))
        if lowest < th.body_radius_m.high + 0.05:
            raise SpecError("scenario.throw.elevation_deg",
                            f"the lowest release point would be {lowest:.2f} m above the floor")
    if "static" in sc.family.values:
        st = sc.static
        room = st.waypoint_distance_m.low * (1 - st.obstacle_at.high)
        if room < st.r_obs_m.high + 0.3:
            raise SpecError("scenario.static.obstacle_at",
                            f"the waypoint is only {room:.2f} m past the obstacle; needs "
                            "r_obs_m + 0.3 m")


def load(path: str | Path) -> tuple[CampaignSpec, str]:
    """A spec file (or a packaged spec: paper, mismatched, px4like, faulty_link, windy) and
    its text."""
    p = Path(path)
    if not p.suffix and not p.exists():
        packaged = resources.files("companion.campaign") / "specs" / f"{path}.toml"
        if not packaged.is_file():
            raise SpecError("SPEC", f"no such file or packaged spec: {path} (packaged: "
                                    f"{', '.join(packaged_specs())})")
        text = packaged.read_text(encoding="utf-8")
    else:
        if not p.is_file():
            raise SpecError("SPEC", f"file not found: {p}")
        text = p.read_text(encoding="utf-8")
    return loads(text), text


def loads(text: str) -> CampaignSpec:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError("SPEC", f"invalid TOML ({exc})") from None
    return from_mapping(raw)


def packaged_specs() -> tuple[str, ...]:
    folder = resources.files("companion.campaign") / "specs"
    return tuple(sorted(f.name[:-5] for f in folder.iterdir() if f.name.endswith(".toml")))
