"""Compile a generated C stepper once, cached by content.

:func:`shared_library` compiles ``<name>.c`` into a shared library with
``$CC`` (or ``gcc``/``cc`` found with :func:`shutil.which`) and
``-O2 -fPIC -shared -std=c99``. The library is cached in ``$VIGEN_CACHE`` (default
``~/.cache/vigen``) under the sha256 of the sources, the compiler's identity and the
flags; it is compiled to a temporary name and renamed into place, and a checksum file
written after it proves the entry complete, so an interrupted or corrupt entry is
detected and rebuilt. The compiler is called with an argument list, never a shell.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shlex
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ...errors import CompilerNotFound, VigenError

FLAGS = ("-O2", "-fPIC", "-shared", "-std=c99")
"""Flags of the cached shared library."""

OK, NONFINITE, NOT_CONVERGED, BAD_ARGUMENT = 0, 1, 2, 3
"""Status codes of the generated C (``<NAME>_OK`` ... in the header)."""

_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}")
"""A stepper name (as ``vigen.spec`` validates it); it becomes a file name in the cache."""

Array = NDArray[np.float64]
_DP = ctypes.POINTER(ctypes.c_double)
_LP = ctypes.POINTER(ctypes.c_long)


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` (split like a shell word list) or gcc / cc on PATH."""
    env = os.environ.get("CC", "").strip()
    if env:
        words = shlex.split(env)
        exe = shutil.which(words[0])
        if exe is None:
            raise CompilerNotFound(f"CC={env!r}: {words[0]!r} not found on PATH")
        return [exe, *words[1:]]
    for cand in ("gcc", "cc", "clang"):
        exe = shutil.which(cand)
        if exe is not None:
            return [exe]
    raise CompilerNotFound("no C compiler found (set CC, or install gcc) to build the C backend")


@lru_cache(maxsize=8)
def _compiler_identity(command: tuple[str, ...]) -> str:
    try:
        out = subprocess.run([*command, "--version"], capture_output=True, text=True, timeout=60, check=False)
    except OSError as exc:
        raise CompilerNotFound(f"{command[0]}: cannot run ({exc})") from exc
    return os.path.realpath(command[0]) + "\n" + out.stdout


def cache_dir() -> Path:
    env = os.environ.get("VIGEN_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "vigen"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _loadable(lib: Path, check: Path) -> bool:
    if not (lib.is_file() and check.is_file()):
        return False
    try:
        return check.read_text(encoding="ascii").strip() == _sha256(lib)
    except (OSError, UnicodeDecodeError):
        return False


def shared_library(folder: Path, name: str, extra_flags: tuple[str, ...] = ()) -> Path:
    """Path of the compiled ``<name>.c`` of ``folder``, building it if the cache lacks it."""
    if not _NAME.fullmatch(name):
        raise VigenError(f"{folder}: stepper name {name[:70]!r} is not a valid name "
                         f"(expected [a-z][a-z0-9_]*, at most 64 characters)")
    src, hdr = folder / f"{name}.c", folder / f"{name}.h"
    if not src.is_file() or not hdr.is_file():
        raise VigenError(f"{folder}: no {name}.c / {name}.h (was the stepper built with the C backend?)")
    cc = compiler()
    flags = (*FLAGS, *extra_flags)
    key = hashlib.sha256()
    for part in (src.read_bytes(), hdr.read_bytes(), _compiler_identity(tuple(cc)).encode(),
                 "\0".join(cc).encode(), "\0".join(flags).encode()):
        key.update(hashlib.sha256(part).digest())
    digest = key.hexdigest()[:32]
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    lib = root / f"{name}-{digest}.so"
    check = root / f"{name}-{digest}.sha256"
    if _loadable(lib, check):
        return lib
    work = Path(tempfile.mkdtemp(prefix=f".{name}-build-", dir=root))
    try:
        # Compile exactly the bytes that were hashed.
        shutil.copyfile(src, work / src.name)
        shutil.copyfile(hdr, work / hdr.name)
        out = work / "lib.so"
        proc = subprocess.run([*cc, *flags, "-o", str(out), str(work / src.name), "-lm"],
                              capture_output=True, text=True, timeout=600, check=False)
        if proc.returncode != 0:
            raise VigenError(f"compiling {src} failed ({cc[0]} exit {proc.returncode}):\n{proc.stderr.strip()}")
        sha = _sha256(out)
        os.replace(out, lib)
        tmp_check = work / "check"
        tmp_check.write_text(sha + "\n", encoding="ascii")
        os.replace(tmp_check, check)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return lib
