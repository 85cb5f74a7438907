"""Companion benchmark: loop overhead and lockstep wall time per scenario.

`python -m companion.bench --json` flies every scenario on the built-in
simulator in lockstep (one planner built for all) and prints one JSON object:
per scenario the loop overhead (telemetry received to command sent, minus the
solve time) median / p99 / max in ms, the solve time, sim and wall time,
minimum distances and collisions, and the load average before and after. The
anchor is the solve time of the same run: overhead is what the loop adds on top
of it. In lockstep the cycle also ingests the step's obstacle samples and waits
for an identification refit when one is due; ``--realtime`` flies on the wall
clock, where samples are ingested by a worker thread as they arrive and refits
run in a worker process, as ``companion run`` flies.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.config import CompanionConfig
from companion.controller import planner_config
from companion.demo import SCENARIOS, fly, load_scenario

logger = logging.getLogger(__name__)


TARGET_OVERHEAD_P99_MS = 1.0


def run(scenarios: tuple[str, ...], repeats: int = 1, seed: int = 1,
        realtime: bool = False) -> dict[str, object]:
    from planner import Planner

    cfg = CompanionConfig()
    t0 = time.monotonic()
    planner = Planner(planner_config(cfg))
    planner.wait_ready()  # the loop's overhead with nothing loading beside it
    build_s = time.monotonic() - t0
    results: dict[str, object] = {}
    all_overhead: list[float] = []
    with tempfile.TemporaryDirectory(prefix="companion-bench-") as tmp:
        for name in scenarios:
            runs = []
            for r in range(repeats):
                out = Path(tmp) / f"{name}-{r}"
                s = fly(load_scenario(name), cfg, out_dir=out, seed=seed + r, planner=planner,
                        realtime=realtime)
                runs.append(s)
            ov = [v for s in runs for v in _overheads(Path(str(s["log"])).parent)]
            all_overhead += ov
            results[name] = {
                "wall_time_s": [s["wall_time_s"] for s in runs],
                "sim_time_s": runs[0]["sim_time_s"],
                "loop_overhead_ms": runs[0]["loop_overhead_ms"],
                "solve_ms": runs[0]["solve_ms"],
                "collisions": sum(int(s["collisions"]) for s in runs),
                "min_distance_m": {str(o["id"]): min(
                    float(x["min_distance_m"]) for s in runs for x in s["obstacles"]
                    if x["id"] == o["id"]) for o in runs[0]["obstacles"]},
                "r_obs_m": {str(o["id"]): o["r_obs_m"] for o in runs[0]["obstacles"]},
            }
    return {"planner_build_s": round(build_s, 2), "clock": "wall" if realtime else "lockstep",
            "scenarios": results, "loop_overhead_ms_all": _pct(all_overhead),
            "target_overhead_p99_ms": TARGET_OVERHEAD_P99_MS}


def _overheads(_out_dir: Path) -> list[float]:
    path = _out_dir / "overhead_ms.json"
    return json.loads(path.read_text()) if path.is_file() else []


def _pct(v: list[float]) -> dict[str, float | None]:
    if not v:
        return {"median": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(v)
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3), "n": len(v)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object (default)")
    p.add_argument("--scenario", action="append", choices=SCENARIOS,
                   help="only these scenarios (repeatable)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--realtime", action="store_true",
                   help="fly on the wall clock (as companion run does), not in lockstep")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    load_before = os.getloadavg()
    out = run(tuple(args.scenario or SCENARIOS), repeats=max(1, args.repeats),
              realtime=args.realtime)
    out["loadavg_1_5_15"] = {"before": [round(x, 2) for x in load_before],
                             "after": [round(x, 2) for x in os.getloadavg()]}
    sys.stdout.write(json.dumps(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
