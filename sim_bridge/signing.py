"""MAVLink 2 signing for the simulator's link (its own copy: the simulator imports none of
the companion's packages, so a shared bug cannot hide).

The key file holds a passphrase (its SHA-256 is the secret, as in MAVProxy and
QGroundControl) or 64 hexadecimal digits (the secret itself). Outgoing frames are signed
with a timestamp that follows the wall clock and never repeats; incoming frames must carry a
good signature with a timestamp newer than the last one of their stream.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.fastpack import crc_x25

logger = logging.getLogger(__name__)

_EPOCH_S = 1_420_070_400  # 2015-01-01 UTC, the signing clock's zero
_TICKS_PER_S = 100_000  # 10 us
_NEW_STREAM_LAG_TICKS = 60 * _TICKS_PER_S
_IFLAG_SIGNED = 0x01
_HEX = re.compile(r"[0-9a-fA-F]{64}")


def load_secret(path: str | Path) -> bytes:
    """The 32-byte secret of a key file; ValueError says what is wrong."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"signing key: cannot read {p}: {exc}") from None
    if not text:
        raise ValueError(f"signing key: {p} is empty")
    return bytes.fromhex(text) if _HEX.fullmatch(text) else hashlib.sha256(
        text.encode("utf-8")).digest()


class Signer:
    """Signs unsigned MAVLink 2 frames (one per datagram) on link ``link_id``."""

    def __init__(self, secret: bytes, link_id: int = 0) -> None:
        if len(secret) != 32:
            raise ValueError("signing key: the secret must be 32 bytes")
        self.secret = secret
        self.link_id = link_id
        self._ticks = 0

    def sign(self, frame: bytes) -> bytes:
        """The frame with the signed flag, its CRC redone and the 13-byte signature."""
        if len(frame) < 12 or frame[0] != mavlink2.PROTOCOL_MARKER_V2 or frame[2] & _IFLAG_SIGNED:
            return frame
        self._ticks = max(self._ticks + 1, int((time.time() - _EPOCH_S) * _TICKS_PER_S))
        body = bytearray(frame[:-2])
        body[2] |= _IFLAG_SIGNED
        msg_id = body[7] | (body[8] << 8) | (body[9] << 16)
        entry = mavlink2.mavlink_map.get(msg_id)
        if entry is None:
            return frame
        crc = crc_x25(bytes(body[1:]) + bytes((entry.crc_extra,)))
        signed = bytes(body) + struct.pack("<H", crc) + bytes((self.link_id,)) + \
            struct.pack("<Q", self._ticks)[:6]
        return signed + hashlib.sha256(self.secret + signed).digest()[:6]


def require_signatures(parser: mavlink2.MAVLink, secret: bytes) -> None:
    """Make ``parser`` refuse unsigned and badly signed frames (signature checked before
    the timestamp, so a forged frame cannot move a stream's clock)."""
    sg = parser.signing
    sg.secret_key = secret
    sg.timestamp = int((time.time() - _EPOCH_S) * _TICKS_PER_S)
    sg.allow_unsigned_callback = lambda _mav, _msg_id: False

    def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        h = hashlib.sha256(secret)
        h.update(msgbuf[:-6])
        if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
            return False
        lo, hi = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        ticks = lo + (hi << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = sg.stream_timestamps.get(stream)
        if (last is not None and ticks <= last) or (
                last is None and ticks + _NEW_STREAM_LAG_TICKS < sg.timestamp):
            return False
        sg.stream_timestamps[stream] = ticks
        sg.timestamp = max(sg.timestamp, ticks)
        return True

    parser.check_signature = check  # type: ignore[method-assign]
