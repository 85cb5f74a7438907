"""What the wire benchmark measures: setpoint gaps and rates, the input box, where the
companion's threads spend their time (stack samples, per-thread CPU and run-queue time,
hypervisor steal and kernel UDP drops from Linux /proc; None elsewhere)."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.demo import percentiles
from mavlink_io.setpoint import TYPE_MASK_ATTITUDE_THRUST

SAMPLE_PERIOD_S = 0.005  # stack samples of the companion's threads during the flood
QUAT_NORM_TOLERANCE = 1e-3  # a setpoint's quaternion further from unit is out of the box
BOX_TOLERANCE_RAD = 1e-4  # float32 on the wire
PROJECT_DIRS = ("companion", "perception", "planner", "mavlink_io")
RUNNER_THREAD = "wire-runner"
BENCH_THREADS = ("wire-sampler", "wire-stats", "wire-sim-watch", "MainThread")  # not sampled
# innermost frames of a thread that waits (Event/Condition, recvfrom, an idle worker)
IDLE_LEAVES = frozenset({"threading.py:wait", "threading.py:wait_for", "link.py:_run",
                         "thread.py:_worker"})


def gap_stats_ms(t_s: np.ndarray) -> dict[str, float | int | None]:
    """Percentiles of the time between consecutive arrivals (ms), and how many there were."""
    gaps = np.diff(np.sort(np.asarray(t_s, dtype=float))) * 1000.0
    return {**percentiles(gaps.tolist()), "n": len(t_s)}


def udp_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the UDP socket bound to ``port`` (a full receive
    buffer), from /proc/net/udp; None where that is not available."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        cols = line.split()
        if len(cols) >= 13 and int(cols[1].rsplit(":", 1)[1], 16) == port:
            return int(cols[-1])
    return None


def largest_gaps(t_s: np.ndarray, events: list[tuple[float, str]], t_ref: float,
                 sampler: StackSampler | None = None, sent_mono: list[float] = (),
                 top: int = 3) -> list[dict[str, Any]]:
    """The ``top`` largest gaps between arrivals: start (s after ``t_ref``), length (ms),
    the command events (COMMAND_LONG, ACK) within the gap or 0.1 s before it, the
    companion's sends inside it (ms after its start), what its threads did (``sampler``)."""
    t = np.sort(np.asarray(t_s, dtype=float))
    if len(t) < 2:
        return []
    gaps = np.diff(t)
    out = []
    for i in np.argsort(-gaps)[:top]:
        near = [f"{name} at {1000.0 * (te - t[i]):+.0f} ms" for te, name in events
                if t[i] - 0.1 <= te <= t[i + 1]]
        out.append({"at_s": round(float(t[i] - t_ref), 3),
                    "gap_ms": round(1000.0 * float(gaps[i]), 1), "events": near,
                    "sends_in_gap_ms": [round(1000.0 * (ts - t[i]), 1) for ts in sent_mono
                                        if t[i] < ts < t[i + 1]],
                    **({"threads": sampler.busy(t[i], t[i + 1])} if sampler else {})})
    return out


def rate_hz(t_s: np.ndarray, t0: float, t1: float) -> float | None:
    """Arrivals per second within [t0, t1)."""
    if t1 <= t0:
        return None
    return round(float(np.count_nonzero((t_s >= t0) & (t_s < t1))) / (t1 - t0), 2)


def box_violations(setpoints: list[tuple[float, ...]], pcfg: Any) -> dict[str, Any]:
    """Every setpoint checked: finite, unit quaternion, throttle 0..1, type mask 7 and the
    world-frame tilt inside the planner's input box (u_min, u_max)."""
    from companion.attitude import world_tilt_from_attitude
    from mavlink_io import frames

    lo = np.asarray(pcfg.u_min[1:], dtype=float) - BOX_TOLERANCE_RAD
    hi = np.asarray(pcfg.u_max[1:], dtype=float) + BOX_TOLERANCE_RAD
    bad: list[dict[str, Any]] = []
    for row in setpoints:
        q, thrust, mask = np.asarray(row[2:6], dtype=float), float(row[6]), int(row[7])
        problem = None
        if not (np.all(np.isfinite(q)) and np.isfinite(thrust)):
            problem = "not finite"
        elif abs(float(np.linalg.norm(q)) - 1.0) > QUAT_NORM_TOLERANCE:
            problem = "quaternion not unit"
        elif not 0.0 <= thrust <= 1.0:
            problem = "throttle outside 0..1"
        elif mask != TYPE_MASK_ATTITUDE_THRUST:
            problem = f"type_mask {mask}"
        else:
            tilt = np.asarray(world_tilt_from_attitude(*frames.planner_euler_from_quat_px4(q)))
            if np.any(tilt < lo) or np.any(tilt > hi):
                problem = f"tilt {np.round(tilt, 4).tolist()} outside the box"
        if problem is not None:
            bad.append({"time_boot_ms": int(row[1]), "problem": problem})
    return {"checked": len(setpoints), "violations": len(bad), "examples": bad[:5]}


class StackSampler:
    """Where the companion's threads are, every SAMPLE_PERIOD_S: innermost frame of the
    project's packages and innermost frame overall. Samples need the GIL and the CPU, so a
    thread that holds the GIL long, or a starved process, is seen less often: shares and
    sample counts, not times."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, str, str, str]] = []
        self.sched: list[tuple[float, str, int, int]] = []  # on a CPU, waiting for one (ns)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="wire-sampler", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(SAMPLE_PERIOD_S):
            every = threading.enumerate()
            threads = [t for t in every if not t.name.startswith(BENCH_THREADS)]
            frames = sys._current_frames()
            now = time.monotonic()
            self.samples += [(now, t.name, *_where(frames[t.ident])) for t in threads
                             if t.ident in frames]
            steal = _steal_ms()
            if steal is not None:
                self.sched.append((now, "steal", steal, 0))
            for t in every:  # the bench's threads too: one of them could be the hog
                sched = _schedstat_ns(t.native_id)
                if sched is not None:
                    self.sched.append((now, t.name, *sched))

    def report(self, t0: float, t1: float, top: int = 6) -> dict[str, Any]:
        """Per thread: samples in [t0, t1) and the most frequent places (share)."""
        rows = [r for r in self.samples if t0 <= r[0] < t1]
        out: dict[str, Any] = {"sampler_ticks": len({r[0] for r in rows}),
                               "ticks_expected": int((t1 - t0) / SAMPLE_PERIOD_S)}
        for name in sorted({r[1] for r in rows}):
            mine = [r for r in rows if r[1] == name]
            out[name] = {}
            for col, key in ((2, "project"), (3, "leaf")):
                keys, counts = np.unique([r[col] for r in mine], return_counts=True)
                out[name][key] = [[str(keys[i]), round(float(counts[i]) / len(mine), 3)]
                                  for i in np.argsort(-counts)[:top]]
        return out

    def busy(self, t0: float, t1: float) -> dict[str, Any]:
        """What each thread did in [t0, t1] when it was not waiting (for one gap)."""
        rows = [r for r in self.samples
                if t0 <= r[0] <= t1 and r[3].rsplit("/", 1)[-1] not in IDLE_LEAVES]
        out: dict[str, Any] = {
            "ticks": len({r[0] for r in self.samples if t0 <= r[0] <= t1}),
            "ticks_expected": int((t1 - t0) / SAMPLE_PERIOD_S)}
        sched: dict[str, Any] = {}
        for name in sorted({r[1] for r in self.sched}):
            before = [r for r in self.sched if r[1] == name and r[0] <= t0]
            after = [r for r in self.sched if r[1] == name and r[0] >= t1]
            if before and after:  # CPU time and run-queue wait around the gap
                (ta, _, run_a, wait_a), (tb, _, run_b, wait_b) = before[-1], after[0]
                scale = 1.0 if name == "steal" else 1e-6
                sched[name] = [round(1000.0 * (tb - ta), 1), round((run_b - run_a) * scale, 1),
                               round((wait_b - wait_a) * scale, 1)]
        # per thread: span, on a CPU, waiting for one; "steal": span, hypervisor steal, 0
        out["sched_ms"] = sched
        for name in sorted({r[1] for r in rows}):
            keys, counts = np.unique([f"{r[2]} > {r[3]}" for r in rows if r[1] == name],
                                     return_counts=True)
            out[name] = [[str(keys[i]), int(counts[i])] for i in np.argsort(-counts)[:2]]
        return out


def _steal_ms() -> int | None:
    """CPU time the hypervisor took from this machine's CPUs, summed (ms, 10 ms steps),
    from /proc/stat; None where that is not available."""
    try:
        cols = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(cols[8]) * 1000 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _schedstat_ns(native_id: int | None) -> tuple[int, int] | None:
    """(time on a CPU, time runnable but waiting for one) of a thread of this process, ns,
    from /proc/self/task/ID/schedstat (Linux); None where that is not available."""
    if native_id is None:
        return None
    try:
        run, wait, _ = Path(f"/proc/self/task/{native_id}/schedstat").read_text().split()
    except (OSError, ValueError):
        return None
    return int(run), int(wait)


def _where(frame: Any) -> tuple[str, str]:
    def name(f: Any) -> str:
        parts = Path(f.f_code.co_filename).parts
        return f"{'/'.join(parts[-2:])}:{f.f_code.co_name}"

    leaf = name(frame)
    f = frame
    while f is not None:
        parts = Path(f.f_code.co_filename).parts
        if len(parts) >= 2 and parts[-2] in PROJECT_DIRS:
            return name(f), leaf
        f = f.f_back
    return leaf, leaf
