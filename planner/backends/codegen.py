"""Optional C code generation of casadi Functions, compiled with the system C compiler.

The generated source is hashed (with the compiler, its flags and the casadi version) and
the shared library is kept in a per-user cache directory, so a second build of the same
Function only loads it. Without a compiler, or when anything in the chain fails, the
casadi Function itself is returned (same results, interpreted).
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


def compiled(f: ca.Function) -> ca.Function:
    """f as a compiled external Function with the same signature, or f when that fails."""
    cc = compiler()
    if cc is None:
        logger.info("no C compiler: %s stays interpreted", f.name())
        return f
    name = f.name()
    try:
        out = cache_dir()
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
        if out.stat().st_uid != os.getuid():
            logger.warning("%s is not ours: %s stays interpreted", out, name)
            return f
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(f)
            cg.generate(tmp + os.sep)
            src = Path(tmp) / f"{name}.c"
            key = hashlib.sha256(src.read_bytes())
            key.update(" ".join((cc, *CC_FLAGS, ca.__version__)).encode())
            lib = out / f"{name}_{key.hexdigest()[:20]}.so"
            if not lib.exists():
                part = Path(tmp) / "lib.so"
                subprocess.run([cc, *CC_FLAGS, "-o", str(part), str(src)], check=True,
                               capture_output=True, timeout=CC_TIMEOUT_S)
                os.replace(part, lib)  # atomic: concurrent builds never see half a file
        g = ca.external(name, str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        logger.warning("code generation of %s failed, interpreted instead: %s", name, exc)
        return f
    if g.n_in() != f.n_in() or g.n_out() != f.n_out() or any(
            g.sparsity_in(i) != f.sparsity_in(i) for i in range(f.n_in())) or any(
            g.sparsity_out(i) != f.sparsity_out(i) for i in range(f.n_out())):
        logger.warning("compiled %s does not match its source, interpreted instead", name)
        return f
    return g
