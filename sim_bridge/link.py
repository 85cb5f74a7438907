"""UDP transport with seeded link faults, and robust MAVLink v2 decoding.

Faults are counted in simulated time: an outgoing datagram is released when
the simulation clock reaches its delivery time, an incoming message is handed
to the autopilot when the clock reaches its arrival time plus the delay.
Outgoing draws come from a seeded generator (the simulator's own output order
is deterministic); incoming draws are keyed by the message content and its
occurrence count, so they do not depend on how a peer's heartbeats interleave.
"""

from __future__ import annotations

import hashlib
import heapq
import logging
import math
import socket
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.signing import require_signatures

logger = logging.getLogger(__name__)

Address = tuple[str, int]


def parse_hostport(text: str, default_host: str = "127.0.0.1") -> Address:
    """Parse ``HOST:PORT`` or ``PORT`` into an address tuple."""
    host, sep, port_text = str(text).rpartition(":")
    if not sep:
        host, port_text = default_host, str(text)
    try:
        port = int(port_text)
    except ValueError as exc:
        raise ValueError(f"address must be HOST:PORT or PORT, got {text!r}") from exc
    if not 0 <= port <= 65535:
        raise ValueError(f"port out of range in {text!r}")
    return (host or default_host, port)


@dataclass(frozen=True)
class FaultConfig:
    """Link faults of one direction."""

    loss: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.loss) and 0.0 <= self.loss <= 1.0):
            raise ValueError(f"loss must be in [0, 1], got {self.loss!r}")
        for name in ("latency_ms", "jitter_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")

    @property
    def active(self) -> bool:
        return self.loss > 0.0 or self.latency_ms > 0.0 or self.jitter_ms > 0.0


@dataclass
class LinkStats:
    received: int = 0
    rejected: int = 0
    rejected_reasons: dict[str, int] = field(default_factory=dict)
    in_dropped: int = 0
    out_sent: int = 0
    out_dropped: int = 0

    def reject(self, reason: str) -> None:
        self.rejected += 1
        self.rejected_reasons[reason] = self.rejected_reasons.get(reason, 0) + 1


MAVLINK2_STX = 0xFD


def frame_content(frame: bytes) -> bytes:
    """A frame's header and payload without the sequence number, and so without the
    checksum and signature, which cover it."""
    if frame[:1] == bytes((MAVLINK2_STX,)) and len(frame) >= 10:
        return frame[:4] + frame[5:10 + frame[1]]  # STX len incompat compat | sys comp id3
    return frame[:2] + frame[3:6 + frame[1]] if len(frame) >= 6 else frame  # MAVLink 1


class ContentDraws:
    """Two seeded uniforms per message, keyed by its content (:func:`frame_content`) and
    how often that content came before: a message's fate does not depend on how many
    others (repeats, heartbeats on the wall clock) went before it, so a seeded run loses
    and delays the same messages every time."""

    def __init__(self, seed: int, salt: bytes = b"") -> None:
        self._seed = int(seed).to_bytes(8, "little", signed=True) + salt
        self._occurrences: dict[bytes, int] = {}

    def uniforms(self, frame: bytes) -> tuple[float, float]:
        key = frame_content(frame)
        n = self._occurrences.get(key, 0)
        self._occurrences[key] = n + 1
        digest = hashlib.blake2b(key + n.to_bytes(4, "little") + self._seed,
                                 digest_size=16).digest()
        return (int.from_bytes(digest[:8], "little") / 2.0**64,
                int.from_bytes(digest[8:], "little") / 2.0**64)


class OutboundQueue:
    """Datagrams (unsigned frames) waiting for their (simulated) delivery time."""

    def __init__(self, faults: FaultConfig, seed: int, stats: LinkStats) -> None:
        self.faults = faults
        self.stats = stats
        self._draws = ContentDraws(seed, b"out")
        self._heap: list[tuple[int, int, socket.socket, bytes, tuple[Address, ...]]] = []
        self._seq = 0

    def push(self, t_us: int, sock: socket.socket, data: bytes,
             addrs: tuple[Address, ...]) -> None:
        f = self.faults
        delay_us = 0
        if f.active:
            u_loss, u_jit = self._draws.uniforms(data)
            if u_loss < f.loss:
                self.stats.out_dropped += 1
                return
            delay_us = round(1000.0 * (f.latency_ms + f.jitter_ms * u_jit))
        self._seq += 1
        heapq.heappush(self._heap, (t_us + delay_us, self._seq, sock, data, addrs))

    def pop_due(self, t_us: int) -> list[tuple[socket.socket, bytes, tuple[Address, ...]]]:
        out = []
        while self._heap and self._heap[0][0] <= t_us:
            _, _, sock, data, addrs = heapq.heappop(self._heap)
            out.append((sock, data, addrs))
        return out


def send_datagram(sock: socket.socket, data: bytes, addrs: tuple[Address, ...],
                  stats: LinkStats) -> None:
    for addr in addrs:
        try:
            sock.sendto(data, addr)
            stats.out_sent += 1
        except OSError as exc:  # e.g. ECONNREFUSED from a closed peer port
            logger.debug("send to %s failed: %s", addr, exc)


class InboundFaults:
    """Seeded, content-keyed loss and delay for received messages."""

    def __init__(self, faults: FaultConfig, seed: int) -> None:
        self.faults = faults
        self._draws = ContentDraws(seed)

    def _uniforms(self, msg: mavlink2.MAVLink_message) -> tuple[float, float]:
        return self._draws.uniforms(bytes(msg.get_msgbuf()))

    def delay_us(self, msg: mavlink2.MAVLink_message) -> int | None:
        """Delay for this message in microseconds, or None when it is lost."""
        f = self.faults
        if not f.active:
            return 0
        u_loss, u_jit = self._uniforms(msg)
        if u_loss < f.loss:
            return None
        return round(1000.0 * (f.latency_ms + f.jitter_ms * u_jit))


class MavlinkDecoder:
    """Decodes one datagram at a time; garbage and truncated frames are counted."""

    def __init__(self, stats: LinkStats, secret: bytes | None = None) -> None:
        self.stats = stats
        self._secret = secret
        self._mav = self._new()

    def _new(self) -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        if self._secret is not None:
            require_signatures(mav, self._secret)
        return mav

    def decode(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        msgs: list[mavlink2.MAVLink_message] = []
        try:
            parsed = self._mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises a variety of errors on garbage
            self.stats.reject(f"decode_error:{type(exc).__name__}")
            self._mav = self._new()
            return msgs
        for m in parsed:
            if isinstance(m, mavlink2.MAVLink_bad_data):
                text = str(getattr(m, "reason", "bad_data"))
                reason = "bad_signature" if text == "Invalid signature" else \
                    text.split(" ")[0].lower()
                self.stats.reject(reason or "bad_data")
            else:
                self.stats.received += 1
                msgs.append(m)
        if self._mav.buf_len() > 0:
            self.stats.reject("truncated")
            self._mav = self._new()
        return msgs


def make_socket(bind: Address) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(bind)
    sock.setblocking(False)
    return sock
