"""One wall-clock flight of the wire benchmark: the companion in this process, the simulator
and the recording proxy as child processes, the hostile sender on demand."""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion import config as cfgmod
from companion.config import CompanionConfig
from companion.demo import free_udp_port, load_scenario
from companion.wire_fuzz import (
    Phase,
    flat_counters,
    sender_process,
)
from companion.wire_measure import (
    RUNNER_THREAD,
    StackSampler,
    udp_drops,
)
from companion.wire_proxy import proxy_process

logger = logging.getLogger(__name__)

STATS_PERIOD_S = 0.25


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
            self.result = self.runner.run(self.stop, ended=self.sim_finished.is_set)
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
