"""The noise-adaptive state observer flown end to end on a noisy PX4-like vehicle."""

import re
from pathlib import Path

import numpy as np

from companion import config as cfgmod
from companion import flightlog
from companion.config import CompanionConfig
from companion.demo import fly, load_scenario
from companion.metrics import ringing_std_rad
from companion.safety import FlightState

ROOT = Path(__file__).resolve().parents[2]
HOVER_LONG = ROOT / "tests" / "data" / "hover_long.toml"
PRESET = ROOT / "sim_bridge" / "presets" / "px4_sih.toml"


def _noisy_px4(tmp_path: Path) -> Path:
    """px4_sih with three times its position and velocity noise (3 cm, 0.15 m/s)."""
    text = PRESET.read_text(encoding="utf-8")
    text = re.sub(r"pos_noise_m = [0-9.]+", "pos_noise_m = 0.03", text)
    text = re.sub(r"vel_noise_m_s = [0-9.]+", "vel_noise_m_s = 0.15", text)
    out = tmp_path / "noisy_px4.toml"
    out.write_text(text, encoding="utf-8")
    return out


def test_a_noisy_vehicle_rings_less_with_the_adaptive_gains(tmp_path, shared_planner):
    """The second half of a 12 s hold: the commanded tilt's ringing (std above 0.3 Hz) with
    the noise-adaptive gains against the fixed ones, and the true hold error (the
    simulator's own position, not the noisy measurement)."""
    vehicle = _noisy_px4(tmp_path)
    ring, hold, gain_vel = {}, {}, {}  # gain: the observer's last velocity gain
    for name, adaptive in (("fixed", False), ("adaptive", True)):
        cfg = cfgmod.replace(CompanionConfig(), estimator={"adaptive": adaptive})
        out = tmp_path / name
        out.mkdir()
        s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=out, planner=shared_planner,
                seed=1, sim_args=("--vehicle", str(vehicle), "--log", str(out / "truth.csv")))
        log = flightlog.load(s["log"])
        log = log[log["safety_state"] == int(FlightState.OFFBOARD)]
        late = log["time_s"] > log["time_s"][-1] - 6.0
        t = log["time_s"][late]
        ring[name] = max(ringing_std_rad(t, log[f"cmd_{a}_rad"][late]).std_rad
                         for a in ("roll", "pitch"))
        gain_vel[name] = float(log["observer_gain_vel"][-1])
        truth = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
        tail = truth["t_s"] > truth["t_s"][-1] - 6.0
        ref = (log["ref_n_m"][-1], log["ref_e_m"][-1])
        err = np.hypot(truth["x_ned_m"][tail] - ref[0], truth["y_ned_m"][tail] - ref[1])
        hold[name] = float(np.sqrt(np.mean(err * err)))
    assert gain_vel["adaptive"] < 0.6 * CompanionConfig().estimator.velocity_gain, gain_vel
    assert ring["adaptive"] < 0.7 * ring["fixed"], ring
    assert hold["adaptive"] < hold["fixed"] + 0.005, hold
