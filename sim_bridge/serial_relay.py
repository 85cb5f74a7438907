"""The simulator behind a serial line: a pseudo-terminal relayed to its UDP port.

The companion opens the pty's slave (through a symlink, ``serial:LINK:BAUD``) as it would
a flight controller's TELEM port; the relay writes every datagram from the simulator into
the master and sends each MAVLink frame read from it to the simulator as one datagram, so
the simulator's lockstep sees its peer as on UDP. ``unplug`` closes the pty and removes
the symlink (a USB device going away), ``plug`` makes a new one (as a process: SIGUSR1,
SIGUSR2). A pty has no baud rate and no line noise; bytes the companion does not read in
time are dropped (counted). POSIX only.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import select
import signal
import sys
import threading
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.link import Address, make_socket, parse_hostport

logger = logging.getLogger(__name__)

POLL_S = 0.02
MAX_READ_BYTES = 65535


@dataclass
class RelayStats:
    datagrams_in: int = 0  # from the simulator
    bytes_to_pty: int = 0
    bytes_dropped: int = 0  # the pty was full or unplugged
    frames_out: int = 0  # to the simulator
    bad_frames: int = 0  # from the pty, not forwarded
    plugs: int = 0


class SerialRelay:
    """Relays ``sim`` (the simulator's --bind address) to a pty reachable at ``link``."""

    def __init__(self, sim: Address, link: Path, bind: Address = ("127.0.0.1", 0)) -> None:
        self.sim = sim
        self.link = Path(link)
        self.stats = RelayStats()
        self.sock = make_socket(bind)
        self._master: int | None = None
        self._slave: int | None = None
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        # run by the relay loop; a deque, not a Queue: signal handlers append to it
        self._calls: deque[tuple[Callable[[], None], threading.Event]] = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._plug()

    @property
    def port(self) -> int:
        """The UDP port the simulator sends to (its --target)."""
        return int(self.sock.getsockname()[1])

    # -- the device coming and going (run in the relay thread once it runs) -------------
    def plug(self) -> None:
        self._in_thread(self._plug)

    def unplug(self) -> None:
        self._in_thread(self._unplug)

    def _in_thread(self, fn: Callable[[], None]) -> None:
        if self._thread is None or not self._thread.is_alive():
            fn()
            return
        done = threading.Event()
        self._calls.append((fn, done))
        done.wait()

    def handle_signal(self, signum: int, _frame: object) -> None:
        """SIGUSR1 unplugs, SIGUSR2 plugs (done by the relay loop)."""
        fn = self._unplug if signum == signal.SIGUSR1 else self._plug
        self._calls.append((fn, threading.Event()))

    def _plug(self) -> None:
        if self._master is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: bytes as they are
        os.set_blocking(master, False)
        self._master, self._slave = master, slave  # the slave is held open: reads never EIO
        tmp = self.link.with_name(self.link.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.link)
        self.stats.plugs += 1
        logger.info("serial relay: %s -> %s, simulator at %s:%d", self.link,
                    os.ttyname(slave), *self.sim)

    def _unplug(self) -> None:
        self.link.unlink(missing_ok=True)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        self._parser = mavlink2.MAVLink(None)  # a frame cut off by the unplug is lost
        self._parser.robust_parsing = True
        logger.info("serial relay: %s unplugged", self.link)

    # -- relaying ------------------------------------------------------------------------
    def start(self) -> SerialRelay:
        self._thread = threading.Thread(target=self.run, name="serial-relay", daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.close()

    def close(self) -> None:
        """Remove the device and the socket (the loop must not be running)."""
        self._unplug()
        self.sock.close()

    def run(self) -> None:
        while not self._stop.is_set():
            while self._calls:
                fn, done = self._calls.popleft()
                fn()
                done.set()
            fds = [self.sock] + ([self._master] if self._master is not None else [])
            readable, _, _ = select.select(fds, [], [], POLL_S)
            if self.sock in readable:
                self._from_sim()
            if self._master is not None and self._master in readable:
                self._from_pty()

    def _from_sim(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(MAX_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                logger.debug("serial relay: recv: %s", exc)
                return
            self.stats.datagrams_in += 1
            if self._master is None:
                self.stats.bytes_dropped += len(data)
                continue
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                n = 0
            self.stats.bytes_to_pty += n
            self.stats.bytes_dropped += len(data) - n

    def _from_pty(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, MAX_READ_BYTES)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            return
        for msg in self._parser.parse_buffer(data) or []:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self.stats.bad_frames += 1
                continue
            self.sock.sendto(bytes(msg.get_msgbuf()), self.sim)
            self.stats.frames_out += 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sim_bridge.serial_relay",
        description="Put the simulator behind a pty: start this, then the simulator with "
                    "--target 127.0.0.1:PORT, then the companion with serial:LINK:BAUD.")
    p.add_argument("--sim", default="127.0.0.1:14580", help="the simulator's --bind HOST:PORT")
    p.add_argument("--bind", default="14540", help="PORT or HOST:PORT the simulator sends to")
    p.add_argument("--link", type=Path, default=Path("/tmp/ttySIM"),
                   help="symlink to create for the pty's slave")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    try:
        relay = SerialRelay(parse_hostport(args.sim), args.link,
                            parse_hostport(args.bind, default_host="127.0.0.1"))
    except (ValueError, OSError) as exc:
        print(f"serial relay: error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: relay.request_stop())
    signal.signal(signal.SIGUSR1, relay.handle_signal)  # unplug
    signal.signal(signal.SIGUSR2, relay.handle_signal)  # plug
    print(f"serial relay: {args.link} <-> UDP port {relay.port} <-> simulator at "
          f"{args.sim}", file=sys.stderr, flush=True)
    try:
        relay.run()
    except KeyboardInterrupt:
        pass
    finally:
        relay.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
