"""`companion identify LOG`: fit the planner's model to a flight log and write a config.

Reads the companion's own CSV (companion/flightlog.py) or a PX4 ULog (pyulog), keeps the
longest OFFBOARD stretch, converts it to the planner's frame (NWU; world-frame tilt, so roll and
pitch are yaw-compensated) and runs planner.identify. A ULog's setpoint is logged inside PX4, so
the delay fitted from it excludes the MAVLink link; the CSV's includes it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.attitude import world_tilt_from_attitude
from companion.config import THRUST_CURVES, ThrustConfig
from companion.safety import FlightState
from mavlink_io import frames
from planner.config import PlannerConfig
from planner.identify import MAX_GAP_S, ModelIdentification, identify_model
from planner.model import ModelParams

logger = logging.getLogger(__name__)

CSV_COLUMNS = ("time_s", "safety_state", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s", "roll_rad",
               "pitch_rad", "yaw_rad", "cmd_roll_rad", "cmd_pitch_rad", "cmd_yaw_rad",
               "cmd_throttle", "hover_throttle")
ULOG_TOPICS = ("vehicle_attitude", "vehicle_attitude_setpoint", "vehicle_local_position",
               "vehicle_status")
NAV_STATE_OFFBOARD = 14  # PX4 vehicle_status.nav_state


class IdentifyError(ValueError):
    """A log that cannot be identified from (missing file, columns, OFFBOARD part)."""


@dataclass(frozen=True)
class LogSeries:
    """One contiguous OFFBOARD stretch in the planner's frame; cmd[k] holds from t_s[k]."""

    t_s: np.ndarray
    cmd_phi_rad: np.ndarray
    cmd_theta_rad: np.ndarray
    phi_rad: np.ndarray
    theta_rad: np.ndarray
    vel_nwu_m_s: np.ndarray
    throttle: np.ndarray
    hover_throttle: float | None  # the companion's own estimate, when the log has one
    source: str


def _world_tilt(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """PX4 Euler angles (NED/FRD) -> planner world-frame (phi, theta), shape (n, 2)."""
    return np.array([world_tilt_from_attitude(*frames.px4_euler_to_planner(r, p, y))
                     for r, p, y in zip(roll, pitch, yaw, strict=True)]).reshape(-1, 2)


def _longest_stretch(t: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Indices of the longest run of mask rows without a gap above MAX_GAP_S."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return idx
    breaks = np.flatnonzero((np.diff(idx) > 1) | (np.diff(t[idx]) > MAX_GAP_S)) + 1
    runs = np.split(idx, breaks)
    return max(runs, key=lambda r: t[r[-1]] - t[r[0]])


def load_csv(path: Path) -> LogSeries:
    try:
        data = np.genfromtxt(path, delimiter=",", names=True)
    except (ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise IdentifyError(f"{path}: not a flight-log CSV ({first})") from None
    names = data.dtype.names or ()
    missing = [c for c in CSV_COLUMNS if c not in names]
    if missing:
        raise IdentifyError(f"{path}: missing columns {', '.join(missing)}")
    data = np.atleast_1d(data)
    t = data["time_s"]
    rows = _longest_stretch(t, data["safety_state"] == int(FlightState.OFFBOARD))
    if rows.size < 2:
        raise IdentifyError(f"{path}: no OFFBOARD part (safety_state {int(FlightState.OFFBOARD)})")
    d = data[rows]
    meas = _world_tilt(d["roll_rad"], d["pitch_rad"], d["yaw_rad"])
    cmd = _world_tilt(d["cmd_roll_rad"], d["cmd_pitch_rad"], d["cmd_yaw_rad"])
    vel = frames.ned_to_nwu(np.column_stack([d["vel_n_m_s"], d["vel_e_m_s"], d["vel_d_m_s"]]))
    hover = d["hover_throttle"][np.isfinite(d["hover_throttle"])]
    return LogSeries(d["time_s"], cmd[:, 0], cmd[:, 1], meas[:, 0], meas[:, 1], vel,
                     d["cmd_throttle"], float(np.median(hover)) if hover.size else None,
                     "companion CSV")


def _topic(ulog: Any, name: str) -> dict[str, np.ndarray]:
    for d in ulog.data_list:
        if d.name == name and getattr(d, "multi_id", 0) == 0:
            return d.data
    raise IdentifyError(f"ULog has no topic {name}")


def _field(topic: dict[str, np.ndarray], name: str, field: str) -> np.ndarray:
    if field not in topic:
        raise IdentifyError(f"ULog topic {name} has no field {field}")
    return np.asarray(topic[field], dtype=float)


def _tilt_from_quats(q: np.ndarray) -> np.ndarray:
    """PX4 quaternions (n, 4) w-x-y-z FRD -> NED to planner world-frame (phi, theta)."""
    eul = np.array([frames.euler_zyx_from_quat(qi) for qi in q]).reshape(-1, 3)
    return _world_tilt(eul[:, 0], eul[:, 1], eul[:, 2])


def series_from_ulog(ulog: Any) -> LogSeries:
    """A parsed ULog (pyulog's interface: data_list[i].name / .data[field]) to a series.

    The time base is vehicle_attitude_setpoint's (each setpoint holds until the next);
    attitude, velocity and throttle (-thrust_body[2]) are interpolated onto it, and
    vehicle_status.nav_state == 14 selects OFFBOARD.
    """
    att = _topic(ulog, "vehicle_attitude")
    sp = _topic(ulog, "vehicle_attitude_setpoint")
    lpos = _topic(ulog, "vehicle_local_position")
    status = _topic(ulog, "vehicle_status")
    ts = _field(sp, "vehicle_attitude_setpoint", "timestamp") * 1e-6
    q_d = np.column_stack([_field(sp, "vehicle_attitude_setpoint", f"q_d[{i}]")
                           for i in range(4)])
    throttle = -_field(sp, "vehicle_attitude_setpoint", "thrust_body[2]")
    ta = _field(att, "vehicle_attitude", "timestamp") * 1e-6
    q = np.column_stack([_field(att, "vehicle_attitude", f"q[{i}]") for i in range(4)])
    tl = _field(lpos, "vehicle_local_position", "timestamp") * 1e-6
    vel_ned = np.column_stack([_field(lpos, "vehicle_local_position", f) for f in
                               ("vx", "vy", "vz")])
    t_st = _field(status, "vehicle_status", "timestamp") * 1e-6
    nav = _field(status, "vehicle_status", "nav_state")
    i_st = np.searchsorted(t_st, ts, side="right") - 1
    offboard = (i_st >= 0) & (nav[np.clip(i_st, 0, None)] == NAV_STATE_OFFBOARD)
    inside = (ts >= max(ta[0], tl[0])) & (ts <= min(ta[-1], tl[-1]))
    rows = _longest_stretch(ts, offboard & inside)
    if rows.size < 2:
        raise IdentifyError(f"ULog: no OFFBOARD part (vehicle_status.nav_state "
                            f"{NAV_STATE_OFFBOARD}) with attitude and position")
    t = ts[rows]
    cmd = _tilt_from_quats(q_d[rows])
    # Quaternion components are interpolated and renormalised: fine at >= 50 Hz attitude.
    q_t = np.column_stack([np.interp(t, ta, q[:, i]) for i in range(4)])
    meas = _tilt_from_quats(q_t)
    vel = frames.ned_to_nwu(np.column_stack([np.interp(t, tl, vel_ned[:, i])
                                             for i in range(3)]))
    return LogSeries(t, cmd[:, 0], cmd[:, 1], meas[:, 0], meas[:, 1], vel, throttle[rows],
                     None, "PX4 ULog")


def load_ulog(path: Path) -> LogSeries:
    try:
        from pyulog import ULog
    except ImportError:
        raise IdentifyError("reading a ULog needs pyulog (pip install pyulog)") from None
    try:
        ulog = ULog(str(path), list(ULOG_TOPICS))
    except Exception as exc:  # pyulog raises several types on a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise IdentifyError(f"{path}: not a readable ULog ({first})") from None
    return series_from_ulog(ulog)


def load_log(path: str | Path) -> LogSeries:
    """A companion CSV or a PX4 ULog (.ulg) as one OFFBOARD series; IdentifyError if not."""
    p = Path(path)
    if not p.is_file():
        raise IdentifyError(f"file not found: {p}")
    with p.open("rb") as f:
        head = f.read(7)
    return load_ulog(p) if head.startswith(b"ULog") else load_csv(p)


def identify_log(series: LogSeries, *, prior: PlannerConfig | None = None,
                 prior_hover_throttle: float | None = None) -> ModelIdentification:
    pcfg = prior or PlannerConfig()
    hover = prior_hover_throttle or series.hover_throttle or ThrustConfig().hover_throttle
    return identify_model(series.t_s, series.cmd_phi_rad, series.cmd_theta_rad, series.phi_rad,
                          series.theta_rad, series.vel_nwu_m_s, series.throttle,
                          prior=ModelParams.from_config(pcfg), prior_hover_throttle=hover,
                          exponent=None, gravity_m_s2=pcfg.gravity_m_s2)


def _curve_name(exponent: float) -> str:
    return next(k for k, v in THRUST_CURVES.items() if v == exponent)


def config_values(ident: ModelIdentification) -> dict[str, dict[str, Any]]:
    """The [planner], [thrust] and [delay] tables (hover clipped into ThrustConfig's range)."""
    m = ident.model
    th = ThrustConfig()
    thrust: dict[str, Any] = {"hover_throttle": round(min(max(
        ident.hover_throttle, th.hover_throttle_min), th.hover_throttle_max), 4)}
    if ident.thrust.exponent_identified:
        thrust["curve"] = _curve_name(ident.exponent)
    return {
        "planner": {"tau_phi_s": round(m.tau_phi_s, 4), "tau_theta_s": round(m.tau_theta_s, 4),
                    "k_phi": round(m.k_phi, 4), "k_theta": round(m.k_theta, 4),
                    "drag_1_s": [round(d, 4) for d in m.drag_1_s]},
        "thrust": thrust,
        # the start of the online estimate, which keeps refining it in flight
        "delay": {"initial_latency_ms": round(1e3 * ident.delay_s, 1)},
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def render_toml(ident: ModelIdentification, source: str) -> str:
    flags = ident.identified
    lines = [f"# Identified by `companion identify` from {source}.",
             "# Parts not identified keep the prior: "
             + (", ".join(k for k, ok in flags.items() if not ok) or "none") + "."]
    for section, values in config_values(ident).items():
        lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def report_dict(ident: ModelIdentification, series: LogSeries) -> dict[str, Any]:
    def rec(obj: Any) -> dict[str, Any]:
        return {k: (_finite(v) if isinstance(v, float) else v)
                for k, v in dataclasses.asdict(obj).items()}

    return {"source": series.source, "samples": int(series.t_s.size),
            "duration_s": float(series.t_s[-1] - series.t_s[0]),
            "identified": ident.identified, "config": config_values(ident),
            "roll": rec(ident.roll), "pitch": rec(ident.pitch), "thrust": rec(ident.thrust),
            "drag": [rec(a) for a in ident.drag.axes]}


def report_text(ident: ModelIdentification, series: LogSeries) -> str:
    out = [f"{series.source}: {series.t_s.size} samples, "
           f"{series.t_s[-1] - series.t_s[0]:.1f} s of OFFBOARD"]
    for name, f in (("roll", ident.roll), ("pitch", ident.pitch)):
        status = ("ok" if f.ok else "NOT USED") + (f" ({f.reason})" if f.reason else "")
        out.append(f"  {name:5s}: delay {1e3 * f.delay_s:6.1f} ms  tau {f.tau_s:.3f} s  "
                   f"K {f.gain:.3f}  rms {f.rms_rad:.4f} rad  r2 {f.r2:.3f}  "
                   f"cmd std {f.excitation_rad:.3f} rad  {status}")
    th = ident.thrust
    out.append(f"  thrust: hover {th.hover_throttle:.4f}  curve "
               f"{_curve_name(th.exponent)}{'' if th.exponent_identified else ' (kept)'}  "
               f"rms {th.rms_m_s2:.3f} m/s^2  r2 {th.r2:.3f}  "
               f"{'ok' if th.ok else 'NOT USED (' + th.reason + ')'}")
    for c, a in zip("xyz", ident.drag.axes, strict=True):
        out.append(f"  drag {c}: {a.drag_1_s:.3f} 1/s  rms {a.rms_m_s2:.3f} m/s^2  "
                   f"r2 {a.r2:.3f}  speed std {a.excitation_m_s:.3f} m/s  "
                   f"{'ok' if a.ok else 'NOT USED (' + a.reason + ')'}")
    out.append(f"  delay (both axes): {1e3 * ident.delay_s:.1f} ms")
    return "\n".join(out)


def run(log: str, out: str | None, as_json: bool) -> tuple[int, str]:
    """Exit code and the text to print; IdentifyError for bad input."""
    series = load_log(log)
    ident = identify_log(series)
    text = json.dumps(report_dict(ident, series)) if as_json else report_text(ident, series)
    if not any(ident.identified.values()):
        return 1, text + ("" if as_json else "\n  nothing identified: no config written")
    if out is not None:
        Path(out).write_text(render_toml(ident, Path(log).name), encoding="utf-8")
        if not as_json:
            text += f"\n  wrote {out}"
    return 0, text
