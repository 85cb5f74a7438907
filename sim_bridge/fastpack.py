"""Fast MAVLink v2 framing for the high-rate telemetry (same bytes as pymavlink).

pymavlink builds a message object, a header object and a CRC object per frame;
at lockstep speed that dominates the step. Here a frame is one ``struct.pack``
and a CRC computed in C: X.25 (CRC-16/MCRF4XX, reflected) equals the
bit-reversal of CRC-CCITT (``binascii.crc_hqx``) over bit-reversed bytes.
"""

from __future__ import annotations

import binascii
import logging
import struct

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


def crc_x25(data: bytes) -> int:
    """MAVLink's X.25 checksum of ``data``."""
    return _rev16(binascii.crc_hqx(data.translate(_REV8), 0xFFFF))


def _spec(cls) -> tuple[int, int, struct.Struct]:
    return cls.id, cls.crc_extra, cls.unpacker


LOCAL_POSITION_NED = _spec(mavlink2.MAVLink_local_position_ned_message)
ATTITUDE = _spec(mavlink2.MAVLink_attitude_message)
ATTITUDE_QUATERNION = _spec(mavlink2.MAVLink_attitude_quaternion_message)
ATTITUDE_TARGET = _spec(mavlink2.MAVLink_attitude_target_message)


def frame(spec: tuple[int, int, struct.Struct], seq: int, system_id: int, component_id: int,
          *values: float) -> bytes:
    """One unsigned MAVLink v2 frame; ``values`` in the message's wire order."""
    msg_id, crc_extra, packer = spec
    payload = packer.pack(*values).rstrip(b"\x00") or b"\x00"
    head = _HEADER.pack(253, len(payload), 0, 0, seq, system_id, component_id,
                        msg_id & 0xFFFF, msg_id >> 16)
    body = head + payload
    crc = crc_x25(body[1:] + bytes((crc_extra,)))
    return body + struct.pack("<H", crc)
