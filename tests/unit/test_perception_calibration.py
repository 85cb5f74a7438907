"""The margin calibration tool: its tracks at a chosen tracking noise, and its bands."""

import dataclasses

import numpy as np
import pytest

from perception import calibration
from perception.config import TrackerConfig


def _static_scatter_m(noise_m):
    tr = calibration.calibration_tracks(3, noise_m)[0]
    assert tr.name == "static"
    return float(np.std(tr.pos_m - tr.truth_pos_m[0], axis=0).mean())


def test_the_tracks_carry_the_noise_asked_for():
    assert _static_scatter_m(None) == pytest.approx(0.01, rel=0.15)  # the generator's own
    assert _static_scatter_m(0.025) == pytest.approx(0.025, rel=0.15)


def test_a_noisier_tracker_is_reported_per_band():
    out = calibration.run(seeds=1, noise_m=0.02)
    assert out["noise_m"] == 0.02
    proj = out["all"]["projectile"]
    for lo, hi in calibration.BANDS_S:
        band = proj[f"{lo}-{hi}s"]
        assert band["n"] > 0 and 0.0 <= band["covered_by_margin"] <= 1.0


@pytest.mark.parametrize("bad", ["0", "-0.01", "nan"])
def test_a_bad_noise_is_refused(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        calibration.main(["--noise-m", bad])
    assert exc.value.code == 2
    assert "--noise-m" in capsys.readouterr().err


def _projectile_band(cfg, noise_m, band="0.1-0.3s"):
    return calibration.run(seeds=2, cfg=cfg, noise_m=noise_m)["all"]["projectile"][band]


def test_a_noisy_trackers_projectile_margin_covers_its_errors():
    """k was calibrated at noise under the floor: a track showing 2.5 cm scales it up, so
    the margin covers most near-term errors again; unscaled it covers well under 70 %."""
    scaled = TrackerConfig()
    unscaled = dataclasses.replace(scaled, cov_margin_noise_scaled=())
    assert _projectile_band(scaled, 0.025)["covered_by_margin"] >= 0.9
    assert _projectile_band(unscaled, 0.025)["covered_by_margin"] < 0.7


def test_a_clean_trackers_margin_barely_moves():
    scaled = _projectile_band(TrackerConfig(), None)
    unscaled = _projectile_band(
        dataclasses.replace(TrackerConfig(), cov_margin_noise_scaled=()), None)
    assert scaled["margin_median_m"] == pytest.approx(unscaled["margin_median_m"], rel=0.05)
    assert scaled["covered_by_margin"] >= unscaled["covered_by_margin"]


@pytest.mark.parametrize("bad", ["projectile", ["ballistic"], [1]])
def test_a_bad_noise_scaled_class_list_is_refused(bad):
    with pytest.raises(ValueError, match="cov_margin_noise_scaled"):
        TrackerConfig(cov_margin_noise_scaled=bad)
