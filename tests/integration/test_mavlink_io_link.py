"""MavlinkLink over loopback UDP: URLs, addressing, malformed input, listener errors, close."""

import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import LinkUrl, MavlinkLink
from tests.helpers import Collector, wait_until

pytestmark = pytest.mark.timeout(30)


def heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_PX4):
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, 0, 3)


def packed(msg, system=1, component=1):
    return msg.pack(mavlink2.MAVLink(None, srcSystem=system, srcComponent=component))


def raw_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
        ("udpout:127.0.0.1:14580", LinkUrl("udpout", "127.0.0.1", 14580)),
        ("udpin://127.0.0.1:0", LinkUrl("udpin", "127.0.0.1", 0)),
    ],
)
def test_url_parsing(url, expected):
    assert LinkUrl.parse(url) == expected


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("tcp:127.0.0.1:5760", "scheme"),
        ("udpin:127.0.0.1", "expected"),
        ("udpin:127.0.0.1:abc", "port must be an integer"),
        ("udpin:127.0.0.1:70000", "out of range"),
        ("udpout:127.0.0.1:0", "out of range"),
        ("udpin::14540", "missing host"),
        ("", "expected"),
        (14540, "expected a string"),
    ],
)
def test_bad_urls_raise_value_error(url, reason):
    with pytest.raises(ValueError, match=reason):
        MavlinkLink(url)


def test_busy_port_is_a_value_error_not_a_silent_share():
    with MavlinkLink("udpin:127.0.0.1:0") as first:
        port = first.local_address[1]
        with pytest.raises(ValueError, match="cannot open"):
            MavlinkLink(f"udpin:127.0.0.1:{port}")


def test_udpin_pins_the_autopilot_at_its_first_heartbeat_address():
    with MavlinkLink("udpin:127.0.0.1:0", source_system=1) as link:
        target = link.local_address
        ap_a, ap_b, gcs, obstacle = raw_socket(), raw_socket(), raw_socket(), raw_socket()
        try:
            assert link.peer_address is None
            assert not link.send(heartbeat())
            gcs.sendto(packed(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID), 255, 190), target)
            obstacle.sendto(packed(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID), 100, 25), target)
            time.sleep(0.1)
            assert link.peer_address is None and link.autopilot_system is None
            ap_a.sendto(packed(heartbeat()), target)
            assert wait_until(lambda: link.peer_address == ap_a.getsockname())
            assert link.autopilot_system == 1
            other = raw_socket()
            other.sendto(packed(heartbeat(), system=2), target)  # another vehicle
            for _ in range(20):  # an impostor claiming the autopilot's ids from elsewhere
                ap_b.sendto(packed(heartbeat()), target)
            assert wait_until(lambda: link.stats().spoofed_frames == 20)
            assert link.peer_address == ap_a.getsockname()  # replies stay with the pinned one
            other.close()
            assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
            data, _ = ap_a.recvfrom(512)
            assert data[0] == mavlink2.PROTOCOL_MARKER_V2
            assert link.stats().tx_no_peer == 1 and link.stats().frames_tx == 1
        finally:
            for s in (ap_a, ap_b, gcs, obstacle):
                s.close()


def test_garbage_is_counted_and_good_frames_still_arrive():
    rng = np.random.default_rng(1)
    collector = Collector()
    with MavlinkLink("udpin:127.0.0.1:0") as link:
        link.add_listener(collector)
        peer = raw_socket()
        try:
            good = packed(heartbeat())
            bad_crc = bytearray(good)
            bad_crc[-2] ^= 0x55
            bad_flags = bytearray(good)
            bad_flags[2] = 0x80  # unknown incompat flag
            for blob in [bytes(bad_crc), good[:5], bytes(bad_flags), b"\x00\x01\x02",
                         good + good[:6]]:
                peer.sendto(blob, link.local_address)
            for _ in range(50):
                peer.sendto(bytes(rng.integers(0, 256, int(rng.integers(1, 280)),
                                               dtype=np.uint8)), link.local_address)
            peer.sendto(good, link.local_address)
            assert wait_until(lambda: link.stats().datagrams_rx == 56)
            stats = link.stats()
            assert stats.bad_frames >= 6
            assert collector.types().count("HEARTBEAT") == 2  # in "good + junk" and the last
            assert stats.frames_rx == len(collector.types())
        finally:
            peer.close()


def test_unknown_message_ids_are_counted_apart():
    with MavlinkLink("udpin:127.0.0.1:0") as link:
        peer = raw_socket()
        frame = bytearray(packed(heartbeat()))
        frame[7:10] = (60000).to_bytes(3, "little")  # msgid not in common.xml
        peer.sendto(bytes(frame), link.local_address)
        assert wait_until(lambda: link.stats().unknown_frames == 1)
        assert link.stats().frames_rx == 0
        peer.close()


def test_failing_listener_is_counted_and_others_still_run():
    collector = Collector()

    def broken(msg, addr):
        raise RuntimeError("listener bug")

    with MavlinkLink("udpin:127.0.0.1:0") as link:
        link.add_listener(broken)
        link.add_listener(collector)
        peer = raw_socket()
        for _ in range(3):
            peer.sendto(packed(heartbeat()), link.local_address)
        assert wait_until(lambda: len(collector.types()) == 3)
        assert link.stats().callback_errors == 3
        peer.close()


def test_udpout_sends_with_its_identity_and_receives_replies():
    peer = raw_socket()
    collector = Collector()
    with MavlinkLink(f"udpout:127.0.0.1:{peer.getsockname()[1]}", source_system=9,
                     source_component=191) as link:
        link.add_listener(collector)
        assert link.peer_address == peer.getsockname()
        assert link.local_address[1] != 0
        link.send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
        link.set_source(3)
        link.send(heartbeat(mavlink2.MAV_AUTOPILOT_INVALID))
        parser = mavlink2.MAVLink(None)
        ids = []
        for _ in range(2):
            data, addr = peer.recvfrom(512)
            (msg,) = parser.parse_buffer(data)
            ids.append((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()))
        assert ids == [(9, 191, 0), (3, 191, 1)]
        peer.sendto(packed(heartbeat()), addr)
        assert wait_until(lambda: collector.types() == ["HEARTBEAT"])
        assert link.peer_address == peer.getsockname()  # udpout target never moves
    peer.close()


def test_close_joins_the_reader_promptly():
    link = MavlinkLink("udpin:127.0.0.1:0", recv_timeout_s=0.1)
    thread = link._thread
    assert thread.is_alive()
    t0 = time.monotonic()
    link.close()
    assert not thread.is_alive()
    assert time.monotonic() - t0 < 1.0
    link.close()  # idempotent
    assert not link.send(heartbeat())  # closed: counted, not raised
    assert link.stats().tx_errors == 1


def test_reader_idles_without_busy_looping():
    with MavlinkLink("udpin:127.0.0.1:0", recv_timeout_s=0.2):
        t0 = time.thread_time()
        cpu0 = time.process_time()
        time.sleep(0.6)
        used = time.process_time() - cpu0 - (time.thread_time() - t0)
        assert used < 0.05


@pytest.mark.parametrize("kwargs", [{"source_system": 300}, {"source_component": -1},
                                    {"recv_timeout_s": 0}, {"autopilot_system": "1"}])
def test_bad_link_options(kwargs):
    with pytest.raises(ValueError):
        MavlinkLink("udpin:127.0.0.1:0", **kwargs)
