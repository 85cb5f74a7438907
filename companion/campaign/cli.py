"""``companion campaign SPEC`` and ``companion campaign replay RESULTS --seed N``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from companion.campaign.dist import SpecError

logger = logging.getLogger(__name__)

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="SPEC",
                   help="campaign spec TOML, a packaged spec (paper, mismatched, px4like, "
                        "faulty_link, windy), or 'replay' to re-fly one run of RESULTS")
    p.add_argument("results", metavar="RESULTS", nargs="?",
                   help="(replay) the results folder of a campaign")
    p.add_argument("--out", metavar="DIR",
                   help="results folder (default runs/campaign/<spec name>); replay: where "
                        "the log and plots go")
    p.add_argument("--planner", default="nmpc", metavar="LIST",
                   help="what flies: nmpc, nmpc-static, apf, hover (comma list; all on the "
                        "same seeds)")
    p.add_argument("--runs", type=int, metavar="N", help="override the spec's run count")
    p.add_argument("--base-seed", type=int, metavar="N", help="override the spec's first seed")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes (default: cores)")
    p.add_argument("--resume", action="store_true",
                   help="continue RESULTS: fly only the seeds without a row")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="Dask scheduler (tcp://host:8786) to run on, instead of local workers")
    p.add_argument("--replay-worst", type=int, default=3, metavar="K",
                   help="re-fly the K worst runs per variant with logs for the figures (0: no)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--seed", type=int, help="(replay) the run's seed")
    p.add_argument("--variant", default="nmpc", help="(replay) the run's variant")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")


def _fail(key: str, reason: str) -> int:
    sys.stderr.write(f"companion: error: {key}: {reason}\n")
    return EXIT_USAGE


def _progress(quiet: bool) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    state: dict[str, Any] = {"bar": None, "violations": 0, "failed": 0}

    def update(row: dict[str, Any], done: int, total: int) -> None:
        if state["bar"] is None:
            state["bar"] = tqdm(total=total, unit="run", dynamic_ncols=True, file=sys.stderr)
        state["violations"] += bool(row.get("violated"))
        state["failed"] += row.get("failure") is not None
        state["bar"].set_postfix(violations=state["violations"], failed=state["failed"],
                                 refresh=False)
        state["bar"].update(1)
        if done == total:
            state["bar"].close()

    return update


def _rate(r: dict[str, Any]) -> str:
    if not r["runs"]:
        return "-"
    lo, hi = r["ci95"]
    return f"{r['count']}/{r['runs']} = {100 * r['rate']:.2f}% [{100 * lo:.2f}, {100 * hi:.2f}]"


def human(summary: dict[str, Any], out_dir: Path) -> str:
    lines = [f"campaign {summary['spec']} ({summary['spec_hash']}), {summary['seeds']} seeds"]
    for v, s in summary["variants"].items():
        worst = s["worst"][0] if s["worst"] else None
        lines += [
            f"  {v}: {s['flown']} flown, {s['failed']} broke",
            f"    inside r_obs, avoidable runs: {_rate(s['violations_avoidable'])}",
            f"    inside r_obs, all runs:       {_rate(s['violations_all'])}",
            f"    collisions, all runs:         {_rate(s['collisions_all'])}",
        ]
        if worst:
            lines.append(f"    worst: seed {worst['seed']} ({worst['family']}), min distance "
                         f"{worst['min_distance_m']} m, margin {worst['min_margin_m']:+.4f} m")
    ex = summary["execution"]
    lines.append(f"  {ex['runs_this_call']} runs in {ex['wall_s']} s ({ex['runs_per_s']} runs/s, "
                 f"{ex['sim_s_per_wall_s']} sim s per wall s); results in {out_dir}")
    if ex["interrupted"]:
        lines.append("  interrupted: finished rows are kept; --resume continues")
    return "\n".join(lines)


def _replay(args: argparse.Namespace) -> int:
    from companion.campaign.execute import CampaignError, replay

    if not args.results or args.seed is None:
        return _fail("replay", "usage: companion campaign replay RESULTS --seed N "
                               "[--variant V]")
    try:
        out = replay(args.results, args.seed, args.variant, args.out)
    except (CampaignError, SpecError) as exc:
        return _fail(exc.key, exc.reason)
    row, rec = out["row"], out["recorded"]
    if args.json:
        sys.stdout.write(json.dumps({"same": out["same"], "out_dir": out["out_dir"],
                                     "plots": out["plots"],
                                     "replayed_m": row.get("obs_min_distance_m"),
                                     "recorded_m": rec["obs_min_distance_m"],
                                     "failure": row.get("failure")}) + "\n")
    else:
        sys.stdout.write(f"{args.variant} seed {args.seed}: min distance "
                         f"{row.get('obs_min_distance_m')} m (recorded "
                         f"{rec['obs_min_distance_m']} m): "
                         f"{'same' if out['same'] else 'DIFFERENT'}\n"
                         f"log and plots in {out['out_dir']}\n")
    return 0 if out["same"] else 1


def run(args: argparse.Namespace) -> int:
    import dataclasses

    if args.spec == "replay":
        return _replay(args)
    from companion.campaign.execute import CampaignError, run_campaign
    from companion.campaign.spec import load

    try:
        spec, text = load(args.spec)
    except SpecError as exc:
        return _fail(f"spec {exc.key}", exc.reason)
    for flag, value, field in (("--runs", args.runs, "runs"),
                               ("--base-seed", args.base_seed, "base_seed")):
        if value is not None:
            if value < (1 if field == "runs" else 0):
                return _fail(flag, f"must be >= {1 if field == 'runs' else 0}, got {value}")
            spec = dataclasses.replace(spec, **{field: value})
    if args.workers is not None and args.workers < 1:
        return _fail("--workers", f"must be >= 1, got {args.workers}")
    variants = [v.strip() for v in args.planner.split(",") if v.strip()]
    out_dir = Path(args.out) if args.out else Path("runs") / "campaign" / spec.name
    quiet = args.json or not sys.stdout.isatty()
    try:
        result = run_campaign(spec, text, out_dir, variants=variants, workers=args.workers,
                              resume=args.resume, cluster=args.cluster,
                              progress=_progress(quiet), replay_worst=max(0, args.replay_worst),
                              make_figures=not args.no_figures)
    except CampaignError as exc:
        return _fail(exc.key, exc.reason)
    except RuntimeError as exc:  # workers or cluster that cannot start
        sys.stderr.write(f"companion: error: {exc}\n")
        return 1
    if args.json:
        sys.stdout.write(json.dumps(result.summary) + "\n")
    else:
        sys.stdout.write(human(result.summary, result.out_dir) + "\n")
    return EXIT_INTERRUPTED if result.interrupted else 0
