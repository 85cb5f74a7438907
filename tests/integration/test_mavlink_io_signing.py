"""MAVLink 2 signing on a MavlinkLink against raw pymavlink peers over loopback UDP."""

import hashlib
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_io import MavlinkLink
from mavlink_io.signing import SigningClock, SigningKey, key_from_passphrase, now_ticks
from tests.helpers import wait_until

PASSPHRASE = "correct horse battery staple"


def signer(secret: bytes, system=1, component=1, link_id=0) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.signing.secret_key = secret
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = now_ticks()
    return mav


def heartbeat():
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR,
                                              mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def position(t_ms):
    return mavlink2.MAVLink_local_position_ned_message(t_ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "vehicle.key"
    p.write_text(PASSPHRASE + "\n", encoding="utf-8")
    return p


@pytest.fixture
def signed_link(key_file):
    key = SigningKey.from_file(key_file)
    link = MavlinkLink("udpin:127.0.0.1:0", source_system=1, signing=key)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    got = []
    link.add_listener(lambda msg, addr: got.append(msg))
    yield link, peer, key, got
    link.close()
    peer.close()


def test_the_key_is_the_sha256_of_the_passphrase(key_file, tmp_path):
    key = SigningKey.from_file(key_file)
    assert key.secret == hashlib.sha256(PASSPHRASE.encode()).digest() == \
        key_from_passphrase(PASSPHRASE)
    raw = tmp_path / "raw.key"
    raw.write_text(key.secret.hex())
    assert SigningKey.from_file(raw).secret == key.secret
    empty = tmp_path / "empty.key"
    empty.write_text("  \n")
    with pytest.raises(ValueError, match="passphrase is empty"):
        SigningKey.from_file(empty)
    with pytest.raises(ValueError, match="cannot read"):
        SigningKey.from_file(tmp_path / "missing.key")


def test_signed_frames_pass_unsigned_and_wrong_key_frames_are_dropped(signed_link):
    link, peer, key, got = signed_link
    target = link.local_address
    good = signer(key.secret)
    wrong = signer(key_from_passphrase("another passphrase"))
    plain = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    peer.sendto(position(1).pack(plain), target)
    peer.sendto(position(2).pack(wrong), target)
    peer.sendto(position(3).pack(good), target)
    assert wait_until(lambda: len(got) == 1 and link.stats().bad_signatures == 2)
    assert got[0].time_boot_ms == 3


def test_replayed_and_old_frames_are_refused(signed_link):
    link, peer, key, got = signed_link
    target = link.local_address
    good = signer(key.secret)
    first = position(10).pack(good)
    second = position(20).pack(good)
    peer.sendto(first, target)
    peer.sendto(second, target)
    peer.sendto(first, target)  # replayed: its timestamp is older than the last one seen
    peer.sendto(second, target)  # replayed: the same timestamp
    assert wait_until(lambda: link.stats().bad_signatures == 2)
    assert [m.time_boot_ms for m in got] == [10, 20]


def test_a_forged_frame_stamped_far_ahead_does_not_lock_the_stream_out(signed_link):
    link, peer, key, got = signed_link
    target = link.local_address
    forger = signer(key_from_passphrase("not the key"))
    forger.signing.timestamp = now_ticks() + 10**12  # centuries ahead
    peer.sendto(position(5).pack(forger), target)
    peer.sendto(position(6).pack(signer(key.secret)), target)
    assert wait_until(lambda: len(got) == 1)
    assert got[0].time_boot_ms == 6 and link.stats().bad_signatures == 1


def test_outgoing_frames_are_signed_with_a_monotonic_persisted_timestamp(signed_link):
    link, peer, key, _ = signed_link
    peer.sendto(heartbeat().pack(signer(key.secret)), link.local_address)  # pins the peer
    assert wait_until(lambda: link.peer_address is not None)
    receiver = mavlink2.MAVLink(None)
    receiver.signing.secret_key = key.secret
    receiver.signing.allow_unsigned_callback = lambda _m, _i: False
    stamps = []
    for _ in range(5):
        assert link.send(mavlink2.MAVLink_system_time_message(0, 0))
        data, _ = peer.recvfrom(512)
        (msg,) = receiver.parse_buffer(data)
        assert msg.get_type() == "SYSTEM_TIME"  # a wrong signature would not parse
        stamps.append(receiver.signing.timestamp)
    assert stamps == sorted(set(stamps))
    link.close()
    saved = int(key.timestamp_path.read_text())
    assert saved >= stamps[-1]
    assert SigningClock(key).next() > saved  # a restart continues after it
