"""The noise-adaptive state observer flown end to end on a noisy PX4-like vehicle."""

import re
from pathlib import Path

from companion import config as cfgmod
from companion.config import CompanionConfig
from tests.integration.hold_flights import PRESET, fly_hold, late_hold_rms_m, late_ringing_rad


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
        log, truth = fly_hold(tmp_path / name, cfg, vehicle, shared_planner)
        ring[name] = late_ringing_rad(log)
        gain_vel[name] = float(log["observer_gain_vel"][-1])
        hold[name] = late_hold_rms_m(truth, (log["ref_n_m"][-1], log["ref_e_m"][-1]))
    assert gain_vel["adaptive"] < 0.6 * CompanionConfig().estimator.velocity_gain, gain_vel
    assert ring["adaptive"] < 0.7 * ring["fixed"], ring
    assert hold["adaptive"] < hold["fixed"] + 0.005, hold
