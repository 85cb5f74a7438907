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
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import CompanionConfig
from companion.demo import percentiles
from companion.runner import POWER_OFF_REASON
from companion.wire_flight import (
    STATS_PERIOD_S,
    Flight,
    FlightSpec,
    start_sender,
)
from companion.wire_fuzz import (
    KINDS,
    MALFORMED_COUNTERS,
    Phase,
    counter_delta,
    refusal_table,
)
from companion.wire_measure import (
    box_violations,
    gap_stats_ms,
    largest_gaps,
    rate_hz,
)

logger = logging.getLogger(__name__)

SETPOINT_RATE_TARGET_HZ = 19.0
GAP_TARGET_MS = 100.0
STARTUP_TAIL_S = 1.0  # the start-up window ends this long after the last engagement ACK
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
                 and "stop requested" not in t.reason and t.reason != POWER_OFF_REASON),
                None)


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


REFUSAL_COUNTERS = frozenset({c for k in KINDS for c in k.counters} | set(MALFORMED_COUNTERS))
SETTLE_MAX_S = 3.0


def _settled_at(flight: Flight) -> float:
    """When the refusal counters stopped moving after the fuzz: the companion's reader has
    parsed what its socket held (on a loaded machine it lags the sender by up to seconds,
    and a frame still queued is neither counted nor a kernel drop). At most SETTLE_MAX_S."""
    end = time.monotonic() + SETTLE_MAX_S
    last: dict[str, int] | None = None
    while time.monotonic() < end:
        time.sleep(2.0 * STATS_PERIOD_S)
        now = flight.stats_at(time.monotonic())
        cur = {k: now.get(k, 0) for k in REFUSAL_COUNTERS}
        if cur == last:
            break
        last = cur
    return time.monotonic()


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
        state_end = (flight.runner.safety.state.name, flight.client.mode)
        t_end = _settled_at(flight)
    finally:
        out = flight.finish()
    by_phase = {p["name"]: p for p in sent}
    fz = by_phase["fuzz"]
    before = flight.stats_at(fz["t0"])
    after = flight.stats_at(t_end)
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
    planner.wait_ready()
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
