"""Optional C code generation of casadi Functions, compiled with the system C compiler.

The generated source is hashed (with the compiler, its flags and the casadi version) and
the shared library is kept in a per-user cache directory, so a second build of the same
Function only loads it. The compiler runs as a child process while the caller goes on
building (start(); .result() later). Without a compiler, or when anything in the chain
fails, the casadi Function itself is returned (same results, interpreted).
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

logger = logging.getLogger(__name__)

CC_FLAGS = ("-O0", "-shared", "-fPIC")  # -O1 is no faster here and compiles 3x slower
CC_TIMEOUT_S = 60.0


def cache_dir() -> Path:
    """Where compiled Functions are kept (PLANNER_CODEGEN_DIR overrides)."""
    env = os.environ.get("PLANNER_CODEGEN_DIR")
    if env:
        return Path(env)
    return Path(tempfile.gettempdir()) / f"planner-codegen-{os.getuid()}"


def compiler() -> str | None:
    """Path of the C compiler ($CC, else gcc, else cc), None when there is none."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


class Compilation:
    """One Function on its way to a shared library; result() waits for the compiler."""

    def __init__(self, f: ca.Function) -> None:
        self.f = f
        self._lib: Path | None = None
        self._tmp: str | None = None
        self._proc: subprocess.Popen | None = None
        cc = compiler()
        if cc is None:
            logger.info("no C compiler: %s stays interpreted", f.name())
            return
        name = f.name()
        try:
            out = cache_dir()
            out.mkdir(mode=0o700, parents=True, exist_ok=True)
            if out.stat().st_uid != os.getuid():
                logger.warning("%s is not ours: %s stays interpreted", out, name)
                return
            self._tmp = tempfile.mkdtemp(dir=out)
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(f)
            cg.generate(self._tmp + os.sep)
            src = Path(self._tmp) / f"{name}.c"
            key = hashlib.sha256(src.read_bytes())
            key.update(" ".join((cc, *CC_FLAGS, ca.__version__)).encode())
            self._lib = out / f"{name}_{key.hexdigest()[:20]}.so"
            if not self._lib.exists():
                self._proc = subprocess.Popen(
                    [cc, *CC_FLAGS, "-o", str(Path(self._tmp) / "lib.so"), str(src)],
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
            logger.warning("code generation of %s failed, interpreted instead: %s", name, exc)
            self._lib = None
            self._cleanup()

    def result(self) -> ca.Function:
        """The compiled Function, or the original one when compiling failed."""
        f, name = self.f, self.f.name()
        try:
            if self._lib is None:
                return f
            if self._proc is not None:
                try:
                    _, err = self._proc.communicate(timeout=CC_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.communicate()
                    raise
                if self._proc.returncode != 0:
                    raise RuntimeError(f"compiler exit {self._proc.returncode}: "
                                       f"{err.decode(errors='replace')[:300]}")
                # atomic: concurrent builds never see half a file
                os.replace(Path(self._tmp) / "lib.so", self._lib)
            g = ca.external(name, str(self._lib))
        except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
            logger.warning("code generation of %s failed, interpreted instead: %s", name, exc)
            return f
        finally:
            self._cleanup()
        if g.n_in() != f.n_in() or g.n_out() != f.n_out() or any(
                g.sparsity_in(i) != f.sparsity_in(i) for i in range(f.n_in())) or any(
                g.sparsity_out(i) != f.sparsity_out(i) for i in range(f.n_out())):
            logger.warning("compiled %s does not match its source, interpreted instead", name)
            return f
        return g

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._proc = None


def start(f: ca.Function) -> Compilation:
    """Generate the C source of f now and start compiling it in a child process."""
    return Compilation(f)


def compiled(f: ca.Function) -> ca.Function:
    """f as a compiled external Function with the same signature, or f when that fails."""
    return start(f).result()
