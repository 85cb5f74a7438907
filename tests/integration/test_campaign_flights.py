"""Campaigns of real lockstep flights: end to end, interrupt and resume, replay, determinism,
baselines on the same seeds, and the Dask cluster path."""

import dataclasses
import importlib.util
import json

import pytest

from companion.campaign.execute import run_campaign
from companion.campaign.results import ResultsDir
from companion.campaign.run import RunTask, fly_task, variant_problem
from companion.campaign.spec import load
from companion.cli import main

SPEC, TEXT = load("paper")


class _Stop:
    """Progress callback that presses Ctrl-C after ``after`` rows."""

    def __init__(self, after):
        self.after = after
        self.seen = 0

    def __call__(self, row, done, total):
        self.seen += 1
        if self.seen == self.after:
            raise KeyboardInterrupt


def test_campaign_end_to_end_interrupted_resumed_and_replayed(tmp_path, capsys):
    out = tmp_path / "paper"
    spec = dataclasses.replace(SPEC, runs=4)
    first = run_campaign(spec, TEXT, out, workers=2, progress=_Stop(2), replay_worst=0)
    assert first.interrupted and first.runs_flown == 2
    results = ResultsDir(out)
    done = results.done_keys()
    assert len(done) == 2
    mtimes = {k: results.row_path(*k).stat().st_mtime_ns for k in done}

    second = run_campaign(spec, TEXT, out, workers=2, resume=True, replay_worst=1)
    assert not second.interrupted and second.runs_flown == 2  # only the missing seeds
    assert {k: results.row_path(*k).stat().st_mtime_ns for k in done} == mtimes
    rows = results.rows()
    assert sorted(r["seed"] for r in rows) == [1, 2, 3, 4]
    assert all(r["failure"] is None and r["spec_hash"] == SPEC.hash for r in rows)
    for r in rows:
        assert len(r["obs_min_distance_m"]) == r["n_obstacles"] == len(r["obs_r_obs_m"])
        assert r["solve_ms_p99"] is not None and r["sim_time_s"] >= 4.9
    summary = json.loads((out / "summary.json").read_text())
    nmpc = summary["variants"]["nmpc"]
    assert nmpc["flown"] == 4 and nmpc["violations_all"]["ci95"] is not None
    assert summary["replay_check"] and all(c["same"] for c in summary["replay_check"])
    for name in ("min_margin.png", "violation_vs_tta.png", "worst_paths_nmpc.png"):
        assert (out / name).stat().st_size > 1000

    worst = nmpc["worst"][0]["seed"]
    assert main(["campaign", "replay", str(out), "--seed", str(worst), "--json",
                 "--out", str(tmp_path / "replay")]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["same"] and rep["replayed_m"] == rep["recorded_m"]
    assert any(p.endswith("paths.png") for p in rep["plots"])
    assert (tmp_path / "replay" / "flight.csv").is_file()
    assert main(["campaign", "replay", str(out), "--seed", "99"]) == 2


def test_a_seed_flies_the_same_flight_bit_for_bit(tmp_path):
    spec, _ = load("faulty_link")  # link faults, dropouts and late detection drawn too
    a = fly_task(RunTask(spec, 3, keep_dir=str(tmp_path / "a")))
    b = fly_task(RunTask(spec, 3, keep_dir=str(tmp_path / "b")))
    assert a["failure"] is None and b["failure"] is None
    assert a["obs_min_distance_m"] == b["obs_min_distance_m"]
    assert (tmp_path / "a" / "truth.csv").read_bytes() == (tmp_path / "b" / "truth.csv"
                                                           ).read_bytes()


def test_baseline_variants_fly_the_same_seeds(tmp_path):
    variants = ("nmpc", "hover")
    problem = variant_problem("hover")
    if problem:
        pytest.fail(f"the baseline variants cannot fly yet: {problem} (this test needs "
                    "CompanionConfig.variant from the baselines work)")
    spec = dataclasses.replace(SPEC, runs=2)
    res = run_campaign(spec, TEXT, tmp_path / "v", variants=variants, workers=2,
                       replay_worst=0)
    s = res.summary
    assert set(s["variants"]) == set(variants)
    assert s["paired_with_nmpc"]["hover"]["seeds"] == 2
    rows = ResultsDir(tmp_path / "v").rows()
    assert sorted((r["variant"], r["seed"]) for r in rows) == sorted(
        (v, seed) for v in variants for seed in (1, 2))


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                    reason="Dask distributed (the campaign-cluster extra) is not installed")
def test_cluster_path_on_a_local_dask_cluster(tmp_path):
    from distributed import LocalCluster

    spec = dataclasses.replace(SPEC, runs=2)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        res = run_campaign(spec, TEXT, tmp_path / "c", cluster=cluster.scheduler_address,
                           replay_worst=0, make_figures=False)
    rows = ResultsDir(tmp_path / "c").rows()
    assert sorted(r["seed"] for r in rows) == [1, 2]
    assert all(r["failure"] is None for r in rows)
    local = {r["seed"]: r["obs_min_distance_m"] for r in rows}
    again = fly_task(RunTask(spec, 1))
    assert again["obs_min_distance_m"] == local[1]
    assert res.summary["execution"]["cluster"] == cluster.scheduler_address


def test_a_specs_planner_settings_reach_the_planner_that_flies():
    """The [companion.planner] table of a spec changes the planner of its runs (a worker
    keeps one planner per planner config, not the defaults' for every spec)."""
    from companion import config as cfgmod
    from companion.campaign.run import shared_planner
    from companion.config import CompanionConfig

    default = shared_planner()
    tuned = shared_planner(cfgmod.replace(CompanionConfig(),
                                          planner={"rti_max_iterations": 1}))
    from planner import PlannerConfig

    assert default.cfg.rti_max_iterations == PlannerConfig().rti_max_iterations != 1
    assert tuned.cfg.rti_max_iterations == 1
    assert shared_planner(CompanionConfig()) is default
