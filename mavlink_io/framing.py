"""MAVLink frames out of datagrams or out of a byte stream, with pymavlink's parser.

A datagram holds whole frames: bytes left over at its end are a truncated frame. A stream
has no boundaries: a frame may be split across reads, several may come in one read, and a
partial frame waits for the next read. On a stream a frame that fails its CRC (or has
unknown incompatibility flags) may have been a false start, a stray 0xFD in noise: the
parser then rescans from the byte after that start, so a real frame inside the bytes it
swallowed is still found. A frame with an unknown message id has no CRC to check: on a
stream it is taken as a frame only when a start marker follows it (it waits for the next
read when nothing does), else it is rescanned as a false start too.
"""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

BAD_PREFIX = "Bad prefix"  # pymavlink's reason for bytes before a start marker
BAD_SIGNATURE = "Invalid signature"  # pymavlink's reason: a well framed, badly signed frame
_START_MARKERS = (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2)


class Framer:
    """Feeds bytes to one pymavlink parser; returns messages, bad data included.

    Bad input comes back as ``MAVLink_bad_data`` (never raised): pymavlink's own reasons,
    ``"N truncated bytes"`` for a datagram's leftover or a stream cut mid-frame, and
    ``"parser error ..."`` if pymavlink itself raises.
    """

    def __init__(self, parser: mavlink2.MAVLink, *, stream: bool) -> None:
        parser.robust_parsing = True
        self.parser = parser
        self.stream = stream

    def feed(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """The messages completed by ``data`` (datagram: all of it; stream: so far)."""
        out: list[mavlink2.MAVLink_message] = []
        try:
            msg = self.parser.parse_char(data)
            while msg is not None:
                if self.stream and isinstance(msg, mavlink2.MAVLink_unknown):
                    p = self.parser
                    if not p.buf_len():  # nothing after it yet: decide on the next read
                        p.buf = bytearray(msg.get_msgbuf())
                        p.buf_index = 0
                        p.expected_length = mavlink2.HEADER_LEN_V1 + 2
                        break
                    if p.buf[p.buf_index] not in _START_MARKERS:
                        msg = mavlink2.MAVLink_bad_data(msg.get_msgbuf(),
                                                        "unknown message id, no frame after it")
                out.append(msg)
                if self.stream and _false_start(msg):
                    self._rescan_after_start(msg)
                msg = self.parser.parse_char(b"")
        except Exception as exc:  # a parser bug must not kill the reader
            out.append(mavlink2.MAVLink_bad_data(bytearray(), f"parser error {exc}"))
            self._reset()
            return out
        if not self.stream:
            truncated = self.flush()
            if truncated is not None:
                out.append(truncated)
        return out

    def flush(self) -> mavlink2.MAVLink_bad_data | None:
        """Drop a partial frame (a stream that ended); it comes back as bad data, or None."""
        left = self.parser.buf_len()
        if not left:
            return None
        data = bytearray(self.parser.buf[self.parser.buf_index:])
        self._reset()
        return mavlink2.MAVLink_bad_data(data, f"{left} truncated bytes")

    def _rescan_after_start(self, bad: mavlink2.MAVLink_bad_data) -> None:
        p = self.parser
        p.buf = bytearray(bad.get_msgbuf()[1:]) + p.buf[p.buf_index:]
        p.buf_index = 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _reset(self) -> None:
        p = self.parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2


def _false_start(msg: mavlink2.MAVLink_message) -> bool:
    """Bad data that began at a start marker and failed a check other than the signature."""
    if not isinstance(msg, mavlink2.MAVLink_bad_data):
        return False
    return msg.reason not in (BAD_PREFIX, BAD_SIGNATURE) and len(msg.get_msgbuf()) > 1
