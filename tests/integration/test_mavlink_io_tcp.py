"""MavlinkLink over loopback TCP: tcpout to tcpin both ways, drops, reconnects, refusals."""

import hashlib
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import MavlinkLink
from mavlink_io.signing import SigningKey
from tests.helpers import Collector, wait_until

pytestmark = pytest.mark.timeout(60)

WAIT_S = 10.0  # generous: reconnect backoff is at most 2 s, the machine may be loaded


def heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_PX4):
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, 0, 3)


def position(x):
    return mavlink2.MAVLink_local_position_ned_message(0, x, 0.0, 0.0, 0.0, 0.0, 0.0)


def packed(msg, system=1, component=1):
    return msg.pack(mavlink2.MAVLink(None, srcSystem=system, srcComponent=component))


def tcp_client(port, host="127.0.0.1"):
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind((host, 0))
    s.connect(("127.0.0.1", port))
    s.settimeout(WAIT_S)
    return s


def test_tcpout_to_tcpin_both_ways_in_order():
    at_ap, at_companion = Collector(), Collector()
    with MavlinkLink("tcpin:127.0.0.1:0", source_system=1, source_component=1,
                     name="ap") as ap:
        ap.add_listener(at_ap)
        port = ap.local_address[1]
        with MavlinkLink(f"tcpout:127.0.0.1:{port}", name="companion") as companion:
            companion.add_listener(at_companion)
            assert wait_until(lambda: companion.peer_address == ("127.0.0.1", port), WAIT_S)
            assert wait_until(lambda: ap.peer_address is not None, WAIT_S)
            for i in range(300):  # far more than one read: frames split and bunched
                assert ap.send(position(float(i)))
                assert companion.send(position(float(-i)))
            assert ap.send(heartbeat())
            assert wait_until(lambda: len(at_companion.xs()) == 300, WAIT_S)
            assert wait_until(lambda: len(at_ap.xs()) == 300, WAIT_S)
            assert at_companion.xs() == [float(i) for i in range(300)]
            assert at_ap.xs() == [float(-i) for i in range(300)]
            assert wait_until(lambda: companion.autopilot_system == 1, WAIT_S)
            for link in (ap, companion):
                stats = link.stats()
                assert stats.bad_frames == 0 and stats.frames_tx >= 300
                assert link.transport_stats().connects == 1


def test_tcpout_reconnects_when_the_peer_comes_back():
    with MavlinkLink("tcpin:127.0.0.1:0", name="ap") as ap:
        port = ap.local_address[1]
        companion = MavlinkLink(f"tcpout:127.0.0.1:{port}", name="companion")
        try:
            assert wait_until(lambda: companion.peer_address is not None, WAIT_S)
            ap.close()  # the peer goes away
            assert wait_until(lambda: companion.transport_stats().outages == 1, WAIT_S)
            assert companion.peer_address is None
            assert not companion.send(heartbeat())
            assert companion.stats().tx_no_peer >= 1
            assert wait_until(lambda: companion.transport_stats().connect_failures >= 2,
                              WAIT_S)  # still retrying
            seen = Collector()
            with MavlinkLink(f"tcpin:127.0.0.1:{port}", name="ap again") as back:
                back.add_listener(seen)
                assert wait_until(lambda: companion.transport_stats().connects == 2, WAIT_S)
                assert wait_until(lambda: companion.send(position(4.0)), WAIT_S)
                assert wait_until(lambda: seen.xs() == [4.0], WAIT_S)
        finally:
            companion.close()


def test_tcpin_takes_the_autopilot_back_from_its_host_only():
    seen = Collector()
    with MavlinkLink("tcpin:127.0.0.1:0", name="companion") as link:
        link.add_listener(seen)
        port = link.local_address[1]
        ap = tcp_client(port)
        ap.sendall(packed(heartbeat()))
        assert wait_until(lambda: link.autopilot_system == 1, WAIT_S)
        intruder = tcp_client(port, "127.0.0.3")  # while the autopilot is connected
        assert intruder.recv(64) == b""  # closed at once
        intruder.close()
        assert wait_until(lambda: link.transport_stats().refused_peers == 1, WAIT_S)

        ap.close()  # the autopilot drops
        assert wait_until(lambda: link.transport_stats().outages == 1, WAIT_S)
        assert not link.send(heartbeat())
        other = tcp_client(port, "127.0.0.2")  # another host takes the free slot: refused
        assert other.recv(64) == b""
        other.close()
        assert wait_until(lambda: link.transport_stats().refused_peers == 2, WAIT_S)
        assert link.peer_address is None

        ap = tcp_client(port)  # the autopilot's host again, a new source port
        assert wait_until(lambda: link.peer_address == ap.getsockname(), WAIT_S)
        ap.sendall(packed(position(2.0)))
        assert wait_until(lambda: seen.xs() == [2.0], WAIT_S)
        assert link.send(position(3.0))
        parser = mavlink2.MAVLink(None)
        (msg,) = parser.parse_buffer(ap.recv(512))
        assert msg.x == 3.0
        assert link.transport_stats().connects == 2
        ap.close()


def test_tcpin_serves_one_peer_at_a_time_before_the_autopilot_is_known():
    with MavlinkLink("tcpin:127.0.0.1:0") as link:
        port = link.local_address[1]
        first = tcp_client(port)
        assert wait_until(lambda: link.peer_address == first.getsockname(), WAIT_S)
        second = tcp_client(port)
        assert second.recv(64) == b""
        assert link.peer_address == first.getsockname()
        assert wait_until(lambda: link.transport_stats().refused_peers == 1, WAIT_S)
        first.close()
        second.close()


def test_a_stream_cut_mid_frame_counts_one_bad_frame_and_the_next_connection_is_clean():
    seen = Collector()
    with MavlinkLink("tcpin:127.0.0.1:0") as link:
        link.add_listener(seen)
        port = link.local_address[1]
        ap = tcp_client(port)
        frame = packed(position(1.0))
        ap.sendall(frame + frame[:9])
        assert wait_until(lambda: seen.xs() == [1.0], WAIT_S)
        ap.close()
        assert wait_until(lambda: link.stats().bad_frames == 1, WAIT_S)
        ap = tcp_client(port)
        ap.sendall(frame)
        assert wait_until(lambda: seen.xs() == [1.0, 1.0], WAIT_S)
        assert link.stats().bad_frames == 1
        ap.close()


@pytest.mark.parametrize("url", ["tcpout:no-such-host.invalid:5760", "tcpin:192.0.2.1:5760",
                                 "serial:/dev/does-not-exist:57600"])
def test_what_cannot_be_opened_is_a_value_error(url):
    with pytest.raises(ValueError, match="cannot open"):
        MavlinkLink(url)


def test_the_autopilot_connecting_again_replaces_its_half_open_connection():
    with MavlinkLink("tcpin:127.0.0.1:0") as link:
        port = link.local_address[1]
        stale = tcp_client(port)
        stale.sendall(packed(heartbeat()))
        assert wait_until(lambda: link.autopilot_system == 1, WAIT_S)
        fresh = tcp_client(port)  # e.g. after a reboot that never closed the old one
        assert wait_until(lambda: link.peer_address == fresh.getsockname(), WAIT_S)
        assert stale.recv(64) == b""
        assert link.transport_stats().outages == 1 and link.transport_stats().connects == 2
        assert link.send(position(5.0))
        (msg,) = mavlink2.MAVLink(None).parse_buffer(fresh.recv(512))
        assert msg.x == 5.0
        stale.close()
        fresh.close()


def test_signed_links_over_tcp_refuse_unsigned_frames():
    key = SigningKey(hashlib.sha256(b"tcp key").digest())
    seen = Collector()
    with MavlinkLink("tcpin:127.0.0.1:0", signing=key, name="ap") as ap:
        ap.add_listener(seen)
        port = ap.local_address[1]
        with MavlinkLink(f"tcpout:127.0.0.1:{port}", signing=key) as companion:
            assert wait_until(lambda: companion.peer_address is not None, WAIT_S)
            assert wait_until(lambda: ap.peer_address is not None, WAIT_S)
            for i in range(20):
                assert companion.send(position(float(i)))
            assert wait_until(lambda: len(seen.xs()) == 20, WAIT_S)
        assert wait_until(lambda: ap.transport_stats().outages == 1, WAIT_S)
        plain = tcp_client(port)  # the signed peer has gone; an unsigned one comes
        plain.sendall(packed(position(99.0)) * 3)
        assert wait_until(lambda: ap.stats().bad_signatures == 3, WAIT_S)
        assert seen.xs() == [float(i) for i in range(20)]
        plain.close()


def test_the_clients_stats_carry_the_stream_links_connections():
    """ClientStats holds a stream link's connects and outages (None for UDP), so a flight's
    summary shows a link that came and went."""
    from mavlink_io.autopilot import AutopilotClient

    with AutopilotClient.connect("udpin:127.0.0.1:0") as udp:
        assert udp.stats().transport is None
    with AutopilotClient.connect("tcpin:127.0.0.1:0") as client:
        port = client.link.local_address[1]
        peer = tcp_client(port)
        assert wait_until(lambda: client.stats().transport.connects == 1, WAIT_S)
        peer.close()
        assert wait_until(lambda: client.stats().transport.outages == 1, WAIT_S)
        assert client.stats().tracks_transport is None
