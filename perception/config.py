"""Tracker configuration: one frozen dataclass, loadable from TOML, validated on construction."""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

logger = logging.getLogger(__name__)

_CLASS_NAMES = ("static", "linear", "projectile")
# k of the uncertainty margin per class (calibration: python -m perception.calibration)
_K_SIGMA_DEFAULT = {"static": 3.1, "linear": 2.3, "projectile": 0.9}


def _frozen_map(value: Any, name: str, key_type: type) -> Mapping:
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a mapping, got {type(value).__name__}")
    out = {}
    for k, v in value.items():
        try:
            key = key_type(k)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}: bad key {k!r}") from exc
        try:
            val = float(v)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}[{k!r}] must be a number") from exc
        if not (math.isfinite(val) and val >= 0.0):
            raise ValueError(f"{name}[{k!r}] must be finite and >= 0, got {v!r}")
        out[key] = val
    return MappingProxyType(out)


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of the obstacle tracker (frame NWU, z up; SI units).

    Filter: two Kalman filter hypotheses per track on [x, y, z, vx, vy, vz] (per axis,
    ``perception.axiskf``), one constant velocity (static and linear classes), one with
    gravity and linear drag as input and the floor bounce (projectile class). Process
    noise is filterpy's piecewise white-noise acceleration with the given standard
    deviations. ``radius_by_id`` wins over ``radius_by_class`` (latched at the first
    full-window classification), which wins over ``default_radius_m``. The clearance at
    horizon step j is radius + r_s(j) + min(k_class * sigma_j, ``cov_margin_max_m``),
    sigma_j the predicted position standard deviation (``perception.margins``), k_class
    from ``cov_inflation_k_sigma_by_class`` (all three classes; 0 = no margin). The k's
    hold for tracking noise up to the floor ``meas_noise_m``; for the classes in
    ``cov_margin_noise_scaled`` a track's k is multiplied by the noise it measured over the
    floor (``Track.observed_noise_m``), since its covariance is then no longer held up by the
    floor's conservatism (``docs/vehicle.md``, Margins).
    """

    ts_s: float = 0.05
    horizon_steps: int = 40
    window_m: int = 5
    track_timeout_s: float = 0.5
    # measurement and process noise; adaptive_noise: the tracks' own measured noise when it
    # is larger (perception.noise), meas_noise_m staying the floor
    meas_noise_m: float = 0.01
    adaptive_noise: bool = True
    # with adaptive_noise, what a track assumes until it has measured its own (a tracking
    # system is not known to be as clean as the floor until its samples show it)
    unverified_noise_m: float = 0.03
    cv_accel_noise_m_s2: float = 2.0
    projectile_accel_noise_m_s2: float = 4.0
    init_vel_std_m_s: float = 1.0
    onset_vel_std_m_s: float = 8.0
    # gating: an innovation is gated when it exceeds, for both filters,
    # min(gate_speed_m_s * dt, gate_max_m) + gate_sigma * sqrt(largest innovation variance)
    gate_speed_m_s: float = 15.0
    gate_max_m: float = 0.5
    gate_sigma: float = 4.0
    # innovation squared Mahalanobis distance above which a filter treats the sample as a
    # manoeuvre (velocity covariance reset); the CV filter with the projectile one (or
    # while not projectile) = motion onset, which restarts the classification window
    maneuver_d2: float = 25.0
    # for the next samples after an onset the velocity re-opens above onset_follow_d2
    onset_follow_d2: float = 0.0
    onset_follow_samples: int = 1
    # consecutive, mutually consistent gated samples that re-initialise the track
    reinit_after: int = 2
    # physics of the projectile hypothesis
    gravity_m_s2: float = 9.81
    drag_per_s: tuple[float, float, float] = (0.1, 0.1, 0.1)
    floor_z_m: float = 0.0
    body_radius_m: float = 0.1
    body_radius_by_id: Mapping[int, float] = field(default_factory=dict)
    restitution: float = 0.7
    restitution_tangential: float = 1.0
    restitution_std: float = 0.1
    rest_speed_m_s: float = 0.3
    # class selection: static preferred below static_speed_m_s; leaving the current class
    # needs switch_margin (m + m/s) per past window sample; an onset from rest faster than
    # release_speed_m_s (confirmed by the next sample) starts as projectile
    static_speed_m_s: float = 0.1
    switch_margin: float = 0.2
    release_speed_m_s: float = 2.0
    # a fresh track whose fitted speed minus inflight_speed_sigma standard deviations
    # exceeds release_speed_m_s, and whose fitted height is not that many standard
    # deviations under the bounce plane, is taken as a throw first seen in flight
    inflight_speed_sigma: float = 2.0
    # samples of a new track fitted by least squares to start it moving (perception.fresh)
    fresh_samples: int = 12
    # radii and clearance
    default_radius_m: float = 0.4
    radius_by_id: Mapping[int, float] = field(default_factory=dict)
    radius_by_class: Mapping[str, float] = field(default_factory=dict)
    safety_radius_max_m: float = 0.2
    cov_inflation_k_sigma_by_class: Mapping[str, float] = field(
        default_factory=lambda: dict(_K_SIGMA_DEFAULT))
    cov_margin_max_m: float = 0.4
    cov_margin_noise_scaled: tuple[str, ...] = ("projectile",)
    max_tracks: int = 64

    def __post_init__(self) -> None:
        positive = (
            "ts_s", "track_timeout_s", "meas_noise_m", "cv_accel_noise_m_s2",
            "projectile_accel_noise_m_s2", "init_vel_std_m_s", "onset_vel_std_m_s",
            "gate_speed_m_s", "gate_max_m", "gate_sigma", "maneuver_d2",
            "gravity_m_s2",
        )
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                math.isfinite(v) and v > 0
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        nonneg = (
            "onset_follow_d2", "body_radius_m", "restitution_std", "rest_speed_m_s",
            "static_speed_m_s",
            "switch_margin", "release_speed_m_s", "unverified_noise_m", "inflight_speed_sigma",
            "default_radius_m",
            "safety_radius_max_m", "cov_margin_max_m",
        )
        for name in nonneg:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                math.isfinite(v) and v >= 0
            ):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.adaptive_noise, bool):
            raise ValueError(f"adaptive_noise must be true or false, got {self.adaptive_noise!r}")
        if not isinstance(self.floor_z_m, int | float) or not math.isfinite(self.floor_z_m):
            raise ValueError(f"floor_z_m must be finite, got {self.floor_z_m!r}")
        for name, lo in (("horizon_steps", 1), ("window_m", 2), ("reinit_after", 1),
                         ("max_tracks", 1), ("onset_follow_samples", 0),
                         ("fresh_samples", 2)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
        for name in ("restitution", "restitution_tangential"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        try:
            drag = tuple(float(b) for b in self.drag_per_s)
        except (TypeError, ValueError) as exc:
            raise ValueError("drag_per_s must be three numbers") from exc
        if len(drag) != 3 or not all(math.isfinite(b) and b >= 0 for b in drag):
            raise ValueError(f"drag_per_s must be three finite numbers >= 0, got {drag!r}")
        object.__setattr__(self, "drag_per_s", drag)
        object.__setattr__(self, "radius_by_id", _frozen_map(self.radius_by_id,
                                                             "radius_by_id", int))
        object.__setattr__(self, "body_radius_by_id", _frozen_map(self.body_radius_by_id,
                                                                  "body_radius_by_id", int))
        by_class = _frozen_map(self.radius_by_class, "radius_by_class", str)
        bad = sorted(set(by_class) - set(_CLASS_NAMES))
        if bad:
            raise ValueError(f"radius_by_class: unknown class(es) {bad}; use {_CLASS_NAMES}")
        object.__setattr__(self, "radius_by_class", by_class)
        k_by_class = _frozen_map(self.cov_inflation_k_sigma_by_class,
                                 "cov_inflation_k_sigma_by_class", str)
        if set(k_by_class) != set(_CLASS_NAMES):
            raise ValueError(f"cov_inflation_k_sigma_by_class must give exactly {_CLASS_NAMES}, "
                             f"got {sorted(k_by_class)}")
        object.__setattr__(self, "cov_inflation_k_sigma_by_class", k_by_class)
        scaled = self.cov_margin_noise_scaled
        if isinstance(scaled, str) or not all(isinstance(c, str) for c in scaled):
            raise ValueError(f"cov_margin_noise_scaled must be a list of class names, "
                             f"got {scaled!r}")
        bad = sorted(set(scaled) - set(_CLASS_NAMES))
        if bad:
            raise ValueError(f"cov_margin_noise_scaled: unknown class(es) {bad}; "
                             f"use {_CLASS_NAMES}")
        object.__setattr__(self, "cov_margin_noise_scaled", tuple(scaled))

    @classmethod
    def from_toml(cls, path: str | Path) -> TrackerConfig:
        """Load from a TOML file: keys at top level or in a ``[tracker]`` table."""
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
        return cls.from_mapping(data.get("tracker", data))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TrackerConfig:
        """Build from a plain mapping; unknown keys raise ValueError naming them."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if "cov_inflation_k_sigma" in unknown:
            raise ValueError("cov_inflation_k_sigma was replaced by "
                             "cov_inflation_k_sigma_by_class (static, linear, projectile)")
        if unknown:
            raise ValueError(f"unknown tracker config key(s): {unknown}")
        kwargs = dict(data)
        for key in ("drag_per_s", "cov_margin_noise_scaled"):
            if key in kwargs and isinstance(kwargs[key], list):
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)

    def bounce_plane_z_m(self, obstacle_id: int) -> float:
        """Height of the ball centre at floor contact: floor plus the body radius."""
        return self.floor_z_m + self.body_radius_by_id.get(obstacle_id, self.body_radius_m)
