"""Flight log: one CSV row per control cycle plus a JSON sidecar.

The CSV is numeric only, with a header row, so it loads in one line:
``np.genfromtxt(path, delimiter=",", names=True)`` or ``pandas.read_csv(path)``.
Positions are in PX4's local NED frame (metres), angles in radians.
Codes: ``safety_state`` is FlightState (0 waiting for link, 1 streaming,
2 offboard, 3 failsafe, 4 preempted, 5 stopped); ``plan_status`` is 0 ok,
1 a flagged (fallback) plan, 2 no plan; ``obsK_class`` is 0 static, 1 linear,
2 projectile, -1 empty slot. Slot K holds the K-th predicted track by id order
(a track beyond the vehicle's reach over the horizon is tracked but not predicted);
its predicted positions ``obsK_pJ_{n,e,d}`` are horizon steps J (decimated).
The sidecar ``<log>.json`` holds the run's config, the safety transitions and
the code tables. ``obsK_margin_m`` is the largest uncertainty margin the track added to
its clearance over the horizon; ``tracking_margin_m`` the one added for the vehicle's own
tracking error.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.safety import FlightState, Transition
from mavlink_io import frames

if TYPE_CHECKING:  # the controller (planner, casadi) is not needed to read a log
    from companion.controller import CycleRecord

logger = logging.getLogger(__name__)

CLASS_CODES = {"static": 0, "linear": 1, "projectile": 2}
CLASS_NAMES = tuple(CLASS_CODES)
_BASE = ("time_s", "safety_state", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s",
         "vel_d_m_s", "roll_rad", "pitch_rad", "yaw_rad", "ref_n_m", "ref_e_m", "ref_d_m",
         "cmd_roll_rad", "cmd_pitch_rad", "cmd_yaw_rad", "cmd_throttle", "u_thrust_m_s2",
         "u_phi_rad", "u_theta_rad", "hover_throttle", "solve_ms", "plan_status", "iterations",
         "clearance_violation_m", "rejected_measurements", "perception_ms",
         # delay compensation: the plan starts prediction_span_ms after the state's stamp,
         # from x0 (position NED, world-frame tilt of the planner), with this model
         "delay_ms", "prediction_span_ms", "x0_n_m", "x0_e_m", "x0_d_m", "x0_phi_rad",
         "x0_theta_rad", "tau_phi_s", "tau_theta_s", "k_phi", "k_theta", "drag_x_1_s",
         "drag_y_1_s", "drag_z_1_s",
         "dist_n_m_s2", "dist_e_m_s2",  # the model's steady disturbance (companion/disturbance.py)
         "tracking_error_m", "tracking_margin_m",
         "echo_delay_ms",  # the ATTITUDE_TARGET echo's delay (companion/echo.py), NaN before
         # the state observer's position and velocity gains (mean of the axes)
         "observer_gain_pos", "observer_gain_vel")


def _slot_columns(k: int, pred_steps: Sequence[int]) -> list[str]:
    cols = [f"obs{k}_id", f"obs{k}_class", f"obs{k}_n_m", f"obs{k}_e_m", f"obs{k}_d_m",
            f"obs{k}_distance_m", f"obs{k}_radius_m", f"obs{k}_margin_m",
            f"obs{k}_noise_m"]  # the tracking noise the track assumes
    cols += [f"obs{k}_e_{c}" for c in CLASS_NAMES]
    for j in pred_steps:
        cols += [f"obs{k}_p{j}_n_m", f"obs{k}_p{j}_e_m", f"obs{k}_p{j}_d_m"]
    return cols


class FlightLog:
    """Append-only per-cycle CSV; flushes every row so a crash loses nothing."""

    def __init__(self, path: str | Path, *, horizon_steps: int, slots: int = 4,
                 decimation: int = 5, meta: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.slots = slots
        self.pred_steps = list(range(0, horizon_steps + 1, decimation))
        if self.pred_steps[-1] != horizon_steps:
            self.pred_steps.append(horizon_steps)
        self.columns = list(_BASE)
        for k in range(slots):
            self.columns += _slot_columns(k, self.pred_steps)
        self._file = self.path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file)
        self._csv.writerow(self.columns)
        self._meta: dict[str, Any] = dict(meta or {})
        self._meta["codes"] = {
            "safety_state": {s.name: int(s) for s in FlightState},
            "plan_status": {"ok": 0, "flagged": 1, "none": 2},
            "class": CLASS_CODES,
        }
        self._meta["prediction_steps"] = self.pred_steps
        self.rows = 0

    def write(self, rec: CycleRecord, safety_state: FlightState) -> None:
        st = rec.state
        pos = frames.nwu_to_ned(np.asarray(st.pos_nwu_m, dtype=float))
        vel = frames.nwu_to_ned(np.asarray(st.vel_nwu_m_s, dtype=float))
        roll, pitch, yaw = frames.planner_euler_to_px4(st.roll_rad, st.pitch_rad, st.yaw_rad)
        ref = frames.nwu_to_ned(rec.x_ref[:3])
        plan = rec.plan
        status = 2 if plan is None else (0 if rec.plan_ok else 1)
        row: list[float] = [
            rec.time_s, int(safety_state), *pos, *vel, roll, pitch, yaw, *ref,
            rec.command.roll_ned_rad, rec.command.pitch_ned_rad, rec.command.yaw_ned_rad,
            rec.command.thrust_norm, *rec.u_world, rec.hover_throttle,
            math.nan if plan is None else plan.solve_ms, status,
            -1 if plan is None else plan.iterations,
            math.nan if plan is None else plan.max_clearance_violation_m,
            rec.rejected_measurements, rec.perception_ms,
            1000.0 * rec.delay_s, 1000.0 * rec.prediction_span_s,
            *frames.nwu_to_ned(np.asarray(rec.x_planner[:3], dtype=float)),
            float(rec.x_planner[6]), float(rec.x_planner[7]),
            *(rec.model.as_vector()[:7].tolist() if rec.model is not None else [math.nan] * 7),
            *((rec.model.dist_m_s2[0], -rec.model.dist_m_s2[1]) if rec.model is not None
              else (math.nan, math.nan)),
            rec.tracking_error_m, rec.tracking_margin_m, 1000.0 * rec.echo_delay_s,
            *rec.observer_gain,
        ]
        preds = sorted(rec.predictions, key=lambda p: p.obstacle_id)[: self.slots]
        for k in range(self.slots):
            if k < len(preds):
                p = preds[k]
                cur = frames.nwu_to_ned(np.asarray(p.pos_m[0], dtype=float))
                margin = getattr(p, "uncertainty_margin_m", None)
                row += [p.obstacle_id, CLASS_CODES.get(str(p.motion_class.value), -1), *cur,
                        rec.distances_m.get(p.obstacle_id, math.nan), p.radius_m,
                        math.nan if margin is None else float(np.max(margin)),
                        float(getattr(p, "meas_noise_m", math.nan))]
                row += [float(p.class_errors.get(c, math.nan)) for c in CLASS_NAMES]
                for j in self.pred_steps:
                    row += list(frames.nwu_to_ned(np.asarray(p.pos_m[j], dtype=float)))
            else:
                row += [-1, -1] + [math.nan] * (7 + len(CLASS_NAMES) + 3 * len(self.pred_steps))
        self._csv.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
        self._file.flush()
        self.rows += 1

    def close(self, transitions: Sequence[Transition] = (), **extra: Any) -> None:
        if self._file.closed:
            return
        self._file.close()
        self._meta["rows"] = self.rows
        self._meta["transitions"] = [
            {"monotonic_s": t.monotonic_s, "time_boot_ms": t.time_boot_ms,
             "from": t.source.name, "to": t.target.name, "reason": t.reason}
            for t in transitions]
        self._meta.update(extra)
        sidecar = self.path.with_suffix(self.path.suffix + ".json")
        sidecar.write_text(json.dumps(self._meta, indent=2, default=str), encoding="utf-8")
        logger.info("flight log closed: %s (%d rows)", self.path, self.rows)


def load(path: str | Path) -> np.ndarray:
    """The log as a numpy structured array (one field per column)."""
    return np.genfromtxt(path, delimiter=",", names=True)
