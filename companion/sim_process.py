"""Starting the built-in simulator as a process of its own, two ways.

``popen_sim`` runs ``python -m sim_bridge`` (a fresh interpreter: about 0.3 s of imports on
this machine). ``forked_sim`` forks it from a server process that has imported the
simulator once (multiprocessing's forkserver), which a campaign worker flying hundreds of
runs uses: the same simulator, the same arguments, without the imports. Both return an
object with the part of ``subprocess.Popen`` the demo uses (pid, poll, wait, terminate,
send_signal, returncode).
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

SimLauncher = Callable[[Sequence[str], Path], Any]  # (simulator argv, its stderr file)

_PRELOAD = ["sim_bridge.cli", "companion.sim_process"]


@functools.cache
def _forkserver() -> Any:
    """multiprocessing's forkserver context with the simulator preloaded (its server
    starts at the first Process)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def popen_sim(argv: Sequence[str], stderr_path: Path) -> subprocess.Popen:
    """``python -m sim_bridge ARGV`` with stdout discarded and stderr appended to
    ``stderr_path``."""
    with stderr_path.open("a", encoding="utf-8") as err:
        return subprocess.Popen([sys.executable, "-m", "sim_bridge", *argv],
                                stdout=subprocess.DEVNULL, stderr=err)


def _run_sim(argv: list[str], stderr_path: str) -> None:
    """In the forked child: the simulator's own main, stdout discarded, stderr to a file."""
    null = os.open(os.devnull, os.O_WRONLY)
    err = os.open(stderr_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(null, 1)
    os.dup2(err, 2)
    os.close(null)
    os.close(err)
    from sim_bridge.cli import main

    sys.exit(main(argv))


class ForkedSim:
    """A simulator forked from the preloaded server, with Popen's interface."""

    def __init__(self, argv: Sequence[str], stderr_path: Path) -> None:
        self._proc = _forkserver().Process(target=_run_sim, args=(list(argv), str(stderr_path)),
                                      name="sim-bridge", daemon=False)
        self._proc.start()
        self.pid = self._proc.pid

    @property
    def returncode(self) -> int | None:
        return self._proc.exitcode

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired("sim_bridge", timeout or 0.0)
        return self._proc.exitcode

    def terminate(self) -> None:
        self._proc.terminate()

    def send_signal(self, sig: int) -> None:
        if self._proc.exitcode is None and self.pid is not None:
            os.kill(self.pid, sig)


def forked_sim(argv: Sequence[str], stderr_path: Path) -> ForkedSim | subprocess.Popen:
    """The simulator forked from the preloaded server (started at the first call); where
    the platform has no forkserver, ``popen_sim``."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return popen_sim(argv, stderr_path)
    return ForkedSim(argv, stderr_path)
