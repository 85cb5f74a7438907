"""The fast telemetry frames are byte-identical to pymavlink's and decode back."""

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from sim_bridge import fastpack
from sim_bridge.autopilot import Autopilot, Mode
from sim_bridge.link import LinkStats, MavlinkDecoder
from sim_bridge.telemetry import AutopilotEncoder, ObstacleEncoder
from sim_bridge.vehicle import VehicleParams


def test_crc_matches_pymavlink():
    for data in (b"", b"123456789", bytes(range(256)), b"\xfd\x1c\x00"):
        assert fastpack.crc_x25(data) == x25crc(data).crc


@pytest.mark.parametrize("seq", [0, 1, 255])
def test_frames_are_byte_identical_to_pymavlink(seq):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    cases = [
        (fastpack.LOCAL_POSITION_NED, (1234, 0.1, -0.2, -1.0, 0.0, 0.5, 0.0),
         mav.local_position_ned_encode(1234, 0.1, -0.2, -1.0, 0.0, 0.5, 0.0)),
        (fastpack.LOCAL_POSITION_NED, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
         mav.local_position_ned_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),  # all zero payload
        (fastpack.ATTITUDE, (50, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0),
         mav.attitude_encode(50, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0)),
        (fastpack.ATTITUDE_QUATERNION, (50, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0, 0, 0, 0),
         mav.attitude_quaternion_encode(50, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0, 0, 0, 0])),
        (fastpack.ATTITUDE_TARGET, (50, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 7),
         mav.attitude_target_encode(50, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)),
    ]
    for spec, values, msg in cases:
        assert fastpack.frame(spec, seq, 1, 1, *values) == bytes(msg.pack(mav))


def test_encoders_round_trip_through_the_decoder():
    enc = AutopilotEncoder()
    ap = Autopilot(VehicleParams(), [0.0, 0.0, -1.0])
    dec = MavlinkDecoder(LinkStats())
    data = (enc.heartbeat(ap) + enc.attitude_quaternion(100, (0.1, -0.2, 0.3), (0, 0, 0))
            + enc.local_position(100, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3))
            + enc.attitude_target(100, ap) + ObstacleEncoder(100).local_position(90, (3, 0, -1)))
    hb, att, lpn, tgt, obs = dec.decode(data)
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4 and hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == Mode.HOLD.custom_mode
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert [hb.get_seq(), att.get_seq(), lpn.get_seq(), tgt.get_seq()] == [0, 1, 2, 3]
    w, x, y, z = att.q1, att.q2, att.q3, att.q4
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    assert roll == pytest.approx(0.1, abs=1e-6)
    assert (lpn.x, lpn.y, lpn.z, lpn.time_boot_ms) == pytest.approx((1.0, 2.0, -3.0, 100))
    assert tgt.type_mask == 7 and tgt.thrust == pytest.approx(0.5, abs=1e-6)
    assert (obs.get_srcSystem(), obs.get_srcComponent(), obs.time_boot_ms) == (100, 25, 90)
