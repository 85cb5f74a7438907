"""One MAVLink 2 connection over UDP: own socket, robust parsing, one reader thread."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from . import signing as signing_mod
from .records import LinkStats
from .signing import SigningClock, SigningKey

logger = logging.getLogger(__name__)

MessageCallback = Callable[[mavlink2.MAVLink_message, tuple[str, int]], None]

_MAX_DATAGRAM = 65535
_BAD_WARNING_PERIOD_S = 5.0


@dataclass(frozen=True)
class LinkUrl:
    """Parsed connection URL: ``udpin:HOST:PORT`` (bind) or ``udpout:HOST:PORT`` (send)."""

    mode: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> LinkUrl:
        if not isinstance(url, str):
            raise ValueError(f"url: expected a string like 'udpin:0.0.0.0:14540', got {url!r}")
        text = url.strip()
        if "://" in text:
            text = text.replace("://", ":", 1)
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"url: expected 'udpin:HOST:PORT' or 'udpout:HOST:PORT', got {url!r}")
        mode, host, port_text = parts
        if mode not in ("udpin", "udpout"):
            raise ValueError(f"url: scheme must be 'udpin' or 'udpout', got {mode!r} in {url!r}")
        if not host:
            raise ValueError(f"url: missing host in {url!r}")
        try:
            port = int(port_text)
        except ValueError:
            raise ValueError(f"url: port must be an integer, got {port_text!r}") from None
        if not 0 <= port <= 65535 or (mode == "udpout" and port == 0):
            raise ValueError(f"url: port out of range: {port} in {url!r}")
        return cls(mode, host, port)


class MavlinkLink:
    """A MAVLink 2 link over one UDP socket.

    ``udpin:HOST:PORT`` binds HOST:PORT and pins the autopilot at its first valid HEARTBEAT
    (component ``autopilot_component`` of ``autopilot_system``; while the system is unknown,
    the first heartbeat from that component whose autopilot field is not
    MAV_AUTOPILOT_INVALID fixes it), together with the address it came from: replies go
    there only. ``udpout:HOST:PORT`` binds an ephemeral port, sends to HOST:PORT and pins
    that address. Frames from any other address that claim the autopilot's system and
    component are dropped and counted (``spoofed_frames``, one warning per address). A
    reader thread parses every datagram and hands each good message to the listeners;
    malformed bytes are counted and logged, never raised. With ``signing`` every frame sent
    is signed and every frame received must carry a good signature (``bad_signatures``).
    An autopilot that comes back on another address is not followed: the companion sees its
    state go stale and fails safe.
    """

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 255,
        source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER,
        autopilot_system: int | None = None,
        autopilot_component: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        recv_timeout_s: float = 0.1,
        name: str | None = None,
        signing: SigningKey | None = None,
    ) -> None:
        self.url = LinkUrl.parse(url)
        _check_id(source_system, "source_system")
        _check_id(source_component, "source_component")
        if autopilot_system is not None:
            _check_id(autopilot_system, "autopilot_system")
        if not recv_timeout_s > 0:
            raise ValueError(f"recv_timeout_s: must be > 0, got {recv_timeout_s}")
        self.name = name or url
        self._autopilot_system = autopilot_system
        self._autopilot_component = autopilot_component
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._listeners: list[MessageCallback] = []
        self._counts = dict.fromkeys(LinkStats.__dataclass_fields__, 0)
        self._peer: tuple[str, int] | None = None
        self._spoof_warned: set[tuple[str, int]] = set()
        self._next_bad_warning_s = 0.0

        self._encoder = mavlink2.MAVLink(None, srcSystem=source_system,
                                         srcComponent=source_component)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._clock: SigningClock | None = None
        if signing is not None:
            signing_mod.enable(self._encoder, self._parser, signing)
            self._clock = SigningClock(signing)

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.url.mode == "udpin":
                self._sock.bind((self.url.host, self.url.port))
            else:
                self._sock.bind(("0.0.0.0", 0))
                self._peer = (socket.gethostbyname(self.url.host), self.url.port)
        except OSError as exc:
            self._sock.close()
            raise ValueError(f"url: cannot open {url!r}: {exc}") from exc
        self._sock.settimeout(recv_timeout_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-rx {self.name}",
                                        daemon=True)
        self._thread.start()
        logger.info("link %s open on %s:%d", self.name, *self.local_address)

    # ------------------------------------------------------------------ public
    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) the socket is bound to; port is the real one when 0 was asked."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """Where ``send`` goes: the udpout target or the autopilot's heartbeat address."""
        with self._lock:
            return self._peer

    @property
    def autopilot_system(self) -> int | None:
        """The autopilot's system id (given, or learned from its heartbeat)."""
        with self._lock:
            return self._autopilot_system

    @property
    def source_system(self) -> int:
        return self._encoder.srcSystem

    @property
    def source_component(self) -> int:
        return self._encoder.srcComponent

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The encoder (for ``mav.<message>_encode(...)``); do not send through it."""
        return self._encoder

    def set_source(self, system_id: int, component_id: int | None = None) -> None:
        """Set the system (and component) id stamped on outgoing frames."""
        _check_id(system_id, "system_id")
        with self._send_lock:
            self._encoder.srcSystem = system_id
            if component_id is not None:
                _check_id(component_id, "component_id")
                self._encoder.srcComponent = component_id

    def expect_autopilot(self, system_id: int) -> None:
        """Fix the autopilot's system id (instead of learning it from the first heartbeat)."""
        _check_id(system_id, "system_id")
        with self._lock:
            self._autopilot_system = system_id

    def add_listener(self, callback: MessageCallback) -> None:
        """Call ``callback(msg, (host, port))`` from the reader thread for each message."""
        with self._lock:
            self._listeners.append(callback)

    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Encode ``msg`` as MAVLink 2 and send it to the peer; False if there is none yet."""
        if self._stop.is_set():
            self._count("tx_errors")
            logger.debug("link %s: send after close dropped", self.name)
            return False
        peer = self.peer_address
        if peer is None:
            self._count("tx_no_peer")
            return False
        with self._send_lock:
            if self._clock is not None:
                self._encoder.signing.timestamp = self._clock.next(
                    self._parser.signing.timestamp)
            buf = msg.pack(self._encoder)
            self._encoder.seq = (self._encoder.seq + 1) % 256
        try:
            self._sock.sendto(buf, peer)
        except OSError as exc:
            self._count("tx_errors")
            logger.warning("link %s: send to %s failed: %s", self.name, peer, exc)
            return False
        self._count("frames_tx")
        return True

    def stats(self) -> LinkStats:
        with self._lock:
            return LinkStats(**self._counts)

    def close(self) -> None:
        """Stop the reader thread (joined) and close the socket. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join()
        self._sock.close()
        if self._clock is not None:
            self._clock.save()
        logger.info("link %s closed: %s", self.name, self.stats())

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- private
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError as exc:
                if not self._stop.is_set():
                    logger.warning("link %s: receive failed: %s", self.name, exc)
                    self._stop.wait(0.1)
                continue
            self._handle_datagram(data, addr)

    def _handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self._count("datagrams_rx")
        self._count("bytes_rx", len(data))
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # a parser bug must not kill the reader
            msgs = []
            self._count("bad_frames")
            self._log_bad(addr, f"parser error {exc}")
        leftover = self._parser.buf_len()
        if leftover:
            # A MAVLink frame never spans datagrams: what is left is a truncated frame.
            self._count("bad_frames")
            self._log_bad(addr, f"{leftover} truncated bytes")
            self._parser.buf = bytearray()
            self._parser.buf_index = 0
            self._parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for msg in msgs:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                if msg.reason == "Invalid signature":
                    self._count("bad_signatures")  # unsigned, wrong key, old or replayed
                    logger.debug("link %s: frame with a bad signature from %s", self.name,
                                 addr)
                else:
                    self._count("bad_frames")
                    self._log_bad(addr, msg.reason)
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                # not in common.xml: its CRC cannot be checked, so it is not used
                self._count("unknown_frames")
                logger.debug("link %s: %s from %s", self.name, msg.get_type(), addr)
                continue
            if self._spoofed(msg, addr):
                continue
            self._count("frames_rx")
            if msg.get_type() == "HEARTBEAT":
                self._note_heartbeat(msg, addr)
            with self._lock:
                listeners = tuple(self._listeners)
            for callback in listeners:
                try:
                    callback(msg, addr)
                except Exception:
                    self._count("callback_errors")
                    logger.exception("link %s: listener failed on %s", self.name,
                                     msg.get_type())

    def _log_bad(self, addr: tuple[str, int], reason: str) -> None:
        """Warn about malformed input at most every few seconds, debug-log each one."""
        now = time.monotonic()
        if now >= self._next_bad_warning_s:
            self._next_bad_warning_s = now + _BAD_WARNING_PERIOD_S
            logger.warning("link %s: malformed MAVLink from %s (%s); %d bad frames so far",
                           self.name, addr, reason, self.stats().bad_frames)
        else:
            logger.debug("link %s: malformed MAVLink from %s: %s", self.name, addr, reason)

    def _spoofed(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> bool:
        """A frame claiming the pinned autopilot's ids from another address (counted)."""
        with self._lock:
            peer, system = self._peer, self._autopilot_system
            if peer is None or system is None or addr == peer \
                    or msg.get_srcSystem() != system \
                    or msg.get_srcComponent() != self._autopilot_component:
                return False
            self._counts["spoofed_frames"] += 1
            first = addr not in self._spoof_warned
            if first and len(self._spoof_warned) < 64:
                self._spoof_warned.add(addr)
        if first:
            logger.warning("link %s: frames claiming the autopilot (system %d) from %s, not "
                           "its address %s: dropped", self.name, system, addr, peer)
        return True

    def _note_heartbeat(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        if msg.get_srcComponent() != self._autopilot_component:
            return
        sysid = msg.get_srcSystem()
        with self._lock:
            if self._autopilot_system is None:
                if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                    return
                self._autopilot_system = sysid
                logger.info("link %s: autopilot is system %d at %s", self.name, sysid, addr)
            if sysid != self._autopilot_system:
                return
            if self.url.mode == "udpin" and self._peer is None:
                logger.info("link %s: autopilot pinned at %s", self.name, addr)
                self._peer = addr


def _check_id(value: int, name: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 255:
        raise ValueError(f"{name}: expected an integer 0..255, got {value!r}")
