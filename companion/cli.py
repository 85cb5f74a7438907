"""`companion` command line: run (fly a vehicle), demo (built-in simulator), plot (a log).

Points given on the command line are in PX4's local NED frame in metres:
``--hold 0,0,-1`` is one metre above the origin.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from companion import config as cfgmod
from companion.campaign.cli import add_arguments as add_campaign_arguments
from companion.config import MOTION_CLASSES, CompanionConfig, ConfigError, client_options

logger = logging.getLogger(__name__)

EXIT_USAGE = 2

_EPILOG = """\
examples:
  companion demo                         fly the default scenario (a thrown ball) in lockstep
  companion demo pedestrian --json       another scenario, summary as one JSON object
  companion run --connect udpin:0.0.0.0:14540 --hold 0,0,-1.5 --radius 101=0.6
                                         face PX4 SITL or a vehicle; OFFBOARD after 1.2 s
  companion plot runs/projectile/flight.csv
                                         PNG figures of a flight log

frames: --hold and waypoints are PX4 local NED in metres (down is positive, so
-1 is one metre up). Obstacles are MAVLink systems 100-199 sending
LOCAL_POSITION_NED, on the autopilot link or on --tracks.

exit codes of run: 0 stopped as asked (hold taken), 2 bad usage or config,
3 preempted (left OFFBOARD), 4 OFFBOARD or arming refused, 5 failsafe (stale state,
attitude or heartbeat, geofence), 6 no autopilot, 7 autopilot rebooted,
8 internal error, 9 HOLD and LAND both refused after a stop or failsafe.
"""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _usage_error(flag: str, reason: str) -> NoReturn:
    sys.stderr.write(f"companion: error: {flag}: {reason}\n")
    raise SystemExit(EXIT_USAGE)


def _number(flag: str, text: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(text)
    except ValueError:
        _usage_error(flag, f"expected a number, got {text!r}")
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        _usage_error(flag, f"must be a finite number {bound}, got {text!r}")
    return v


def _positive(flag: str, text: str) -> float:
    return _number(flag, text)


def parse_point(flag: str, text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        _usage_error(flag, f"expected N,E,D in metres (e.g. 0,0,-1), got {text!r}")
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        _usage_error(flag, f"expected three finite numbers N,E,D, got {text!r}")
    return (vals[0], vals[1], vals[2])


def _pairs(flag: str, items: Sequence[str], key_kind: str) -> dict[Any, float]:
    out: dict[Any, float] = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep:
            _usage_error(flag, f"expected {key_kind.upper()}=R, got {item!r}")
        if key_kind == "id":
            try:
                k: Any = int(key)
            except ValueError:
                _usage_error(flag, f"obstacle id must be an integer, got {key!r}")
            if not 0 <= k <= 255:
                _usage_error(flag, f"obstacle id must be 0..255, got {k}")
        else:
            k = key.strip().lower()
            if k not in MOTION_CLASSES:
                _usage_error(flag, f"unknown class {key!r}; known: {', '.join(MOTION_CLASSES)}")
        out[k] = _positive(flag, val)
    return out


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config (defaults: the paper's)")
    p.add_argument("--obstacle-radius", metavar="R", help="default obstacle radius r_obs (m)")
    p.add_argument("--radius", metavar="ID=R", action="append", default=[],
                   help="radius of one obstacle system id (repeatable)")
    p.add_argument("--radius-class", metavar="CLASS=R", action="append", default=[],
                   help="radius per motion class: static, linear, projectile (repeatable)")
    p.add_argument("--safety-radius-max", metavar="M",
                   help="safety radius at the end of the horizon (m, default 0.2)")
    p.add_argument("--hover-throttle", metavar="H", help="throttle 0..1 that hovers (default 0.5)")
    p.add_argument("--log", metavar="PATH", help="flight log CSV (sidecar PATH.json)")
    p.add_argument("--delay-ms", metavar="MS",
                   help="command-to-effect delay to compensate (default: estimated in flight)")
    p.add_argument("--no-delay-compensation", action="store_true",
                   help="plan from the measured state, as if commands acted at once")
    p.add_argument("--planner", metavar="VARIANT", choices=cfgmod.VARIANTS,
                   help=f"what flies: {', '.join(cfgmod.VARIANTS)} (default: the config's, nmpc)")
    p.add_argument("--signing-key", metavar="FILE", dest="signing_key",
                   help="MAVLink 2 signing on both links: a passphrase file (MAVProxy and "
                        "QGroundControl key format); unsigned frames are then refused")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="companion", formatter_class=argparse.RawDescriptionHelpFormatter,
                     description="NMPC companion for PX4: flies a quadrotor through moving "
                                 "obstacles with SET_ATTITUDE_TARGET in OFFBOARD mode.",
                     epilog=_EPILOG)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="fly a vehicle over MAVLink",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("--connect", metavar="URL",
                     help="autopilot link: udpin|udpout|tcpin|tcpout:HOST:PORT or "
                          "serial:DEVICE:BAUD (default udpin:0.0.0.0:14540, PX4 SITL's)")
    run.add_argument("--tracks", metavar="URL", help="separate obstacle-tracks link")
    run.add_argument("--hold", metavar="N,E,D", help="hold point, PX4 local NED (m)")
    run.add_argument("--latency-ms", metavar="MS", dest="latency_ms_fixed",
                     help="same as --delay-ms")
    run.add_argument("--arm", action="store_true",
                     help="arm (and take off) if the vehicle is disarmed; off by default")
    _add_common(run)
    demo = sub.add_parser("demo", help="fly a scenario on the built-in simulator")
    demo.add_argument("scenario", nargs="?", default="projectile",
                      help="hover, static, projectile (default), pedestrian, bounce, multiple, "
                           "or a scenario TOML file")
    demo.add_argument("--realtime", action="store_true", help="wall-clock time, not lockstep")
    demo.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    demo.add_argument("--out", metavar="DIR", help="where the log and plots go (default runs/)")
    demo.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    demo.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    demo.add_argument("--vehicle", metavar="FILE",
                      help="simulator vehicle: a preset (px4_sih) or a TOML file")
    demo.add_argument("--latency-ms", metavar="X",
                      help="simulator link latency, each direction (ms)")
    demo.add_argument("--loss", metavar="P", help="simulator packet loss probability")
    _add_common(demo)
    plot = sub.add_parser("plot", help="PNG figures from a flight log")
    plot.add_argument("log", metavar="LOG", help="flight log CSV")
    plot.add_argument("--out", metavar="DIR", help="output folder (default: next to the log)")
    ident = sub.add_parser("identify", help="fit the planner's model to a flight log")
    ident.add_argument("log", metavar="LOG", help="flight log CSV or PX4 ULog (.ulg)")
    ident.add_argument("--out", metavar="FILE", help="write the fitted config (TOML) here")
    ident.add_argument("--json", action="store_true", help="print the report as one JSON object")
    add_campaign_arguments(sub.add_parser(
        "campaign", help="fly many randomized runs of a spec; statistics against baselines"))
    return parser


def config_from_args(args: argparse.Namespace) -> CompanionConfig:
    """The TOML config (or defaults) with the CLI flags applied; exits 2 on bad values."""
    try:
        cfg = cfgmod.load(args.config) if args.config else CompanionConfig()
    except ConfigError as exc:
        _usage_error(exc.field if exc.field.startswith("--") else f"--config {exc.field}",
                     exc.reason)
    changes: dict[str, dict[str, Any]] = {"obstacles": {}, "mission": {}, "thrust": {},
                                          "link": {}, "delay": {}}
    delay_ms = getattr(args, "latency_ms_fixed", None) or args.delay_ms
    if delay_ms is not None:
        changes["delay"]["latency_ms"] = _number("--delay-ms", delay_ms, allow_zero=True)
    if args.no_delay_compensation:
        changes["delay"]["compensate"] = False
    if args.obstacle_radius is not None:
        changes["obstacles"]["default_radius_m"] = _positive("--obstacle-radius",
                                                             args.obstacle_radius)
    if args.radius:
        changes["obstacles"]["radius_by_id"] = {**cfg.obstacles.radius_by_id,
                                                **_pairs("--radius", args.radius, "id")}
    if args.radius_class:
        changes["obstacles"]["radius_by_class"] = {
            **cfg.obstacles.radius_by_class,
            **_pairs("--radius-class", args.radius_class, "class")}
    if args.safety_radius_max is not None:
        changes["obstacles"]["safety_radius_max_m"] = _number(
            "--safety-radius-max", args.safety_radius_max, allow_zero=True)
    if args.hover_throttle is not None:
        h = _positive("--hover-throttle", args.hover_throttle)
        if not 0.05 <= h <= 0.95:
            _usage_error("--hover-throttle", f"must be within 0.05..0.95, got {h}")
        changes["thrust"]["hover_throttle"] = h
    if getattr(args, "hold", None) is not None:
        changes["mission"]["hold_ned_m"] = parse_point("--hold", args.hold)
        changes["mission"]["waypoints_ned_m"] = ()
    if getattr(args, "connect", None) is not None:
        changes["link"]["connect"] = args.connect
    if getattr(args, "tracks", None) is not None:
        changes["link"]["tracks"] = args.tracks
    if getattr(args, "signing_key", None) is not None:
        changes["link"]["signing_key_file"] = args.signing_key
    flag_of = {"link.connect": "--connect", "link.tracks": "--tracks",
               "obstacles.safety_radius_max_m": "--safety-radius-max",
               "delay.latency_ms": "--delay-ms", "link.signing_key_file": "--signing-key"}
    try:
        cfg = cfgmod.replace(cfg, **{k: v for k, v in changes.items() if v})
        if getattr(args, "arm", False):
            cfg = cfgmod.replace(cfg, arm=True)
        if args.log is not None:
            cfg = cfgmod.replace(cfg, log_path=args.log)
        if args.planner is not None:
            cfg = cfgmod.replace(cfg, variant=args.planner)
    except ConfigError as exc:
        _usage_error(flag_of.get(exc.field, exc.field), exc.reason)
    return cfg


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from companion.controller import Controller
    from companion.flightlog import FlightLog
    from companion.runner import OUTCOMES, LinkError, Runner
    from mavlink_io.autopilot import AutopilotClient
    from mavlink_io.signing import SigningKey

    _setup_logging(max(1, args.verbose))
    try:
        controller = Controller(cfg)
    except ValueError as exc:
        _usage_error("--config planner", str(exc))
    try:
        key = SigningKey.from_file(cfg.link.signing_key_file) \
            if cfg.link.signing_key_file else None
    except ValueError as exc:
        _usage_error("--signing-key", str(exc))
    try:
        client = AutopilotClient.connect(
            cfg.link.connect, tracks_url=cfg.link.tracks, tracks_clock=cfg.link.tracks_clock,
            signing=key, **client_options(cfg),
            obstacle_sysids=range(cfg.link.obstacle_sysid_min, cfg.link.obstacle_sysid_max + 1))
    except (OSError, ValueError) as exc:
        _usage_error("--connect", str(exc))
    log = FlightLog(cfg.log_path, horizon_steps=controller.pcfg.horizon_steps,
                    meta={"config": repr(cfg)}) if cfg.log_path else None
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        logger.warning("signal %d: stopping (asking the autopilot to hold)", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # a closed terminal too
        signal.signal(sig, _on_signal)
    runner = Runner(controller, client, log)
    try:
        result = runner.run(stop)
    except LinkError as exc:
        logger.error("%s", exc)
        return OUTCOMES["stopped"] if stop.is_set() else OUTCOMES["link_lost"]
    finally:
        if log is not None:
            log.close(runner.safety.transitions)
        controller.close()
        client.close()
    logger.warning("stopped after %d cycles (%s): %s", result.cycles, result.outcome,
                   result.reason)
    return result.exit_code


def _cmd_plot(args: argparse.Namespace) -> int:
    from companion.plots import plot_log

    path = Path(args.log)
    if not path.is_file():
        _usage_error("LOG", f"file not found: {path}")
    try:
        written = plot_log(path, Path(args.out) if args.out else path.parent)
    except ValueError as exc:
        _usage_error("LOG", str(exc))
    for w in written:
        sys.stdout.write(f"{w}\n")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.demo import DemoError, run_demo

    cfg = config_from_args(args)
    _setup_logging(args.verbose)
    try:
        return run_demo(args, cfg)
    except DemoError as exc:
        if exc.flag:
            _usage_error(exc.flag, exc.reason)
        sys.stderr.write(f"companion: error: {exc.reason}\n")
        return 1


def _cmd_identify(args: argparse.Namespace) -> int:
    from companion.identify import IdentifyError, run

    try:
        code, text = run(args.log, args.out, args.json)
    except IdentifyError as exc:
        _usage_error("LOG", str(exc))
    sys.stdout.write(f"{text}\n")
    return code


def _cmd_campaign(args: argparse.Namespace) -> int:
    from companion.campaign.cli import run

    _setup_logging(getattr(args, "verbose", 0))
    return run(args)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"run": _cmd_run, "demo": _cmd_demo, "plot": _cmd_plot,
               "identify": _cmd_identify, "campaign": _cmd_campaign}[args.command]
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
