"""The wire benchmark's proxy between companion and simulator: drops the first N
COMMAND_ACKs per command id and records every SET_ATTITUDE_TARGET (a child process)."""

from __future__ import annotations

import logging
import select
import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.wire_fuzz import (
    AUTOPILOT_COMPONENT,
    AUTOPILOT_SYSTEM,
    MSG_COMMAND_ACK,
    MSG_COMMAND_LONG,
    MSG_HEARTBEAT,
    MSG_LOCAL_POSITION_NED,
    MSG_SET_ATTITUDE_TARGET,
)

logger = logging.getLogger(__name__)


def _header(data: bytes) -> tuple[int, int, int] | None:
    """(message id, system, component) of a MAVLink 2 datagram, None for anything else."""
    if len(data) < 12 or data[0] != 0xFD:
        return None
    return data[7] | data[8] << 8 | data[9] << 16, data[5], data[6]


class AckDropProxy:
    """UDP between the companion and the simulator: drops the first ``drop_acks``
    COMMAND_ACKs per command id on their way to the companion and records every setpoint
    the simulator is sent, the simulator's positions and heartbeats, ACKs and commands.

    ``sim_side`` is the simulator's ``--target``; the companion sees ``comp_side`` as the
    autopilot; datagrams to ``inject`` reach the companion from the autopilot's address.
    One frame per datagram, as both ends send. Not thread-safe: one ``serve`` at a time.
    """

    def __init__(self, sim_addr: tuple[str, int], companion_addr: tuple[str, int],
                 drop_acks: int = 0, clock_offset: Any = None) -> None:
        if not isinstance(drop_acks, int) or drop_acks < 0:
            raise ValueError(f"drop_acks: must be an integer >= 0, got {drop_acks!r}")
        self.sim_addr, self.companion_addr = sim_addr, companion_addr
        self.drop_acks = drop_acks
        self._offset = clock_offset
        self.sim_side, self.comp_side, self.inject = (_bound() for _ in range(3))
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self.setpoints: list[tuple[float, ...]] = []  # t, ms, qw, qx, qy, qz, thrust, mask
        self.positions: list[tuple[float, ...]] = []  # t, ms, north, east, down
        self.heartbeats: list[tuple[float, int, int]] = []  # t, base_mode, custom_mode
        self.acks: list[tuple[float, int, int, bool]] = []  # t, command, result, dropped
        self.commands: list[tuple[float, int, int]] = []  # t, command, confirmation
        self.acks_dropped: dict[int, int] = {}
        self.to_companion = 0
        self.injected = 0

    @property
    def ports(self) -> dict[str, int]:
        return {name: int(getattr(self, name).getsockname()[1])
                for name in ("sim_side", "comp_side", "inject")}

    def serve(self, stop: Callable[[], bool]) -> None:
        socks = [self.sim_side, self.comp_side, self.inject]
        while not stop():
            readable, _, _ = select.select(socks, [], [], 0.05)
            for sock in readable:
                while True:
                    try:
                        data, _addr = sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # ICMP port unreachable from a peer that went away
                    now = time.monotonic()
                    if sock is self.sim_side:
                        self._from_sim(data, now)
                    elif sock is self.comp_side:
                        self._from_companion(data, now)
                    else:
                        self.injected += 1
                        self._send(self.comp_side, data, self.companion_addr)

    def report(self) -> dict[str, Any]:
        return {"setpoints": self.setpoints, "positions": self.positions,
                "heartbeats": self.heartbeats, "acks": self.acks, "commands": self.commands,
                "acks_dropped": {str(k): v for k, v in self.acks_dropped.items()},
                "to_companion": self.to_companion, "injected": self.injected}

    def close(self) -> None:
        for s in (self.sim_side, self.comp_side, self.inject):
            s.close()

    def _decode(self, data: bytes) -> Any:
        msgs = [m for m in self._parser.parse_buffer(data) or []
                if not isinstance(m, mavlink2.MAVLink_bad_data)]
        return msgs[0] if msgs else None

    def _from_sim(self, data: bytes, now: float) -> None:
        head = _header(data)
        if head is not None and head[1:] == (AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT):
            mid = head[0]
            if mid == MSG_COMMAND_ACK:
                m = self._decode(data)
                if m is not None:
                    n = self.acks_dropped.get(m.command, 0)
                    drop = n < self.drop_acks
                    self.acks.append((now, int(m.command), int(m.result), drop))
                    if drop:
                        self.acks_dropped[m.command] = n + 1
                        return
            elif mid == MSG_LOCAL_POSITION_NED:
                m = self._decode(data)
                if m is not None:
                    self.positions.append((now, m.time_boot_ms, m.x, m.y, m.z))
                    if self._offset is not None:
                        self._offset.value = m.time_boot_ms - now * 1000.0
            elif mid == MSG_HEARTBEAT:
                m = self._decode(data)
                if m is not None:
                    self.heartbeats.append((now, int(m.base_mode), int(m.custom_mode)))
        self.to_companion += 1
        self._send(self.comp_side, data, self.companion_addr)

    def _from_companion(self, data: bytes, now: float) -> None:
        head = _header(data)
        if head is not None and head[0] == MSG_SET_ATTITUDE_TARGET:
            m = self._decode(data)
            if m is not None:
                self.setpoints.append((now, m.time_boot_ms, *m.q, m.thrust, m.type_mask))
        elif head is not None and head[0] == MSG_COMMAND_LONG:
            m = self._decode(data)
            if m is not None:
                self.commands.append((now, int(m.command), int(m.confirmation)))
        self._send(self.sim_side, data, self.sim_addr)

    @staticmethod
    def _send(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        try:
            sock.sendto(data, addr)
        except OSError as exc:
            logger.debug("proxy: send to %s failed: %s", addr, exc)


def _bound() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def proxy_process(sim_addr: tuple[str, int], companion_addr: tuple[str, int],
                  drop_acks: int, clock_offset: Any, stop: Any, conn: Any) -> None:
    """Child process: the proxy; sends its ports, serves until ``stop``, sends its record."""
    proxy = AckDropProxy(sim_addr, companion_addr, drop_acks, clock_offset)
    conn.send(proxy.ports)
    try:
        proxy.serve(stop.is_set)
    finally:
        proxy.close()
    conn.send(proxy.report())
