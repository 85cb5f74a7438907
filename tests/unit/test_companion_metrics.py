"""Flight-log metrics on synthetic signals with known answers."""

import json
import math

import numpy as np
import pytest

from companion.metrics import (
    hold_error_m,
    lag_and_gain,
    log_report,
    ringing_std_rad,
    uniform_grid,
)


def irregular_times(seconds=60.0, seed=0):
    """Row times like the companion's: 32/40/64 ms apart."""
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.choice([0.032, 0.04, 0.064], size=round(seconds / 0.045)))


def multisine(t):
    return (0.05 * np.sin(2 * np.pi * 0.3 * t) + 0.04 * np.sin(2 * np.pi * 0.9 * t + 1.0)
            + 0.08 * np.sin(2 * np.pi * 1.4 * t + 2.0))


def test_ringing_is_the_part_above_the_cut_and_its_period():
    t = irregular_times()
    slow = 0.1 * np.sin(2 * np.pi * 0.05 * t) + 0.01 * t + 0.2  # trend, offset, slow drift
    fast = 0.1 * np.sin(2 * np.pi * 1.5 * t)
    ring = ringing_std_rad(t, slow + fast)
    assert ring.std_rad == pytest.approx(0.1 / math.sqrt(2), rel=0.05)
    assert ring.period_s == pytest.approx(1 / 1.5, rel=0.03)
    assert ringing_std_rad(t, slow).std_rad < 0.01
    # A higher cut removes the ringing too.
    assert ringing_std_rad(t, slow + fast, f_cut_hz=2.0).std_rad < 0.01


def test_hold_error_rms_and_worst():
    t = irregular_times(10.0)
    n = np.full_like(t, 0.3)
    e = np.full_like(t, -0.4)
    rms, worst = hold_error_m(t, n, e, np.zeros_like(t), np.zeros_like(t))
    assert rms == pytest.approx(0.5) and worst == pytest.approx(0.5)
    n[len(t) // 2] = 3.0
    rms2, worst2 = hold_error_m(t, n + 1.0, e, np.ones_like(t), np.zeros_like(t))
    assert worst2 == pytest.approx(math.hypot(3.0, 0.4))
    assert 0.5 < rms2 < 0.6  # one sample barely moves a time-weighted RMS


@pytest.mark.parametrize(("lag_s", "gain"), [(0.237, 0.6), (0.05, 1.0), (0.41, 0.3)])
def test_lag_and_gain_of_a_delayed_scaled_copy(lag_s, gain):
    t = irregular_times()
    cmd = multisine(t)
    meas = gain * multisine(t - lag_s) + 0.02  # an offset does not matter
    lag, g = lag_and_gain(t, cmd, meas)
    assert lag == pytest.approx(lag_s, abs=0.005)
    assert g == pytest.approx(gain, rel=0.03)


def test_band_keeps_out_of_band_content_out_of_the_gain():
    t = irregular_times()
    cmd = multisine(t) + 0.1 * np.sin(2 * np.pi * 4.0 * t)  # ringing the plant ignores
    meas = 0.6 * multisine(t - 0.25)
    broad = lag_and_gain(t, cmd, meas)
    band = lag_and_gain(t, cmd, meas, band_hz=(0.2, 1.5))
    assert band.lag_s == pytest.approx(0.25, abs=0.01)
    assert band.gain == pytest.approx(0.6, rel=0.03)
    assert broad.gain < 0.45


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="t_s"):
        uniform_grid([0.0, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="increasing"):
        uniform_grid([0.0, 1.0, 1.0, 2.0, 3.0], [0.0] * 5)
    with pytest.raises(ValueError, match="shape"):
        ringing_std_rad(np.arange(10.0), np.zeros(9))


def test_log_report_reads_a_flight_csv(tmp_path):
    t = irregular_times(30.0)
    cols = {
        "time_s": t, "safety_state": np.where(t < 2.0, 1, 2),
        "pos_n_m": 0.3 + 0 * t, "pos_e_m": 0 * t, "ref_n_m": 0 * t, "ref_e_m": 0 * t,
        "cmd_roll_rad": multisine(t), "roll_rad": 0.6 * multisine(t - 0.25),
        "cmd_pitch_rad": multisine(t + 3.0), "pitch_rad": 0.5 * multisine(t + 3.0 - 0.2),
    }
    path = tmp_path / "flight.csv"
    np.savetxt(path, np.column_stack(list(cols.values())), delimiter=",",
               header=",".join(cols), comments="")
    report = log_report(path)
    json.dumps(report)  # plain numbers
    assert report["rows"] == int(np.sum(t >= 2.0))
    assert report["roll"]["lag_s"] == pytest.approx(0.25, abs=0.01)
    assert report["roll"]["gain"] == pytest.approx(0.6, rel=0.03)
    assert report["pitch"]["band_lag_s"] == pytest.approx(0.2, abs=0.01)
    assert report["pitch"]["band_gain"] == pytest.approx(0.5, rel=0.03)
    assert report["roll"]["cmd_ringing_period_s"] == pytest.approx(1 / 1.4, rel=0.05)
    assert report["hold_rms_m"] == pytest.approx(0.3) and report["hold_worst_m"] == 0.3
