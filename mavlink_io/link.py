"""One MAVLink 2 connection (UDP, TCP or serial): robust parsing, pinning, one reader thread."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial
from pymavlink.dialects.v20 import common as mavlink2

from . import signing as signing_mod
from .framing import BAD_SIGNATURE, Framer
from .ratelimit import RateLimitedLog
from .records import LinkStats
from .signing import SigningClock, SigningKey
from .transport import (
    NotConnectedError,
    SerialTransport,
    TcpInTransport,
    TcpOutTransport,
    Transport,
    TransportStats,
    UdpTransport,
)

logger = logging.getLogger(__name__)

MessageCallback = Callable[[mavlink2.MAVLink_message, tuple[str, int]], None]

_BAD_WARNING_PERIOD_S = 5.0
NETWORK_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout")
SERIAL_SCHEME = "serial"
URL_FORMS = ("udpin:HOST:PORT", "udpout:HOST:PORT", "tcpin:HOST:PORT", "tcpout:HOST:PORT",
             "serial:DEVICE:BAUD")
BAUD_RATES = serial.SerialBase.BAUDRATES  # the standard rates; others are refused


@dataclass(frozen=True)
class LinkUrl:
    """A parsed connection URL, one of ``URL_FORMS``.

    ``udpin``/``tcpin`` bind (listen on) HOST:PORT, ``udpout``/``tcpout`` send to (connect
    to) HOST:PORT, ``serial`` opens DEVICE at BAUD. DEVICE may contain ':' (the baud rate
    is after the last one); HOST may not (IPv4 or a name).
    """

    mode: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @classmethod
    def parse(cls, url: str) -> LinkUrl:
        """The URL, or ValueError saying what is wrong with it."""
        forms = " or ".join(repr(f) for f in URL_FORMS)
        if not isinstance(url, str):
            raise ValueError(f"url: expected a string like 'udpin:0.0.0.0:14540', got {url!r}")
        text = url.strip()
        if "://" in text:
            text = text.replace("://", ":", 1)
        mode, _, rest = text.partition(":")
        if mode == SERIAL_SCHEME:
            device, sep, baud_text = rest.rpartition(":")
            if not sep:
                raise ValueError(f"url: expected 'serial:DEVICE:BAUD', got {url!r}")
            if not device:
                raise ValueError(f"url: missing serial device in {url!r}")
            try:
                baud = int(baud_text)
            except ValueError:
                raise ValueError(f"url: baud rate must be an integer, got {baud_text!r}") from None
            if baud not in BAUD_RATES:
                raise ValueError(f"url: baud rate {baud} is not a standard rate (e.g. 57600, "
                                 f"115200, 921600) in {url!r}")
            return cls(mode, device=device, baud=baud)
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"url: expected {forms}, got {url!r}")
        mode, host, port_text = parts
        if mode not in NETWORK_SCHEMES:
            raise ValueError(f"url: scheme must be one of {', '.join(NETWORK_SCHEMES)} or "
                             f"{SERIAL_SCHEME}, got {mode!r} in {url!r}")
        if not host:
            raise ValueError(f"url: missing host in {url!r}")
        try:
            port = int(port_text)
        except ValueError:
            raise ValueError(f"url: port must be an integer, got {port_text!r}") from None
        if not 0 <= port <= 65535 or (mode.endswith("out") and port == 0):
            raise ValueError(f"url: port out of range: {port} in {url!r}")
        return cls(mode, host, port)

    @property
    def stream(self) -> bool:
        """A byte stream (TCP, serial) rather than datagrams."""
        return not self.mode.startswith("udp")

    def __str__(self) -> str:
        if self.mode == SERIAL_SCHEME:
            return f"{self.mode}:{self.device}:{self.baud}"
        return f"{self.mode}:{self.host}:{self.port}"


def open_transport(url: LinkUrl, name: str, recv_timeout_s: float) -> Transport:
    """The transport for ``url``; OSError (or ValueError) if it cannot be opened."""
    if url.mode == SERIAL_SCHEME:
        return SerialTransport(name, url.device, url.baud, recv_timeout_s)
    if url.mode == "tcpin":
        return TcpInTransport(name, url.host, url.port)
    if url.mode == "tcpout":
        return TcpOutTransport(name, url.host, url.port)
    return UdpTransport(name, url.mode, url.host, url.port, recv_timeout_s)


class MavlinkLink:
    """A MAVLink 2 link over UDP, TCP or a serial line (see ``LinkUrl``).

    ``udpin:HOST:PORT`` binds HOST:PORT and pins the autopilot at its first valid HEARTBEAT
    (component ``autopilot_component`` of ``autopilot_system``; while the system is unknown,
    the first heartbeat from that component whose autopilot field is not
    MAV_AUTOPILOT_INVALID fixes it), together with the address it came from: replies go
    there only. ``udpout:HOST:PORT`` binds an ephemeral port, sends to HOST:PORT and pins
    that address. Frames from any other address that claim the autopilot's system and
    component are dropped and counted (``spoofed_frames``, one warning per address).

    On a stream (``tcpout``, ``tcpin``, ``serial``) there is one peer, the connection: it is
    the pin, and ``send`` goes to it. A lost connection is reopened by the reader thread
    with a backoff (``transport_stats``); meanwhile ``send`` returns False (``tx_no_peer``)
    and the companion sees its state go stale. ``tcpin`` pins the autopilot's host: after a
    drop only that host may connect again (see ``TcpInTransport``). ``datagrams_rx`` counts
    reads on a stream.

    One reader thread parses what arrives and hands each good message to the listeners;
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
        self._recv_timeout_s = recv_timeout_s
        self._autopilot_system = autopilot_system
        self._autopilot_component = autopilot_component
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._listeners: list[MessageCallback] = []
        self._counts = dict.fromkeys(LinkStats.__dataclass_fields__, 0)
        self._peer: tuple[str, int] | None = None
        self._spoof_warned: set[tuple[str, int]] = set()
        self._next_bad_warning_s = 0.0
        self._rlog = RateLimitedLog(logger)

        self._encoder = mavlink2.MAVLink(None, srcSystem=source_system,
                                         srcComponent=source_component)
        self._parser = mavlink2.MAVLink(None)
        self._framer = Framer(self._parser, stream=self.url.stream)
        self._clock: SigningClock | None = None
        if signing is not None:
            signing_mod.enable(self._encoder, self._parser, signing)
            self._clock = SigningClock(signing)

        try:
            self._transport = open_transport(self.url, self.name, recv_timeout_s)
        except (OSError, ValueError) as exc:
            raise ValueError(f"url: cannot open {url!r}: {exc}") from exc
        self._peer = None if self.url.stream else self._transport.peer()
        self._pinned = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-rx {self.name}",
                                        daemon=True)
        self._thread.start()
        logger.info("link %s open on %s:%s", self.name, *self.local_address)

    # ------------------------------------------------------------------ public
    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) the socket is bound to; port is the real one when 0 was asked.
        tcpout: the connected socket's, ("", 0) while down; serial: (device, baud)."""
        return self._transport.local_address()

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """Where ``send`` goes: the udpout target or the autopilot's heartbeat address; on a
        stream the connected peer (serial: (device, baud)), None while it is down."""
        if self.url.stream:
            return self._transport.peer()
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
        # packed and sent under one lock: frames leave in the order of their signing
        # timestamps and sequence numbers (two threads sending, the heartbeat's and the
        # cycle's, could otherwise swap them, and the receiver drops the older as a replay)
        with self._send_lock:
            if self._clock is not None:
                self._encoder.signing.timestamp = self._clock.next(
                    self._parser.signing.timestamp)
            buf = msg.pack(self._encoder)
            self._encoder.seq = (self._encoder.seq + 1) % 256
            try:
                self._transport.send(buf, peer)
            except NotConnectedError:  # the stream dropped since peer_address was read
                self._count("tx_no_peer")
                return False
            except OSError as exc:
                self._count("tx_errors")
                self._rlog.warning("tx", "link %s: send to %s failed: %s", self.name, peer,
                                   exc)
                return False
        self._count("frames_tx")
        return True

    def stats(self) -> LinkStats:
        with self._lock:
            return LinkStats(**self._counts)

    def transport_stats(self) -> TransportStats:
        """Connections made and lost (streams; all zero for UDP)."""
        return self._transport.stats()

    def close(self) -> None:
        """Stop the reader thread (joined) and close the transport. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._transport.wake()
            self._thread.join()
        self._transport.close()
        if self._clock is not None:
            self._clock.save()
        logger.info("link %s closed: %s %s", self.name, self.stats(), self.transport_stats())

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- private
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    def _run(self) -> None:
        stream = self.url.stream
        while not self._stop.is_set():
            try:
                got = self._transport.receive(self._recv_timeout_s)
            except Exception:  # a transport bug must not kill the reader either
                logger.exception("link %s: receive failed", self.name)
                self._stop.wait(self._recv_timeout_s)
                continue
            if got is None or self._stop.is_set():  # closing: what woke us is not data
                continue
            data, addr = got
            if data or not stream:
                self._handle_bytes(data, addr)
            else:  # the connection ended: a frame it cut off is bad
                cut = self._framer.flush()
                self._handle_messages([cut] if cut is not None else [], addr)

    def _handle_bytes(self, data: bytes, addr: tuple[str, int]) -> None:
        self._count("datagrams_rx")
        self._count("bytes_rx", len(data))
        self._handle_messages(self._framer.feed(data), addr)

    def _handle_messages(self, msgs: list[mavlink2.MAVLink_message],
                         addr: tuple[str, int]) -> None:
        for msg in msgs:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                if msg.reason == BAD_SIGNATURE:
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
        if self.url.stream:
            return False  # one peer: the connection is the pin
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
            pin_stream = self.url.stream and not self._pinned
            self._pinned = self._pinned or pin_stream
        if pin_stream:
            self._transport.pin(addr)


def _check_id(value: int, name: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 255:
        raise ValueError(f"{name}: expected an integer 0..255, got {value!r}")
