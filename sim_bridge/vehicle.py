"""Quadrotor plant: first-order attitude response, thrust curve, drag, ground."""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sim_bridge.rotation import wrap_pi

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle, sensor and autopilot parameters (see ``vehicle.toml``)."""

    gravity_m_s2: float = 9.81
    mass_kg: float = 0.033
    tau_roll_s: float = 0.5
    tau_pitch_s: float = 0.5
    gain_roll: float = 1.0
    gain_pitch: float = 1.0
    tau_yaw_s: float = 0.3
    tau_thrust_s: float = 0.0
    drag_per_s: tuple[float, float, float] = (0.1, 0.1, 0.2)
    hover_throttle: float = 0.5
    thrust_exponent: float = 2.0
    max_thrust_m_s2: float = 30.0
    physics_rate_hz: float = 200.0
    pos_noise_m: float = 0.002
    vel_noise_m_s: float = 0.01
    att_noise_rad: float = 0.001
    command_latency_ms: float = 0.0
    setpoint_timeout_s: float = 1.0
    failsafe_hold_s: float = 3.0
    hold_kp_per_s2: float = 0.6
    hold_kd_per_s: float = 1.2
    hold_kp_z_per_s2: float = 2.0
    hold_kd_z_per_s: float = 2.2
    hold_max_tilt_rad: float = 0.35
    land_speed_m_s: float = 0.5
    auto_disarm_s: float = 2.0
    disarm_in_air_allowed: bool = False

    def __post_init__(self) -> None:
        for name in ("tau_roll_s", "tau_pitch_s", "tau_yaw_s", "physics_rate_hz",
                     "gravity_m_s2", "max_thrust_m_s2", "setpoint_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.thrust_exponent) and 0.5 <= self.thrust_exponent <= 4.0):
            raise ValueError(f"thrust_exponent must be within 0.5..4, got {self.thrust_exponent!r}")
        if not 0.0 < self.hover_throttle < 1.0:
            raise ValueError(f"hover_throttle must be in (0, 1), got {self.hover_throttle!r}")
        if len(self.drag_per_s) != 3 or any(d < 0 for d in self.drag_per_s):
            raise ValueError(f"drag_per_s must be 3 values >= 0, got {self.drag_per_s!r}")
        for name in ("tau_thrust_s", "pos_noise_m", "vel_noise_m_s", "att_noise_rad",
                     "command_latency_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def physics_dt_us(self) -> int:
        return round(1e6 / self.physics_rate_hz)

    @classmethod
    def from_toml(cls, path: str | Path | None = None) -> VehicleParams:
        """Load from a TOML file (sections are flattened); None = packaged defaults."""
        if path is None:
            text = (resources.files("sim_bridge") / "vehicle.toml").read_text()
        else:
            text = Path(path).read_text()
        raw = tomllib.loads(text)
        flat: dict[str, object] = {}
        for key, value in raw.items():
            if isinstance(value, dict):
                flat.update(value)
            else:
                flat[key] = value
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(flat) - known
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s): {sorted(unknown)}")
        if "drag_per_s" in flat:
            flat["drag_per_s"] = tuple(float(v) for v in flat["drag_per_s"])  # type: ignore[union-attr]
        return cls(**flat)  # type: ignore[arg-type]


def thrust_from_throttle(throttle: float, params: VehicleParams) -> float:
    """Mass-normalised thrust (m/s^2) of a 0..1 throttle: g * (throttle / hover)^exponent."""
    ratio = max(0.0, throttle) / params.hover_throttle
    return min(params.gravity_m_s2 * ratio ** params.thrust_exponent, params.max_thrust_m_s2)


def throttle_from_thrust(thrust_m_s2: float, params: VehicleParams) -> float:
    """Throttle 0..1 giving ``thrust_m_s2`` (the map the companion is expected to use)."""
    ratio = max(0.0, thrust_m_s2) / params.gravity_m_s2
    return min(1.0, params.hover_throttle * ratio ** (1.0 / params.thrust_exponent))


@dataclass(frozen=True)
class AttitudeCommand:
    """What the attitude loop tracks: Euler references and collective thrust."""

    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    thrust_m_s2: float = 0.0
    yaw_rate_rad_s: float | None = None  # when set, yaw follows this rate instead


@dataclass
class VehicleState:
    """True vehicle state (NED, FRD Euler angles)."""

    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    thrust_m_s2: float = 0.0
    on_ground: bool = False
    rates_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # body FRD
    acc_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> VehicleState:
        return VehicleState(
            self.pos_ned_m.copy(), self.vel_ned_m_s.copy(), self.roll_rad, self.pitch_rad,
            self.yaw_rad, self.thrust_m_s2, self.on_ground, self.rates_rad_s.copy(),
            self.acc_ned_m_s2.copy(),
        )


def step_vehicle(
    state: VehicleState, command: AttitudeCommand, params: VehicleParams, dt_s: float,
    *, motors_on: bool = True,
) -> VehicleState:
    """Advance the plant by ``dt_s`` (semi-implicit Euler); returns a new state."""
    g = params.gravity_m_s2
    thrust_ref = min(max(command.thrust_m_s2, 0.0), params.max_thrust_m_s2) if motors_on else 0.0
    if params.tau_thrust_s > 0.0:
        alpha = min(1.0, dt_s / params.tau_thrust_s)
        thrust = state.thrust_m_s2 + alpha * (thrust_ref - state.thrust_m_s2)
    else:
        thrust = thrust_ref
    roll_rate = (params.gain_roll * command.roll_rad - state.roll_rad) / params.tau_roll_s
    pitch_rate = (params.gain_pitch * command.pitch_rad - state.pitch_rad) / params.tau_pitch_s
    if command.yaw_rate_rad_s is not None:
        yaw_rate = command.yaw_rate_rad_s
    else:
        yaw_rate = wrap_pi(command.yaw_rad - state.yaw_rad) / params.tau_yaw_s
    roll = state.roll_rad + dt_s * roll_rate
    pitch = state.pitch_rad + dt_s * pitch_rate
    yaw = wrap_pi(state.yaw_rad + dt_s * yaw_rate)

    # Thrust acceleration along -body z, in NED (scalar math: this is the hot loop).
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    dx, dy, dz = params.drag_per_s
    vx, vy, vz = state.vel_ned_m_s.tolist()
    ax = -thrust * (cy * sp * cr + sy * sr) - dx * vx
    ay = -thrust * (sy * sp * cr - cy * sr) - dy * vy
    az = -thrust * (cp * cr) - dz * vz + g
    vx, vy, vz = vx + dt_s * ax, vy + dt_s * ay, vz + dt_s * az
    px, py, pz = state.pos_ned_m.tolist()
    px, py, pz = px + dt_s * vx, py + dt_s * vy, pz + dt_s * vz

    on_ground = False
    if pz >= 0.0 and vz >= 0.0:
        # Resting on (or hitting) the floor at z_ned = 0: the floor takes the load.
        pz = 0.0
        vx = vy = vz = ax = ay = az = 0.0
        on_ground = True
        roll = pitch = 0.0
        roll_rate = pitch_rate = 0.0
    pos = np.array((px, py, pz))
    vel = np.array((vx, vy, vz))
    acc = np.array((ax, ay, az))
    # Body rates (FRD) from the Euler angle rates.
    body_rates = np.array((
        roll_rate - yaw_rate * sp,
        pitch_rate * cr + yaw_rate * sr * cp,
        -pitch_rate * sr + yaw_rate * cr * cp,
    ))
    return VehicleState(pos, vel, roll, pitch, yaw, thrust, on_ground, body_rates, acc)
