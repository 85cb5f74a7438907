"""The flight figures drawn by a child process started before the flight.

A fresh interpreter spends about a second on its first figure (importing matplotlib,
loading fonts); the child does that while the caller flies, then draws the figures of one
log when asked. The protocol is one JSON line each way on the child's stdin and stdout:
``{"log": PATH, "out": DIR}`` in, ``{"written": [PATH, ...]}`` or ``{"error": TEXT}`` out.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

logger = logging.getLogger(__name__)

ANSWER_TIMEOUT_S = 120.0  # the longest a log's figures may take before the child is dropped


def warm_up() -> None:
    """Import matplotlib and draw one figure with text into memory (fonts loaded)."""
    import io

    from companion.plots import new_figure

    fig, ax = new_figure((2.0, 1.0))
    ax.plot([0.0, 1.0], [0.0, 1.0], label="warm")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7)
    fig.savefig(io.BytesIO(), format="png", dpi=50)


class PlotWorker:
    """A child process warming up now; plot() hands it a log and returns the figures'
    paths. If the child fails in any way the figures are drawn in this process."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[str] | None = None
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "companion.plot_worker"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        except OSError as exc:
            logger.warning("plot worker not started (%s): the figures are drawn here", exc)

    def plot(self, log_path: Path, out_dir: Path) -> list[Path]:
        """The figures of ``log_path`` in ``out_dir`` (ValueError: not a flight log)."""
        proc, self._proc = self._proc, None
        answer: dict = {}
        if proc is not None:
            try:
                out, _ = proc.communicate(
                    json.dumps({"log": str(log_path), "out": str(out_dir)}) + "\n",
                    timeout=ANSWER_TIMEOUT_S)
                answer = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
            except (OSError, ValueError, subprocess.TimeoutExpired) as exc:
                logger.warning("plot worker failed (%s): drawing here", exc)
                proc.kill()
                proc.wait()
        if "written" in answer:
            return [Path(p) for p in answer["written"]]
        if "error" in answer:
            logger.warning("plot worker: %s; drawing here", answer["error"])
        from companion.plots import plot_log

        return plot_log(log_path, out_dir)

    def close(self) -> None:
        """Stop a child that was never asked (the flight failed)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.kill()
            proc.wait()


def main() -> int:
    warm_up()
    line = sys.stdin.readline()
    if not line.strip():
        return 0  # the parent went away without asking
    try:
        request = json.loads(line)
        from companion.plots import plot_log

        written = plot_log(Path(request["log"]), Path(request["out"]))
        sys.stdout.write(json.dumps({"written": [str(p) for p in written]}) + "\n")
    except Exception as exc:  # the parent draws the figures itself and says why
        sys.stdout.write(json.dumps({"error": f"{type(exc).__name__}: {exc}"}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
