"""Perception benchmark: ``python -m perception.bench --json``.

Seeded synthetic tracks (``perception.synthetic``: quadratic-drag truth, irregular
30-100 Hz samples, noise, dropouts) through the tracker. Prints one JSON object:

* ``classification[name]``: fraction of samples with the right class after the first M
  samples, samples from release to the first projectile class (ball tracks), flips
  (changes away from a right class) and class changes;
* ``prediction_error_m[name]``: error of the predicted position 0.5 s, 1 s and 2 s ahead
  against the truth, median and max over samples after the first M (ball tracks: from
  release on, while the truth lasts), and the max once M samples have passed since the
  release (or the track start): ``max_settled``;
* ``inflight``: balls first detected in flight at 100 Hz (``synthetic.inflight_ball``, both
  throws, each phase: ascending, apex, descending, right before and right after a bounce):
  samples from the first detection to the first projectile class; walkers first seen
  mid-walk at 100 Hz and at 30 Hz (``synthetic.pedestrian_midwalk``): tracks with any
  projectile sample and such samples;
* ``timing_ms``: update + classify + predict per track and per cycle for 1, 2 and 8
  tracks, median and p99; one cycle = one sample of every track (``tracks_n``) or five
  (``tracks_n_x5``, 100 Hz tracking at a 50 ms cycle), then one ``predict`` of all; each
  ``update`` alone (``ingest_us``) and the ``predict`` per track; the per-axis filter step
  against filterpy's 12-state filter (``filter_step_us``) and a 6x6 matmul as anchors;
  the load average before and after;
* ``tracker``: gated / re-initialised counts.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import sys
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from perception.axiskf import AxisFilters
from perception.classes import cv_transition, drag_transition, white_noise_q
from perception.config import TrackerConfig
from perception.kfmath import ModelCache
from perception.records import Measurement, MotionClass
from perception.synthetic import (
    INFLIGHT_PHASES,
    THROWS_V0,
    SyntheticTrack,
    all_tracks,
    inflight_ball,
    pedestrian_midwalk,
)
from perception.tracker import Tracker

logger = logging.getLogger(__name__)

HORIZONS_S = (0.5, 1.0, 2.0)
TIMED_TRACKS = (1, 2, 8)
# at 100 Hz tracking a 50 ms planner cycle ingests about five samples per track
SAMPLES_PER_CYCLE = 5
TARGET_PER_TRACK_MS = 0.1  # p99 of update + classify + predict per track and cycle


def run_track(tr: SyntheticTrack, cfg: TrackerConfig) -> dict:
    """Classification and prediction metrics of one synthetic track."""
    trk = Tracker(cfg)
    m = cfg.window_m
    classes: list[MotionClass | None] = []
    errs: dict[float, list[float]] = {h: [] for h in HORIZONS_S}
    settled: dict[float, list[float]] = {h: [] for h in HORIZONS_S}
    since = 0  # samples since release (ball tracks) or since the track started
    steps = {h: round(h / cfg.ts_s) for h in HORIZONS_S}
    for t, p in zip(tr.t_s, tr.pos_m, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        track = trk.track(tr.obstacle_id)
        classes.append(track.motion_class if track is not None else None)
        if tr.name == "jump" or len(classes) <= m:
            continue
        if tr.release_s is not None and t < tr.release_s:
            continue
        since += 1
        preds = trk.predict(float(t))
        if not preds:
            continue
        for h in HORIZONS_S:
            if t + h <= tr.t_end_s and steps[h] <= cfg.horizon_steps:
                truth = tr.truth_at(t + h)
                e = float(np.linalg.norm(preds[0].pos_m[steps[h]] - truth))
                errs[h].append(e)
                if since > m:
                    settled[h].append(e)
    right = [c is lab for c, lab in zip(classes, tr.labels, strict=True)]
    scored = right[m:]
    # a flip: the class leaves the right one while the true class stays the same
    flips = sum(1 for i in range(m + 1, len(classes))
                if right[i - 1] and not right[i] and tr.labels[i] is tr.labels[i - 1])
    changes = sum(1 for a, b in itertools.pairwise(classes[m:]) if a is not b)
    out: dict = {
        "samples": len(classes),
        "fraction_correct": round(float(np.mean(scored)), 4) if scored else None,
        "flips": flips,
        "class_changes": changes,
    }
    if tr.release_s is not None:
        after = [i for i, t in enumerate(tr.t_s) if t >= tr.release_s]
        first = next((k + 1 for k, i in enumerate(after)
                      if classes[i] is MotionClass.PROJECTILE), None)
        out["samples_to_projectile"] = first
        flight = [classes[i] for i in after[first - 1:]] if first else []
        out["flips_after_projectile"] = sum(
            1 for a, b in itertools.pairwise(flight)
            if a is MotionClass.PROJECTILE and b is not MotionClass.PROJECTILE)
    pe = {}
    for h in HORIZONS_S:
        e = np.asarray(errs[h])
        es = np.asarray(settled[h])
        pe[f"{h:g}s"] = ({"median": round(float(np.median(e)), 4),
                          "max": round(float(e.max()), 4), "n": int(e.size),
                          "max_settled": round(float(es.max()), 4) if es.size else None}
                         if e.size else None)
    st = trk.stats
    return {"class": out, "pred": pe,
            "tracker": {"gated": st.gated, "reinitialised": st.reinitialised,
                        "motion_onsets": st.motion_onsets}}


def _classes(tr: SyntheticTrack, cfg: TrackerConfig) -> list[MotionClass | None]:
    trk = Tracker(cfg)
    out: list[MotionClass | None] = []
    for t, p in zip(tr.t_s, tr.pos_m, strict=True):
        trk.update(Measurement(tr.obstacle_id, float(t), p))
        track = trk.track(tr.obstacle_id)
        out.append(track.motion_class if track is not None else None)
    return out


def inflight(cfg: TrackerConfig, seeds: int, seed: int) -> dict:
    """Samples to projectile of in-flight-first balls; projectile samples of walkers."""
    out: dict = {}
    for phase in INFLIGHT_PHASES:
        stp: list[int | None] = []
        for s in range(seeds):
            for v0 in THROWS_V0:
                cls = _classes(inflight_ball(seed + 100 * s, phase=phase, v0=v0), cfg)
                stp.append(next((k + 1 for k, c in enumerate(cls)
                                 if c is MotionClass.PROJECTILE), None))
        ok = [v for v in stp if v is not None]
        out[phase] = {"median": float(np.median(ok)) if ok else None,
                      "max": int(max(ok)) if ok else None,
                      "never": int(sum(1 for v in stp if v is None)),
                      "within_4": int(sum(1 for v in ok if v <= 4)), "tracks": len(stp)}
    for rate in (100.0, 30.0):
        n_proj = []
        for s in range(5 * seeds):
            tr = pedestrian_midwalk(seed + 100 * s, rate_hz=rate)
            n_proj.append(sum(1 for c in _classes(tr, cfg) if c is MotionClass.PROJECTILE))
        out[f"pedestrian_midwalk_{rate:g}hz"] = {"tracks": len(n_proj),
                     "tracks_with_projectile": int(sum(1 for v in n_proj if v)),
                     "projectile_samples": int(sum(n_proj))}
    return out


def _q(a: list[float], scale: float = 1.0) -> dict:
    """Median and p99 of ``a`` times ``scale``, rounded."""
    v = np.asarray(a) * scale
    return {"median": round(float(np.median(v)), 4), "p99": round(float(np.percentile(v, 99)), 4)}


def timing(cfg: TrackerConfig, n_tracks: int, seed: int, repeats: int,
           samples_per_cycle: int = 1) -> dict:
    """Time of update + classify + predict per track and per cycle, in ms.

    One cycle = ``samples_per_cycle`` samples of each of ``n_tracks`` tracks, then one
    ``predict`` of all. With one track each synthetic kind is timed on its own; with more
    the kinds are mixed. Each ``update`` (the per-sample ingest) and each ``predict`` of
    the cycle are also timed on their own (``ingest_us``, ``predict_per_track_us``).
    """
    per_cycle: list[float] = []
    ingest_us: list[float] = []
    predict_us: list[float] = []
    per_kind: dict[str, list[float]] = {}
    clock = time.perf_counter
    for r in range(repeats):
        base = all_tracks(seed + 10 * r)
        groups = ([[tr] for tr in base] if n_tracks == 1
                  else [[base[k % len(base)] for k in range(n_tracks)]])
        for tracks in groups:
            n = min(len(tr.t_s) for tr in tracks)
            cycles = [[Measurement(200 + k, float(tr.t_s[i]), tr.pos_m[i])
                       for i in range(j, min(j + samples_per_cycle, n))
                       for k, tr in enumerate(tracks)]
                      for j in range(0, n, samples_per_cycle)]
            trk = Tracker(cfg)
            for c, ms in enumerate(cycles):
                t_cycle = max(m.t_s for m in ms)
                t0 = clock()
                for meas in ms:
                    t1 = clock()
                    trk.update(meas)
                    if c > 0:
                        ingest_us.append((clock() - t1) * 1e6)
                t1 = clock()
                trk.predict(t_cycle)
                t2 = clock()
                if c > 0:  # the first cycle creates the tracks
                    predict_us.append((t2 - t1) * 1e6 / n_tracks)
                    per_cycle.append((t2 - t0) * 1e3)
                    if n_tracks == 1:
                        per_kind.setdefault(tracks[0].name, []).append(per_cycle[-1])
    out = {
        "cycles": len(per_cycle),
        "samples_per_cycle": samples_per_cycle,
        "cycle_ms": _q(per_cycle),
        "per_track_ms": _q(per_cycle, 1.0 / n_tracks),
        "ingest_us": _q(ingest_us),
        "predict_per_track_us": _q(predict_us),
    }
    if per_kind:
        out["per_kind_median_ms"] = {k: round(float(np.median(v)), 4)
                                     for k, v in per_kind.items()}
    return out


def filter_step_us() -> dict:
    """One predict + update of both hypotheses: the per-axis filters against filterpy's
    12-state ``KalmanFilter`` on the same stacked matrices (the anchor of the timings)."""
    cache = ModelCache(TrackerConfig())
    af = AxisFilters()
    af.set([0.0, 0.0, 1.0] * 2, [1.0, 0.0, 2.0] * 2, [1e-4] * 6, [0.0] * 6, [1.0] * 6)
    dt, z = 0.01, (0.01, 0.0, 1.02)
    kf = KalmanFilter(dim_x=12, dim_z=6)
    kf.H = np.zeros((6, 12))
    kf.H[:3, :3] = kf.H[3:, 6:9] = np.eye(3)
    kf.R = np.eye(6) * cache.meas_var_m2
    f = np.eye(12)
    f[:6, :6] = cv_transition(dt)
    b = np.zeros((12, 3))
    f[6:, 6:], b[6:] = drag_transition(dt, cache.drag, cache.cfg.gravity_m_s2)
    q = np.zeros((12, 12))
    q[:6, :6] = white_noise_q(dt, cache.var_cv)
    q[6:, 6:] = white_noise_q(dt, cache.var_bal)
    u, zz = np.array([0.0, 0.0, -cache.cfg.gravity_m_s2]), np.array(z * 2)

    def axis() -> None:
        af.predict(*cache.step_coefs(dt))
        af.update(z, cache.meas_var_m2)

    def stacked() -> None:
        kf.predict(u=u, B=b, F=f, Q=q)
        kf.update(zz)

    out = {}
    for name, fn in (("axis_filters", axis), ("filterpy_12_state", stacked)):
        best = math.inf
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(1000):
                fn()
            best = min(best, (time.perf_counter() - t0) / 1000)
        out[name] = round(best * 1e6, 3)
    return out


def machine_reference_us() -> float:
    """Time of one 6x6 numpy matmul on this machine (context for the timings)."""
    a = np.eye(6)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(2000):
            a @ a
        best = min(best, (time.perf_counter() - t0) / 2000)
    return round(best * 1e6, 3)


def timing_all(cfg: TrackerConfig, seed: int, repeats: int) -> dict:
    """Timings for 1, 2 and 8 tracks, one sample per cycle and ``SAMPLES_PER_CYCLE``."""
    load_before = os.getloadavg()
    out: dict = {f"tracks_{n}": timing(cfg, n, seed, repeats) for n in TIMED_TRACKS}
    out.update({f"tracks_{n}_x{SAMPLES_PER_CYCLE}": timing(cfg, n, seed, repeats,
                                                           SAMPLES_PER_CYCLE)
                for n in TIMED_TRACKS})
    out["target_per_track_ms"] = TARGET_PER_TRACK_MS
    out["filter_step_us"] = filter_step_us()
    out["numpy_matmul_6x6_us"] = machine_reference_us()
    out["loadavg_1_5_15"] = {"before": [round(v, 2) for v in load_before],
                             "after": [round(v, 2) for v in os.getloadavg()]}
    return out


def run(seeds: int = 20, seed: int = 0, timing_repeats: int = 5,
        cfg: TrackerConfig | None = None) -> dict:
    cfg = cfg or TrackerConfig()
    per: dict[str, list[dict]] = {}
    for s in range(seeds):
        for tr in all_tracks(seed + 100 * s):
            per.setdefault(tr.name, []).append(run_track(tr, cfg))
    classification = {}
    prediction = {}
    tracker = {}
    for name, rs in per.items():
        c = [r["class"] for r in rs]
        entry = {
            "fraction_correct_mean": round(float(np.mean([x["fraction_correct"] for x in c])),
                                           4),
            "fraction_correct_min": round(float(np.min([x["fraction_correct"] for x in c])), 4),
            "flips_total": int(sum(x["flips"] for x in c)),
            "tracks_with_flips": int(sum(1 for x in c if x["flips"] > 0)),
            "class_changes_total": int(sum(x["class_changes"] for x in c)),
        }
        if "samples_to_projectile" in c[0]:
            stp = [x["samples_to_projectile"] for x in c]
            ok = [v for v in stp if v is not None]
            entry["samples_to_projectile"] = {
                "median": float(np.median(ok)) if ok else None,
                "max": int(max(ok)) if ok else None,
                "never": int(sum(1 for v in stp if v is None)),
                "within_3": int(sum(1 for v in ok if v <= 3)),
            }
            entry["flips_after_projectile_total"] = int(
                sum(x["flips_after_projectile"] for x in c))
        classification[name] = entry
        if name != "jump":
            pe = {}
            for h in (f"{h:g}s" for h in HORIZONS_S):
                vals = [r["pred"][h] for r in rs if r["pred"][h] is not None]
                if vals:
                    st = [v["max_settled"] for v in vals if v["max_settled"] is not None]
                    pe[h] = {"median": round(float(np.median([v["median"] for v in vals])), 4),
                             "max": round(float(np.max([v["max"] for v in vals])), 4),
                             "max_settled": round(float(np.max(st)), 4) if st else None}
            prediction[name] = pe
        tracker[name] = {k: int(sum(r["tracker"][k] for r in rs))
                         for k in ("gated", "reinitialised", "motion_onsets")}
    return {
        "seeds": seeds,
        "seed": seed,
        "window_m": cfg.window_m,
        "ts_s": cfg.ts_s,
        "horizon_steps": cfg.horizon_steps,
        "classification": classification,
        "prediction_error_m": prediction,
        "inflight": inflight(cfg, seeds, seed),
        "timing_ms": timing_all(cfg, seed, timing_repeats),
        "tracker": tracker,
    }


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    ap = argparse.ArgumentParser(prog="python -m perception.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--seeds", type=int, default=20, help="synthetic sets per track kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timing-repeats", type=int, default=5)
    ap.add_argument("--config", help="tracker TOML (default: built-in defaults)")
    args = ap.parse_args(argv)
    cfg = TrackerConfig.from_toml(args.config) if args.config else TrackerConfig()
    result = run(args.seeds, args.seed, args.timing_repeats, cfg)
    sys.stdout.write(json.dumps(result, indent=None if args.json else 2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
