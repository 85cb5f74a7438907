"""``--cluster ADDRESS``: the same run tasks on a Dask distributed cluster.

Each Dask worker thread flies its runs through one guarded child process of its own (a
one-worker :class:`WorkerPool`, kept for the life of the thread), so the planner is built
once per thread and the per-run wall limit and crash handling are the local ones. Rows
come back to the submitting process, which writes them. Needs the ``campaign-cluster``
extra and this package installed on every worker.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from typing import Any

from companion.campaign.pool import WorkerPool
from companion.campaign.run import RunTask, failure_row

logger = logging.getLogger(__name__)

_LOCAL = threading.local()


class ClusterError(RuntimeError):
    """The cluster extra is missing or the scheduler cannot be reached."""


def guarded_run(task: RunTask, task_fn: str) -> dict[str, Any]:
    """Runs on a Dask worker: one run through this thread's guarded child process."""
    pool = getattr(_LOCAL, "pool", None)
    if pool is None or pool.task_fn != task_fn:
        pool = _LOCAL.pool = WorkerPool(1, task_fn=task_fn)
    rows: list[dict[str, Any]] = []
    pool.run([task], rows.append)
    return rows[0]


class ClusterRunner:
    """Submits run tasks to the scheduler at ``address`` and hands back rows."""

    def __init__(self, address: str, *, task_fn: str, connect_timeout_s: float = 20.0) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ClusterError("--cluster needs Dask distributed: pip install "
                               "'dynobs-nmpc[campaign-cluster]'") from None
        try:
            self.client = Client(address, timeout=connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        self.task_fn = task_fn

    def __enter__(self) -> ClusterRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, tasks: Iterable[RunTask], on_row: Callable[[dict[str, Any]], None]) -> None:
        from distributed import as_completed

        futures = {self.client.submit(guarded_run, t, self.task_fn, pure=False): t
                   for t in tasks}
        try:
            for fut in as_completed(list(futures)):
                task = futures[fut]
                try:
                    row = fut.result()
                except Exception as exc:  # a worker lost for good, a serialisation error
                    row = failure_row(task, f"cluster: {type(exc).__name__}: {exc}"[:2000])
                on_row(row)
        except BaseException:
            self.client.cancel(list(futures))
            raise

    def close(self) -> None:
        self.client.close()
