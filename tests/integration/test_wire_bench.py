"""The wire benchmark's building blocks at a tiny size: the ACK-dropping proxy, the fuzz
frames and their refusal counters, the input-box check, and one short fuzzed flight."""

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.config import CompanionConfig
from companion.controller import planner_config
from companion.wire_bench import box_violations, part_fuzz
from companion.wire_fuzz import (
    COMMAND_ACK,
    HEARTBEAT,
    KINDS,
    LOCAL_POSITION_NED,
    FrameMaker,
    counter_delta,
    flat_counters,
    refusal_table,
)
from companion.wire_proxy import AckDropProxy
from mavlink_io.autopilot import AutopilotClient
from mavlink_io.frames import quat_px4_from_planner_euler
from mavlink_io.link import MavlinkLink
from sim_bridge.fastpack import frame
from tests.helpers import wait_until

OFFBOARD_CUSTOM_MODE = 6 << 16


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.5)
    return s


def _ack(command: int, result: int) -> bytes:
    return frame(COMMAND_ACK, 0, 1, 1, command, result, 0, 0, 1, 191)


def _received(sock: socket.socket) -> list:
    parser = mavlink2.MAVLink(None)
    msgs = []
    sock.settimeout(0.3)
    while True:
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            return msgs
        msgs += parser.parse_buffer(data) or []


def test_the_proxy_drops_the_first_n_acks_of_each_command_and_records_setpoints():
    sim, companion = _udp(), _udp()
    proxy = AckDropProxy(sim.getsockname(), companion.getsockname(), drop_acks=2)
    stop = threading.Event()
    server = threading.Thread(target=proxy.serve, args=(stop.is_set,), daemon=True)
    server.start()
    try:
        to_companion = ("127.0.0.1", proxy.ports["sim_side"])
        for result in (4, 1, 0):  # three answers to DO_SET_MODE: only the third passes
            sim.sendto(_ack(mavlink2.MAV_CMD_DO_SET_MODE, result), to_companion)
        for _ in range(2):  # both answers to ARM are dropped
            sim.sendto(_ack(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0), to_companion)
        sim.sendto(frame(HEARTBEAT, 0, 1, 1, OFFBOARD_CUSTOM_MODE, 2, 12, 129, 4, 3),
                   to_companion)
        acks = [m for m in _received(companion) if m.get_type() == "COMMAND_ACK"]
        assert [(m.command, m.result) for m in acks] == [(mavlink2.MAV_CMD_DO_SET_MODE, 0)]
        q = quat_px4_from_planner_euler(0.1, -0.2, 0.0)
        sp = mavlink2.MAVLink_set_attitude_target_message(1234, 1, 1, 7, list(q), 0, 0, 0,
                                                          0.5)
        companion.sendto(sp.pack(mavlink2.MAVLink(None, 1, 191)),
                         ("127.0.0.1", proxy.ports["comp_side"]))
        got = [m for m in _received(sim) if m.get_type() == "SET_ATTITUDE_TARGET"]
        assert len(got) == 1 and got[0].time_boot_ms == 1234
    finally:
        stop.set()
        server.join()
        proxy.close()
    assert proxy.acks_dropped == {mavlink2.MAV_CMD_DO_SET_MODE: 2,
                                  mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: 2}
    assert [a[3] for a in proxy.acks] == [True, True, False, True, True]
    assert len(proxy.setpoints) == 1 and proxy.setpoints[0][1] == 1234
    assert proxy.setpoints[0][2:6] == pytest.approx(tuple(q), abs=1e-6)
    assert len(proxy.heartbeats) == 1


@pytest.fixture
def pinned_client():
    """A client whose autopilot (system 1) is pinned at ``ap`` and flies in OFFBOARD."""
    link = MavlinkLink("udpin:127.0.0.1:0", name="autopilot")
    client = AutopilotClient(link)
    ap = _udp()
    port = ("127.0.0.1", link.local_address[1])
    t0 = time.monotonic()

    def clock_ms() -> float:
        return 5000.0 + 1000.0 * (time.monotonic() - t0)

    ap.sendto(frame(HEARTBEAT, 0, 1, 1, OFFBOARD_CUSTOM_MODE, 2, 12, 129, 4, 3), port)
    ap.sendto(frame(LOCAL_POSITION_NED, 1, 1, 1, int(clock_ms()), 0.0, 0.0, -1.0, 0, 0, 0),
              port)
    assert wait_until(lambda: client.latest_state() is not None)
    yield client, ap, port, clock_ms
    client.close()
    ap.close()


def test_every_fuzz_kind_is_refused_and_counted_by_its_own_counter(pinned_client):
    client, ap, port, clock_ms = pinned_client
    foreign = _udp()
    maker = FrameMaker(5, clock_ms)
    state0 = client.latest_state()
    n = 20
    for kind in KINDS:
        before = flat_counters(client.stats())
        sock = ap if kind.inpath else foreign
        for _ in range(n):
            sock.sendto(maker.make(kind.name), port)
        counter = kind.counters[0]

        def seen(before=before, counter=counter, kind=kind) -> bool:
            delta = counter_delta(flat_counters(client.stats()), before)
            return sum(delta.get(c, 0) for c in kind.counters) >= n

        assert wait_until(seen), kind.name
        time.sleep(0.05)  # anything counted twice would show now
        delta = counter_delta(flat_counters(client.stats()), before)
        table = refusal_table({kind.name: n}, delta)
        assert table["missing"] == 0, (kind.name, delta)
        if kind.exact:  # each frame counted once, by one of its counters
            assert sum(delta.get(c, 0) for c in kind.counters) == n, (kind.name, delta)
        queued = client.drain_obstacles()  # what was not coalesced is queued
        assert len(queued) == (delta.get("obstacles", 0) if kind.name == "many_obstacle_ids"
                               else 0), kind.name
        assert client.mode == "OFFBOARD" and client.reboots == 0, kind.name
        # nothing reached the vehicle's state: same position, no absurd stamp
        st = client.latest_state()
        assert st.time_boot_ms == state0.time_boot_ms and st.newest_ms < 2**31, kind.name
        assert np.array_equal(st.pos_nwu_m, state0.pos_nwu_m), kind.name
    foreign.close()


def test_the_fuzz_frames_are_what_their_kind_says():
    """The fast packer's frames decode with pymavlink into the hostile message meant."""
    maker = FrameMaker(9, lambda: 1000.0)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    hb = parser.parse_buffer(maker.make("spoof_heartbeat"))[0]
    assert hb.get_type() == "HEARTBEAT" and (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.custom_mode != OFFBOARD_CUSTOM_MODE
    ack = parser.parse_buffer(maker.make("spoof_ack"))[0]
    assert ack.get_type() == "COMMAND_ACK" and ack.target_system not in (0, 1)
    fut = parser.parse_buffer(maker.make("obstacle_future"))[0]
    assert fut.get_type() == "LOCAL_POSITION_NED" and 100 <= fut.get_srcSystem() < 200
    assert fut.time_boot_ms > 1000.0 + 500.0 and fut.get_srcComponent() == 25
    bad = parser.parse_buffer(maker.make("bad_crc"))
    assert bad and all(isinstance(m, mavlink2.MAVLink_bad_data) for m in bad)


def test_the_box_check_flags_what_must_never_be_sent():
    pcfg = planner_config(CompanionConfig())
    ok_q = tuple(quat_px4_from_planner_euler(0.2, -0.1, 1.0))  # inside the box at any yaw
    rows = [(0.0, 1, *ok_q, 0.5, 7),
            (0.0, 2, np.nan, 0.0, 0.0, 0.0, 0.5, 7),
            (0.0, 3, *ok_q, 1.2, 7),
            (0.0, 4, *quat_px4_from_planner_euler(0.5, 0.0, 0.0), 0.5, 7),
            (0.0, 5, 2.0, 0.0, 0.0, 0.0, 0.5, 7),
            (0.0, 6, *ok_q, 0.5, 0)]
    out = box_violations(rows, pcfg)
    assert out["checked"] == 6 and out["violations"] == 5
    assert [e["time_boot_ms"] for e in out["examples"]] == [2, 3, 4, 5, 6]


def test_a_short_fuzzed_flight_keeps_offboard_and_never_sends_out_of_the_box(
        shared_planner, tmp_path):
    """The refusals under fire, not the stale-state policy: a loaded machine can stall the
    process for a few hundred ms, so the flight gets a 2 s stale-state limit."""
    out = part_fuzz(shared_planner, tmp_path, n_frames=1000, quiet_s=0.5, stale_state_s=2.0)
    assert out["run"]["outcome"] == "stopped", out["run"]  # by the bench, after the fuzz
    assert not out["crashed"] and out["callback_errors"] == 0
    assert out["commands_checked"] > 20 and out["commands_out_of_box"] == 0
    assert out["sim_setpoints_rejected"] == 0
    assert out["state_at_fuzz_end"] == {"companion": "OFFBOARD", "companion_sees": "OFFBOARD",
                                        "simulator": "OFFBOARD"}
    assert out["frames_sent"] == 1000
    # a datagram no counter saw was dropped by the kernel (a full socket buffer)
    if out["kernel_drops"] is not None:
        assert out["refusals_missing"] <= out["kernel_drops"]
    assert out["during"]["hold_error_horizontal_m"]["max"] < 0.1
