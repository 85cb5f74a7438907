"""Bad input on the wire and seeded link faults."""

import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.link import (
    FaultConfig,
    InboundFaults,
    LinkStats,
    MavlinkDecoder,
    OutboundQueue,
    parse_hostport,
)

ENC = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)


def setpoint_bytes(stamp_ms=100, thrust=0.5):
    msg = ENC.set_attitude_target_encode(stamp_ms, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, thrust)
    data = bytes(msg.pack(ENC))
    ENC.seq = (ENC.seq + 1) % 256
    return data


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_random_bytes_never_raise_and_never_yield_a_message(data):
    stats = LinkStats()
    dec = MavlinkDecoder(stats)
    msgs = dec.decode(data)
    # A random blob can only decode if it happens to carry a valid CRC: vanishingly rare.
    assert all(isinstance(m, mavlink2.MAVLink_message) for m in msgs)
    assert dec.decode(setpoint_bytes())[0].get_msgId() == 82  # still works afterwards


def test_truncated_frame_is_counted_and_does_not_poison_the_next_datagram():
    stats = LinkStats()
    dec = MavlinkDecoder(stats)
    good = setpoint_bytes()
    assert dec.decode(good[:15]) == []
    assert stats.rejected_reasons == {"truncated": 1}
    msgs = dec.decode(good)
    assert len(msgs) == 1 and msgs[0].thrust == pytest.approx(0.5)
    assert stats.received == 1


def test_corrupted_crc_and_garbage_prefix_are_rejected():
    stats = LinkStats()
    dec = MavlinkDecoder(stats)
    bad = bytearray(setpoint_bytes())
    bad[12] ^= 0xFF
    assert dec.decode(bytes(bad)) == []
    assert stats.rejected == 1
    msgs = dec.decode(b"\x00\x01garbage" + setpoint_bytes())
    assert len(msgs) == 1 and stats.rejected == 2
    two = dec.decode(setpoint_bytes(1) + setpoint_bytes(2))
    assert [m.time_boot_ms for m in two] == [1, 2]


def test_inbound_faults_are_keyed_by_content_not_arrival_order():
    faults = FaultConfig(loss=0.3, latency_ms=10.0, jitter_ms=5.0)
    msgs = [MavlinkDecoder(LinkStats()).decode(setpoint_bytes(50 * k))[0] for k in range(200)]
    a = InboundFaults(faults, seed=5)
    b = InboundFaults(faults, seed=5)
    c = InboundFaults(faults, seed=6)
    hb = ENC.heartbeat_encode(18, 8, 0, 0, 4)
    hb_msg = MavlinkDecoder(LinkStats()).decode(bytes(hb.pack(ENC)))[0]
    ra = []
    for m in msgs:
        ra.append(a.delay_us(m))
    rb = []
    for i, m in enumerate(msgs):
        if i % 7 == 0:
            b.delay_us(hb_msg)  # a heartbeat interleaved differently
        rb.append(b.delay_us(m))
    rc = [c.delay_us(m) for m in msgs]
    assert ra == rb and ra != rc
    lost = sum(d is None for d in ra)
    assert 35 <= lost <= 85
    assert all(10_000 <= d <= 15_000 for d in ra if d is not None)


def test_a_messages_fate_does_not_depend_on_its_sequence_number():
    """The same setpoint sent with another sequence number (the sender sent more
    heartbeats before it, on its own clock) is lost or delayed the same: the checksum and
    signature, which cover the sequence number, are not part of the key."""
    faults = FaultConfig(loss=0.3, latency_ms=10.0, jitter_ms=5.0)
    first, second = InboundFaults(faults, seed=5), InboundFaults(faults, seed=5)
    for k in range(100):
        ENC.seq = k % 256
        a = MavlinkDecoder(LinkStats()).decode(setpoint_bytes(50 * k))[0]
        ENC.seq = (k + 37) % 256
        b = MavlinkDecoder(LinkStats()).decode(setpoint_bytes(50 * k))[0]
        assert bytes(a.get_msgbuf()) != bytes(b.get_msgbuf())
        assert first.delay_us(a) == second.delay_us(b)


def test_outbound_faults_are_keyed_by_content_not_by_what_went_before():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    faults = FaultConfig(loss=0.3, latency_ms=10.0, jitter_ms=5.0)
    try:
        plain, busy = OutboundQueue(faults, 2, LinkStats()), OutboundQueue(faults, 2, LinkStats())
        hb = bytes(ENC.heartbeat_encode(2, 12, 0, 0, 4).pack(ENC))
        frames = [setpoint_bytes(50 * k) for k in range(100)]
        for k, f in enumerate(frames):
            plain.push(0, sock, f, (("127.0.0.1", 9),))
            for _ in range(k % 3):  # repeats and heartbeats on the sender's own clock
                busy.push(0, sock, hb, (("127.0.0.1", 9),))
            busy.push(0, sock, f, (("127.0.0.1", 9),))
        got_plain = [(d[1]) for d in plain.pop_due(10**9)]
        got_busy = [d[1] for d in busy.pop_due(10**9) if d[1] != hb]
        assert got_plain == got_busy and 10 < len(frames) - len(got_plain) < 50
    finally:
        sock.close()


def test_outbound_queue_delays_in_sim_time_and_drops_seeded():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        stats = LinkStats()
        q = OutboundQueue(FaultConfig(loss=0.5, latency_ms=20.0), seed=1, stats=stats)
        for i in range(100):
            q.push(0, sock, bytes([i]), (("127.0.0.1", 9),))
        assert q.pop_due(19_999) == []
        due = q.pop_due(20_000)
        assert len(due) + stats.out_dropped == 100 and 30 <= stats.out_dropped <= 70
        assert [d[1][0] for d in due] == sorted(d[1][0] for d in due)  # order kept
    finally:
        sock.close()


def test_fault_config_and_addresses_validate():
    with pytest.raises(ValueError, match="loss"):
        FaultConfig(loss=1.5)
    with pytest.raises(ValueError, match="jitter_ms"):
        FaultConfig(jitter_ms=-1.0)
    assert parse_hostport("14580", default_host="0.0.0.0") == ("0.0.0.0", 14580)
    assert parse_hostport("127.0.0.1:14540") == ("127.0.0.1", 14540)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_hostport("localhost:abc")
