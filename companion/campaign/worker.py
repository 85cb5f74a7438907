"""A campaign worker process: ``python -m companion.campaign.worker RFD WFD [MODULE:FUNC]``.

It reads RunTask objects from file descriptor RFD and writes ("row", row) to WFD
(multiprocessing connections: pickles with a length prefix), after one ("ready", pid,
init_s) once the planner is built. FUNC (default ``companion.campaign.run:fly_task``)
flies a task; an exception it raises becomes a failure row here, a hang or a crash is the
pool's to see. The worker is started in its own session, so killing its process group
also ends the simulator it started.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

logger = logging.getLogger(__name__)

DEFAULT_TASK_FN = "companion.campaign.run:fly_task"


def resolve(path: str) -> Callable[[Any], dict[str, Any]]:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str]) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s worker %(process)d %(name)s: %(message)s")
    t0 = time.monotonic()
    rx, tx = Connection(int(argv[0]), writable=False), Connection(int(argv[1]), readable=False)
    fn = resolve(argv[2] if len(argv) > 2 else DEFAULT_TASK_FN)
    from companion.campaign.run import failure_row, shared_planner

    shared_planner()
    tx.send(("ready", os.getpid(), time.monotonic() - t0))
    while True:
        try:
            task = rx.recv()
        except EOFError:
            return 0
        if task is None:
            return 0
        t = time.monotonic()
        try:
            row = fn(task)
        except Exception as exc:
            logger.exception("task raised")
            row = failure_row(task, f"{type(exc).__name__}: {exc}"[:2000],
                              round(time.monotonic() - t, 3))
        tx.send(("row", row))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
