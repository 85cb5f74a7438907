"""The margin calibration tool: its tracks at a chosen tracking noise, and its bands."""

import numpy as np
import pytest

from perception import calibration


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
