"""MAVLink 2 message signing: keys, the signing clock, and a stricter signature check.

Key format: the one MAVProxy (``signing setup PASSPHRASE``) and QGroundControl use, the
SHA-256 of a passphrase as the 32-byte secret. A key file holds the passphrase (one line;
surrounding white space is ignored) or, written as exactly 64 hexadecimal digits, the secret
itself. The signing timestamp counts 10 us since 2015-01-01 UTC; it never goes back: the
last one used is kept in ``<key file>.timestamp`` and a restart continues after it.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

SIGNING_EPOCH_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000  # the signing timestamp counts 10 us
NEW_STREAM_TOLERANCE_TICKS = 60 * TICKS_PER_S  # a new stream may lag our clock by a minute
PERSIST_PERIOD_S = 5.0
_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret of a passphrase (SHA-256, as MAVProxy and QGroundControl do)."""
    if not passphrase:
        raise ValueError("signing key: the passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def now_ticks() -> int:
    """The signing clock now (10 us since 2015-01-01 UTC)."""
    return int((time.time() - SIGNING_EPOCH_S) * TICKS_PER_S)


@dataclass(frozen=True)
class SigningKey:
    """A secret and where its timestamp is kept (None: not kept across restarts)."""

    secret: bytes
    timestamp_path: Path | None = None
    link_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != 32:
            raise ValueError("signing key: the secret must be 32 bytes")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing key: link_id must be 0..255, got {self.link_id}")

    @classmethod
    def from_file(cls, path: str | Path, link_id: int = 0) -> SigningKey:
        """Read a key file (passphrase, or 64 hex digits); ValueError names what is wrong."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"signing key: cannot read {p}: {exc}") from None
        secret = bytes.fromhex(text) if _HEX_KEY.fullmatch(text) else key_from_passphrase(text)
        return cls(secret, p.with_name(p.name + ".timestamp"), link_id)


class SigningClock:
    """The outgoing timestamp: monotonic, at least the wall clock, persisted."""

    def __init__(self, key: SigningKey) -> None:
        self._path = key.timestamp_path
        self._lock = threading.Lock()
        stored = self._load()
        self.ticks = max(now_ticks(), stored + 1)
        self._saved_at = 0.0

    def _load(self) -> int:
        if self._path is None or not self._path.is_file():
            return 0
        try:
            return int(self._path.read_text(encoding="ascii").strip())
        except (OSError, ValueError) as exc:
            logger.warning("signing timestamp file %s unreadable (%s): starting from the clock",
                           self._path, exc)
            return 0

    def next(self, floor: int = 0) -> int:
        """A timestamp for the next outgoing frame (never below ``floor`` or the clock)."""
        with self._lock:
            self.ticks = max(self.ticks + 1, now_ticks(), floor)
            if time.monotonic() - self._saved_at > PERSIST_PERIOD_S:
                self._save_locked()
            return self.ticks

    def save(self) -> None:
        with self._lock:
            self._save_locked()

    def _save_locked(self) -> None:
        self._saved_at = time.monotonic()
        if self._path is None:
            return
        try:
            tmp = self._path.with_name(self._path.name + ".tmp")
            tmp.write_text(f"{self.ticks}\n", encoding="ascii")
            tmp.replace(self._path)
        except OSError as exc:
            logger.warning("signing timestamp not saved to %s: %s", self._path, exc)


def check_signature(mav: mavlink2.MAVLink, msgbuf: bytearray, src_system: int,
                    src_component: int) -> bool:
    """The signing spec's check, signature first: a frame with a wrong signature never
    moves a stream's timestamp (pymavlink's own check does, so one forged frame stamped far
    ahead would lock a stream out). Replays and old timestamps are refused."""
    sg = mav.signing
    assert sg.secret_key is not None
    h = hashlib.sha256()
    h.update(sg.secret_key)
    h.update(msgbuf[:-6])
    if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
        return False
    link_id = msgbuf[-13]
    lo, hi = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    ticks = lo + (hi << 32)
    stream = (link_id, src_system, src_component)
    last = sg.stream_timestamps.get(stream)
    if last is not None:
        if ticks <= last:
            return False
    elif ticks + NEW_STREAM_TOLERANCE_TICKS < sg.timestamp:
        return False
    sg.stream_timestamps[stream] = ticks
    sg.timestamp = max(sg.timestamp, ticks)
    return True


def enable(encoder: mavlink2.MAVLink, parser: mavlink2.MAVLink, key: SigningKey) -> None:
    """Sign what ``encoder`` packs; make ``parser`` refuse unsigned or badly signed frames."""
    encoder.signing.secret_key = key.secret
    encoder.signing.link_id = key.link_id
    encoder.signing.sign_outgoing = True
    parser.signing.secret_key = key.secret
    parser.signing.timestamp = now_ticks()
    parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    parser.check_signature = (  # type: ignore[method-assign]
        lambda msgbuf, sys_id, comp_id: check_signature(parser, msgbuf, sys_id, comp_id))
