"""A hold in a steady wind on a vehicle whose thrust axis sits off level, end to end."""

import math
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
        out = tmp_path / name
        out.mkdir()
        s = fly(load_scenario(str(HOVER_LONG)), cfg, out_dir=out, planner=shared_planner,
                seed=1, sim_args=("--vehicle", str(vehicle), "--log", str(out / "truth.csv")))
        log = flightlog.load(s["log"])
        log = log[log["safety_state"] == int(FlightState.OFFBOARD)]
        late = log["time_s"] > log["time_s"][-1] - 6.0
        ring[name] = max(ringing_std_rad(log["time_s"][late], log[f"cmd_{a}_rad"][late]).std_rad
                         for a in ("roll", "pitch"))
        last = log["time_s"] > log["time_s"][-1] - 3.0  # the steady estimate, not one sample
        dist[name] = np.array([log["dist_n_m_s2"][last].mean(), log["dist_e_m_s2"][last].mean()])
        truth = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
        tail = truth["t_s"] > truth["t_s"][-1] - 6.0
        # against the hold point asked for (0, 0), not the integrator's shifted reference
        err = np.hypot(truth["x_ned_m"][tail], truth["y_ned_m"][tail])
        hold[name] = float(np.sqrt(np.mean(err * err)))
    assert hold["off"] > 0.08, hold  # windy enough to matter (the integrator alone lags)
    assert hold["on"] < min(0.04, 0.4 * hold["off"]), hold
    np.testing.assert_allclose(dist["on"], acc, atol=0.05)
    assert not dist["off"].any()
    assert ring["on"] < 0.02, ring
