"""The bytes under a MavlinkLink: UDP datagrams, or a serial or TCP byte stream.

A transport moves bytes and knows its peer; MAVLink (framing, pinning, signing) is the
link's. Only the link's reader thread calls ``receive``; a stream transport reconnects
from there, with a backoff, and ``send`` raises ``NotConnectedError`` while it is down. A lost
connection is logged once per outage (rate-limited) and counted in ``TransportStats``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
from abc import ABC, abstractmethod
from typing import Any

import serial

from .ratelimit import RateLimitedLog
from .records import TransportStats

logger = logging.getLogger(__name__)

Address = tuple[str, int]

MAX_READ_BYTES = 65535
RECONNECT_MIN_S = 0.1  # first retry after a loss; doubles per failure up to the max
RECONNECT_MAX_S = 2.0
STREAM_WRITE_TIMEOUT_S = 0.1  # a write that cannot go out by then fails (tx_errors)
TCP_CONNECT_TIMEOUT_S = 1.0
TCP_KEEPALIVE_IDLE_S = 2  # a silently dead TCP peer is noticed after idle + count * interval
TCP_KEEPALIVE_INTERVAL_S = 1
TCP_KEEPALIVE_COUNT = 3


class NotConnectedError(ConnectionError):
    """A stream transport between connections."""


class Transport(ABC):
    """Bytes in and out for one link."""

    stream: bool = False

    def __init__(self, name: str) -> None:
        self.name = name
        self._counts_lock = threading.Lock()
        self._counts = dict.fromkeys(TransportStats.__dataclass_fields__, 0)

    @abstractmethod
    def receive(self, timeout_s: float) -> tuple[bytes, Address] | None:
        """Bytes and where they came from, or None if nothing came within ``timeout_s``.
        A stream returns ``(b"", peer)`` once when its connection ended."""

    @abstractmethod
    def send(self, data: bytes, addr: Address) -> None:
        """Send ``data`` (to ``addr`` for UDP); raises OSError (NotConnectedError while down)."""

    @abstractmethod
    def local_address(self) -> Address: ...

    @abstractmethod
    def close(self) -> None: ...

    def wake(self) -> None:  # noqa: B027 - a no-op by default, on purpose
        """Make a receive() in progress return now (before close(); streams: no-op, their
        reader wakes within its timeout)."""

    def peer(self) -> Address | None:
        """A stream's connected peer (None while down); UDP: the fixed target, if any."""
        return None

    def pin(self, addr: Address) -> None:
        """The autopilot was found at ``addr`` (a connection's peer)."""
        logger.debug("link %s: autopilot at %s", self.name, addr)

    def stats(self) -> TransportStats:
        with self._counts_lock:
            return TransportStats(**self._counts)

    def _count(self, key: str) -> None:
        with self._counts_lock:
            self._counts[key] += 1


class UdpTransport(Transport):
    """One UDP socket: bound to HOST:PORT (udpin) or to an ephemeral port (udpout)."""

    def __init__(self, name: str, mode: str, host: str, port: int,
                 recv_timeout_s: float) -> None:
        super().__init__(name)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._target: Address | None = None
        try:
            if mode == "udpin":
                self._sock.bind((host, port))
            else:
                self._sock.bind(("0.0.0.0", 0))
                self._target = (socket.gethostbyname(host), port)
        except OSError:
            self._sock.close()
            raise
        self._sock.settimeout(recv_timeout_s)

    def receive(self, timeout_s: float) -> tuple[bytes, Address] | None:
        try:
            data, addr = self._sock.recvfrom(MAX_READ_BYTES)
        except TimeoutError:
            return None
        except OSError as exc:
            logger.warning("link %s: receive failed: %s", self.name, exc)
            time.sleep(timeout_s)
            return None
        return data, addr

    def send(self, data: bytes, addr: Address) -> None:
        self._sock.sendto(data, addr)

    def local_address(self) -> Address:
        host, port = self._sock.getsockname()[:2]
        return host, port

    def peer(self) -> Address | None:
        return self._target

    def wake(self) -> None:
        """An empty datagram to ourselves: the reader's recvfrom returns at once."""
        try:
            port = self._sock.getsockname()[1]
            self._sock.sendto(b"", ("127.0.0.1", port))
        except OSError as exc:  # closed already, or no loopback: the timeout still ends it
            logger.debug("link %s: wake failed: %s", self.name, exc)

    def close(self) -> None:
        self._sock.close()


class StreamTransport(Transport):
    """A byte stream to one peer at a time, reopened by the reader when it is lost."""

    stream = True

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._rlog = RateLimitedLog(logger)
        self._write_lock = threading.Lock()  # also held while the reader swaps connections
        self._conn: Any = None
        self._peer: Address | None = None
        self._backoff_s = RECONNECT_MIN_S
        self._retry_at_s = 0.0
        self._down_since_s: float | None = time.monotonic()

    # -- the parts a stream supplies --------------------------------------------------
    @abstractmethod
    def _connect(self, timeout_s: float) -> tuple[Any, Address] | None:
        """Open a connection (None: no peer came within ``timeout_s``); raises OSError."""

    @abstractmethod
    def _read(self, conn: Any, timeout_s: float) -> bytes | None:
        """Bytes, None if none within ``timeout_s``, b"" at end of stream; raises OSError."""

    @abstractmethod
    def _write(self, conn: Any, data: bytes) -> None: ...

    @abstractmethod
    def _close_conn(self, conn: Any) -> None: ...

    # -- shared -----------------------------------------------------------------------
    def receive(self, timeout_s: float) -> tuple[bytes, Address] | None:
        conn, peer = self._conn, self._peer
        if conn is None:
            self._try_connect(timeout_s)
            return None
        try:
            data = self._read(conn, timeout_s)
        except OSError as exc:
            self._lost(str(exc) or type(exc).__name__)
            return b"", peer
        if self._conn is not conn:  # replaced while reading: the old stream ended
            return b"", peer
        if data is None:
            return None
        if data:
            return data, peer
        self._lost("closed by the peer")
        return b"", peer

    def send(self, data: bytes, addr: Address) -> None:
        with self._write_lock:
            if self._conn is None:
                raise NotConnectedError(f"{self.name}: not connected")
            self._write(self._conn, data)

    def peer(self) -> Address | None:
        with self._write_lock:
            return self._peer if self._conn is not None else None

    def close(self) -> None:
        with self._write_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            self._close_conn(conn)

    def _try_connect(self, timeout_s: float) -> None:
        now = time.monotonic()
        if now < self._retry_at_s:
            time.sleep(min(timeout_s, self._retry_at_s - now))
            return
        try:
            opened = self._connect(timeout_s)
        except (OSError, ValueError) as exc:  # pyserial raises both
            self._count("connect_failures")
            self._retry_at_s = time.monotonic() + self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, RECONNECT_MAX_S)
            if self.stats().connects == 0 and self.stats().connect_failures == 1:
                self._rlog.warning("down", "link %s: cannot connect (%s); retrying every "
                                   "%g s at most", self.name, exc, RECONNECT_MAX_S)
            else:
                logger.debug("link %s: reconnect failed: %s", self.name, exc)
            return
        if opened is not None:
            self._up(*opened)

    def _up(self, conn: Any, peer: Address) -> None:
        self._count("connects")  # counted before anyone can see the connection
        with self._write_lock:
            self._conn, self._peer = conn, peer
        self._backoff_s = RECONNECT_MIN_S
        down = self._down_since_s
        self._down_since_s = None
        if down is not None and self.stats().connects > 1:
            self._rlog.warning("up", "link %s: connected again to %s after %.1f s", self.name,
                               peer, time.monotonic() - down)
        else:
            logger.info("link %s: connected to %s", self.name, peer)

    def _lost(self, reason: str) -> None:
        self._count("outages")
        with self._write_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            self._close_conn(conn)
        now = time.monotonic()
        self._down_since_s = now
        self._retry_at_s = now + RECONNECT_MIN_S
        self._backoff_s = RECONNECT_MIN_S
        self._rlog.warning("down", "link %s: connection to %s lost (%s); reconnecting",
                           self.name, self._peer, reason)


class SerialTransport(StreamTransport):
    """A serial device (a flight controller's TELEM port, a USB CDC device), opened
    exclusively; a device that goes away is reopened at its path when it comes back."""

    def __init__(self, name: str, device: str, baud: int, recv_timeout_s: float) -> None:
        super().__init__(name)
        self._device, self._baud = device, baud
        self._recv_timeout_s = recv_timeout_s
        opened = self._connect(recv_timeout_s)  # a device missing at start is an error
        self._up(*opened)

    def _connect(self, timeout_s: float) -> tuple[Any, Address]:
        port = serial.Serial(self._device, self._baud, timeout=self._recv_timeout_s,
                             write_timeout=STREAM_WRITE_TIMEOUT_S, exclusive=True)
        return port, (self._device, self._baud)

    def _read(self, conn: serial.Serial, timeout_s: float) -> bytes | None:
        first = conn.read(1)  # waits up to the port's timeout
        if not first:
            return None  # a serial line has no end of stream: a gone device raises
        waiting = conn.in_waiting
        return first + conn.read(waiting) if waiting else first

    def _write(self, conn: serial.Serial, data: bytes) -> None:
        if not hasattr(conn, "fileno"):  # not POSIX: pyserial's write and its timeout
            conn.write(data)
            return
        # pyserial's write() raises a timeout for bytes that went out when the thread was
        # descheduled past the timeout (a loaded machine); its POSIX fd is non-blocking
        fd = conn.fileno()
        deadline = time.monotonic() + STREAM_WRITE_TIMEOUT_S
        view = memoryview(data)
        while view:
            with contextlib.suppress(BlockingIOError):
                view = view[os.write(fd, view):]
            left_s = max(0.0, deadline - time.monotonic())
            if view and not select.select([], [fd], [], left_s)[1]:
                raise TimeoutError(f"serial write timed out, {len(view)} bytes unsent")

    def _close_conn(self, conn: serial.Serial) -> None:
        try:
            conn.close()
        except (OSError, serial.SerialException) as exc:
            logger.debug("link %s: close: %s", self.name, exc)

    def local_address(self) -> Address:
        return self._device, self._baud


def _tune_tcp(sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # setpoints go out at once
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for opt, value in (("TCP_KEEPIDLE", TCP_KEEPALIVE_IDLE_S),
                       ("TCP_KEEPINTVL", TCP_KEEPALIVE_INTERVAL_S),
                       ("TCP_KEEPCNT", TCP_KEEPALIVE_COUNT)):
        if hasattr(socket, opt):
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, opt), value)
    sock.settimeout(STREAM_WRITE_TIMEOUT_S)  # bounds sendall; reads wait in select


class _TcpStream(StreamTransport):
    def _read(self, conn: socket.socket, timeout_s: float) -> bytes | None:
        readable, _, _ = select.select([conn], [], [], timeout_s)
        return conn.recv(MAX_READ_BYTES) if readable else None

    def _write(self, conn: socket.socket, data: bytes) -> None:
        conn.sendall(data)

    def _close_conn(self, conn: socket.socket) -> None:
        conn.close()


class TcpOutTransport(_TcpStream):
    """Connects to HOST:PORT (PX4 SITL's TCP port, a MAVLink router) and reconnects."""

    def __init__(self, name: str, host: str, port: int) -> None:
        super().__init__(name)
        socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)  # an unknown host: error now
        self._target = (host, port)

    def _connect(self, timeout_s: float) -> tuple[socket.socket, Address]:
        sock = socket.create_connection(self._target, timeout=TCP_CONNECT_TIMEOUT_S)
        _tune_tcp(sock)
        return sock, self._target

    def local_address(self) -> Address:
        with self._write_lock:
            conn = self._conn
            if conn is None:
                return "", 0
            host, port = conn.getsockname()[:2]
            return host, port


class TcpInTransport(_TcpStream):
    """Listens on HOST:PORT and serves one peer at a time.

    While a peer is connected others are refused (accepted and closed at once, counted).
    Once the autopilot is pinned, only its host may connect again: after a drop a peer
    from another host is refused, and a new connection from the autopilot's host replaces
    the current one (the old one is then presumed dead, e.g. half-open after a reboot).
    """

    def __init__(self, name: str, host: str, port: int) -> None:
        super().__init__(name)
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(1)
        except OSError:
            self._listener.close()
            raise
        self._pinned_host: str | None = None

    def pin(self, addr: Address) -> None:
        if self._pinned_host is None:
            self._pinned_host = addr[0]
            logger.info("link %s: only %s may connect from now on", self.name, addr[0])

    def _accept(self) -> tuple[socket.socket, Address] | None:
        """The waiting connection if its host may connect, else None (refused)."""
        try:
            sock, addr = self._listener.accept()
        except OSError as exc:  # e.g. the peer reset before accept: not our connection
            logger.debug("link %s: accept failed: %s", self.name, exc)
            return None
        peer = (addr[0], addr[1])
        allowed = self._pinned_host in (None, peer[0])
        if allowed and (self._conn is None or self._pinned_host is not None):
            _tune_tcp(sock)
            return sock, peer
        self._count("refused_peers")  # counted before the peer can see the close
        sock.close()
        self._rlog.warning("refused", "link %s: connection from %s refused (%s)", self.name,
                           peer, "serving one peer at a time" if allowed else
                           f"the autopilot is at {self._pinned_host}")
        return None

    def _connect(self, timeout_s: float) -> tuple[socket.socket, Address] | None:
        readable, _, _ = select.select([self._listener], [], [], timeout_s)
        return self._accept() if readable else None

    def _read(self, conn: socket.socket, timeout_s: float) -> bytes | None:
        readable, _, _ = select.select([self._listener, conn], [], [], timeout_s)
        if self._listener in readable:
            replacement = self._accept()
            if replacement is not None:
                self._lost("the autopilot's host connected again")
                self._up(*replacement)
                return None
        return conn.recv(MAX_READ_BYTES) if conn in readable else None

    def local_address(self) -> Address:
        host, port = self._listener.getsockname()[:2]
        return host, port

    def close(self) -> None:
        super().close()
        self._listener.close()
