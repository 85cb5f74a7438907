"""Run a campaign (every seed x variant), resume it, summarise it, replay one run."""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.campaign import figures
from companion.campaign.results import ResultsDir, ResultsError
from companion.campaign.run import RunTask, fly_task, variant_problem
from companion.campaign.spec import CampaignSpec, loads
from companion.campaign.summary import summarise
from companion.campaign.worker import DEFAULT_TASK_FN

logger = logging.getLogger(__name__)

Progress = Callable[[dict[str, Any], int, int], None]


class CampaignError(ValueError):
    """A campaign that cannot start as asked (``key`` names the flag)."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


@dataclass(frozen=True)
class CampaignResult:
    out_dir: Path
    summary: dict[str, Any]
    runs_flown: int  # by this call
    interrupted: bool
    figures: tuple[Path, ...]


def repeatable(spec: CampaignSpec) -> bool:
    """Whether lockstep runs of the spec replay bit for bit: not with jitter on the
    simulator's outbound link, nor with its delay next to any other link fault (measured;
    the lockstep handshake then depends on thread timing)."""
    out, inn = spec.link.from_vehicle, spec.link.to_vehicle
    others = out.loss.high > 0 or any(getattr(inn, k).high > 0
                                      for k in ("loss", "latency_ms", "jitter_ms"))
    return out.jitter_ms.high == 0 and not (out.latency_ms.high > 0 and others)


def plan(spec: CampaignSpec, variants: Sequence[str],
         done: set[tuple[str, int]]) -> list[RunTask]:
    """Every (seed, variant) not yet done, seed by seed (all variants of a seed together)."""
    return [RunTask(spec, s, v) for s in spec.seeds for v in variants if (v, s) not in done]


def _executor(workers: int, cluster: str | None, task_fn: str, log: Path) -> Any:
    if cluster:
        from companion.campaign.cluster import ClusterRunner

        return ClusterRunner(cluster, task_fn=task_fn)
    from companion.campaign.pool import WorkerPool

    return WorkerPool(workers, task_fn=task_fn, log_path=log)


def _worst_tasks(spec: CampaignSpec, rows: list[dict[str, Any]], variants: Sequence[str],
                 n: int, out: Path) -> list[RunTask]:
    tasks = []
    for v in variants:
        flown = sorted((r for r in rows if r["variant"] == v and r["failure"] is None
                        and r["min_margin_m"] is not None),
                       key=lambda r: (r["min_margin_m"], r["seed"]))
        tasks += [RunTask(spec, r["seed"], v, str(out / "worst" / f"{v}-{r['seed']}"))
                  for r in flown[:n]]
    return tasks


def same_flight(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Same minimum distance to every obstacle (the simulator rounds them to 0.1 mm)."""
    return a.get("failure") is None and b.get("failure") is None \
        and list(a["obs_min_distance_m"]) == list(b["obs_min_distance_m"])


def run_campaign(spec: CampaignSpec, spec_text: str, out_dir: str | Path, *,
                 variants: Sequence[str] = ("nmpc",), workers: int | None = None,
                 resume: bool = False, cluster: str | None = None,
                 task_fn: str = DEFAULT_TASK_FN, progress: Progress | None = None,
                 replay_worst: int = 3, make_figures: bool = True) -> CampaignResult:
    """Fly every seed of ``spec`` for every variant into ``out_dir`` (see results.py).

    Ctrl-C (KeyboardInterrupt) stops the workers and returns with ``interrupted`` set;
    every row written before stays, and ``resume=True`` flies only what is missing.
    """
    for v in variants:
        problem = variant_problem(v)
        if problem:
            raise CampaignError("--planner", problem)
    if len(set(variants)) != len(variants):
        raise CampaignError("--planner", f"listed twice: {list(variants)}")
    workers = workers or os.cpu_count() or 1
    if not repeatable(spec):
        logger.warning("link.from_vehicle latency or jitter with other link faults: runs are "
                       "not bit-for-bit repeatable in lockstep (replays may differ)")
    results = ResultsDir(out_dir)
    try:
        results.prepare(spec_text, spec.hash, resume=resume)
    except ResultsError as exc:
        raise CampaignError("--out", str(exc)) from None
    tasks = plan(spec, variants, results.done_keys())
    total, written = len(tasks), 0
    sim_s = 0.0

    def on_row(row: dict[str, Any]) -> None:
        nonlocal written, sim_s
        results.write_row(row)
        written += 1
        sim_s += row.get("sim_time_s") or 0.0
        if progress is not None:
            progress(row, written, total)

    interrupted = False
    t0 = time.monotonic()
    flown_s = 0.0
    replays: list[dict[str, Any]] = []
    init_s: list[float] = []
    try:
        with _executor(workers, cluster, task_fn, results.path / "workers.log") as ex:
            if tasks:
                ex.run(tasks, on_row)
            flown_s = time.monotonic() - t0
            init_s = list(getattr(ex, "init_s", []))
            if replay_worst > 0:
                todo = _worst_tasks(spec, results.rows(), variants, replay_worst,
                                    results.path)
                ex.run(todo, replays.append)
    except KeyboardInterrupt:
        interrupted = True
        flown_s = flown_s or time.monotonic() - t0
        logger.warning("interrupted: %d of %d runs written", written, total)
    rows = results.rows()
    summary = summarise(rows, spec_name=spec.name, spec_hash=spec.hash, variants=variants)
    recorded = {(r["variant"], r["seed"]): r for r in rows}
    summary["replay_check"] = [
        {"variant": r["variant"], "seed": r["seed"],
         "recorded_m": recorded[(r["variant"], r["seed"])]["obs_min_distance_m"],
         "replayed_m": r.get("obs_min_distance_m"),
         "same": same_flight(recorded[(r["variant"], r["seed"])], r)} for r in replays]
    summary["repeatable"] = repeatable(spec)
    summary["execution"] = {
        "interrupted": interrupted, "runs_this_call": written, "runs_planned": total,
        "workers": 1 if cluster else workers, "cluster": cluster,
        "wall_s": round(flown_s, 2),
        "runs_per_s": round(written / flown_s, 3) if flown_s > 0 else None,
        "sim_s_per_wall_s": round(sim_s / flown_s, 2) if flown_s > 0 else None,
        "worker_init_s": [round(s, 2) for s in init_s],
    }
    (results.path / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    made: list[Path] = []
    if make_figures and rows:
        made.append(figures.margin_distribution(rows, list(summary["variants"]),
                                                results.path / "min_margin.png"))
        made.append(figures.rate_vs_tta(rows, list(summary["variants"]),
                                        results.path / "violation_vs_tta.png"))
        for v in summary["variants"]:
            worst = [(r, results.path / "worst" / f"{v}-{r['seed']}") for r in replays
                     if r["variant"] == v]
            p = figures.worst_paths(worst, results.path / f"worst_paths_{v}.png")
            if p is not None:
                made.append(p)
    return CampaignResult(results.path, summary, written, interrupted, tuple(made))


def replay(results_dir: str | Path, seed: int, variant: str = "nmpc",
           out_dir: str | Path | None = None) -> dict[str, Any]:
    """Re-fly one recorded run in this process with its flight log, truth log and plots.

    Returns {"row", "recorded", "same", "out_dir", "plots"}; CampaignError when the
    results folder has no such run or its spec changed.
    """
    results = ResultsDir(results_dir)
    if not results.spec_path.is_file():
        raise CampaignError("RESULTS", f"no spec.toml in {results.path}: not a campaign folder")
    spec = loads(results.spec_path.read_text(encoding="utf-8"))
    path = results.row_path(variant, seed)
    if not path.is_file():
        raise CampaignError("--seed", f"no run {variant}/{seed} in {results.path}")
    recorded = next(r for r in results.rows() if r["variant"] == variant and r["seed"] == seed)
    if recorded["spec_hash"] != spec.hash:
        raise CampaignError("RESULTS", f"spec.toml hashes to {spec.hash}, the run was flown "
                                       f"with {recorded['spec_hash']}")
    out = Path(out_dir) if out_dir else results.path / "replay" / f"{variant}-{seed}"
    row = fly_task(RunTask(spec, seed, variant, str(out)))
    plots: list[str] = []
    if row.get("failure") is None:
        from companion.plots import plot_log

        plots = [str(p) for p in plot_log(out / "flight.csv", out)]
        fig = figures.worst_paths([(row, out)], out / "path.png")
        if fig is not None:
            plots.append(str(fig))
    return {"row": row, "recorded": recorded, "same": same_flight(recorded, row),
            "out_dir": str(out), "plots": plots}
