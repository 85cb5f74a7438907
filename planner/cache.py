"""Disk cache of built casadi Functions and compiled libraries, shared by every process.

One policy for everything the planner builds at start: a bundle (named serialised casadi
Functions and named binary blobs such as compiled shared libraries) is stored under a key
that hashes what it was built from (the caller's material, e.g. the config) and the
library versions (casadi, numpy, python, the planner's own source). Files are written to a
temporary name and renamed into place, so two processes building at once both succeed and
leave one complete file. Every file carries an HMAC of its key and payload under a
per-user secret (``.key`` in the cache directory, mode 0600): a corrupt, truncated or
foreign file is refused and rebuilt, never loaded.

The directory is PLANNER_CACHE_DIR if set, else planner-cache-<uid> in the temp directory.
It holds at most PLANNER_CACHE_MAX_MB (default 1024) of bundles: after a store, the least
recently used ones (a load touches its file) are deleted until the rest fit, never the one
just written; a process that then misses one rebuilds it. Limits: anyone who can read the
key file can forge entries, so the directory must stay private (it is created 0700 and
refused when another user owns it).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import os
import platform
import secrets
import sys
import tempfile
import threading
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

logger = logging.getLogger(__name__)

CACHE_ENV = "PLANNER_CACHE_DIR"
MAX_MB_ENV = "PLANNER_CACHE_MAX_MB"
DEFAULT_MAX_MB = 1024.0  # one configuration's bundles are about 60 MB
MAGIC = b"planner-cache-v2\n"
KEY_FILE = ".key"
KEY_BYTES = 32
SUFFIX = ".bundle"
_PACKAGE_DIR = Path(__file__).resolve().parent
# Held while casadi expressions are built or deserialised: building is not thread-safe
# (evaluating finished Functions is, so solves never take it).
BUILD_LOCK = threading.RLock()


def cache_dir() -> Path:
    """Where built Functions are kept (PLANNER_CACHE_DIR overrides)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    return Path(tempfile.gettempdir()) / f"planner-cache-{os.getuid()}"


def cache_max_bytes() -> int:
    """The cache's size limit (PLANNER_CACHE_MAX_MB overrides; ValueError names it)."""
    raw = os.environ.get(MAX_MB_ENV)
    if raw is None or raw == "":
        return int(DEFAULT_MAX_MB * 1e6)
    try:
        mb = float(raw)
    except ValueError:
        mb = float("nan")
    if not mb > 0.0 or mb == float("inf"):
        raise ValueError(f"{MAX_MB_ENV}: must be a number of MB > 0, got {raw!r}")
    return int(mb * 1e6)


def source_hash() -> str:
    """sha256 of the planner package's Python sources (path and bytes, sorted)."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE_DIR.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE_DIR)).encode())
        h.update(b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()


def library_versions() -> dict[str, str]:
    """What a cached build depends on besides its own material."""
    return {"casadi": ca.__version__, "numpy": np.__version__,
            "python": sys.version.split()[0], "machine": platform.machine(),
            "planner": source_hash()}


@dataclass
class Bundle:
    """What one cache entry holds. ``deferred``: serialised Functions a load was asked to
    leave as text (``DiskCache.load(defer=...)``); function() turns them into Functions on
    first use."""

    functions: dict[str, ca.Function] = field(default_factory=dict)
    blobs: dict[str, bytes] = field(default_factory=dict)
    deferred: dict[str, bytes] = field(default_factory=dict)

    def names(self) -> set[str]:
        """Every Function the bundle holds, deserialised or not."""
        return set(self.functions) | set(self.deferred)

    def function(self, name: str) -> ca.Function:
        """The Function ``name``, deserialised now if it was deferred (KeyError if absent)."""
        f = self.functions.get(name)
        if f is None:
            with BUILD_LOCK:  # checked again: another thread may have deserialised it
                f = self.functions.get(name)
                if f is None:
                    f = self.functions[name] = ca.Function.deserialize(
                        self.deferred[name].decode())
                    del self.deferred[name]
        return f


class DiskCache:
    """Load-or-build of bundles. ``versions`` None: library_versions() (tests inject)."""

    def __init__(self, directory: Path | None = None,
                 versions: Mapping[str, str] | None = None,
                 max_bytes: int | None = None) -> None:
        self.directory = Path(directory) if directory is not None else cache_dir()
        self._versions = dict(versions) if versions is not None else None
        self.max_bytes = cache_max_bytes() if max_bytes is None else int(max_bytes)
        self.evicted = 0
        self._secret: bytes | None = None
        self.hits = 0
        self.misses = 0
        self.refused = 0

    @property
    def versions(self) -> dict[str, str]:
        if self._versions is None:
            self._versions = library_versions()
        return self._versions

    def key(self, kind: str, material: object) -> str:
        """Hex key of a bundle: kind, material (JSON-able) and the library versions."""
        text = json.dumps({"kind": kind, "material": material, "versions": self.versions},
                          sort_keys=True, default=repr)
        return f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:32]}"

    def get_or_build(self, kind: str, material: object, build: Callable[[], Bundle]
                     ) -> Bundle:
        """The stored bundle of (kind, material), else build() stored and returned."""
        key = self.key(kind, material)
        got = self.load(key)
        if got is not None:
            return got
        bundle = build()
        self.store(key, bundle)
        return bundle

    # ------------------------------------------------------------------ files
    def path(self, key: str) -> Path:
        return self.directory / f"{key}{SUFFIX}"

    def load(self, key: str, defer: Collection[str] = ()) -> Bundle | None:
        """The bundle under key, None (a miss) when absent, unreadable, corrupt or not ours.

        Functions named in ``defer`` stay serialised until ``Bundle.function`` asks for
        them (deserialising costs about 20 ms per MB; a caller with a compiled twin may
        never need them). A deferred Function that then fails to deserialise raises there:
        the file's HMAC vouched for it, so that is a casadi fault, not a foreign file.
        """
        got = self._load(key, frozenset(defer))
        if got is None:
            self.misses += 1
        else:
            self.hits += 1
        return got

    def _load(self, key: str, defer: frozenset[str]) -> Bundle | None:
        secret = self._key_material()
        if secret is None:
            return None
        path = self.path(key)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            logger.warning("cache file %s unreadable (%s): rebuilding", path, exc)
            return None
        head = len(MAGIC) + hashlib.sha256().digest_size
        mac = data[len(MAGIC): head]
        payload = data[head:]
        if not (data.startswith(MAGIC) and hmac.compare_digest(mac, _mac(secret, key, payload))):
            self.refused += 1
            logger.warning("cache file %s is corrupt or was not written here: rebuilding", path)
            return None
        try:
            bundle = _unpack(payload, defer)
        except (ValueError, KeyError, TypeError, RuntimeError, UnicodeDecodeError) as exc:
            self.refused += 1
            logger.warning("cache file %s does not load (%s): rebuilding", path, exc)
            return None
        with contextlib.suppress(OSError):  # deleted meanwhile: nothing to mark
            os.utime(path)  # recently used: the last to be evicted
        return bundle

    def store(self, key: str, bundle: Bundle) -> bool:
        """Write atomically (temp file + rename); False (logged) when the cache is unusable."""
        secret = self._key_material()
        if secret is None:
            return False
        try:
            payload = _pack(bundle)
        except RuntimeError as exc:
            logger.warning("bundle %s cannot be serialised (%s): not cached", key, exc)
            return False
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(MAGIC + _mac(secret, key, payload) + payload)
            os.replace(tmp, self.path(key))
        except OSError as exc:
            logger.warning("cache file %s not written: %s", self.path(key), exc)
            Path(tmp).unlink(missing_ok=True)
            return False
        self._evict(keep=self.path(key))
        return True

    def _evict(self, keep: Path) -> None:
        """Delete the least recently used bundles until the rest fit in max_bytes."""
        entries = []
        for path in self.directory.glob(f"*{SUFFIX}"):
            try:
                st = path.stat()
            except OSError:  # deleted meanwhile by another process
                continue
            entries.append((st.st_mtime, st.st_size, path))
        total = sum(size for _, size, _ in entries)
        for _, size, path in sorted(entries):
            if total <= self.max_bytes:
                break
            if path == keep:
                continue
            try:
                path.unlink()
            except OSError:
                continue
            total -= size
            self.evicted += 1
            logger.info("cache file %s evicted (least recently used; %.0f MB kept)", path,
                        total / 1e6)

    def private_dir(self) -> Path | None:
        """The cache directory when it exists and is ours (created 0700), else None."""
        d = self.directory
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            st = d.stat()
        except OSError as exc:
            logger.warning("cache directory %s unusable (%s): building without a cache", d, exc)
            return None
        if st.st_uid != os.getuid() or st.st_mode & 0o022:
            logger.warning("cache directory %s is not private to this user: not used", d)
            return None
        return d

    def _key_material(self) -> bytes | None:
        """The per-user secret, created on first use."""
        if self._secret is not None:
            return self._secret
        d = self.private_dir()
        if d is None:
            return None
        path = d / KEY_FILE
        if not path.exists():
            # complete before it is visible: written aside, then linked (one writer wins)
            try:
                fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-key-")
                with os.fdopen(fd, "wb") as fh:
                    fh.write(secrets.token_bytes(KEY_BYTES))
                try:
                    os.link(tmp, path)
                except FileExistsError:
                    pass
                finally:
                    os.unlink(tmp)
            except OSError as exc:
                logger.warning("cache key %s not created (%s): no cache", path, exc)
                return None
        try:
            st = path.stat()
            secret = path.read_bytes()
        except OSError as exc:
            logger.warning("cache key %s unreadable (%s): building without a cache", path, exc)
            return None
        if st.st_uid != os.getuid() or st.st_mode & 0o077 or len(secret) != KEY_BYTES:
            logger.warning("cache key %s is not a private key of this user: not used", path)
            return None
        self._secret = secret
        return secret


def _pack(bundle: Bundle) -> bytes:
    """Payload: header length (8 bytes), a JSON header naming every part and its length,
    then the parts (serialised Functions as text, blobs raw). No base64 or big JSON: a
    background load holds the interpreter lock as little as possible."""
    parts = [(k, f.serialize().encode()) for k, f in bundle.functions.items()]
    parts += list(bundle.deferred.items())
    blobs = list(bundle.blobs.items())
    header = json.dumps({"functions": [[k, len(b)] for k, b in parts],
                         "blobs": [[k, len(b)] for k, b in blobs]}).encode()
    return b"".join([len(header).to_bytes(8, "little"), header, *(b for _, b in parts),
                     *(b for _, b in blobs)])


def _unpack(payload: bytes, defer: frozenset[str] = frozenset()) -> Bundle:
    view = memoryview(payload)
    n = int.from_bytes(view[:8], "little")
    header = json.loads(bytes(view[8: 8 + n]))
    o = 8 + n
    bundle = Bundle()
    for name, size in header["functions"]:
        text = bytes(view[o: o + size])
        if name in defer:
            bundle.deferred[name] = text
        else:
            bundle.functions[name] = ca.Function.deserialize(text.decode())
        o += size
    for name, size in header["blobs"]:
        bundle.blobs[name] = bytes(view[o: o + size])
        o += size
    if o != len(payload):
        raise ValueError("payload length does not match its header")
    return bundle


def _mac(secret: bytes, key: str, payload: bytes) -> bytes:
    return hmac.new(secret, key.encode() + b"\0" + payload, hashlib.sha256).digest()


_DEFAULT: dict[Path, DiskCache] = {}


def default_cache() -> DiskCache:
    """The process's cache for the current cache_dir() (one per directory)."""
    d = cache_dir()
    if d not in _DEFAULT:
        _DEFAULT[d] = DiskCache(d)
    return _DEFAULT[d]
