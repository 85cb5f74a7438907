"""The simulation proper: vehicle, autopilot, obstacles and ground truth, no I/O."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.autopilot import Autopilot
from sim_bridge.scenario import GroundTruth, ObstacleState, Scenario, TruthLog, step_obstacle
from sim_bridge.vehicle import VehicleParams, VehicleState, step_vehicle

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET content: q (w, x, y, z) NED->FRD, throttle 0..1."""

    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    thrust_norm: float = 0.5
    type_mask: int = 7
    body_rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


class NoiseStream:
    """Standard normal draws from a seeded generator, produced in blocks."""

    def __init__(self, seed: np.random.SeedSequence, block: int = 4096) -> None:
        self._rng = np.random.default_rng(seed)
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def take(self, n: int) -> list[float]:
        if self._i + n > len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        out = self._buf[self._i:self._i + n]
        self._i += n
        return out


class SimCore:
    """Advances the world in fixed physics sub-steps on an integer microsecond clock."""

    def __init__(self, scenario: Scenario, params: VehicleParams, seed: int = 0,
                 *, log_every_substeps: int = 2) -> None:
        self.scenario = scenario
        self.params = params
        self.seed = int(seed)
        self.dt_us = params.physics_dt_us
        self.t_us = 0
        pos = np.array(scenario.vehicle_pos_ned_m, dtype=float)
        self.state = VehicleState(pos_ned_m=pos.copy(), yaw_rad=scenario.vehicle_yaw_rad,
                                  thrust_m_s2=params.gravity_m_s2, on_ground=pos[2] >= 0.0)
        self.autopilot = Autopilot(params, pos, scenario.vehicle_yaw_rad, armed=True)
        self.obstacles = [ObstacleState.initial(spec) for spec in scenario.obstacles]
        self.truth = [GroundTruth(spec.r_obs_m, spec.body_radius_m + scenario.vehicle_radius_m)
                      for spec in scenario.obstacles]
        self._sensor_noise = NoiseStream(np.random.SeedSequence([self.seed, 1]))
        self._mocap_noise = NoiseStream(np.random.SeedSequence([self.seed, 2]))
        self._dropout = np.random.default_rng(np.random.SeedSequence([self.seed, 3]))
        self.log = TruthLog()
        self._log_every = max(1, int(log_every_substeps))
        self._substeps = 0

    # ------------------------------------------------------------------ clock
    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    @property
    def scenario_time_s(self) -> float | None:
        """Seconds since OFFBOARD engagement, None before it."""
        engaged = self.autopilot.offboard_engaged_s
        return None if engaged is None else self.t_s - engaged

    def done(self, duration_s: float) -> bool:
        st = self.scenario_time_s
        return st is not None and st >= duration_s - 1e-9

    # ------------------------------------------------------------------- step
    def substep(self) -> None:
        """One physics step of ``params.physics_dt_us``."""
        dt = self.dt_us * 1e-6
        t = self.t_s
        scen_t = self.scenario_time_s
        cmd = self.autopilot.update(t, dt, self.state)
        self.state = step_vehicle(self.state, cmd, self.params, dt, motors_on=self.autopilot.armed)
        for obs in self.obstacles:
            step_obstacle(obs, scen_t, dt, self.params.gravity_m_s2)
        self.t_us += self.dt_us
        self._substeps += 1
        t_new = self.t_s
        pos = self.state.pos_ned_m.tolist()
        for obs, truth in zip(self.obstacles, self.truth, strict=True):
            truth.update(t_new, math.dist(obs.pos_ned_m.tolist(), pos))
        if self._substeps % self._log_every == 0:
            self._log()

    def step(self, dt_s: float, command: AttitudeSetpoint | None = None) -> bool | None:
        """Apply ``command`` (as if it arrived now), then advance by ``dt_s``.

        Returns whether the command was accepted (None without one).
        """
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        accepted = None
        if command is not None:
            accepted = self.autopilot.handle_setpoint(
                self.t_s, command.type_mask, command.q_wxyz, command.body_rates_rad_s,
                command.thrust_norm)
        for _ in range(round(dt_s * 1e6 / self.dt_us)):
            self.substep()
        return accepted

    def _log(self) -> None:
        s = self.state
        self.log.t_s.append(self.t_s)
        self.log.vehicle.append([*s.pos_ned_m.tolist(), *s.vel_ned_m_s.tolist(), s.roll_rad,
                                 s.pitch_rad, s.yaw_rad, s.thrust_m_s2])
        self.log.obstacles.append([v for o in self.obstacles for v in o.pos_ned_m.tolist()])
        self.log.mode.append(self.autopilot.mode_name)

    # ---------------------------------------------------------------- sensors
    def measured_vehicle(self) -> tuple[list[float], list[float], tuple[float, float, float],
                                        tuple[float, float, float]]:
        """Position, velocity, Euler angles and body rates with seeded sensor noise."""
        p = self.params
        s = self.state
        n = self._sensor_noise.take(9)
        pn, vn, an = p.pos_noise_m, p.vel_noise_m_s, p.att_noise_rad
        pos = [x + pn * e for x, e in zip(s.pos_ned_m.tolist(), n[0:3], strict=True)]
        vel = [x + vn * e for x, e in zip(s.vel_ned_m_s.tolist(), n[3:6], strict=True)]
        rpy = (s.roll_rad + an * n[6], s.pitch_rad + an * n[7], s.yaw_rad + an * n[8])
        rates = tuple(s.rates_rad_s.tolist())
        return pos, vel, rpy, rates  # type: ignore[return-value]

    def measured_obstacle(self, index: int) -> list[float]:
        """An obstacle's position as a motion-capture system reports it (seeded noise)."""
        sigma = self.scenario.mocap_noise_m
        n = self._mocap_noise.take(3)
        return [x + sigma * e for x, e in zip(self.obstacles[index].pos_ned_m.tolist(), n,
                                              strict=True)]

    def tracked_obstacle(self, index: int) -> list[float] | None:
        """The tracking system's sample of an obstacle, or None when it has none: before the
        obstacle's first detection, or dropped (``mocap_dropout``). Noise and dropout are
        drawn for every sample, so neither setting shifts the other's random stream."""
        meas = self.measured_obstacle(index)
        dropped = self._dropout.random() < self.scenario.mocap_dropout
        first = self.scenario.obstacles[index].first_detection_s
        if first is not None:
            st = self.scenario_time_s
            if st is None or st + 1e-9 < first:
                return None
        return None if dropped else meas

    # ---------------------------------------------------------------- summary
    def obstacle_records(self) -> list[dict]:
        out = []
        for spec, truth in zip(self.scenario.obstacles, self.truth, strict=True):
            md = truth.min_distance_m
            out.append({
                "id": spec.id,
                "r_obs_m": spec.r_obs_m,
                "min_distance_m": round(md, 4) if math.isfinite(md) else None,
                "radius_violations": truth.radius_violations,
                "collisions": truth.collisions,
            })
        return out
