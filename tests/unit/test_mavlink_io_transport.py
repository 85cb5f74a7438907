"""Connection URLs of every transport, and MAVLink framing of datagrams and byte streams."""

import hashlib

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import LinkUrl
from mavlink_io.framing import Framer
from mavlink_io.signing import SigningKey, enable, now_ticks


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
        ("udpout:127.0.0.1:14580", LinkUrl("udpout", "127.0.0.1", 14580)),
        ("tcpout:127.0.0.1:5760", LinkUrl("tcpout", "127.0.0.1", 5760)),
        ("tcpin:0.0.0.0:5760", LinkUrl("tcpin", "0.0.0.0", 5760)),
        ("tcpin:localhost:0", LinkUrl("tcpin", "localhost", 0)),
        ("tcpout://px4-sitl:5760", LinkUrl("tcpout", "px4-sitl", 5760)),
        ("serial:/dev/ttyAMA0:921600", LinkUrl("serial", device="/dev/ttyAMA0", baud=921600)),
        ("serial:///dev/ttyACM0:57600", LinkUrl("serial", device="/dev/ttyACM0", baud=57600)),
        ("serial:/dev/serial/by-id/usb-Auterion_PX4_FMU_v6X.x_0-if00:57600",
         LinkUrl("serial", device="/dev/serial/by-id/usb-Auterion_PX4_FMU_v6X.x_0-if00",
                 baud=57600)),
        # by-path names hold ':' themselves: the baud rate is after the last one
        ("serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0:115200",
         LinkUrl("serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0",
                 baud=115200)),
        ("serial:COM3:57600", LinkUrl("serial", device="COM3", baud=57600)),
    ],
)
def test_url_forms(url, expected):
    parsed = LinkUrl.parse(url)
    assert parsed == expected
    assert LinkUrl.parse(str(parsed)) == parsed  # str() is a URL that parses back
    assert parsed.stream == (not url.startswith("udp"))


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("tcp:127.0.0.1:5760", "scheme must be one of"),
        ("uart:/dev/ttyS0:57600", "scheme must be one of"),
        ("tcpout:127.0.0.1", "expected"),
        ("tcpout:127.0.0.1:0", "out of range"),
        ("tcpin:127.0.0.1:65536", "out of range"),
        ("tcpin::5760", "missing host"),
        ("tcpout:127.0.0.1:http", "port must be an integer"),
        ("serial:/dev/ttyAMA0", "expected 'serial:DEVICE:BAUD'"),
        ("serial:", "expected 'serial:DEVICE:BAUD'"),
        ("serial::57600", "missing serial device"),
        ("serial:/dev/ttyAMA0:fast", "baud rate must be an integer"),
        ("serial:/dev/ttyAMA0:91600", "not a standard rate"),
        ("serial:/dev/ttyAMA0:0", "not a standard rate"),
        ("serial:/dev/ttyAMA0:-57600", "not a standard rate"),
        (None, "expected a string"),
    ],
)
def test_bad_urls_say_what_is_wrong(url, reason):
    with pytest.raises(ValueError, match=reason):
        LinkUrl.parse(url)


# ---------------------------------------------------------------- framing
def frame(msg, system=1, component=1, mav=None):
    return bytes(msg.pack(mav or mavlink2.MAVLink(None, srcSystem=system,
                                                  srcComponent=component)))


def heartbeat():
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR,
                                              mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def position(x):
    return mavlink2.MAVLink_local_position_ned_message(1234, x, 2.0, -1.5, 0.1, 0.2, 0.3)


def good(msgs):
    return [m for m in msgs
            if not isinstance(m, mavlink2.MAVLink_bad_data | mavlink2.MAVLink_unknown)]


def bad(msgs):
    return [m for m in msgs if isinstance(m, mavlink2.MAVLink_bad_data)]


def stream_framer():
    return Framer(mavlink2.MAVLink(None), stream=True)


def test_a_frame_split_at_every_byte_boundary_is_reassembled():
    a, b = frame(heartbeat()), frame(position(1.0))
    data = a + b
    for cut in range(1, len(data)):
        framer = stream_framer()
        msgs = framer.feed(data[:cut]) + framer.feed(data[cut:])
        assert [m.get_type() for m in msgs] == ["HEARTBEAT", "LOCAL_POSITION_NED"], cut
        assert msgs[1].x == 1.0
        assert framer.flush() is None


def test_a_stream_fed_one_byte_at_a_time():
    data = b"".join(frame(position(float(i))) for i in range(5))
    framer = stream_framer()
    msgs = [m for byte in data for m in framer.feed(bytes([byte]))]
    assert [m.x for m in msgs] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_two_frames_in_one_chunk():
    msgs = stream_framer().feed(frame(heartbeat()) + frame(position(7.0)))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "LOCAL_POSITION_NED"]


def test_garbage_between_frames_is_counted_and_the_frames_survive():
    rng = np.random.default_rng(3)
    framer = stream_framer()
    data = b""
    sent = []
    for i in range(30):
        junk = bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8))
        if i % 3 == 0:
            junk += b"\xfd\x20\x00"  # a false start marker with a plausible header
        data += junk + frame(position(float(i)))
        sent.append(float(i))
    msgs = []
    for chunk in np.array_split(np.frombuffer(data, dtype=np.uint8), 17):
        msgs += framer.feed(chunk.tobytes())
    assert [m.x for m in good(msgs)] == sent
    assert len(bad(msgs)) >= 30  # at least one run of garbage before each frame


def test_a_false_start_is_rescanned_so_the_frame_it_swallowed_is_found():
    # 0xFD with length 20 swallows the next frame's first bytes; the CRC then fails
    real = frame(position(5.0))
    framer = stream_framer()
    msgs = framer.feed(b"\xfd\x14\x00\x00\x00" + real)
    assert [m.x for m in good(msgs)] == [5.0]
    assert bad(msgs)


def test_a_stream_cut_mid_frame_is_one_bad_frame_and_the_next_stream_is_clean():
    framer = stream_framer()
    data = frame(heartbeat())
    assert framer.feed(data[:9]) == []
    cut = framer.flush()
    assert cut is not None and "9 truncated bytes" in cut.reason
    assert [m.get_type() for m in framer.feed(data)] == ["HEARTBEAT"]


def test_a_datagram_never_carries_a_frame_into_the_next():
    framer = Framer(mavlink2.MAVLink(None), stream=False)
    data = frame(heartbeat())
    first = framer.feed(data + data[:6])
    assert [m.get_type() for m in good(first)] == ["HEARTBEAT"]
    assert "6 truncated bytes" in bad(first)[0].reason
    second = framer.feed(data[6:])  # the rest of it alone is garbage, not a frame
    assert good(second) == [] and bad(second)


def test_signed_frames_over_a_stream():
    key = SigningKey(hashlib.sha256(b"stream key").digest())
    tx, rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1), mavlink2.MAVLink(None)
    enable(tx, rx, key)
    tx.signing.timestamp = now_ticks()
    framer = Framer(rx, stream=True)
    frames = []
    for i in range(4):
        tx.signing.timestamp += 1
        frames.append(frame(position(float(i)), mav=tx))
    unsigned = frame(position(99.0))
    data = frames[0] + frames[1] + unsigned + frames[2] + frames[1] + frames[3]  # a replay
    msgs = []
    for cut in range(0, len(data), 7):
        msgs += framer.feed(data[cut:cut + 7])
    assert [m.x for m in good(msgs)] == [0.0, 1.0, 2.0, 3.0]
    assert [m.reason for m in bad(msgs)] == ["Invalid signature"] * 2  # unsigned, replay
