"""Recorded tracker outputs on fixed sample streams: speed work must not change them.

``tests/data/perception_golden.json`` holds, per stream, the input samples (rounded to
1 um) and what the tracker produced from them: the class after every sample and, every
few samples, the prediction 20 ms after it (positions at a few horizon steps and the
covariance margin). Positions and margins must agree to ``TOL_M``; classes exactly.
Re-record only for an intended change of behaviour:
``python -m tests.unit.test_perception_golden --record``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from perception import Measurement, Tracker
from perception import synthetic as syn

DATA = Path(__file__).resolve().parents[1] / "data" / "perception_golden.json"
TOL_M = 1e-6  # positions and margins: far below the 1 cm measurement noise
PREDICT_EVERY = 4  # samples between recorded predictions
AHEAD_S = 0.02  # a prediction is asked this long after its sample (extrapolation)
STEPS = (0, 5, 10, 20, 40)  # horizon steps recorded
MAX_SAMPLES = 160


def _streams() -> dict[str, syn.SyntheticTrack]:
    return {
        "static": syn.static_object(11, duration_s=1.5),
        "pedestrian": syn.pedestrian(12, duration_s=2.0),
        "thrown_from_rest": syn.thrown_ball(13),
        "inflight_fast": syn.inflight_ball(14, phase="ascending", v0=syn.THROWS_V0[0]),
        "inflight_slow": syn.inflight_ball(15, phase="descending", v0=syn.THROWS_V0[1]),
        "bounce": syn.thrown_ball(16, oid=103, v0=syn.THROWS_V0[1], hold_s=0.5,
                                  bounce_once=True),
        "noisy_pedestrian": syn.pedestrian(17, duration_s=2.0, noise_m=0.03),
        "noisy_static": syn.static_object(18, duration_s=1.5, noise_m=0.03),
    }


def run_stream(oid: int, t_s: list[float], pos_m: list[list[float]]) -> dict:
    """Classes per sample and predictions every ``PREDICT_EVERY`` samples."""
    trk = Tracker()
    classes, preds = [], []
    for i, (t, p) in enumerate(zip(t_s, pos_m, strict=True)):
        trk.update(Measurement(oid, t, np.array(p)))
        classes.append(trk.track(oid).motion_class.value)
        if i % PREDICT_EVERY == PREDICT_EVERY - 1:
            pr = trk.predict(t + AHEAD_S)[0]
            preds.append({"i": i, "class": pr.motion_class.value,
                          "pos_m": np.round(pr.pos_m[list(STEPS)], 9).tolist(),
                          "margin_m": np.round(pr.uncertainty_margin_m[list(STEPS)], 9).tolist()})
    return {"classes": classes, "predictions": preds}


def record() -> dict:
    out = {}
    for name, tr in _streams().items():
        n = min(len(tr.t_s), MAX_SAMPLES)
        t_s = [round(float(t), 6) for t in tr.t_s[:n]]
        pos = np.round(tr.pos_m[:n], 6).tolist()
        out[name] = {"obstacle_id": tr.obstacle_id, "t_s": t_s, "pos_m": pos,
                     **run_stream(tr.obstacle_id, t_s, pos)}
    return out


GOLDEN = json.loads(DATA.read_text()) if DATA.exists() else {}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_outputs_match_the_recording(name):
    g = GOLDEN[name]
    now = run_stream(g["obstacle_id"], g["t_s"], g["pos_m"])
    assert now["classes"] == g["classes"]
    assert len(now["predictions"]) == len(g["predictions"])
    for a, b in zip(now["predictions"], g["predictions"], strict=True):
        assert a["class"] == b["class"], a["i"]
        np.testing.assert_allclose(a["pos_m"], b["pos_m"], rtol=0.0, atol=TOL_M)
        np.testing.assert_allclose(a["margin_m"], b["margin_m"], rtol=0.0, atol=TOL_M)


def test_the_recording_covers_every_class_and_stream():
    assert len(GOLDEN) == len(_streams())
    seen = {c for g in GOLDEN.values() for c in g["classes"]}
    assert seen == {"static", "linear", "projectile"}


if __name__ == "__main__" and "--record" in sys.argv:
    DATA.write_text(json.dumps(record(), separators=(",", ":")) + "\n")
