"""Lockstep throughput: simulated seconds per wall second with a scripted hover client.

``python -m sim_bridge.bench --json`` starts the simulator as its own process
(``python -m sim_bridge --lockstep``) on free loopback ports, flies the scripted
hover controller against it, and repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sim_bridge.scripted import ScriptedClient


def run_once(scenario: str, seed: int, duration_s: float | None) -> dict:
    client = ScriptedClient()
    with tempfile.TemporaryDirectory() as tmp:
        summary_path = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "sim_bridge", "--lockstep", "--bind", "127.0.0.1:0",
               "--target", f"127.0.0.1:{client.port}", "--scenario", scenario,
               "--seed", str(seed), "--summary-json", str(summary_path)]
        if duration_s is not None:
            cmd += ["--duration", str(duration_s)]
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=env)
        try:
            client.fly_lockstep(idle_timeout_s=1.0, max_wall_s=120.0)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            client.close()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        summary = json.loads(summary_path.read_text())
    sim_cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    gaps = [b - a for a, b in zip(client.log.stamps_ms, client.log.stamps_ms[1:], strict=False)]
    return {
        "sim_s": summary["sim_time_s"],
        "wall_s": summary["wall_time_s"],
        "speedup": summary["sim_time_s"] / max(summary["wall_time_s"], 1e-9),
        "sim_process_cpu_s": sim_cpu_s,  # includes interpreter start-up (~0.2 s)
        "steps": len(client.log.stamps_ms),
        "obstacle_samples": client.log.obstacle_samples,
        "stamp_gap_ms_max": max(gaps) if gaps else None,
        "lockstep_timeouts": summary["lockstep_timeouts"],
        "min_distance_m": [o["min_distance_m"] for o in summary["obstacles"]],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.bench", description=__doc__)
    ap.add_argument("--scenario", default="projectile")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    runs = [run_once(args.scenario, args.seed + i, args.duration) for i in range(args.repeats)]
    speed = [r["speedup"] for r in runs]
    result = {
        "benchmark": "sim_bridge lockstep throughput",
        "scenario": args.scenario,
        "repeats": args.repeats,
        "sim_s_per_wall_s_median": round(statistics.median(speed), 2),
        "sim_s_per_wall_s_min": round(min(speed), 2),
        "sim_s_per_wall_s_max": round(max(speed), 2),
        "steps_per_wall_s_median": round(statistics.median(
            r["steps"] / max(r["wall_s"], 1e-9) for r in runs), 1),
        "sim_process_cpu_s_median": round(statistics.median(
            r["sim_process_cpu_s"] for r in runs), 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "target_speedup": 20.0,
        "meets_target": min(speed) >= 20.0,
        "lockstep_timeouts": sum(r["lockstep_timeouts"] for r in runs),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "timestamp_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "runs": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
                 for r in runs],
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            if key != "runs":
                print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
