"""Wire benchmark: the companion on the wall clock against the simulator, under hostile input.

``python -m companion.wire_bench --json [--quick]`` flies the companion (this process: its
runner, reader and heartbeat threads, as in ``companion run``) against ``python -m
sim_bridge`` in real time, through a proxy process that records every SET_ATTITUDE_TARGET
the simulator is sent and can drop COMMAND_ACKs. It prints one JSON object:

- ``fuzz``: hostile frames (``companion.wire_fuzz.KINDS``) at a vehicle holding in OFFBOARD:
  crashes, setpoint rate and gaps, commands outside the input box, refusal counters per kind
  against what was sent, the flight's state and hold error; the quiet seconds before the
  fuzz are the anchor.
- ``ack_loss``: start-up from the ground (OFFBOARD, then arm) with the first 0, 1, 2
  COMMAND_ACKs per command id dropped: the largest gap between setpoints.
- ``track_flood``: obstacle samples at 5k and 50k per second from 60 ids on the tracks link:
  setpoint rate, cycle time, intake counters and where the threads spend their time (stack
  samples), against a quiet anchor phase of the same flight.

Numbers depend on the machine and its load: ``os.getloadavg()`` is printed with each part.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.demo import free_udp_port, load_scenario, percentiles
from companion.wire_fuzz import (
    Phase,
    counter_delta,
    flat_counters,
    proxy_process,
    refusal_table,
    sender_process,
)
from mavlink_io.autopilot import TYPE_MASK_ATTITUDE_THRUST

logger = logging.getLogger(__name__)

SETPOINT_RATE_TARGET_HZ = 19.0
GAP_TARGET_MS = 100.0
STARTUP_TAIL_S = 1.0  # the start-up window ends this long after the last engagement ACK
STATS_PERIOD_S = 0.25
SAMPLE_PERIOD_S = 0.005  # stack samples of the companion's threads during the flood
QUAT_NORM_TOLERANCE = 1e-3  # a setpoint's quaternion further from unit is out of the box
BOX_TOLERANCE_RAD = 1e-4  # float32 on the wire
PROJECT_DIRS = ("companion", "perception", "planner", "mavlink_io")
RUNNER_THREAD = "wire-runner"
BENCH_THREADS = ("wire-sampler", "wire-stats", "wire-sim-watch", "MainThread")  # not sampled
# innermost frames of a thread that waits (Event/Condition, recvfrom, an idle worker)
IDLE_LEAVES = frozenset({"threading.py:wait", "threading.py:wait_for", "link.py:_run",
                         "thread.py:_worker"})
ACK_FLIGHT_S = 3.0  # seconds flown after OFFBOARD in each start-up flight
FUZZ_RATE_HZ = 5000.0
FLIGHT_ATTEMPTS = 3  # a flight that fails safe before its load starts is flown again
FLOOD_RATES_HZ = (5000.0, 50000.0)
GROUND_SCENARIO = """name = "ground"
description = "On the ground at the origin, for the start-up (OFFBOARD, arm, take-off)."
duration_s = 30.0
vehicle_radius_m = 0.1

[vehicle]
pos_ned_m = [0.0, 0.0, 0.0]
yaw_rad = 0.0
"""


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


@dataclass(frozen=True)
class FlightSpec:
    scenario: str  # a scenario name or a TOML file
    drop_acks: int = 0
    tracks: bool = False
    start_on_ground: bool = False
    sim_duration_s: float = 600.0  # the bench stops the simulator itself
    stale_state_s: float | None = None  # the companion's stale-state limit (None: its default)


class Flight:
    """The companion in this process, the simulator and the proxy as child processes."""

    def __init__(self, spec: FlightSpec, planner: Any, out_dir: Path) -> None:
        from companion.controller import Controller
        from companion.flightlog import FlightLog
        from companion.runner import Runner
        from mavlink_io.autopilot import AutopilotClient
        from mavlink_io.link import MavlinkLink

        out_dir.mkdir(parents=True, exist_ok=True)
        scenario = load_scenario(spec.scenario)
        self.hold_ned_m = (0.0, 0.0, -1.0) if spec.start_on_ground else scenario.hold_ned_m
        self.cfg = cfgmod.replace(
            CompanionConfig(), mission={"hold_ned_m": self.hold_ned_m},
            link={"connect": "udpin:127.0.0.1:0", "cycle_clock": "wall",
                  "tracks": "udpin:127.0.0.1:0" if spec.tracks else None},
            arm=spec.start_on_ground)
        if spec.stale_state_s is not None:
            self.cfg = cfgmod.replace(self.cfg, safety={"stale_state_s": spec.stale_state_s})
        self.controller = Controller(self.cfg, planner=planner)
        lk = self.cfg.link
        link = MavlinkLink(lk.connect, name="autopilot")
        self.tracks_link = MavlinkLink(lk.tracks, name="tracks") if lk.tracks else None
        self.client = AutopilotClient(
            link, tracks_link=self.tracks_link, tracks_clock=lk.tracks_clock,
            obstacle_sysids=range(lk.obstacle_sysid_min, lk.obstacle_sysid_max + 1))
        self.log_path = out_dir / "flight.csv"
        self.log = FlightLog(self.log_path, horizon_steps=self.controller.pcfg.horizon_steps,
                             meta={"scenario": scenario.name, "bench": "wire"})
        self.runner = Runner(self.controller, self.client, self.log)
        self.sent_mono: list[float] = []  # when the companion sent each setpoint
        send = self.client.send_attitude_target

        def timed_send(*args: Any, **kwargs: Any) -> bool:
            self.sent_mono.append(time.monotonic())
            return send(*args, **kwargs)

        self.client.send_attitude_target = timed_send  # type: ignore[method-assign]
        ctx = mp.get_context("spawn")
        self.ctx = ctx
        self.clock_offset = ctx.Value("d", float("nan"))  # vehicle ms minus monotonic ms
        self.sim_port = free_udp_port()
        self._proxy_conn, child = ctx.Pipe()
        self._proxy_stop = ctx.Event()
        self.proxy = ctx.Process(target=proxy_process, name="wire-proxy", args=(
            ("127.0.0.1", self.sim_port), ("127.0.0.1", self.client.link.local_address[1]),
            spec.drop_acks, self.clock_offset, self._proxy_stop, child), daemon=True)
        self.proxy.start()
        if not self._proxy_conn.poll(30.0):
            raise RuntimeError("the proxy process did not start")
        self.proxy_ports: dict[str, int] = self._proxy_conn.recv()
        self.summary_path = out_dir / "sim_summary.json"
        cmd = [sys.executable, "-m", "sim_bridge", "--scenario", str(scenario.path),
               "--bind", f"127.0.0.1:{self.sim_port}",
               "--target", f"127.0.0.1:{self.proxy_ports['sim_side']}",
               "--duration", str(spec.sim_duration_s), "--summary-json", str(self.summary_path),
               "--max-wall-s", str(spec.sim_duration_s + 60.0)]
        self._sim_log = (out_dir / "sim.log").open("w", encoding="utf-8")
        self.sim = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._sim_log)
        self.sim_finished = threading.Event()
        threading.Thread(target=self._watch_sim, name="wire-sim-watch", daemon=True).start()
        if spec.start_on_ground:
            try:
                self._disarm_sim()
            except RuntimeError:
                self.sim.kill()
                self._proxy_stop.set()
                self.client.close()
                raise
        self.stop = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._fly, name=RUNNER_THREAD, daemon=True)
        self.sampler = StackSampler()
        self.sampler.start()
        self.samples: list[tuple[float, dict[str, int], str, str]] = []
        self.thread.start()
        self._stats_stop = threading.Event()
        self._stats = threading.Thread(target=self._sample_stats, name="wire-stats",
                                       daemon=True)
        self._stats.start()

    def _watch_sim(self) -> None:
        self.sim.wait()
        self.sim_finished.set()

    def _disarm_sim(self) -> None:
        """The simulator starts armed: disarm it on the ground, so the companion arms it."""
        from pymavlink.dialects.v20 import common as mavlink2

        mav = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)
        parser = mavlink2.MAVLink(None)
        msg = mavlink2.MAVLink_command_long_message(
            1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0)
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.2)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                sock.sendto(msg.pack(mav), ("127.0.0.1", self.sim_port))
                end = time.monotonic() + 0.3
                while time.monotonic() < end:
                    try:
                        data, _ = sock.recvfrom(65535)
                    except TimeoutError:
                        break
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "COMMAND_ACK" and m.command == msg.command:
                            if m.result != mavlink2.MAV_RESULT_ACCEPTED:
                                raise RuntimeError(f"simulator refused to disarm ({m.result})")
                            return
        raise RuntimeError("simulator did not answer the disarm command")

    def _fly(self) -> None:
        try:
            self.result = self.runner.run(self.stop, sim_finished=self.sim_finished)
        except BaseException as exc:  # counted as a crash by the bench
            self.error = exc
            logger.exception("runner failed")

    def _sample_stats(self) -> None:
        links = {"autopilot": self.client.link,
                 **({"tracks": self.tracks_link} if self.tracks_link is not None else {})}
        while not self._stats_stop.is_set():  # the links count on after the runner ended
            counters = flat_counters(self.client.stats())
            for name, link in links.items():
                drops = udp_drops(link.local_address[1])
                if drops is not None:
                    counters[f"kernel.{name}_drops"] = drops
            self.samples.append((time.monotonic(), counters, self.runner.safety.state.name,
                                 self.client.mode))
            self._stats_stop.wait(STATS_PERIOD_S)

    # ---------------------------------------------------------------- use
    def wait_offboard(self, timeout_s: float = 60.0) -> bool:
        from companion.safety import FlightState

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.thread.is_alive():
            if self.runner.safety.state == FlightState.OFFBOARD \
                    and self.client.mode == "OFFBOARD":
                return True
            time.sleep(0.05)
        return False

    def stats_at(self, t_mono: float) -> dict[str, int]:
        """The counters of the last sample at or before ``t_mono``."""
        best = self.samples[0][1] if self.samples else {}
        for t, counters, _, _ in self.samples:
            if t > t_mono:
                break
            best = counters
        return best

    def finish(self) -> dict[str, Any]:
        """Stop the companion (it asks for HOLD), then the simulator and the proxy."""
        self.stop.set()
        self.thread.join(timeout=30.0)
        self.sampler.stop()
        self._stats_stop.set()
        self._stats.join()
        if self.sim.poll() is None:
            self.sim.send_signal(signal.SIGINT)
        try:
            self.sim.wait(timeout=20.0)
        except subprocess.TimeoutExpired:
            self.sim.kill()
            self.sim.wait()
        self._proxy_stop.set()
        proxy = self._proxy_conn.recv() if self._proxy_conn.poll(30.0) else {}
        self.proxy.join(timeout=10.0)
        stats = self.client.stats()
        alive = {t.name for t in threading.enumerate() if t.is_alive()}
        readers_alive = all(f"mavlink-rx {n}" in alive for n in (
            "autopilot", *(("tracks",) if self.tracks_link is not None else ())))
        self.log.close(self.runner.safety.transitions)
        self.controller.close()
        self.client.close()
        self._sim_log.close()
        sim = json.loads(self.summary_path.read_text()) if self.summary_path.is_file() else {}
        res = self.result
        return {"proxy": proxy, "sim": sim, "stats": flat_counters(stats),
                "result": res, "readers_alive": readers_alive,
                "crashed": self.error is not None or res is None
                or res.outcome == "internal_error" or not readers_alive,
                "sim_exit_code": self.sim.returncode}


def start_sender(flight: Flight, phases: tuple[Phase, ...], dest_port: int, seed: int
                 ) -> tuple[Any, Any, Any]:
    """A sender process, ready (its frames made) but waiting for ``go``."""
    conn, child = flight.ctx.Pipe()
    go = flight.ctx.Event()
    proc = flight.ctx.Process(target=sender_process, name="wire-sender", daemon=True, args=(
        phases, ("127.0.0.1", dest_port), ("127.0.0.1", flight.proxy_ports["inject"]),
        flight.clock_offset, flight.hold_ned_m, seed, go, child))
    proc.start()
    if not conn.poll(60.0) or conn.recv() != "ready":
        raise RuntimeError("the sender process did not get ready")
    return proc, go, conn


def _window(proxy: dict[str, Any], t0: float, t1: float, hold: np.ndarray,
            sent_mono: list[float]) -> dict[str, Any]:
    """Setpoint rate and gaps at the proxy (the simulator's side) and at the companion's
    send, and the hold error, between two monotonic instants."""
    sp = np.asarray(proxy["setpoints"], dtype=float).reshape(-1, 8)
    t = sp[:, 0]
    pos = np.asarray(proxy["positions"], dtype=float).reshape(-1, 5)
    sel = pos[(pos[:, 0] >= t0) & (pos[:, 0] < t1)]
    horiz = np.hypot(sel[:, 2] - hold[0], sel[:, 3] - hold[1]).tolist()
    vert = np.abs(sel[:, 4] - hold[2]).tolist()
    in_win = (t >= t0) & (t < t1)
    sent = np.asarray(sent_mono, dtype=float)
    return {"duration_s": round(t1 - t0, 2), "setpoint_rate_hz": rate_hz(t, t0, t1),
            "setpoint_gap_ms": gap_stats_ms(t[in_win]),
            "send_gap_ms": gap_stats_ms(sent[(sent >= t0) & (sent < t1)]),
            "hold_error_horizontal_m": percentiles(horiz),
            "hold_error_vertical_m": percentiles(vert)}


def _ending(out: dict[str, Any]) -> dict[str, Any]:
    """How the companion's run ended: outcome, reason and its safety transitions."""
    res = out["result"]
    if res is None:
        return {"outcome": None, "reason": None, "transitions": []}
    return {"outcome": res.outcome, "reason": res.reason,
            "transitions": [f"{t.source.name} -> {t.target.name}: {t.reason}"
                            for t in res.transitions]}


def _mode_at(proxy: dict[str, Any], t: float) -> str | None:
    """The simulator's mode from its last heartbeat before ``t``."""
    from mavlink_io.px4 import px4_mode_name

    hb = [h for h in proxy["heartbeats"] if h[0] <= t]
    return px4_mode_name(int(hb[-1][1]), int(hb[-1][2])) if hb else None


def _left_offboard_s(out: dict[str, Any]) -> float | None:
    """When (monotonic) the companion left OFFBOARD, None if it never did on its own."""
    res = out["result"]
    if res is None:
        return None
    return next((t.monotonic_s for t in res.transitions if t.source.name == "OFFBOARD"
                 and "stop requested" not in t.reason), None)


def retried(fly: Any, attempts: int = FLIGHT_ATTEMPTS) -> dict[str, Any]:
    """``fly(attempt)`` until its companion is still in OFFBOARD when the load starts (a
    flight that fails safe in its quiet anchor measures nothing); the attempts that did
    not count are listed with how they ended."""
    void = []
    for attempt in range(attempts):
        out = fly(attempt)
        left = out.pop("_left_offboard_s")
        if left is None or left >= out.pop("_load_t0"):
            return {**out, "void_attempts": void}
        void.append(out["run"])
    return {**out, "void_attempts": void[:-1]}


def part_fuzz(planner: Any, tmp: Path, n_frames: int, quiet_s: float,
              stale_state_s: float | None = None) -> dict[str, Any]:
    spec = FlightSpec("hover", stale_state_s=stale_state_s)
    return retried(lambda i: _fuzz_flight(planner, tmp / f"fuzz-{i}", spec, n_frames, quiet_s))


def _fuzz_flight(planner: Any, out_dir: Path, spec: FlightSpec, n_frames: int,
                 quiet_s: float) -> dict[str, Any]:
    flight = Flight(spec, planner, out_dir)
    try:
        if not flight.wait_offboard():
            raise RuntimeError("the fuzz flight never reached OFFBOARD")
        phases = (Phase("quiet", quiet_s), Phase("fuzz", n_frames / FUZZ_RATE_HZ,
                                                  FUZZ_RATE_HZ, fuzz=True),
                  Phase("after", quiet_s))
        proc, go, conn = start_sender(flight, phases, flight.client.link.local_address[1], 7)
        go.set()
        sent = conn.recv() if conn.poll(600.0) else []
        proc.join(timeout=10.0)
        t_end = time.monotonic()
        state_end = (flight.runner.safety.state.name, flight.client.mode)
    finally:
        out = flight.finish()
    by_phase = {p["name"]: p for p in sent}
    fz = by_phase["fuzz"]
    before = flight.stats_at(fz["t0"])
    after = flight.stats_at(by_phase["after"]["t0"] + quiet_s - STATS_PERIOD_S)
    delta = counter_delta(after, before)
    table = refusal_table(fz["sent_by_kind"], delta)
    hold = np.asarray(flight.hold_ned_m)
    box = box_violations(out["proxy"]["setpoints"], flight.controller.pcfg)
    return {
        "loadavg": os.getloadavg(), "frames_sent": sum(fz["sent_by_kind"].values()),
        "send_rate_hz": round(sum(fz["sent_by_kind"].values()) / fz["duration_s"], 1),
        "send_errors": fz["send_errors"], "sent_by_kind": fz["sent_by_kind"],
        "refusals": table["rows"], "refusals_missing": table["missing"],
        "kernel_drops": delta.get("kernel.autopilot_drops", 0)
        if "kernel.autopilot_drops" in after else None,
        "counter_delta": delta, "crashed": out["crashed"], "run": _ending(out),
        "callback_errors": out["stats"].get("link.callback_errors", 0),
        "commands_checked": box["checked"], "commands_out_of_box": box["violations"],
        "sim_setpoints_rejected": out["sim"].get("frames", {}).get("setpoints_rejected"),
        "state_at_fuzz_end": {"companion": state_end[0], "companion_sees": state_end[1],
                              "simulator": _mode_at(out["proxy"], t_end)},
        "sim_events": out["sim"].get("events", []),
        "anchor": _window(out["proxy"], by_phase["quiet"]["t0"], by_phase["quiet"]["t1"], hold,
                          flight.sent_mono),
        "during": _window(out["proxy"], fz["t0"], fz["t1"], hold, flight.sent_mono),
        "after": _window(out["proxy"], by_phase["after"]["t0"], by_phase["after"]["t1"], hold,
                         flight.sent_mono),
        "targets": {"setpoint_rate_hz_min": SETPOINT_RATE_TARGET_HZ, "out_of_box": 0,
                    "crashes": 0},
        "_left_offboard_s": _left_offboard_s(out), "_load_t0": fz["t0"],
    }


def _ack_flight(planner: Any, ground: Path, out_dir: Path, n: int) -> dict[str, Any]:
    """One start-up from the ground with the first ``n`` ACKs per command id dropped."""
    from pymavlink.dialects.v20 import common as mavlink2

    engage = (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)
    flight = Flight(FlightSpec(str(ground), drop_acks=n, start_on_ground=True), planner,
                    out_dir)
    try:
        if flight.wait_offboard():
            flight.sim_finished.wait(timeout=ACK_FLIGHT_S)  # the companion stops it first
    finally:
        out = flight.finish()
    proxy, res = out["proxy"], out["result"]
    t = np.asarray(proxy["setpoints"], dtype=float).reshape(-1, 8)[:, 0]
    answered = [next((a[0] for a in proxy["acks"] if a[1] == c and not a[3]), None)
                for c in engage]  # the first ACK that got through, per command
    t_end = max((a for a in answered if a is not None),
                default=float(t[-1]) if len(t) else 0.0) + STARTUP_TAIL_S
    startup = t[t <= t_end]
    sent = np.asarray(flight.sent_mono)
    events = [(c[0], f"COMMAND_LONG {c[1]} try {c[2] + 1}") for c in proxy["commands"]] + [
        (a[0], f"ACK {a[1]} {'dropped' if a[3] else 'passed'}") for a in proxy["acks"]]
    return {
        "startup_gaps_ms": (np.diff(startup) * 1000.0).tolist(),
        "send_gaps_ms": (np.diff(sent[(sent >= startup[0] - 0.1) & (sent <= t_end)])
                         * 1000.0).tolist() if len(startup) else [],
        "startup_s": round(float(t_end - startup[0]), 2) if len(startup) else None,
        "acks_dropped": proxy["acks_dropped"],
        "command_retries": out["stats"].get("command_retries"),
        "largest_gap": largest_gaps(startup, events, float(t[0]) if len(t) else 0.0,
                                    flight.sampler, flight.sent_mono, top=1),
        "engaged": res is not None and any(tr.target.name == "OFFBOARD"
                                           for tr in res.transitions),
        "armed_by_companion": any(e.endswith(" armed") for e in out["sim"].get("events", [])),
        "crashed": out["crashed"], "outcome": None if res is None else res.outcome,
        "reason": None if res is None else res.reason}


def part_ack_loss(planner: Any, tmp: Path, drops: tuple[int, ...], repeats: int
                  ) -> dict[str, Any]:
    ground = tmp / "ground.toml"
    ground.write_text(GROUND_SCENARIO, encoding="utf-8")
    out: dict[str, Any] = {"repeats": repeats, "target_gap_ms_max": GAP_TARGET_MS}
    for n in drops:
        runs = [_ack_flight(planner, ground, tmp / f"ack-{n}-{r}", n) for r in range(repeats)]
        gaps = [g for r in runs for g in r.pop("startup_gaps_ms")]
        sent = [g for r in runs for g in r.pop("send_gaps_ms")]
        out[f"drop_{n}"] = {
            "startup_setpoint_gap_ms": {**percentiles(gaps), "n": len(gaps)},
            "startup_send_gap_ms": {**percentiles(sent), "n": len(sent)},
            "max_gap_ms_per_run": [r["largest_gap"][0]["gap_ms"] if r["largest_gap"] else None
                                   for r in runs],
            "over_target_runs": sum(1 for r in runs if r["largest_gap"]
                                    and r["largest_gap"][0]["gap_ms"] > GAP_TARGET_MS),
            "runs": runs}
    out["loadavg"] = os.getloadavg()
    return out


def _cycles_by_time(flight: Flight, result: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cycle: vehicle time (s), cycle time (solve + loop, ms), perception time (ms)."""
    log = np.genfromtxt(flight.log_path, delimiter=",", names=True,
                        usecols=("time_s", "perception_ms", "solve_ms"))
    t = np.atleast_1d(log["time_s"])
    perception = np.atleast_1d(log["perception_ms"])
    solve = np.asarray(result.solve_ms) if result is not None else np.zeros(0)
    over = np.asarray(result.overhead_ms) if result is not None else np.zeros(0)
    cycle = solve + over if len(solve) == len(t) else np.full(len(t), np.nan)
    return t, cycle, perception


def part_flood(planner: Any, tmp: Path, phase_s: float) -> dict[str, Any]:
    return retried(lambda i: _flood_flight(planner, tmp / f"flood-{i}", phase_s))


def _flood_flight(planner: Any, out_dir: Path, phase_s: float) -> dict[str, Any]:
    flight = Flight(FlightSpec("hover", tracks=True), planner, out_dir)
    try:
        if not flight.wait_offboard():
            raise RuntimeError("the flood flight never reached OFFBOARD")
        phases = (Phase("anchor", phase_s),
                  *(p for r in FLOOD_RATES_HZ for p in (
                      Phase(f"flood_{int(r)}", phase_s, r), Phase(f"pause_{int(r)}", 2.0))))
        assert flight.tracks_link is not None
        tracks_port = flight.tracks_link.local_address[1]
        proc, go, conn = start_sender(flight, phases, tracks_port, 11)
        go.set()
        sent = conn.recv() if conn.poll(600.0) else []
        proc.join(timeout=10.0)
        offset_ms = flight.clock_offset.value
    finally:
        out = flight.finish()
    t_cyc, cycle_ms, perception_ms = _cycles_by_time(flight, out["result"])
    hold = np.asarray(flight.hold_ned_m)
    phases_out = {}
    for p in sent:
        if p["name"].startswith("pause"):
            continue
        v0, v1 = (p["t0"] * 1000.0 + offset_ms) / 1000.0, (p["t1"] * 1000.0 + offset_ms) / 1000.0
        sel = (t_cyc >= v0) & (t_cyc < v1)
        delta = counter_delta(flight.stats_at(p["t1"]), flight.stats_at(p["t0"]))
        phases_out[p["name"]] = {
            **_window(out["proxy"], p["t0"], p["t1"], hold, flight.sent_mono),
            "samples_sent": p["sent"], "send_rate_hz": round(p["sent"] / p["duration_s"], 1),
            "cycle_ms": percentiles(cycle_ms[sel][np.isfinite(cycle_ms[sel])].tolist()),
            "perception_ms": percentiles(perception_ms[sel].tolist()),
            "cycles": int(np.count_nonzero(sel)),
            "samples_per_cycle": round(delta.get("obstacles", 0) / max(1, np.count_nonzero(sel)),
                                       1),
            "kernel_drops": delta.get("kernel.tracks_drops", 0)
            if "kernel.tracks_drops" in flight.stats_at(p["t1"]) else None,
            "tracks_link": {k: v for k, v in delta.items()
                            if k.startswith("tracks.") or k.startswith("obstacles")},
            "profile": flight.sampler.report(p["t0"], p["t1"]),
        }
    return {"loadavg": os.getloadavg(), "ids": 60, "phases": phases_out,
            "crashed": out["crashed"], "run": _ending(out),
            "sim_events": out["sim"].get("events", []),
            "targets": {"setpoint_rate_hz_min": SETPOINT_RATE_TARGET_HZ},
            "_left_offboard_s": _left_offboard_s(out),
            "_load_t0": next((p["t0"] for p in sent if p["name"] != "anchor"), 0.0)}


def run(quick: bool = False, parts: tuple[str, ...] = ("fuzz", "ack_loss", "track_flood")
        ) -> dict[str, Any]:
    from companion.controller import planner_config
    from planner import Planner

    t0 = time.monotonic()
    planner = Planner(planner_config(CompanionConfig()))
    out: dict[str, Any] = {"quick": quick, "loadavg_start": os.getloadavg(),
                           "planner_build_s": round(time.monotonic() - t0, 2)}
    with tempfile.TemporaryDirectory(prefix="wire-bench-") as tmp_name:
        tmp = Path(tmp_name)
        if "fuzz" in parts:
            out["fuzz"] = part_fuzz(planner, tmp, 5_000 if quick else 100_000,
                                    1.5 if quick else 3.0)
        if "ack_loss" in parts:
            out["ack_loss"] = part_ack_loss(planner, tmp, (0, 1, 2), 1 if quick else 5)
        if "track_flood" in parts:
            out["track_flood"] = part_flood(planner, tmp, 2.0 if quick else 8.0)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.wire_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object (default)")
    p.add_argument("--quick", action="store_true", help="small counts: under a minute")
    p.add_argument("--part", action="append", choices=("fuzz", "ack_loss", "track_flood"),
                   help="only these parts (repeatable)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    out = run(args.quick, tuple(args.part or ("fuzz", "ack_loss", "track_flood")))
    sys.stdout.write(json.dumps(out, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
