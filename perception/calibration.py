"""Calibration of the uncertainty margin: ``python -m perception.calibration --json``.

Seeded synthetic tracks (``perception.synthetic``; the bench's set plus balls first seen
in flight and walkers first seen mid-walk) through the tracker. At every sample the
prediction is compared with the truth at each horizon step: the realised error |e_j|
against the predicted sigma_j (``perception.margins.sigma_max_m``). The ratio |e_j| /
sigma_j is the k that a margin k * sigma_j would need to cover that error. Prints, per
class of the prediction (only predictions of the right class; the fraction of the rest
is reported) and per band of look-ahead, the 95 % and 99 % quantiles of that ratio, the
95 % and 99 % quantiles of the error, the median sigma and the median margin with the configured k
and cap, for all samples and for settled ones (``window_m`` samples after the release or
the first detection).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys

import numpy as np

from perception import synthetic as syn
from perception.config import TrackerConfig
from perception.margins import sigma_max_m
from perception.records import Measurement
from perception.tracker import Tracker

logger = logging.getLogger(__name__)

BANDS_S = ((0.1, 0.3), (0.3, 0.6), (0.6, 0.9), (0.9, 1.2), (0.3, 1.2))


def calibration_tracks(seed: int, noise_m: float | None = None) -> list[syn.SyntheticTrack]:
    """The bench's set plus in-flight-first balls (each phase) and a mid-walk walker
    (``noise_m``: every track's measurement noise; None: the generators' defaults)."""
    kw = {} if noise_m is None else {"noise_m": noise_m}
    out = syn.all_tracks(seed, noise_m)[:4]
    for i, phase in enumerate(syn.INFLIGHT_PHASES):
        out.append(syn.inflight_ball(seed + 5 + i, phase=phase,
                                     v0=syn.THROWS_V0[(seed + i) % 2], **kw))
    out.append(syn.pedestrian_midwalk(seed + 11, **kw))
    return out


def collect(tr: syn.SyntheticTrack, cfg: TrackerConfig, rows: dict) -> None:
    """Append (step, error, sigma, settled, right class) per prediction of one track."""
    trk = Tracker(cfg)
    steps = np.arange(cfg.horizon_steps + 1)
    since = 0
    for t, p, label in zip(tr.t_s, tr.pos_m, tr.labels, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        if tr.release_s is None or t >= tr.release_s:
            since += 1
        preds = trk.predict(float(t))
        if not preds:
            continue
        pr = preds[0]
        t_j = float(t) + steps * cfg.ts_s
        ok = t_j <= tr.t_end_s
        err = np.linalg.norm(pr.pos_m - tr.truth_at(t_j), axis=1)
        sig = sigma_max_m(pr.pos_cov_m2)
        r = rows.setdefault(pr.motion_class.value, [])
        right = pr.motion_class is label
        r.append((steps[ok], err[ok], sig[ok], pr.uncertainty_margin_m[ok],
                  since > cfg.window_m, right))


def summarise(rows: list, cfg: TrackerConfig, settled_only: bool) -> dict:
    sel = [r for r in rows if r[4] or not settled_only]
    right = [r for r in sel if r[5]]
    out: dict = {"predictions": len(sel),
                 "wrong_class_fraction": round(1.0 - len(right) / len(sel), 4) if sel else None}
    if not right:
        return out
    step = np.concatenate([r[0] for r in right])
    err = np.concatenate([r[1] for r in right])
    sig = np.concatenate([r[2] for r in right])
    mar = np.concatenate([r[3] for r in right])
    for lo, hi in BANDS_S:
        m = (step * cfg.ts_s >= lo - 1e-9) & (step * cfg.ts_s <= hi + 1e-9)
        if not m.any():
            continue
        ratio = err[m] / np.maximum(sig[m], 1e-12)
        out[f"{lo:g}-{hi:g}s"] = {
            "n": int(m.sum()),
            "k95": round(float(np.quantile(ratio, 0.95)), 3),
            "k99": round(float(np.quantile(ratio, 0.99)), 3),
            "err95_m": round(float(np.quantile(err[m], 0.95)), 4),
            "err99_m": round(float(np.quantile(err[m], 0.99)), 4),
            "sigma_median_m": round(float(np.median(sig[m])), 4),
            "margin_median_m": round(float(np.median(mar[m])), 4),
            "covered_by_margin": round(float(np.mean(err[m] <= mar[m])), 4),
        }
    return out


def run(seeds: int = 40, seed: int = 0, cfg: TrackerConfig | None = None,
        noise_m: float | None = None) -> dict:
    cfg = cfg or TrackerConfig()
    rows: dict = {}
    for s in range(seeds):
        for tr in calibration_tracks(seed + 100 * s, noise_m):
            collect(tr, cfg, rows)
    return {
        "seeds": seeds, "seed": seed, "noise_m": noise_m,
        "k_sigma_by_class": dict(cfg.cov_inflation_k_sigma_by_class),
        "cov_margin_max_m": cfg.cov_margin_max_m,
        "all": {c: summarise(r, cfg, False) for c, r in sorted(rows.items())},
        "settled": {c: summarise(r, cfg, True) for c, r in sorted(rows.items())},
    }


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    ap = argparse.ArgumentParser(prog="python -m perception.calibration", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", help="tracker TOML (default: built-in defaults)")
    ap.add_argument("--noise-m", type=float, default=None,
                    help="every track's measurement noise, m (default: the synthetic "
                         "generators' own, 5 mm to 1 cm): calibrate at your tracker's")
    args = ap.parse_args(argv)
    if args.noise_m is not None and not (math.isfinite(args.noise_m) and args.noise_m > 0):
        ap.error(f"--noise-m must be a finite number > 0, got {args.noise_m}")
    cfg = TrackerConfig.from_toml(args.config) if args.config else TrackerConfig()
    sys.stdout.write(json.dumps(run(args.seeds, args.seed, cfg, args.noise_m),
                                indent=None if args.json else 2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
