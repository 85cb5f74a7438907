"""Campaign throughput against separate ``companion demo`` processes, and start-up costs.

``python -m companion.campaign.bench --json [--runs 20] [--spec paper]`` flies the first
RUNS seeds of the spec twice on this machine: as one campaign (a worker per core, each
planner built once, a simulator process per run), and as the anchor, the same runs as
separate ``companion demo SCENARIO --vehicle FILE --config FILE`` processes, as many at a
time as there are cores. It prints one JSON object: runs/s and simulated seconds per wall
second of both, whether both flew the same minimum distances, and where each run's wall
time goes (worker start-up once; per run: setup, simulator start to first state, streaming
before OFFBOARD, the flight, teardown). This is a measurement script, not a test. The
anchor needs a spec without link faults (the demo CLI has symmetric link flags only).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.campaign.draw import draw_run, to_toml
from companion.campaign.execute import run_campaign
from companion.campaign.results import ResultsDir
from companion.campaign.spec import CampaignSpec, load

logger = logging.getLogger(__name__)

PHASES = ("setup_s", "connect_s", "stream_s", "flight_s", "teardown_s")


def _demo_cmd(spec: CampaignSpec, seed: int, folder: Path) -> list[str]:
    draw = draw_run(spec, seed)
    if draw.sim_args:
        raise ValueError("the anchor cannot fly link faults; use a spec without them")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scenario.toml").write_text(to_toml(draw.scenario), encoding="utf-8")
    (folder / "vehicle.toml").write_text(to_toml(draw.vehicle), encoding="utf-8")
    cmd = [sys.executable, "-m", "companion.cli", "demo", str(folder / "scenario.toml"),
           "--vehicle", str(folder / "vehicle.toml"), "--seed", str(seed), "--json",
           "--no-plots", "--out", str(folder / "out")]
    if draw.waypoints_ned_m:
        pts = ", ".join(f"[{', '.join(repr(v) for v in p)}]" for p in draw.waypoints_ned_m)
        (folder / "config.toml").write_text(f"[mission]\nwaypoints_ned_m = [{pts}]\n",
                                            encoding="utf-8")
        cmd += ["--config", str(folder / "config.toml")]
    return cmd


def anchor(spec: CampaignSpec, parallel: int, tmp: Path) -> dict[str, Any]:
    """The runs as separate demo processes, ``parallel`` at a time."""
    cmds = [(s, _demo_cmd(spec, s, tmp / f"demo-{s}")) for s in spec.seeds]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    results: dict[int, dict[str, Any]] = {}
    running: list[tuple[int, subprocess.Popen, float]] = []
    proc_wall: list[float] = []
    t0 = time.monotonic()
    while cmds or running:
        while cmds and len(running) < parallel:
            seed, cmd = cmds.pop(0)
            running.append((seed, subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                                   stderr=subprocess.DEVNULL, env=env),
                            time.monotonic()))
        seed, proc, started = running.pop(0)
        out, _ = proc.communicate()
        proc_wall.append(time.monotonic() - started)
        lines = out.decode().strip().splitlines()
        results[seed] = json.loads(lines[-1]) if lines else {}
    wall = time.monotonic() - t0
    sim = sum(float(r.get("sim_time_s") or 0.0) for r in results.values())
    in_fly = [float(r.get("wall_time_s") or 0.0) for r in results.values()]
    return {"runs": len(results), "wall_s": round(wall, 2),
            "runs_per_s": round(len(results) / wall, 3),
            "sim_s_per_wall_s": round(sim / wall, 2),
            "per_process_s_median": round(float(np.median(proc_wall)), 3),
            "fly_s_median": round(float(np.median(in_fly)), 3),
            "process_startup_s_median": round(float(np.median(proc_wall) - np.median(in_fly)),
                                              3),
            "min_distance_m": {s: [o["min_distance_m"] for o in r.get("obstacles", [])]
                               for s, r in results.items()}}


def campaign(spec: CampaignSpec, text: str, workers: int, tmp: Path) -> dict[str, Any]:
    res = run_campaign(spec, text, tmp / "campaign", workers=workers, replay_worst=0,
                       make_figures=False)
    rows = ResultsDir(tmp / "campaign").rows()
    ex = res.summary["execution"]
    phases = {p: round(float(np.median([r[p] for r in rows if r[p] is not None])), 4)
              for p in PHASES}
    per_run = float(np.median([r["wall_time_s"] for r in rows]))
    phases["other_s"] = round(per_run - sum(phases.values()), 4)
    return {"runs": len(rows), "wall_s": ex["wall_s"], "runs_per_s": ex["runs_per_s"],
            "sim_s_per_wall_s": ex["sim_s_per_wall_s"],
            "worker_init_s": ex["worker_init_s"], "run_wall_s_median": round(per_run, 3),
            "run_phases_s_median": phases,
            "failed": sum(r["failure"] is not None for r in rows),
            "min_distance_m": {r["seed"]: r["obs_min_distance_m"] for r in rows}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.campaign.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object (default)")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--spec", default="paper")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    spec, text = load(args.spec)
    spec = dataclasses.replace(spec, runs=args.runs)
    with tempfile.TemporaryDirectory(prefix="campaign-bench-") as tmp:
        camp = campaign(spec, text, args.workers, Path(tmp))
        anc = anchor(spec, args.workers, Path(tmp))
    same = all(camp["min_distance_m"].get(s) == d for s, d in anc.pop("min_distance_m").items())
    camp.pop("min_distance_m")
    out = {"spec": spec.name, "runs": args.runs, "workers": args.workers,
           "campaign": camp, "anchor_demo_processes": anc, "same_min_distances": same,
           "speedup": round(camp["runs_per_s"] / anc["runs_per_s"], 2),
           "projected_1000_runs_min": round(1000 / camp["runs_per_s"] / 60, 1)}
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
