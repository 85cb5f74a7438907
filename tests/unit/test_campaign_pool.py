"""Worker pool: a crashing, hanging or raising run becomes a row; the campaign goes on."""

import dataclasses
import os
import time

from companion.campaign.pool import WorkerPool
from companion.campaign.run import RunTask, failure_row
from companion.campaign.spec import load

TASK_FN = "tests.unit.test_campaign_pool:faulty_task"


def faulty_task(task):
    """Run stand-in for the pool's worker: seed 2 crashes, 3 hangs, 4 raises."""
    if task.seed == 2:
        os._exit(3)
    if task.seed == 3:
        time.sleep(3600)
    if task.seed == 4:
        raise RuntimeError("boom")
    return {**failure_row(task, "unused"), "failure": None, "wall_time_s": 0.0}


def test_crash_hang_and_error_become_rows_and_the_pool_carries_on(tmp_path):
    spec = dataclasses.replace(load("paper")[0], wall_limit_s=3.0)
    rows = []
    t0 = time.monotonic()
    with WorkerPool(2, task_fn=TASK_FN, log_path=tmp_path / "workers.log") as pool:
        pool.run([RunTask(spec, s) for s in range(1, 7)], rows.append)
        pool.run([RunTask(spec, 7)], rows.append)  # still usable after replacements
    assert time.monotonic() - t0 < 40
    by_seed = {r["seed"]: r for r in rows}
    assert sorted(by_seed) == [1, 2, 3, 4, 5, 6, 7] and len(rows) == 7
    assert "worker died" in by_seed[2]["failure"] and "exit code 3" in by_seed[2]["failure"]
    assert by_seed[3]["failure"].startswith("timeout") and by_seed[3]["wall_time_s"] >= 3.0
    assert by_seed[4]["failure"] == "RuntimeError: boom"
    assert all(by_seed[s]["failure"] is None for s in (1, 5, 6, 7))
    assert by_seed[2]["family"] is not None  # a broken run keeps its drawn parameters
    assert pool.killed == 2
