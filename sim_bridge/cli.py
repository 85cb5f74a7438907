"""Command line: ``sim-bridge`` / ``python -m sim_bridge``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import signal
import sys
from pathlib import Path

from sim_bridge.link import FaultConfig, parse_hostport
from sim_bridge.scenario import load_scenario
from sim_bridge.server import ServerConfig, SimServer
from sim_bridge.signing import load_secret
from sim_bridge.vehicle import VehicleParams, preset_names

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-bridge",
        description="Crazyflie-like quadrotor simulator that speaks MAVLink like PX4.")
    p.add_argument("--scenario", default="projectile",
                   help="hover|static|projectile|pedestrian|bounce|multiple or a TOML file")
    p.add_argument("--lockstep", action="store_true",
                   help="advance one control period per SET_ATTITUDE_TARGET")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency-ms", type=float, default=0.0, help="link delay, both directions")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="extra uniform random delay 0..X ms, both directions")
    p.add_argument("--loss", type=float, default=0.0, help="packet loss probability, both ways")
    for direction, what in (("in", "to the simulator (setpoints, commands)"),
                            ("out", "from the simulator (telemetry, tracks)")):
        p.add_argument(f"--loss-{direction}", type=float, default=None,
                       help=f"packet loss probability {what}; overrides --loss")
        p.add_argument(f"--latency-ms-{direction}", type=float, default=None,
                       help=f"link delay {what}; overrides --latency-ms")
        p.add_argument(f"--jitter-ms-{direction}", type=float, default=None,
                       help=f"extra uniform delay 0..X ms {what}; overrides --jitter-ms")
    p.add_argument("--duration", type=float, default=None,
                   help="sim seconds after OFFBOARD engagement (default: scenario's)")
    p.add_argument("--summary-json", type=Path, default=None)
    p.add_argument("--bind", default="14580", help="PORT or HOST:PORT to listen on")
    p.add_argument("--target", default="127.0.0.1:14540", help="HOST:PORT to send to")
    p.add_argument("--tracks-target", default=None,
                   help="HOST:PORT for obstacle tracks (default: on the autopilot link)")
    p.add_argument("--vehicle", default=None,
                   help=f"vehicle preset ({', '.join(preset_names())}) or a TOML file")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing: a passphrase file (or 64 hex digits); every frame "
                        "out is signed and unsigned frames in are refused")
    p.add_argument("--telemetry-cut-s", type=float, default=None,
                   help="stop telemetry this many sim seconds after OFFBOARD")
    p.add_argument("--lockstep-timeout-s", type=float, default=5.0)
    p.add_argument("--telemetry-rate-hz", type=float, default=50.0,
                   help="vehicle telemetry rate in real-time mode (where the vehicle "
                        "sets none)")
    p.add_argument("--max-wall-s", type=float, default=300.0,
                   help="give up (and write the summary) after this much wall time; 0: never")
    p.add_argument("--mocap-rate-hz", type=float, default=None,
                   help="obstacle track rate (default: the scenario's, 100 Hz)")
    p.add_argument("--mocap-noise-m", type=float, default=None,
                   help="obstacle track noise, 1 sigma (default: the scenario's)")
    p.add_argument("--log", type=Path, default=None, help="true states as .csv or .npz")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


def fault_configs(args: argparse.Namespace) -> tuple[FaultConfig, FaultConfig]:
    """(outbound, inbound) link faults: the symmetric flags, overridden per direction."""
    out = []
    for direction in ("out", "in"):
        def pick(name: str, d: str = direction) -> float:
            own = getattr(args, f"{name}_{d}")
            return getattr(args, name) if own is None else own
        out.append(FaultConfig(loss=pick("loss"), latency_ms=pick("latency_ms"),
                               jitter_ms=pick("jitter_ms")))
    return out[0], out[1]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        scenario = load_scenario(args.scenario)
        overrides = {}
        if args.mocap_rate_hz is not None:
            overrides["mocap_rate_hz"] = args.mocap_rate_hz
        if args.mocap_noise_m is not None:
            if not (math.isfinite(args.mocap_noise_m) and args.mocap_noise_m >= 0):
                raise ValueError(f"mocap_noise_m must be >= 0, got {args.mocap_noise_m}")
            overrides["mocap_noise_m"] = args.mocap_noise_m
        if overrides:
            scenario = dataclasses.replace(scenario, **overrides)
        params = VehicleParams.load(args.vehicle)
        out_faults, in_faults = fault_configs(args)
        config = ServerConfig(
            bind=parse_hostport(args.bind, default_host="0.0.0.0"),
            target=parse_hostport(args.target),
            tracks_target=parse_hostport(args.tracks_target) if args.tracks_target else None,
            lockstep=args.lockstep, seed=args.seed, duration_s=args.duration,
            telemetry_rate_hz=args.telemetry_rate_hz,
            lockstep_timeout_s=args.lockstep_timeout_s, telemetry_cut_s=args.telemetry_cut_s,
            max_wall_s=args.max_wall_s, out_faults=out_faults, in_faults=in_faults,
            signing_secret=load_secret(args.signing_key) if args.signing_key else None)
    except (ValueError, OSError) as exc:
        print(f"sim-bridge: error: {exc}", file=sys.stderr)
        return 2
    try:
        server = SimServer(scenario, params, config)
    except OSError as exc:
        print(f"sim-bridge: error: cannot bind {args.bind}: {exc}", file=sys.stderr)
        return 2

    def _stop(signum, _frame) -> None:
        logger.warning("signal %d: stopping", signum)
        server.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(f"sim-bridge: listening on UDP port {server.port}, sending to "
          f"{config.target[0]}:{config.target[1]}", file=sys.stderr, flush=True)
    try:
        summary = server.run()
    finally:
        server.close()
    if args.log is not None:
        server.core.log.write(args.log, [o.id for o in scenario.obstacles])
    text = json.dumps(summary)
    if args.summary_json is not None:
        args.summary_json.write_text(text + "\n")
    print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
