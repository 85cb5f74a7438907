"""Quadrotor plant: attitude response (first-order lag or PX4-like cascade), thrust curve,
drag, ground."""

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

ATTITUDE_MODELS = ("first_order", "cascaded")
PRESETS_DIR = "presets"  # packaged vehicle presets, sim_bridge/presets/<name>.toml
WIND_MAX_M_S = 30.0  # bounds of the disturbance knobs (a typo, not a storm, beyond them)
TRIM_MAX_RAD = 0.3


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
    # steady wind (NED, m/s): drag acts on the velocity through the air
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # thrust axis against the reported attitude (roll, pitch; rad): an IMU mounted off level
    # or a centre of mass off the middle. The vehicle drifts at a zero tilt command.
    thrust_trim_rad: tuple[float, float] = (0.0, 0.0)
    hover_throttle: float = 0.5
    thrust_exponent: float = 2.0
    max_thrust_m_s2: float = 30.0
    physics_rate_hz: float = 200.0
    attitude_model: str = "first_order"
    att_p_per_s: float = 6.5
    max_rate_rad_s: float = 3.8
    rate_p_per_s: float = 20.0
    rate_d: float = 0.0
    tau_torque_s: float = 0.03
    max_ang_acc_rad_s2: float = 200.0
    attitude_rate_hz: float = 0.0
    local_position_rate_hz: float = 0.0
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
        if len(self.wind_ned_m_s) != 3 or not all(
                math.isfinite(w) and abs(w) <= WIND_MAX_M_S for w in self.wind_ned_m_s):
            raise ValueError(f"wind_ned_m_s must be 3 finite values within +-{WIND_MAX_M_S} "
                             f"m/s, got {self.wind_ned_m_s!r}")
        if len(self.thrust_trim_rad) != 2 or not all(
                math.isfinite(a) and abs(a) <= TRIM_MAX_RAD for a in self.thrust_trim_rad):
            raise ValueError(f"thrust_trim_rad must be 2 finite values within +-{TRIM_MAX_RAD} "
                             f"rad, got {self.thrust_trim_rad!r}")
        for name in ("tau_thrust_s", "pos_noise_m", "vel_noise_m_s", "att_noise_rad",
                     "command_latency_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("attitude_rate_hz", "local_position_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0 (0: the server's rate), "
                                 f"got {value!r}")
        if self.attitude_model not in ATTITUDE_MODELS:
            raise ValueError(f"attitude_model must be one of {ATTITUDE_MODELS}, "
                             f"got {self.attitude_model!r}")
        self._check_cascade()

    def _check_cascade(self) -> None:
        for name in ("att_p_per_s", "max_rate_rad_s", "rate_p_per_s", "tau_torque_s",
                     "max_ang_acc_rad_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.rate_d) and 0.0 <= self.rate_d <= 10.0):
            raise ValueError(f"rate_d must be within 0..10, got {self.rate_d!r}")
        if self.attitude_model == "cascaded":
            radius = cascade_spectral_radius(self, 1.0 / self.physics_rate_hz)
            if not radius < 1.0:
                raise ValueError(
                    f"att_p_per_s / rate_p_per_s / rate_d / tau_torque_s: the cascaded attitude "
                    f"loop is unstable at physics_rate_hz={self.physics_rate_hz} "
                    f"(spectral radius {radius:.3f})")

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
        return cls.from_toml_text(text)

    @classmethod
    def from_preset(cls, name: str) -> VehicleParams:
        """A packaged preset by name (``sim_bridge/presets/<name>.toml``)."""
        names = preset_names()
        if name not in names:
            raise ValueError(f"unknown vehicle preset {name!r} (presets: {', '.join(names)})")
        return cls.from_toml_text(_presets().joinpath(f"{name}.toml").read_text())

    @classmethod
    def load(cls, spec: str | Path | None) -> VehicleParams:
        """``spec``: None (packaged defaults), a preset name or a TOML file path."""
        if spec is None:
            return cls.from_toml()
        text = str(spec)
        if text in preset_names():
            return cls.from_preset(text)
        path = Path(text)
        if not path.is_file():
            raise ValueError(f"vehicle: {text!r} is neither a preset "
                             f"({', '.join(preset_names())}) nor a file")
        return cls.from_toml(path)

    @classmethod
    def from_toml_text(cls, text: str) -> VehicleParams:
        """Parse TOML text (sections are flattened)."""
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
        for name in ("drag_per_s", "wind_ned_m_s", "thrust_trim_rad"):
            if name in flat:
                flat[name] = tuple(float(v) for v in flat[name])  # type: ignore[union-attr]
        return cls(**flat)  # type: ignore[arg-type]


def _presets():
    return resources.files("sim_bridge").joinpath(PRESETS_DIR)


def preset_names() -> tuple[str, ...]:
    """Names of the packaged vehicle presets."""
    files = _presets().iterdir()
    return tuple(sorted(f.name[:-5] for f in files if f.name.endswith(".toml")))


def cascade_axis_step(angle_rad: float, rate_rad_s: float, acc_rad_s2: float,
                      target_rad: float, params: VehicleParams,
                      dt_s: float) -> tuple[float, float, float]:
    """One step of PX4's cascade on one tilt axis: attitude P (rate-limited) -> rate P/D
    -> angular acceleration through a first-order torque lag. Returns (angle, rate, acc)."""
    lim = params.max_rate_rad_s
    rate_sp = min(lim, max(-lim, params.att_p_per_s * (target_rad - angle_rad)))
    acc_cmd = params.rate_p_per_s * (rate_sp - rate_rad_s) - params.rate_d * acc_rad_s2
    acc_lim = params.max_ang_acc_rad_s2
    acc_cmd = min(acc_lim, max(-acc_lim, acc_cmd))
    acc = acc_rad_s2 + (1.0 - math.exp(-dt_s / params.tau_torque_s)) * (acc_cmd - acc_rad_s2)
    rate = rate_rad_s + dt_s * acc
    return angle_rad + dt_s * rate, rate, acc


def cascade_spectral_radius(params: VehicleParams, dt_s: float) -> float:
    """Largest |eigenvalue| of the unsaturated :func:`cascade_axis_step` (< 1: stable)."""
    eps = 1e-9  # small enough to stay clear of the rate and acceleration limits
    cols = [cascade_axis_step(*(eps * unit).tolist(), 0.0, params, dt_s) for unit in np.eye(3)]
    return float(np.max(np.abs(np.linalg.eigvals(np.array(cols).T / eps))))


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
    # Cascaded attitude model: Euler rates and angular accelerations of roll and pitch.
    roll_rate_rad_s: float = 0.0
    pitch_rate_rad_s: float = 0.0
    roll_acc_rad_s2: float = 0.0
    pitch_acc_rad_s2: float = 0.0

    def copy(self) -> VehicleState:
        return VehicleState(
            self.pos_ned_m.copy(), self.vel_ned_m_s.copy(), self.roll_rad, self.pitch_rad,
            self.yaw_rad, self.thrust_m_s2, self.on_ground, self.rates_rad_s.copy(),
            self.acc_ned_m_s2.copy(), self.roll_rate_rad_s, self.pitch_rate_rad_s,
            self.roll_acc_rad_s2, self.pitch_acc_rad_s2,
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
    roll_ref = params.gain_roll * command.roll_rad
    pitch_ref = params.gain_pitch * command.pitch_rad
    if params.attitude_model == "cascaded":
        roll, roll_rate, roll_acc = cascade_axis_step(
            state.roll_rad, state.roll_rate_rad_s, state.roll_acc_rad_s2, roll_ref, params, dt_s)
        pitch, pitch_rate, pitch_acc = cascade_axis_step(
            state.pitch_rad, state.pitch_rate_rad_s, state.pitch_acc_rad_s2, pitch_ref, params,
            dt_s)
    else:
        roll_rate = (roll_ref - state.roll_rad) / params.tau_roll_s
        pitch_rate = (pitch_ref - state.pitch_rad) / params.tau_pitch_s
        roll = state.roll_rad + dt_s * roll_rate
        pitch = state.pitch_rad + dt_s * pitch_rate
        roll_acc = pitch_acc = 0.0
    if command.yaw_rate_rad_s is not None:
        yaw_rate = command.yaw_rate_rad_s
    else:
        yaw_rate = wrap_pi(command.yaw_rad - state.yaw_rad) / params.tau_yaw_s
    yaw = wrap_pi(state.yaw_rad + dt_s * yaw_rate)

    # Thrust acceleration along -body z, in NED (scalar math: this is the hot loop).
    trim_r, trim_p = params.thrust_trim_rad
    roll_t, pitch_t = roll + trim_r, pitch + trim_p  # the thrust axis's tilt
    ctr, strr = math.cos(roll_t), math.sin(roll_t)
    ctp, stp = math.cos(pitch_t), math.sin(pitch_t)
    cy, sy = math.cos(yaw), math.sin(yaw)
    dx, dy, dz = params.drag_per_s
    wx, wy, wz = params.wind_ned_m_s
    vx, vy, vz = state.vel_ned_m_s.tolist()
    ax = -thrust * (cy * stp * ctr + sy * strr) - dx * (vx - wx)
    ay = -thrust * (sy * stp * ctr - cy * strr) - dy * (vy - wy)
    az = -thrust * (ctp * ctr) - dz * (vz - wz) + g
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
        roll_rate = pitch_rate = roll_acc = pitch_acc = 0.0
    pos = np.array((px, py, pz))
    vel = np.array((vx, vy, vz))
    acc = np.array((ax, ay, az))
    # Body rates (FRD) from the Euler angle rates.
    cr, sr = math.cos(roll), math.sin(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    body_rates = np.array((
        roll_rate - yaw_rate * sp,
        pitch_rate * cr + yaw_rate * sr * cp,
        -pitch_rate * sr + yaw_rate * cr * cp,
    ))
    return VehicleState(pos, vel, roll, pitch, yaw, thrust, on_ground, body_rates, acc,
                        roll_rate, pitch_rate, roll_acc, pitch_acc)
