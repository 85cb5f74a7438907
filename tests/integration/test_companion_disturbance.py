"""A hold in a steady wind on a vehicle whose thrust axis sits off level, end to end."""

import math
import re
from pathlib import Path

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig
from tests.integration.hold_flights import PRESET, fly_hold, late_hold_rms_m, late_ringing_rad

WIND_NED_M_S = (3.0, -2.0, 0.0)
TRIM_RAD = (0.03, -0.02)  # roll, pitch of the thrust axis against the reported attitude


def _windy_px4(tmp_path: Path) -> tuple[Path, np.ndarray]:
    """px4_sih in the wind above, with the trim; returns the file and the acceleration the
    two give a level hover (NED north, east)."""
    text = PRESET.read_text(encoding="utf-8")
    text = re.sub(r"\[sensors\]", f"wind_ned_m_s = {list(WIND_NED_M_S)}\n"
                  f"thrust_trim_rad = {list(TRIM_RAD)}\n\n[sensors]", text)
    out = tmp_path / "windy_px4.toml"
    out.write_text(text, encoding="utf-8")
    drag = re.search(r"drag_per_s = \[([0-9.]+), ([0-9.]+)", text)
    g = 9.81
    acc = np.array([float(drag.group(1)) * WIND_NED_M_S[0] - g * math.sin(TRIM_RAD[1]),
                    float(drag.group(2)) * WIND_NED_M_S[1] + g * math.sin(TRIM_RAD[0])])
    return out, acc


def test_a_hold_in_the_wind_has_no_offset_and_the_log_shows_the_disturbance(
        tmp_path, shared_planner):
    """The second half of a 12 s hold against the same flight without the estimate: the
    true horizontal hold error, the logged disturbance and the commanded tilt's ringing."""
    vehicle, acc = _windy_px4(tmp_path)
    hold, ring, dist = {}, {}, {}
    for name, enabled in (("off", False), ("on", True)):
        cfg = cfgmod.replace(CompanionConfig(), disturbance={"enabled": enabled})
        log, truth = fly_hold(tmp_path / name, cfg, vehicle, shared_planner)
        ring[name] = late_ringing_rad(log)
        last = log["time_s"] > log["time_s"][-1] - 3.0  # the steady estimate, not one sample
        dist[name] = np.array([log["dist_n_m_s2"][last].mean(), log["dist_e_m_s2"][last].mean()])
        # against the hold point asked for, not the integrator's shifted reference
        hold[name] = late_hold_rms_m(truth, (0.0, 0.0))
    assert hold["off"] > 0.08, hold  # windy enough to matter (the integrator alone lags)
    assert hold["on"] < min(0.04, 0.4 * hold["off"]), hold
    np.testing.assert_allclose(dist["on"], acc, atol=0.05)
    assert not dist["off"].any()
    assert ring["on"] < 0.02, ring
