"""Worker processes that fly runs, each with its own planner, under a per-run wall limit.

Each worker is ``python -m companion.campaign.worker`` in its own session (process group),
so a run past its limit is ended by killing the group (worker and simulator) and becomes a
row with the reason; a worker that dies mid-run does too; either is replaced by a fresh
worker. Rows reach ``on_row`` in the calling thread, one at a time, as runs finish.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from companion.campaign.run import RunTask, failure_row
from companion.campaign.worker import DEFAULT_TASK_FN

logger = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0  # import and planner build
MAX_START_FAILURES = 3
POLL_S = 0.25


class PoolError(RuntimeError):
    """Workers cannot start (their stderr is in the pool's log file)."""


@dataclass
class _Worker:
    proc: subprocess.Popen
    tx: Connection
    rx: Connection
    spawned_s: float
    ready: bool = False
    init_s: float | None = None
    task: RunTask | None = None
    started_s: float = 0.0


class WorkerPool:
    """``size`` worker processes; ``run`` feeds them tasks until all have a row."""

    def __init__(self, size: int, *, task_fn: str = DEFAULT_TASK_FN,
                 log_path: Path | None = None) -> None:
        if size < 1:
            raise ValueError(f"workers must be >= 1, got {size}")
        self.size = size
        self.task_fn = task_fn
        self.log_path = log_path
        self.workers: list[_Worker] = []
        self.init_s: list[float] = []  # start-up time of every worker that got ready
        self.killed = 0
        self._start_failures = 0

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _spawn(self) -> _Worker:
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1",
                   PYTHONPATH=os.pathsep.join(p for p in sys.path if p and os.path.isdir(p)))
        err = self.log_path.open("ab") if self.log_path else subprocess.DEVNULL
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "companion.campaign.worker", str(to_child_r),
                 str(from_child_w), self.task_fn],
                pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True)
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
            if self.log_path:
                err.close()  # type: ignore[union-attr]
        w = _Worker(proc, Connection(to_child_w, readable=False),
                    Connection(from_child_r, writable=False), time.monotonic())
        self.workers.append(w)
        return w

    def _kill(self, w: _Worker) -> int | None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(w.proc.pid, signal.SIGKILL)
        try:
            rc = w.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            rc = None
        for c in (w.tx, w.rx):
            c.close()
        self.workers.remove(w)
        return rc

    def _lost(self, w: _Worker, reason: str, on_row: Callable[[dict[str, Any]], None]) -> None:
        """A worker is gone or ended: its run becomes a row, a new worker takes its place."""
        task = w.task
        rc = self._kill(w)
        if task is not None:
            self.killed += 1
            on_row(failure_row(task, reason.format(rc=rc),
                               round(time.monotonic() - w.started_s, 3)))
        elif not w.ready:
            self._start_failures += 1
            if self._start_failures >= MAX_START_FAILURES:
                where = f" (see {self.log_path})" if self.log_path else ""
                raise PoolError(f"campaign workers fail to start (exit code {rc}){where}")

    def run(self, tasks: Iterable[RunTask], on_row: Callable[[dict[str, Any]], None]) -> None:
        """Fly every task; returns when each has produced its row."""
        pending = collections.deque(tasks)
        while len(self.workers) < min(self.size, len(pending)):
            self._spawn()
        while pending or any(w.task is not None for w in self.workers):
            for w in list(self.workers):
                if w.ready and w.task is None and pending:
                    w.task, w.started_s = pending.popleft(), time.monotonic()
                    try:
                        w.tx.send(w.task)
                    except OSError:
                        self._lost(w, "worker gone before the run (exit code {rc})", on_row)
            by_conn = {w.rx: w for w in self.workers}
            for conn in wait(list(by_conn), timeout=POLL_S):
                w = by_conn[conn]  # type: ignore[index]
                try:
                    msg = conn.recv()  # type: ignore[union-attr]
                except (EOFError, OSError):
                    self._lost(w, "worker died during the run (exit code {rc})", on_row)
                    continue
                if msg[0] == "ready":
                    w.ready, w.init_s = True, float(msg[2])
                    self.init_s.append(w.init_s)
                    self._start_failures = 0
                elif msg[0] == "row":
                    w.task = None
                    on_row(msg[1])
            now = time.monotonic()
            for w in list(self.workers):
                if w.task is not None and now - w.started_s > w.task.spec.wall_limit_s:
                    logger.warning("run %s/%d past %.0f s: ending it", w.task.variant,
                                   w.task.seed, w.task.spec.wall_limit_s)
                    self._lost(w, f"timeout: no result within {w.task.spec.wall_limit_s:g} s "
                                  "(worker killed)", on_row)
                elif not w.ready and now - w.spawned_s > START_TIMEOUT_S:
                    self._lost(w, "worker did not start (exit code {rc})", on_row)
            missing = min(self.size, len(pending) + sum(w.task is not None
                                                        for w in self.workers))
            while len(self.workers) < missing:
                self._spawn()

    def close(self) -> None:
        """Ask the workers to stop; kill those that do not within 2 s."""
        for w in self.workers:
            with contextlib.suppress(OSError):
                w.tx.send(None)
        deadline = time.monotonic() + 2.0
        for w in list(self.workers):
            if w.task is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    w.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            self._kill(w)
