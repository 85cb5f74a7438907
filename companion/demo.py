"""`companion demo`: the built-in simulator and the companion over loopback UDP.

The simulator runs as its own process (`python -m sim_bridge`), so the two
ends share nothing but the sockets. Radii and the hold point come from the
scenario file.
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig, client_options
from companion.sim_process import SimLauncher, popen_sim

logger = logging.getLogger(__name__)

SCENARIOS = ("hover", "static", "projectile", "pedestrian", "bounce", "multiple")


class DemoError(RuntimeError):
    def __init__(self, reason: str, flag: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.flag = flag


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    hold_ned_m: tuple[float, float, float]
    radii_m: dict[int, float]


def load_scenario(name_or_file: str) -> Scenario:
    """Resolve a scenario name or TOML path; DemoError names what is wrong."""
    p = Path(name_or_file)
    if not p.suffix:
        if name_or_file not in SCENARIOS:
            raise DemoError(f"unknown scenario {name_or_file!r}; known: {', '.join(SCENARIOS)} "
                            "or a TOML file", "SCENARIO")
        folder = importlib.resources.files("sim_bridge") / "scenarios"
        p = Path(str(folder / f"{name_or_file}.toml"))
    if not p.is_file():
        raise DemoError(f"scenario file not found: {p}", "SCENARIO")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
        hold = data["vehicle"]["pos_ned_m"]
        radii = {int(o["id"]): float(o["r_obs_m"]) for o in data.get("obstacles", [])}
        name = str(data.get("name", p.stem))
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DemoError(f"{p}: not a valid scenario ({exc})", "SCENARIO") from None
    return Scenario(name, p, (float(hold[0]), float(hold[1]), float(hold[2])), radii)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def percentiles(values: list[float] | tuple[float, ...]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(np.max(a)), 3)}


def fly(scenario: Scenario, cfg: CompanionConfig, *, out_dir: Path, realtime: bool = False,
        seed: int = 1, sim_args: tuple[str, ...] = (), planner: Any = None,
        wall_limit_s: float = 300.0, sim_grace_s: float = 5.0,
        launch_sim: SimLauncher = popen_sim) -> dict[str, Any]:
    """Fly one scenario end to end; returns the demo summary (the --json shape).
    ``launch_sim`` starts the simulator (companion.sim_process)."""
    from companion.controller import Controller
    from companion.flightlog import FlightLog
    from companion.runner import LinkError, Runner
    from mavlink_io.autopilot import AutopilotClient
    from mavlink_io.signing import SigningKey

    t_wall = time.monotonic()
    radii = {**scenario.radii_m, **cfg.obstacles.radius_by_id}
    cfg = cfgmod.replace(cfg, obstacles={"radius_by_id": radii},
                         mission={"hold_ned_m": scenario.hold_ned_m},
                         link={"connect": "udpin:127.0.0.1:0",
                               "cycle_clock": "wall" if realtime else "vehicle"})
    # built before the simulator starts: its lockstep waits for the first command only
    # lockstep_timeout_s, and a build on a cold planner cache takes longer
    controller = Controller(cfg, planner=planner)
    key_file = cfg.link.signing_key_file
    client = AutopilotClient.connect(
        cfg.link.connect, signing=SigningKey.from_file(key_file) if key_file else None,
        **client_options(cfg))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = Path(cfg.log_path) if cfg.log_path else out_dir / "flight.csv"
    log = FlightLog(log_path, horizon_steps=controller.pcfg.horizon_steps,
                    meta={"scenario": scenario.name, "config": repr(cfg)})
    summary_path = out_dir / "sim_summary.json"
    cmd = ["--scenario", str(scenario.path), "--bind", str(free_udp_port()),
           "--target", f"127.0.0.1:{client.link.local_address[1]}", "--seed", str(seed),
           "--summary-json", str(summary_path), *sim_args]
    if key_file:
        cmd += ["--signing-key", str(key_file)]
    if not realtime:
        cmd.append("--lockstep")
    logger.info("starting simulator: sim_bridge %s", " ".join(cmd))
    sim_log = out_dir / "sim.log"
    sim_log.write_text("", encoding="utf-8")
    proc = launch_sim(cmd, sim_log)
    finished = threading.Event()

    def _watch() -> None:
        try:
            proc.wait(timeout=wall_limit_s)
        except subprocess.TimeoutExpired:
            logger.error("simulator still running after %.0f s: terminating", wall_limit_s)
            proc.terminate()
            proc.wait()
        finished.set()
        client.interrupt()  # the runner's wait for a next step ends now, not when stale

    threading.Thread(target=_watch, name="sim-watch", daemon=True).start()
    runner = Runner(controller, client, log)
    try:
        try:
            result = runner.run(ended=finished.is_set)
        except LinkError as exc:
            proc.terminate()
            proc.wait(timeout=10)
            tail = sim_log.read_text(encoding="utf-8")[-2000:]
            what = "the simulator exited before its first heartbeat" if finished.is_set() \
                else str(exc)
            raise DemoError(f"{what}; simulator exit code {proc.returncode}:\n{tail}") from None
        if not finished.wait(timeout=sim_grace_s):
            logger.warning("companion stopped (%s) before the simulator; stopping it",
                           result.reason)
            proc.send_signal(signal.SIGINT)
            finished.wait(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        log.close(runner.safety.transitions)
        controller.close()
        client.close()
    if not summary_path.is_file():
        tail = sim_log.read_text(encoding="utf-8")[-2000:]
        raise DemoError(f"simulator wrote no summary (exit code {proc.returncode}):\n{tail}")
    sim = json.loads(summary_path.read_text(encoding="utf-8"))
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "collisions": int(sim.get("collisions", 0)),
        "radius_violations": int(sim.get("radius_violations", 0)),
        "obstacles": [
            {"id": o["id"], "r_obs_m": o["r_obs_m"], "min_distance_m": o["min_distance_m"],
             "radius_violations": o.get("radius_violations", 0),
             "collisions": o.get("collisions", 0)} for o in sim.get("obstacles", [])],
        "solve_ms": percentiles(result.solve_ms),
        "loop_overhead_ms": percentiles(result.overhead_ms),
        "sim_time_s": sim.get("duration_s"),
        "wall_time_s": round(time.monotonic() - t_wall, 2),
        "cycles": result.cycles,
        "end": result.reason,
        "lockstep": not realtime,
        "log": str(log_path),
        "cycle_period_ms": percentiles(result.cycle_period_ms),
        "state_rates_hz": result.state_rates_hz,
    }
    summary["hold_requested_after_s"] = result.hold_requested_after_s
    summary["sim"] = sim
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    (out_dir / "overhead_ms.json").write_text(json.dumps(list(result.overhead_ms)),
                                              encoding="utf-8")
    return summary


def _human(summary: dict[str, Any]) -> str:
    lines = [f"scenario {summary['scenario']}: {summary['collisions']} collisions, "
             f"{summary['radius_violations']} radius violations"]
    for o in summary["obstacles"]:
        margin = "ok" if o["min_distance_m"] >= o["r_obs_m"] else "INSIDE r_obs"
        lines.append(f"  obstacle {o['id']}: min distance {o['min_distance_m']:.3f} m, "
                     f"r_obs {o['r_obs_m']:.2f} m ({margin})")
    s = summary["solve_ms"]
    if s["median"] is not None:
        lines.append(f"  solve ms: median {s['median']}, p99 {s['p99']}, max {s['max']}")
    lines.append(f"  sim time {summary['sim_time_s']} s, wall time {summary['wall_time_s']} s; "
                 f"log {summary['log']}")
    return "\n".join(lines)


def run_demo(args: argparse.Namespace, cfg: CompanionConfig) -> int:
    scenario = load_scenario(args.scenario)
    out_dir = Path(args.out) if args.out else Path("runs") / scenario.name
    sim_args: list[str] = []
    if args.vehicle:
        from sim_bridge.vehicle import preset_names
        if args.vehicle not in preset_names() and not Path(args.vehicle).is_file():
            raise DemoError(f"neither a file nor a preset ({', '.join(preset_names())}): "
                            f"{args.vehicle}", "--vehicle")
        sim_args += ["--vehicle", args.vehicle]
    for flag, value, hi in (("--latency-ms", args.latency_ms, 1000.0), ("--loss", args.loss, 0.9)):
        if value is None:
            continue
        try:
            v = float(value)
        except ValueError:
            raise DemoError(f"expected a number, got {value!r}", flag) from None
        if not 0.0 <= v <= hi:
            raise DemoError(f"must be within 0..{hi:g}, got {value!r}", flag)
        sim_args += [flag, str(v)]
    plots = None
    if not args.no_plots and not args.realtime:
        # lockstep: a child warms up for the figures while the vehicle flies (on the wall
        # clock it would take CPU from the flight, so the figures come after it)
        from companion.plot_worker import PlotWorker
        plots = PlotWorker()
    try:
        summary = fly(scenario, cfg, out_dir=out_dir, realtime=args.realtime, seed=args.seed,
                      sim_args=tuple(sim_args))
        if plots is not None:
            summary["plots"] = [str(p) for p in plots.plot(Path(summary["log"]), out_dir)]
        elif not args.no_plots:
            from companion.plots import plot_log
            summary["plots"] = [str(p) for p in plot_log(Path(summary["log"]), out_dir)]
    finally:
        if plots is not None:
            plots.close()
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        sys.stdout.write(_human(summary) + "\n")
    return 0 if summary["collisions"] == 0 else 1
