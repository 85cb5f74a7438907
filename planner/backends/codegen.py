"""Optional C code generation of casadi Functions, compiled with the system C compiler.

The compiler runs as a child process while the caller goes on building (start();
.result() later); the library's bytes (Compilation.library) are kept by the caller in the
planner's disk cache (planner.cache, one policy for everything built at start), and
load() turns them back into a Function without compiling. Without a compiler, or when
anything in the chain fails, the casadi Function itself is returned (same results,
interpreted).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from planner.cache import Bundle, default_cache

logger = logging.getLogger(__name__)

CC_FLAGS = ("-shared", "-fPIC")
DEFAULT_OPT = "-O0"  # the optimisation level unless the caller picks one
CC_TIMEOUT_S = 60.0


def compiler() -> str | None:
    """Path of the C compiler ($CC, else gcc, else cc), None when there is none."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


def _work_dir() -> str:
    """A fresh private directory for sources and libraries on their way."""
    d = default_cache().private_dir()
    return tempfile.mkdtemp(dir=d, prefix=".cc-") if d is not None else tempfile.mkdtemp()


def _same_signature(f: ca.Function, g: ca.Function) -> bool:
    return (g.n_in() == f.n_in() and g.n_out() == f.n_out()
            and all(g.sparsity_in(i) == f.sparsity_in(i) for i in range(f.n_in()))
            and all(g.sparsity_out(i) == f.sparsity_out(i) for i in range(f.n_out())))


class Compilation:
    """One Function on its way to a shared library; result() waits for the compiler."""

    def __init__(self, f: ca.Function, opt: str = DEFAULT_OPT) -> None:
        self.f = f
        self.library: bytes | None = None  # the compiled library, once result() succeeded
        self._tmp: str | None = None
        self._proc: subprocess.Popen | None = None
        cc = compiler()
        if cc is None:
            logger.info("no C compiler: %s stays interpreted", f.name())
            return
        name = f.name()
        try:
            self._tmp = _work_dir()
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(f)
            cg.generate(self._tmp + os.sep)
            src = Path(self._tmp) / f"{name}.c"
            self._proc = subprocess.Popen(
                [cc, opt, *CC_FLAGS, "-o", str(Path(self._tmp) / "lib.so"), str(src)],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
            logger.warning("code generation of %s failed, interpreted instead: %s", name, exc)
            self._cleanup()

    def result(self) -> ca.Function:
        """The compiled Function, or the original one when compiling failed."""
        f, name = self.f, self.f.name()
        if self._proc is None:
            self._cleanup()
            return f
        try:
            try:
                _, err = self._proc.communicate(timeout=CC_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.communicate()
                raise
            if self._proc.returncode != 0:
                raise RuntimeError(f"compiler exit {self._proc.returncode}: "
                                   f"{err.decode(errors='replace')[:300]}")
            assert self._tmp is not None
            lib = Path(self._tmp) / "lib.so"
            g = ca.external(name, str(lib))
            data = lib.read_bytes()
        except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
            logger.warning("code generation of %s failed, interpreted instead: %s", name, exc)
            return f
        finally:
            self._cleanup()
        if not _same_signature(f, g):
            logger.warning("compiled %s does not match its source, interpreted instead", name)
            return f
        self.library = data
        return g

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._proc = None


def start(f: ca.Function, opt: str = DEFAULT_OPT) -> Compilation:
    """Generate the C source of f now and start compiling it in a child process."""
    return Compilation(f, opt)


def load(name: str, library: bytes) -> ca.Function | None:
    """The compiled Function ``name`` from a library's bytes, None when it does not load.

    The bytes come from the disk cache, which vouched for them: they were compiled from
    the Function stored beside them and checked against its signature then
    (Compilation.result), so the interpreted twin need not be deserialised to check again.
    """
    tmp = None
    try:
        tmp = _work_dir()
        path = Path(tmp) / "lib.so"
        path.write_bytes(library)
        return ca.external(name, str(path))  # loaded now: the file may go
    except (OSError, RuntimeError) as exc:
        logger.warning("cached library of %s does not load, interpreted instead: %s",
                       name, exc)
        return None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def compiled(f: ca.Function) -> ca.Function:
    """f as a compiled external Function with the same signature, or f when that fails.

    The library is kept in the disk cache under f's serialised form, the compiler and
    its flags, so a second call (any process) only loads it.
    """
    cc = compiler()
    if cc is None:
        return f
    cache = default_cache()
    material = {"function": hashlib.sha256(f.serialize().encode()).hexdigest(),
                "compiler": cc, "flags": [DEFAULT_OPT, *CC_FLAGS]}
    key = cache.key(f"cc-{f.name()}", material)
    bundle = cache.load(key)
    if bundle is not None and "lib" in bundle.blobs:
        g = load(f.name(), bundle.blobs["lib"])
        if g is not None and _same_signature(f, g):
            return g
        logger.warning("cached library of %s does not match it: interpreted", f.name())
        return f
    comp = start(f)
    g = comp.result()
    if comp.library is not None:
        cache.store(key, Bundle(blobs={"lib": comp.library}))
    return g
