"""The wire benchmark's wire side: hostile frame kinds and their makers, the paced sender,
and the proxy that drops COMMAND_ACKs (the last two run as child processes of the bench).

Each kind names the counter of the companion that must refuse it (``ClientStats`` flattened
by :func:`flat_counters`: link counters as ``link.NAME``, tracks link as ``tracks.NAME``)
and whether it is refused once per datagram (``exact``) or at least once (garbage that
pymavlink rejects byte by byte). ``inpath`` kinds come from the autopilot's own address (the
bench injects them through its proxy); the rest from a foreign address. Frames are framed
with the simulator's fast packer (the same bytes as pymavlink, checked by the tests), so a
sender process keeps up with 50,000 frames/s. Stamps that must be fresh or in the future
read the vehicle's clock through ``clock_ms`` (autopilot ``time_boot_ms`` now).
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io.records import CLIENT_RECORD_FIELDS, ClientStats
from mavlink_io.tracks import FUTURE_TOLERANCE_S, OBSTACLE_COMPONENT
from sim_bridge.fastpack import frame

logger = logging.getLogger(__name__)

AUTOPILOT_SYSTEM = 1  # the simulator's system id
AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
OBSTACLE_IDS = range(100, 200)  # the companion's default obstacle systems
FLOOD_IDS = range(100, 160)  # 60 tracks
FAR_RING_M = 30.0  # obstacles of the fuzz and the flood stay this far from the hold point
UINT32_MAX = 0xFFFF_FFFF
HUGE_FLOAT32 = 3e38  # finite as a float32, absurd as a position


def _spec(cls: type) -> tuple[int, int, struct.Struct]:
    return cls.id, cls.crc_extra, cls.unpacker


HEARTBEAT = _spec(mavlink2.MAVLink_heartbeat_message)
LOCAL_POSITION_NED = _spec(mavlink2.MAVLink_local_position_ned_message)
ATTITUDE = _spec(mavlink2.MAVLink_attitude_message)
ATTITUDE_TARGET = _spec(mavlink2.MAVLink_attitude_target_message)
COMMAND_ACK = _spec(mavlink2.MAVLink_command_ack_message)


@dataclass(frozen=True)
class FuzzKind:
    """One kind of hostile frame and the counters (any of them) that must refuse it."""

    name: str
    counters: tuple[str, ...]
    exact: bool = True
    inpath: bool = False
    weight: float = 1.0


KINDS: tuple[FuzzKind, ...] = (
    FuzzKind("random_bytes", ("link.bad_frames", "link.unknown_frames"), exact=False,
             weight=2.0),
    FuzzKind("bad_crc", ("link.bad_frames",)),
    FuzzKind("bad_length", ("link.bad_frames", "link.unknown_frames"), exact=False),
    FuzzKind("bad_magic", ("link.bad_frames", "link.unknown_frames"), exact=False),
    FuzzKind("truncated", ("link.bad_frames",)),
    FuzzKind("spoof_heartbeat", ("link.spoofed_frames",)),
    FuzzKind("spoof_position", ("link.spoofed_frames",)),
    FuzzKind("spoof_ack", ("link.spoofed_frames",)),
    FuzzKind("spoof_attitude_target", ("link.spoofed_frames",)),
    FuzzKind("obstacle_wrong_component", ("obstacles_wrong_component",)),
    FuzzKind("obstacle_future", ("obstacles_future",)),
    FuzzKind("obstacle_nan", ("ignored_messages",)),
    FuzzKind("foreign_system", ("ignored_messages",)),
    # accepted on purpose: every obstacle id at once, far away (the track table's churn)
    FuzzKind("many_obstacle_ids", ("obstacles", "obstacles_coalesced")),
    # from the autopilot's own address: plausibility checks, not address pinning
    FuzzKind("inpath_position_huge", ("implausible_states",), inpath=True, weight=0.5),
    FuzzKind("inpath_position_nan", ("ignored_messages",), inpath=True, weight=0.5),
    FuzzKind("inpath_stamp_leap", ("implausible_states",), inpath=True, weight=0.5),
    FuzzKind("inpath_attitude_leap", ("implausible_states",), inpath=True, weight=0.5),
    FuzzKind("inpath_ack_foreign", ("acks_foreign",), inpath=True, weight=0.5),
)
KIND_BY_NAME = {k.name: k for k in KINDS}


# the flat table's prefix of each of CLIENT_RECORD_FIELDS
_NESTED = {name: "tracks" if name == "tracks_link" else name for name in CLIENT_RECORD_FIELDS}


def flat_counters(stats: ClientStats) -> dict[str, int]:
    """Every counter of a client as one flat table (links as ``link.X`` / ``tracks.X``,
    stream connections as ``transport.X``)."""
    out: dict[str, int] = {}
    for name in ClientStats.__dataclass_fields__:
        value = getattr(stats, name)
        if name in _NESTED:
            prefix = _NESTED[name]
            if value is not None:
                out.update({f"{prefix}.{k}": int(v) for k, v in vars(value).items()})
        else:
            out[name] = int(value)
    return out


def counter_delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    """Counters that changed between two :func:`flat_counters` tables."""
    return {k: v - before.get(k, 0) for k, v in after.items() if v != before.get(k, 0)}


MALFORMED_COUNTERS = ("link.bad_frames", "link.unknown_frames")


def refusal_table(sent_by_kind: dict[str, int], delta: dict[str, int]) -> dict[str, Any]:
    """Datagrams sent per refusing counter against what the counter counted.

    Exact kinds count once each; malformed frames share one row (garbage counts once per
    bad byte run, so that row must count at least what was sent). ``missing``: datagrams of
    the exact kinds, and of the malformed row, that no counter saw (lost before the parser).
    """
    rows: dict[str, dict[str, int]] = {}
    names: dict[str, tuple[str, ...]] = {}
    for kind in KINDS:
        n = sent_by_kind.get(kind.name, 0)
        malformed = kind.counters[0] in MALFORMED_COUNTERS
        key = "malformed" if malformed else "+".join(kind.counters)
        names[key] = MALFORMED_COUNTERS if malformed else kind.counters
        row = rows.setdefault(key, {"sent": 0, "counted": 0})
        row["sent"] += n
    for key, row in rows.items():
        row["counted"] = sum(delta.get(c, 0) for c in names[key])
    missing = sum(max(0, r["sent"] - r["counted"]) for r in rows.values())
    return {"rows": rows, "missing": missing}


class FrameMaker:
    """Makes the frames of each kind; ``clock_ms()`` is the vehicle's clock now."""

    def __init__(self, seed: int, clock_ms: Callable[[], float],
                 hold_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> None:
        self._rng = np.random.default_rng(seed)
        self._clock_ms = clock_ms
        self._hold = np.asarray(hold_ned_m, dtype=float)
        self._seq = 0
        self._makers: dict[str, Callable[[], bytes]] = {
            k.name: getattr(self, f"_make_{k.name}") for k in KINDS}

    def make(self, kind: str) -> bytes:
        """One datagram of ``kind`` (a name of KINDS)."""
        return self._makers[kind]()

    def draw_kinds(self, n: int) -> list[str]:
        """``n`` kind names drawn by weight."""
        w = np.array([k.weight for k in KINDS])
        idx = self._rng.choice(len(KINDS), size=n, p=w / w.sum())
        return [KINDS[i].name for i in idx]

    # ---------------------------------------------------------------- helpers
    def _frame(self, spec: tuple[int, int, struct.Struct], system: int, component: int,
               *values: float) -> bytes:
        self._seq = (self._seq + 1) % 256
        return frame(spec, self._seq, system, component, *values)

    def _now_ms(self) -> int:
        return int(min(max(self._clock_ms(), 0.0), UINT32_MAX))

    def _far_ned_m(self) -> tuple[float, float, float]:
        a = self._rng.uniform(0.0, 2.0 * math.pi)
        r = FAR_RING_M * (1.0 + 0.3 * self._rng.random())
        return (float(self._hold[0] + r * math.cos(a)), float(self._hold[1] + r * math.sin(a)),
                float(self._hold[2]))

    def _valid_autopilot_frame(self) -> bytes:
        t = self._now_ms()
        return self._frame(LOCAL_POSITION_NED, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           t, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)

    def _random_mode(self) -> int:
        main, sub = (4, 6) if self._rng.random() < 0.5 else (int(self._rng.integers(1, 8)), 0)
        return main << 16 | sub << 24

    # ------------------------------------------------------------- malformed
    def _make_random_bytes(self) -> bytes:
        return self._rng.bytes(int(self._rng.integers(1, 281)))

    def _make_bad_crc(self) -> bytes:
        data = bytearray(self._valid_autopilot_frame())
        data[-1 - int(self._rng.integers(0, 2))] ^= int(self._rng.integers(1, 256))
        return bytes(data)

    def _make_bad_length(self) -> bytes:
        data = bytearray(self._valid_autopilot_frame())
        true_len = data[1]
        wrong = int(self._rng.integers(0, 256))
        data[1] = wrong if wrong != true_len else (true_len + 1) % 256
        return bytes(data)

    def _make_bad_magic(self) -> bytes:
        data = bytearray(self._valid_autopilot_frame())
        magic = int(self._rng.integers(0, 256))
        data[0] = magic if magic not in (0xFD, 0xFE) else 0x00
        return bytes(data)

    def _make_truncated(self) -> bytes:
        data = self._valid_autopilot_frame()
        return data[: int(self._rng.integers(1, len(data)))]

    # ----------------------------------------------- valid, from a foreign address
    def _make_spoof_heartbeat(self) -> bytes:
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self._rng.random() < 0.5 else 0)
        return self._frame(HEARTBEAT, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           self._random_mode(), mavlink2.MAV_TYPE_QUADROTOR,
                           mavlink2.MAV_AUTOPILOT_PX4, base, mavlink2.MAV_STATE_ACTIVE, 3)

    def _absurd_position(self) -> tuple[float, ...]:
        choice = int(self._rng.integers(0, 3))
        t = self._now_ms()
        if choice == 0:
            return (t, HUGE_FLOAT32, -HUGE_FLOAT32, HUGE_FLOAT32, 0.0, 0.0, 0.0)
        if choice == 1:
            return (t, math.nan, 0.0, -1.0, math.nan, 0.0, 0.0)
        return (UINT32_MAX, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)

    def _make_spoof_position(self) -> bytes:
        return self._frame(LOCAL_POSITION_NED, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           *self._absurd_position())

    def _ack_to_other(self) -> tuple[float, ...]:
        other = int(self._rng.integers(2, 255))
        command = int(self._rng.choice([mavlink2.MAV_CMD_DO_SET_MODE,
                                        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM]))
        return (command, mavlink2.MAV_RESULT_DENIED, 0, 0, other,
                mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)

    def _make_spoof_ack(self) -> bytes:
        return self._frame(COMMAND_ACK, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           *self._ack_to_other())

    def _make_spoof_attitude_target(self) -> bytes:
        return self._frame(ATTITUDE_TARGET, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           self._now_ms(), 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 7)

    # ------------------------------------------------------------ obstacles
    def _obstacle(self, system: int, component: int, stamp_ms: float,
                  pos: tuple[float, float, float]) -> bytes:
        return self._frame(LOCAL_POSITION_NED, system, component, int(stamp_ms), *pos,
                           0.0, 0.0, 0.0)

    def _obstacle_id(self) -> int:
        return int(self._rng.integers(OBSTACLE_IDS.start, OBSTACLE_IDS.stop))

    def _make_obstacle_wrong_component(self) -> bytes:
        comp = int(self._rng.integers(0, 255))
        comp += comp >= OBSTACLE_COMPONENT
        return self._obstacle(self._obstacle_id(), comp, self._now_ms(), self._far_ned_m())

    def _make_obstacle_future(self) -> bytes:
        ahead_ms = 1000.0 * FUTURE_TOLERANCE_S * (2.0 + 100.0 * self._rng.random())
        stamp = min(self._now_ms() + ahead_ms, UINT32_MAX)
        return self._obstacle(self._obstacle_id(), OBSTACLE_COMPONENT, stamp, self._far_ned_m())

    def _make_obstacle_nan(self) -> bytes:
        return self._obstacle(self._obstacle_id(), OBSTACLE_COMPONENT, self._now_ms(),
                              (math.nan, 0.0, math.inf))

    def _make_foreign_system(self) -> bytes:
        sysid = int(self._rng.choice([*range(2, OBSTACLE_IDS.start),
                                      *range(OBSTACLE_IDS.stop, 255)]))
        return self._frame(LOCAL_POSITION_NED, sysid, AUTOPILOT_COMPONENT, self._now_ms(),
                           0.0, 0.0, -1.0, 0.0, 0.0, 0.0)

    def _make_many_obstacle_ids(self) -> bytes:
        return self._obstacle(self._obstacle_id(), OBSTACLE_COMPONENT, self._now_ms(),
                              self._far_ned_m())

    # ------------------------------------------------- from the autopilot's address
    def _make_inpath_position_huge(self) -> bytes:
        return self._frame(LOCAL_POSITION_NED, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           self._now_ms(), HUGE_FLOAT32, 0.0, -HUGE_FLOAT32, 0.0, 0.0, 0.0)

    def _make_inpath_position_nan(self) -> bytes:
        return self._frame(LOCAL_POSITION_NED, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           self._now_ms(), 0.0, math.nan, -1.0, 0.0, 0.0, 0.0)

    def _make_inpath_stamp_leap(self) -> bytes:
        return self._frame(LOCAL_POSITION_NED, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           UINT32_MAX, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)

    def _make_inpath_attitude_leap(self) -> bytes:
        return self._frame(ATTITUDE, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           UINT32_MAX, 0.3, -0.3, 1.0, 0.0, 0.0, 0.0)

    def _make_inpath_ack_foreign(self) -> bytes:
        return self._frame(COMMAND_ACK, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT,
                           *self._ack_to_other())


class FloodMaker:
    """Valid obstacle samples from ``ids`` in turn, far from the hold point, stamped now."""

    def __init__(self, clock_ms: Callable[[], float], ids: range = FLOOD_IDS,
                 hold_ned_m: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> None:
        self._clock_ms = clock_ms
        self._ids = ids
        angles = np.linspace(0.0, 2.0 * math.pi, len(ids), endpoint=False)
        self._pos = [(hold_ned_m[0] + FAR_RING_M * math.cos(a),
                      hold_ned_m[1] + FAR_RING_M * math.sin(a), hold_ned_m[2]) for a in angles]
        self._i = 0

    def make(self, _kind: str = "flood") -> bytes:
        k = self._i % len(self._ids)
        self._i += 1
        stamp = int(min(max(self._clock_ms(), 0.0), UINT32_MAX))
        return frame(LOCAL_POSITION_NED, self._i % 256, self._ids[k], OBSTACLE_COMPONENT,
                     stamp, *self._pos[k], 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SendReport:
    """What a paced sender sent: datagrams per kind, how long it took, failed sends."""

    sent_by_kind: dict[str, int]
    duration_s: float
    send_errors: int

    @property
    def sent(self) -> int:
        return sum(self.sent_by_kind.values())


def send_paced(make: Callable[[str], bytes], kinds: list[str], rate_hz: float,
               dest: tuple[str, int], inpath_dest: tuple[str, int] | None = None,
               stop: Callable[[], bool] = lambda: False) -> SendReport:
    """Send one datagram per entry of ``kinds`` at ``rate_hz`` (paced every millisecond)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: must be finite and > 0, got {rate_hz!r}")
    if inpath_dest is None and any(KIND_BY_NAME[k].inpath for k in set(kinds)
                                   if k in KIND_BY_NAME):
        raise ValueError("inpath_dest: needed for frames from the autopilot's address")
    sent: dict[str, int] = {}
    errors = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        t0 = time.monotonic()
        i = 0
        while i < len(kinds) and not stop():
            due = min(len(kinds), int((time.monotonic() - t0) * rate_hz) + 1)
            while i < due:
                kind = kinds[i]
                spec = KIND_BY_NAME.get(kind)
                target = inpath_dest if spec is not None and spec.inpath else dest
                try:
                    sock.sendto(make(kind), target)
                    sent[kind] = sent.get(kind, 0) + 1
                except OSError:
                    errors += 1  # ENOBUFS on a flooded loopback
                i += 1
            time.sleep(0.001)
        return SendReport(sent, time.monotonic() - t0, errors)


# ------------------------------------------------------------------ processes of the bench
@dataclass(frozen=True)
class Phase:
    """A stretch of a sender's schedule: quiet (rate 0), fuzz frames or flood samples."""

    name: str
    duration_s: float
    rate_hz: float = 0.0
    fuzz: bool = False


def _clock(offset: Any) -> Callable[[], float]:
    """Vehicle clock (ms) from a shared offset to time.monotonic (0 until it is known)."""
    def now_ms() -> float:
        value = time.monotonic() * 1000.0 + offset.value
        return value if math.isfinite(value) else 0.0
    return now_ms


def sender_process(phases: tuple[Phase, ...], dest: tuple[str, int],
                   inpath_dest: tuple[str, int], clock_offset: Any,
                   hold_ned_m: tuple[float, float, float], seed: int, go: Any,
                   conn: Any) -> None:
    """Child process: draws the schedule's frames, says "ready", waits for ``go``, sends,
    then sends back one dict per phase (monotonic start and end, datagrams per kind)."""
    clock = _clock(clock_offset)
    fuzz = FrameMaker(seed, clock, hold_ned_m)
    flood = FloodMaker(clock, hold_ned_m=hold_ned_m)
    kinds = [fuzz.draw_kinds(round(p.rate_hz * p.duration_s)) if p.fuzz
             else ["flood"] * round(p.rate_hz * p.duration_s) for p in phases]
    conn.send("ready")
    go.wait()
    out = []
    for phase, ks in zip(phases, kinds, strict=True):
        t0 = time.monotonic()
        if phase.rate_hz > 0:
            rep = send_paced(fuzz.make if phase.fuzz else flood.make, ks, phase.rate_hz,
                             dest, inpath_dest)
            sent_by_kind, errors = rep.sent_by_kind, rep.send_errors
        else:
            time.sleep(phase.duration_s)
            sent_by_kind, errors = {}, 0
        t1 = time.monotonic()
        out.append({"name": phase.name, "t0": t0, "t1": t1, "duration_s": t1 - t0,
                    "sent": sum(sent_by_kind.values()), "sent_by_kind": sent_by_kind,
                    "send_errors": errors})
    conn.send(out)


MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_COMMAND_ACK = mavlink2.MAVLINK_MSG_ID_COMMAND_ACK
MSG_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
MSG_SET_ATTITUDE_TARGET = mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
