"""Closed-loop planner benchmark: `python -m planner.bench --json`.

Run: the UAV holds (0, 0, 1) m (NWU, z up) with that point as reference; obstacle 1 is
a projectile thrown from (3, 0.1, 1.2) m at (-4, 0, 3.41) m/s (passes ~0.1 m from the UAV
at t = 0.75 s), obstacle 2 moves from (0, -3, 1) at (0, 1.5, 0) m/s, further obstacles
cross on other lines; r_obs = 0.4 m, clearance r_obs + r_s with r_s 0 -> 0.2 m over the
horizon; with 0 obstacles the UAV only holds (a cycle whose obstacles are all beyond
the plan's reach: the companion predicts none). Plant: the model of eq. 1 integrated with
RK4 at 5 ms; 60 steps of 50 ms. The run
is repeated (--repeats) so p99 is meaningful; the first solve of every run is included.
Each back-end runs alone (no fallback chain) so its own numbers are measured; the other
back-ends (fatrop, alpaqa_panoc when installed) are anchors measured in the same run.
Every run starts from a reset planner with its obstacles just appeared, so the first
solve of a run is the solve after appearance: it is reported apart ("first") from the
rest ("steady"), and both are in the full distribution.
"iterations" is the mean per solve of the back-end's iteration count (HPIPM iterations
for the real-time iteration, NLP iterations for fatrop and ipopt); "sqp_iterations" of
the first solves counts linearisations of the real-time iteration.
"build" times Planner construction in child processes: cold with an empty cache
directory, then warm (a second process on the same directory), wall and CPU time (the
CPU time is what a loaded machine changes least): "build_s" until the planner can plan
(its first slot variants), "ready_s" until everything has loaded (Planner.wait_ready).
"paced" (the default back-end): the same runs with each solve a period (Ts) after the
last, the rest of it asleep, as the loop flies on the wall clock. After the sleep the
solve's code and data are out of the caches: on the development machine the paced
median is 2.5-3.5x the back-to-back one, which is why the loop's solve times on the wall
clock are higher than this bench's. "paced_prewarmed": the same with Planner.prewarm
PREWARM_LEAD_S before each solve, as the wall-clock loop runs it.
"load" is os.getloadavg() before and after the run.
"targets" checks the default back-end against the issue's targets.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from planner.backends import BACKEND_CLASSES, DEFAULT_BACKEND, available_backends
from planner.config import PlannerConfig
from planner.model import rk4_np
from planner.planner import PREWARM_LEAD_S, Planner
from planner.problem import Problem

logger = logging.getLogger(__name__)

R_OBS_M = 0.4
STEPS = 60
PLANT_DT_S = 0.005
HOLD_M = (0.0, 0.0, 1.0)
# 0: free flight, as with obstacles beyond the plan's reach (the companion predicts none)
OBSTACLE_COUNTS = (0, 1, 2, 4, 8)
PACED_REPEATS = 2  # paced runs per obstacle count (3 s of wall time each)

# (initial position m, initial velocity m/s, ballistic?) in NWU, z up.
OBSTACLES = (
    ((3.0, 0.1, 1.2), (-4.0, 0.0, 3.41), True),
    ((0.0, -3.0, 1.0), (0.0, 1.5, 0.0), False),
    ((-2.5, -0.2, 1.0), (2.0, 0.0, 0.0), False),
    ((0.2, 3.0, 0.9), (0.0, -1.2, 0.0), False),
    ((-3.0, -3.0, 2.6), (1.5, 1.5, 0.0), False),
    ((3.0, 3.0, -0.2), (-1.5, -1.5, 0.0), False),
    ((1.8, -1.2, 1.0), (0.0, 0.0, 0.0), False),
    ((-3.0, -1.5, 0.5), (3.0, 0.0, 5.0), True),
)

TARGETS = {"0": {"median_ms": 0.15}, "1": {"median_ms": 0.5, "p99_ms": 1.5, "max_ms": 2.0},
           "2": {"p99_ms": 3.0, "max_ms": 4.0}, "4": {"p99_ms": 3.0, "max_ms": 4.0},
           "8": {"p99_ms": 3.0, "max_ms": 4.0}}
CLEARANCE_TARGET_M = 1e-4
WARM_BUILD_TARGET_S = 0.3
_BUILD_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from planner import Planner, PlannerConfig
from planner.cache import default_cache
t1 = time.perf_counter()
c1 = time.process_time()
pl = Planner(PlannerConfig())
t2 = time.perf_counter()
pl.wait_ready()
t3 = time.perf_counter()
c = default_cache()
print(json.dumps({"import_s": round(t1 - t0, 3), "build_s": round(t2 - t1, 3),
                  "ready_s": round(t3 - t1, 3),
                  "build_cpu_s": round(time.process_time() - c1, 3),
                  "cache_hits": c.hits, "cache_misses": c.misses}))
"""


def obstacle_positions(t_s: np.ndarray, count: int, gravity_m_s2: float) -> np.ndarray:
    """True obstacle centres [count, len(t_s), 3] at times t_s."""
    t = np.asarray(t_s, dtype=float)[:, None]
    out = np.empty((count, t.shape[0], 3))
    for i, (p0, v0, ballistic) in enumerate(OBSTACLES[:count]):
        pos = np.asarray(p0) + np.asarray(v0) * t
        if ballistic:
            pos[:, 2] -= 0.5 * gravity_m_s2 * t[:, 0] ** 2
        out[i] = pos
    return out


def closed_loop(planner: Planner, count: int, period_s: float = 0.0,
                prewarm: bool = False) -> dict:
    """One 60-step run; per-solve timings and the closed-loop safety numbers. With
    ``period_s`` each solve starts a period after the last one (the loop sleeps the rest,
    as on the wall clock); 0: back to back. ``prewarm``: Planner.prewarm PREWARM_LEAD_S
    before each paced solve, as the wall-clock loop runs it."""
    cfg = planner.cfg
    n, m = cfg.horizon_steps, cfg.max_obstacles
    x = np.array([*HOLD_M, 0.0, 0.0, 0.0, 0.0, 0.0])
    x_ref = x.copy()
    u_prev = np.asarray(cfg.u_ref, dtype=float)
    j = np.arange(n + 1)
    clr_profile = R_OBS_M + cfg.safety_radius_max_m * j / n
    clearance = np.zeros((m, n + 1))
    clearance[:count] = clr_profile
    active = np.zeros(m, dtype=bool)
    active[:count] = True
    obs = np.zeros((m, n + 1, 3))
    planner.reset()
    be = planner.backends[0]
    lin_before = getattr(be, "linearisations", 0)
    solve_ms, iters, viol, rate, statuses = [], [], [], [], []
    min_dist = np.inf
    sub = round(cfg.ts_s / PLANT_DT_S)
    due = time.perf_counter()
    for k in range(STEPS):
        t_k = k * cfg.ts_s
        obs[:count] = obstacle_positions(t_k + j * cfg.ts_s, count, cfg.gravity_m_s2)
        if period_s > 0.0:
            if prewarm:
                time.sleep(max(0.0, due - PREWARM_LEAD_S - time.perf_counter()))
                planner.prewarm()
            time.sleep(max(0.0, due - time.perf_counter()))
            due = time.perf_counter() + period_s
        plan = planner.solve(x, u_prev, x_ref, obs, clearance, active)
        solve_ms.append(plan.solve_ms)
        if k == 0:
            first_sqp = getattr(be, "linearisations", 0) - lin_before
        iters.append(plan.iterations)
        viol.append(plan.max_clearance_violation_m)
        rate.append(plan.max_rate_violation_rad)
        statuses.append(plan.status)
        u = np.array(plan.u0)
        d_rate = np.abs(u[1:] - u_prev[1:]) - np.array([cfg.dphi_max_rad, cfg.dtheta_max_rad])
        rate[-1] = max(rate[-1], float(np.max(d_rate)))
        for s in range(sub):
            x = rk4_np(x, u, PLANT_DT_S, cfg=cfg)
            t_s = t_k + (s + 1) * PLANT_DT_S
            p_obs = obstacle_positions(np.array([t_s]), count, cfg.gravity_m_s2)[:, 0]
            if count:
                min_dist = min(min_dist,
                               float(np.min(np.linalg.norm(p_obs - x[:3], axis=1))))
        u_prev = u
    return {"solve_ms": solve_ms, "iterations": iters, "viol": viol, "rate": rate,
            "statuses": statuses, "min_distance_m": min_dist, "first_sqp": first_sqp}


def _distribution(ms: np.ndarray) -> dict:
    return {"median_ms": round(float(np.median(ms)), 4),
            "p90_ms": round(float(np.percentile(ms, 90)), 4),
            "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "max_ms": round(float(np.max(ms)), 4)}


def _finite_or_none(v: float) -> float | None:
    """v rounded, None when there was nothing to measure (no obstacle: JSON has no inf)."""
    return round(float(v), 4) if np.isfinite(v) else None


def summarise(runs: list[dict], deadline_ms: float) -> dict:
    ms = np.concatenate([r["solve_ms"] for r in runs])
    first = np.array([r["solve_ms"][0] for r in runs])
    steady = np.concatenate([r["solve_ms"][1:] for r in runs])
    statuses = [s for r in runs for s in r["statuses"]]
    return {
        **_distribution(ms),
        "first": {**_distribution(first),
                  "iterations_max": int(max(r["iterations"][0] for r in runs)),
                  "sqp_iterations_max": int(max(r["first_sqp"] for r in runs))},
        "steady": _distribution(steady),
        "iterations": round(float(np.mean(np.concatenate([r["iterations"] for r in runs]))), 3),
        "max_clearance_violation_m": float(max(max(r["viol"]) for r in runs)),
        "max_rate_violation_rad": float(max(0.0, max(max(r["rate"]) for r in runs))),
        "min_distance_m": _finite_or_none(min(r["min_distance_m"] for r in runs)),
        "deadline_misses": int(np.sum(ms > deadline_ms)),
        "solves": int(ms.size),
        "not_ok": int(sum(s != "ok" for s in statuses)),
    }


def build_times() -> dict:
    """Planner construction in a child process: cold (empty cache directory), then warm."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="planner-bench-cache-") as d:
        env = dict(os.environ, PLANNER_CACHE_DIR=d)
        for name in ("cold", "warm"):
            proc = subprocess.run([sys.executable, "-c", _BUILD_CHILD], env=env, check=True,
                                  capture_output=True, text=True, timeout=600)
            out[name] = json.loads(proc.stdout.splitlines()[-1])
    return out


def run(backends: list[str], counts: tuple[int, ...], repeats: int, build: bool = True,
        paced: bool = True) -> dict:
    base = PlannerConfig()
    out: dict = {"default_backend": DEFAULT_BACKEND, "repeats": repeats, "steps": STEPS,
                 "r_obs_m": R_OBS_M, "deadline_ms": base.deadline_ms,
                 "load": {"before": [round(v, 2) for v in os.getloadavg()]}}
    if build:
        out["build"] = build_times()
    out["backends"] = {}
    for name in backends:
        t0 = time.perf_counter()
        cfg = replace(base, fallback_backends=())
        # built directly: optional back-ends (alpaqa_panoc) are not PlannerConfig.backend values
        planner = Planner(cfg, backends=[BACKEND_CLASSES[name](cfg, Problem(cfg))])
        planner.wait_ready()  # the solves are timed with nothing loading beside them
        build_s = time.perf_counter() - t0
        res: dict = {"build_s": round(build_s, 3)}
        for count in counts:
            runs = [closed_loop(planner, count) for _ in range(repeats)]
            res[str(count)] = summarise(runs, base.deadline_ms)
            if paced and name == DEFAULT_BACKEND:
                for key, warm in (("paced", False), ("paced_prewarmed", True)):
                    ms = np.concatenate([closed_loop(planner, count, base.ts_s, warm)["solve_ms"]
                                         for _ in range(PACED_REPEATS)])
                    res[str(count)][key] = _distribution(ms)
        out["backends"][name] = res
    out["load"]["after"] = [round(v, 2) for v in os.getloadavg()]
    default = out["backends"].get(DEFAULT_BACKEND)
    if default:
        out["targets"] = _targets(default)
        if build:
            out["targets"][f"build_warm<={WARM_BUILD_TARGET_S}s"] = (
                out["build"]["warm"]["build_s"] <= WARM_BUILD_TARGET_S)
    return out


def _targets(res: dict) -> dict:
    met = {}
    for count, keys in TARGETS.items():
        if count in res:
            for key, limit in keys.items():
                met[f"{count}:{key}<={limit}"] = res[count][key] <= limit
    for count in (c for c in res if c.isdigit()):
        met[f"{count}:clearance<={CLEARANCE_TARGET_M}"] = (
            res[count]["max_clearance_violation_m"] <= CLEARANCE_TARGET_M)
        met[f"{count}:no_deadline_miss"] = res[count]["deadline_misses"] == 0
        if count != "0":
            met[f"{count}:min_distance>=r_obs"] = res[count]["min_distance_m"] >= R_OBS_M
    return met


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m planner.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON object on one line "
                    "(without: the same object indented)")
    ap.add_argument("--repeats", type=int, default=10, help="closed-loop runs per case")
    ap.add_argument("--quick", action="store_true", help="2 repeats, 1 and 4 obstacles")
    ap.add_argument("--no-build", action="store_true", help="skip the cold/warm build timing")
    ap.add_argument("--no-paced", action="store_true",
                    help="skip the paced runs (a solve each period, asleep between)")
    ap.add_argument("--backends", default=",".join(available_backends()),
                    help="comma-separated back-ends (default: every installed one)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    names = [b for b in args.backends.split(",") if b]
    unknown = [b for b in names if b not in available_backends()]
    if unknown:
        ap.error(f"unknown or unavailable back-end(s): {unknown}")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    counts = (1, 4) if args.quick else OBSTACLE_COUNTS
    repeats = 2 if args.quick else args.repeats
    result = run(names, counts, repeats, build=not args.no_build, paced=not args.no_paced)
    sys.stdout.write(json.dumps(result, indent=None if args.json else 2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
