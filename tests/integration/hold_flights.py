"""A 12 s hold flown in lockstep with the simulator's own truth log, and what is read off it."""

from pathlib import Path

import numpy as np

from companion import flightlog
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.metrics import ringing_std_rad
from companion.safety import FlightState

ROOT = Path(__file__).resolve().parents[2]
HOVER_LONG = ROOT / "tests" / "data" / "hover_long.toml"
PRESET = ROOT / "sim_bridge" / "presets" / "px4_sih.toml"
LATE_S = 6.0  # the second half of the hold: what is judged


def fly_hold(out: Path, cfg: CompanionConfig, vehicle: Path, planner) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """(flight log rows in OFFBOARD, the simulator's truth log) of hover_long, seed 1."""
    out.mkdir()
    s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=out, planner=planner, seed=1,
            sim_args=("--vehicle", str(vehicle), "--log", str(out / "truth.csv")))
    log = flightlog.load(s["log"])
    truth = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
    return log[log["safety_state"] == int(FlightState.OFFBOARD)], truth


def late_ringing_rad(log: np.ndarray) -> float:
    """The larger of the commanded roll's and pitch's ringing (std above 0.3 Hz), late."""
    late = log["time_s"] > log["time_s"][-1] - LATE_S
    return max(ringing_std_rad(log["time_s"][late], log[f"cmd_{a}_rad"][late]).std_rad
               for a in ("roll", "pitch"))


def late_hold_rms_m(truth: np.ndarray, ref_ne_m: tuple[float, float]) -> float:
    """True horizontal RMS distance from ``ref_ne_m`` (north, east), late in the hold."""
    tail = truth["t_s"] > truth["t_s"][-1] - LATE_S
    err = np.hypot(truth["x_ned_m"][tail] - ref_ne_m[0], truth["y_ned_m"][tail] - ref_ne_m[1])
    return float(np.sqrt(np.mean(err * err)))
