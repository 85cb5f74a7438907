"""Link benchmark: round-trip time of one frame over each transport.

`python -m mavlink_io.bench --json` sends a SYSTEM_TIME frame through a MavlinkLink, a
loopback echo sends the bytes straight back (a UDP socket, a TCP peer, a pty's master:
a serial cable with TX wired to RX), and the link's reader hands the frame to a listener;
the time from ``send`` to the listener is one round trip. Prints median, p90, p99 and max
in microseconds per transport. The anchor is UDP in the same run: what TCP and the pty
add on top of it. A pty is not a UART: a real line adds 10 bits per byte at its baud rate.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .link import MavlinkLink


def _echo(readable: Callable[[], object], read: Callable[[], bytes | None],
          write: Callable[[bytes], None], stop: threading.Event) -> threading.Thread:
    def loop() -> None:
        while not stop.is_set():
            if select.select([readable()], [], [], 0.05)[0]:
                data = read()
                if data:
                    write(data)

    thread = threading.Thread(target=loop, name="bench-echo", daemon=True)
    thread.start()
    return thread


def _round_trips(link: MavlinkLink, n: int) -> list[float]:
    got = threading.Event()
    link.add_listener(lambda msg, addr: got.set())
    out = []
    for i in range(n):
        got.clear()
        t0 = time.perf_counter()
        if not link.send(mavlink2.MAVLink_system_time_message(i, 0)):
            raise RuntimeError(f"{link.name}: send failed")
        if not got.wait(2.0):
            raise RuntimeError(f"{link.name}: no echo")
        out.append((time.perf_counter() - t0) * 1e6)
    return out


def bench_udp(n: int) -> list[float]:
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    stop = threading.Event()
    last: list[tuple[str, int]] = []

    def read() -> bytes:
        data, addr = peer.recvfrom(65535)
        last[:] = [addr]
        return data

    echo = _echo(lambda: peer, read, lambda d: peer.sendto(d, last[0]), stop)
    link = MavlinkLink(f"udpout:127.0.0.1:{peer.getsockname()[1]}", name="udp")
    try:
        return _round_trips(link, n)
    finally:
        stop.set()
        echo.join()
        link.close()
        peer.close()


def bench_tcp(n: int) -> list[float]:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    link = MavlinkLink(f"tcpout:127.0.0.1:{server.getsockname()[1]}", name="tcp")
    conn, _ = server.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    stop = threading.Event()
    echo = _echo(lambda: conn, lambda: conn.recv(65535), conn.sendall, stop)
    try:
        while link.peer_address is None:
            time.sleep(0.01)
        return _round_trips(link, n)
    finally:
        stop.set()
        echo.join()
        link.close()
        conn.close()
        server.close()


def bench_pty(n: int) -> list[float]:
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()
    echo = _echo(lambda: master, lambda: os.read(master, 65535),
                 lambda d: os.write(master, d), stop)
    try:
        with tempfile.TemporaryDirectory(prefix="mavlink-bench-") as tmp:
            device = Path(tmp) / "tty"
            device.symlink_to(os.ttyname(slave))
            with MavlinkLink(f"serial:{device}:921600", name="serial") as link:
                return _round_trips(link, n)
    finally:
        stop.set()
        echo.join()
        os.close(master)
        os.close(slave)


def summary(samples_us: list[float]) -> dict[str, float]:
    a = np.asarray(samples_us)
    return {"median_us": round(float(np.median(a)), 1),
            "p90_us": round(float(np.percentile(a, 90)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(float(a.max()), 1), "n": int(a.size)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mavlink_io.bench", description=__doc__)
    p.add_argument("--round-trips", type=int, default=2000)
    p.add_argument("--json", action="store_true", help="one JSON object (the default)")
    args = p.parse_args(argv)
    result: dict[str, object] = {"load_avg_1min": round(os.getloadavg()[0], 2)}
    for name, fn in (("udp", bench_udp), ("tcp", bench_tcp), ("serial_pty", bench_pty)):
        result[name] = summary(fn(args.round_trips))
    anchor = result["udp"]["median_us"]  # type: ignore[index]
    result["median_vs_udp"] = {k: round(result[k]["median_us"] / anchor, 2)  # type: ignore[index]
                               for k in ("tcp", "serial_pty")}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
