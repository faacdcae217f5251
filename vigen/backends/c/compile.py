"""Compile a generated C stepper once, cached by content, and load it safely.

:func:`shared_library` compiles ``<name>.c`` of a stepper folder into a shared library
with ``$CC`` (or ``gcc``/``cc``/``clang`` found with :func:`shutil.which`) and
``-O2 -fPIC -shared -std=c99``; :func:`load_library` also ``dlopen``\\ s it and checks it.
The runtime should use :func:`load_library`.

**What an entry proves.** An entry lives in the cache folder as ``<name>-<digest>.so`` with
``<name>-<digest>.sha256`` beside it. ``<digest>`` abbreviates the *cache key*: the sha256
of the cache format, the stepper name, the bytes of ``<name>.c`` and ``<name>.h`` (and of
the folder's files they include: a composed stepper's ``<name>_base.c`` and ``.h``), the
compiler's identity (resolved path and ``--version`` output), the compiler command and
the flags. The library is compiled from exactly the bytes that were hashed, together
with a generated translation unit that exports
``const char <name>_vigen_cache_key[] = "vigen-c-cache-key:<key>"``. An entry is used
only when all of these hold:

* the ``.so`` and the ``.sha256`` are regular files (never symlinks, folders or FIFOs:
  every cache file is opened with ``O_NOFOLLOW``), owned by the current user and of
  bounded size;
* the ``.sha256`` file holds the sha256 of the ``.so`` (so an interrupted write, which
  can only leave the checksum missing, or a corrupted library, is detected);
* the ``.so`` is a complete ELF file (every loaded segment lies inside the file: a
  truncated library would otherwise crash the process with SIGBUS in ``dlopen``) and
  contains the key string, so a foreign shared object is never even ``dlopen``\\ ed;
* after ``dlopen`` (:func:`load_library` only), ``<name>_vigen_cache_key`` holds exactly
  this key and every symbol the runtime needs (:data:`RUNTIME_SYMBOLS`) is exported.

An entry that fails the first three checks is rebuilt. An entry that fails the last is
unloaded, removed and rebuilt once; if the rebuilt library fails again, a
:class:`VigenError` says what is missing. Whatever sits at an entry path (a file, a
symlink, a folder) is replaced by ``rename``, never written through, so a planted
symlink cannot redirect a write outside the cache, and libraries are loaded only from a
regular file directly inside the real (symlink-resolved) cache folder. Entries are never
modified in place, so a library mapped by a running process is never changed under it.

**Concurrency.** Builds of one entry are serialized by ``flock`` on
``<name>-<digest>.lock``: of several processes (or threads) that miss the same entry at
once, one compiles and the others wait for it and reuse the result. Readers of a valid
entry take no lock. A library is compiled in a private ``.<name>-build-*`` folder and
renamed into place, then its checksum file is; build folders left behind by a killed
compile are swept after an hour.

**The cache folder** is ``$VIGEN_CACHE``, or ``~/.cache/vigen`` when it is unset or
empty. It must be a directory (created, mode 0700, if missing) owned by the current
user, writable by them and not writable by every user: anyone who can write it can
make vigen load their code. When ``VIGEN_CACHE`` is set and fails this, the load fails
with a :class:`UserError` that names ``VIGEN_CACHE``, the problem and what is expected
(an explicit setting is never silently ignored). When the *default* folder fails it,
vigen warns with one line on stderr and uses a private temporary folder (mode 0700,
removed at exit) for the rest of the process. Nothing here protects against the owner
of the cache folder, members of a group allowed to write it, or whoever controls its
parent folders: they are trusted.

Every command is an argument list; no shell is ever involved.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import errno
import fcntl
import hashlib
import os
import re
import shlex
import shutil
import stat
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from ...errors import CompilerNotFound, UserError, VigenError
from ...fsio import read_at_most

FLAGS = ("-O2", "-fPIC", "-shared", "-std=c99")
"""Flags of the cached shared library."""

OK, NONFINITE, NOT_CONVERGED, BAD_ARGUMENT, SINGULAR = 0, 1, 2, 3, 4
"""Status codes of the generated C (``<NAME>_OK`` ... in the header; ``SINGULAR`` only
from ``<name>_init`` of a stepper with a work struct)."""

RUNTIME_SYMBOLS: tuple[str, ...] = ("start", "step", "simulate", "simulate_status", "simulate_batch",
                                    "simulate_batch_status", "momentum", "energy")
"""Functions every generated stepper exports, as suffixes of ``<name>_``; the default
list :func:`load_library` checks."""

CACHE_FORMAT = "vigen-c-cache/2"
"""Version of the entry layout; part of every cache key."""

KEY_PREFIX = "vigen-c-cache-key:"
"""The cache key string in a library is ``KEY_PREFIX + <64 hex digits>``."""

_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}")
"""A stepper name (as ``vigen.spec`` validates it); it becomes a file name in the cache."""

_SUFFIX = re.compile(r"[a-z0-9_]{1,64}")
_HEX64 = re.compile(r"[0-9a-f]{64}")
_MAX_CHECKSUM_BYTES = 256
_MAX_LIBRARY_BYTES = 1 << 30
_LOCK_TIMEOUT = 1800.0
_COMPILE_TIMEOUT = 600
_STALE_BUILD_SECONDS = 3600.0

_KEY_SOURCE = """\
/* Generated by vigen: the cache key of this build of {name}.c. Do not edit. */
#if defined(__GNUC__)
#define VIGEN_EXPORT __attribute__((visibility("default")))
#else
#define VIGEN_EXPORT
#endif
extern VIGEN_EXPORT const char {name}_vigen_cache_key[];
VIGEN_EXPORT const char {name}_vigen_cache_key[] = "{key}";
"""

_FALLBACK: Path | None = None
"""The private temporary cache of this process, once the default one proved unusable."""


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` (split like a shell word list) or gcc / cc / clang on PATH.

    Raises :class:`CompilerNotFound` when there is none (or ``$CC`` cannot be split)."""
    env = os.environ.get("CC", "").strip()
    if env:
        try:
            words = shlex.split(env)
        except ValueError as exc:
            raise CompilerNotFound(f"CC={env!r} cannot be split into words ({exc})") from exc
        exe = shutil.which(words[0]) if words and words[0] else None
        if exe is None:
            raise CompilerNotFound(f"CC={env!r}: {words[0] if words else ''!r} not found on PATH")
        return [exe, *words[1:]]
    for cand in ("gcc", "cc", "clang"):
        exe = shutil.which(cand)
        if exe is not None:
            return [exe]
    raise CompilerNotFound("no C compiler found (set CC, or install gcc) to build the C backend")


@lru_cache(maxsize=8)
def _compiler_identity(command: tuple[str, ...]) -> str:
    """The resolved compiler path and its ``--version`` output (part of every cache key)."""
    try:
        out = subprocess.run([*command, "--version"], capture_output=True, text=True, errors="replace",
                             stdin=subprocess.DEVNULL, timeout=60, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompilerNotFound(f"{command[0]}: cannot run ({exc})") from exc
    return os.path.realpath(command[0]) + "\n" + out.stdout


def cache_dir() -> Path:
    """The configured cache folder: ``$VIGEN_CACHE``, or ``~/.cache/vigen`` when unset.

    Only the setting; the folder actually used can be a private temporary one (see the
    module docstring)."""
    env = os.environ.get("VIGEN_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "vigen"


# ----------------------------------------------------------------- the cache folder


def _root_problem(path: Path) -> str | None:
    """Why ``path`` cannot serve as the cache folder (creating it if missing), or None."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create the folder ({exc.strerror or exc})"
    try:
        st = os.stat(path)
    except OSError as exc:
        return f"cannot inspect the folder ({exc.strerror or exc})"
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a folder"
    if st.st_uid != os.geteuid():
        return f"it is owned by user {st.st_uid}, not by you (user {os.geteuid()})"
    if st.st_mode & stat.S_IWOTH:
        return "it is writable by every user, who could plant libraries in it"
    if not os.access(path, os.W_OK | os.X_OK):
        return "it is not writable"
    return None


def _cache_root() -> Path:
    """The real path of a usable cache folder (see the module docstring for the policy)."""
    global _FALLBACK
    env = os.environ.get("VIGEN_CACHE")
    if env:
        path = Path(env)
        problem = _root_problem(path)
        if problem is not None:
            raise UserError(f"VIGEN_CACHE={env!r} cannot hold the C compile cache: {problem}; expected a folder "
                            f"you own, writable by you and not by every user (or unset VIGEN_CACHE to use "
                            f"~/.cache/vigen)")
        return Path(os.path.realpath(path))
    try:
        default = Path.home() / ".cache" / "vigen"
        problem = _root_problem(default)
    except RuntimeError as exc:  # no home folder at all
        default, problem = Path("~/.cache/vigen"), str(exc)
    if problem is None:
        return Path(os.path.realpath(default))
    if _FALLBACK is None or _root_problem(_FALLBACK) is not None:
        try:
            made = Path(os.path.realpath(tempfile.mkdtemp(prefix="vigen-cache-")))
        except OSError as exc:
            raise VigenError(f"no usable C compile cache: {default}: {problem}, and no temporary folder "
                             f"({exc.strerror or exc}); set VIGEN_CACHE to a folder you own") from exc
        atexit.register(shutil.rmtree, made, ignore_errors=True)
        _FALLBACK = made
        sys.stderr.write(f"vigen: warning: the C compile cache {default} is unusable ({problem}); using "
                         f"{made} for this run (set VIGEN_CACHE to a writable folder to keep compiled steppers)\n")
        sys.stderr.flush()
    return _FALLBACK


# -------------------------------------------------------------- reading cache files


def _read_regular(path: Path, limit: int) -> bytes | None:
    """The bytes of ``path`` if it is a regular file (not a symlink, FIFO, device or
    folder) owned by the current user and at most ``limit`` bytes long; else None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or st.st_size > limit:
            return None
        data = read_at_most(fd, st.st_size)  # one byte more reveals a file that grew
        return data if len(data) <= limit else None
    except OSError:
        return None
    finally:
        os.close(fd)


def _elf_complete(data: bytes) -> bool:
    """Whether an ELF file's headers, loaded segments and section table all lie inside it.

    Data that is not ELF passes (``dlopen`` refuses it cleanly); a truncated ELF file
    does not (``dlopen`` would map pages past its end and die of SIGBUS on them)."""
    if data[:4] != b"\x7fELF":
        return True
    if len(data) < 52 or data[4] not in (1, 2) or data[5] not in (1, 2):
        return False
    wide, end = data[4] == 2, "<" if data[5] == 1 else ">"
    try:
        if wide:
            phoff, shoff = struct.unpack_from(end + "QQ", data, 32)
            phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", data, 54)
        else:
            phoff, shoff = struct.unpack_from(end + "II", data, 28)
            phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", data, 42)
        size = len(data)
        if phnum == 0 or phentsize < (56 if wide else 32) or phoff + phnum * phentsize > size:
            return False
        if shoff and shoff + shnum * shentsize > size:
            return False
        for k in range(phnum):
            at = phoff + k * phentsize
            if wide:
                (ptype,) = struct.unpack_from(end + "I", data, at)
                offset, _, _, filesz = struct.unpack_from(end + "QQQQ", data, at + 8)
            else:
                ptype, offset, _, _, filesz = struct.unpack_from(end + "IIIII", data, at)
            if ptype == 1 and offset + filesz > size:  # PT_LOAD
                return False
    except struct.error:
        return False
    return True


def _key_bytes(key: str) -> bytes:
    return (KEY_PREFIX + key).encode("ascii") + b"\0"


def _loadable(lib: Path, check: Path, key: str | None = None) -> bool:
    """Whether ``lib`` and its checksum file ``check`` form a complete, intact entry:
    both regular files of ours (not followed if symlinks), the checksum of bounded size
    and equal to the sha256 of ``lib``, ``lib`` a complete ELF file and, when ``key`` is
    given, carrying that cache key. Reads only; never ``dlopen``\\ s."""
    text = _read_regular(check, _MAX_CHECKSUM_BYTES)
    if text is None:
        return False
    try:
        want = text.decode("ascii").strip()
    except UnicodeDecodeError:
        return False
    if not _HEX64.fullmatch(want):
        return False
    data = _read_regular(lib, _MAX_LIBRARY_BYTES)
    if data is None or hashlib.sha256(data).hexdigest() != want or not _elf_complete(data):
        return False
    return key is None or _key_bytes(key) in data


# ----------------------------------------------------------------- writing entries


def _remove(path: Path) -> None:
    """Remove whatever is at ``path`` (a symlink itself, never its target; a folder with
    its contents); nothing if there is nothing."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _replace(src: Path, dst: Path) -> None:
    """Rename ``src`` over ``dst`` (a symlink at ``dst`` is replaced, not followed); a
    folder in the way is removed first."""
    try:
        os.replace(src, dst)
    except OSError as exc:
        if exc.errno not in (errno.EISDIR, errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):
            raise
        _remove(dst)
        os.replace(src, dst)


def _write_new(path: Path, data: bytes) -> None:
    """Create ``path`` (which must not exist: no planted file or symlink is reused) and
    write ``data`` durably."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@dataclass(frozen=True)
class _Entry:
    """One cache entry: where it lives, the key it must carry and what builds it."""

    name: str
    folder: Path
    root: Path
    key: str
    sources: tuple[tuple[str, bytes], ...]
    command: tuple[str, ...]

    @property
    def stem(self) -> str:
        return f"{self.name}-{self.key[:32]}"

    @property
    def lib(self) -> Path:
        return self.root / f"{self.stem}.so"

    @property
    def check(self) -> Path:
        return self.root / f"{self.stem}.sha256"

    @property
    def lock(self) -> Path:
        return self.root / f"{self.stem}.lock"

    def valid(self) -> bool:
        return _loadable(self.lib, self.check, self.key)


def _entry(folder: Path, name: str, extra_flags: tuple[str, ...]) -> _Entry:
    """Read the stepper's sources once and work out its cache entry."""
    folder = Path(folder)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise VigenError(f"{folder}: stepper name {str(name)[:70]!r} is not a valid name "
                         f"(expected [a-z][a-z0-9_]*, at most 64 characters)")
    if not all(isinstance(f, str) for f in extra_flags):
        raise VigenError(f"extra compiler flags must be strings, got {extra_flags!r}")
    src, hdr = folder / f"{name}.c", folder / f"{name}.h"
    try:
        if not src.is_file() or not hdr.is_file():
            raise VigenError(f"{folder}: no {name}.c / {name}.h (was the stepper built with the C backend?)")
        own: tuple[tuple[str, bytes], ...] = ((src.name, src.read_bytes()), (hdr.name, hdr.read_bytes()))
        sources = own + _included(folder, own)
    except OSError as exc:
        raise VigenError(f"{folder}: cannot read {name}.c / {name}.h ({exc.strerror or exc})") from exc
    cc = compiler()
    command = (*cc, *FLAGS, *extra_flags)
    h = hashlib.sha256()
    for part in (CACHE_FORMAT.encode(), name.encode(), sources[0][1], sources[1][1], _KEY_SOURCE.encode(),
                 _compiler_identity(tuple(cc)).encode(), "\0".join(cc).encode(),
                 "\0".join((*FLAGS, *extra_flags)).encode()):
        h.update(hashlib.sha256(part).digest())
    for fname, data in sources[2:]:  # a composed stepper's base (only then: other keys are unchanged)
        h.update(hashlib.sha256(fname.encode() + b"\0" + data).digest())
    return _Entry(name, folder, _cache_root(), h.hexdigest(), sources, command)


_INCLUDE = re.compile(rb'(?m)^#include "([a-z][a-z0-9_]{0,80}\.[ch])"')
"""A local include of a generated file: a composed ``<name>.c`` includes ``<name>_base.c``, its
header ``<name>_base.h`` (docs/math.md section 12); plain names in the stepper's folder only."""

_MAX_INCLUDED = 8


def _included(folder: Path, sources: tuple[tuple[str, bytes], ...]) -> tuple[tuple[str, bytes], ...]:
    """The files of ``folder`` that ``sources`` include (``#include "<file>"``, transitively),
    besides themselves, in the order they are first included: they are compiled, and hashed
    into the key, with the stepper. A name that is not a regular file of the folder is left
    to the compiler (which says it is missing)."""
    seen = {fname for fname, _ in sources}
    out: list[tuple[str, bytes]] = []
    todo = [data for _, data in sources]
    while todo:
        for match in _INCLUDE.finditer(todo.pop(0)):
            fname = match.group(1).decode("ascii")
            path = folder / fname
            if fname in seen or path.is_symlink() or not path.is_file():
                continue
            if len(out) >= _MAX_INCLUDED:
                raise VigenError(f"{folder}: the C stepper includes more than {_MAX_INCLUDED} files")
            seen.add(fname)
            data = path.read_bytes()
            out.append((fname, data))
            todo.append(data)
    return tuple(out)


@contextlib.contextmanager
def _locked(entry: _Entry) -> Iterator[None]:
    """Hold the entry's build lock (``flock`` on a regular file opened without following
    symlinks; anything else found there is removed and the lock file recreated)."""
    fd = -1
    for _ in range(3):
        try:
            fd = os.open(entry.lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            if exc.errno not in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EMLINK):
                raise
            _remove(entry.lock)
            continue
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid():
            break
        os.close(fd)
        fd = -1
        _remove(entry.lock)
    if fd < 0:
        raise VigenError(f"{entry.lock}: cannot create the build lock of the C compile cache")
    try:
        deadline = time.monotonic() + _LOCK_TIMEOUT
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise VigenError(f"{entry.lock}: another process has been compiling {entry.name} for "
                                     f"{_LOCK_TIMEOUT:.0f} s; giving up") from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # releases the lock


def _sweep(entry: _Entry) -> None:
    """Remove this stepper's build folders that a killed compile left over an hour ago."""
    now = time.time()
    with contextlib.suppress(OSError):
        for path in entry.root.glob(f".{entry.name}-build-*"):
            with contextlib.suppress(OSError):
                if now - os.lstat(path).st_mtime > _STALE_BUILD_SECONDS:
                    _remove(path)


def _build(entry: _Entry) -> None:
    """Compile the entry from the hashed bytes and publish it (library, then checksum).

    The caller holds the entry lock."""
    _sweep(entry)
    work = Path(tempfile.mkdtemp(prefix=f".{entry.name}-build-", dir=entry.root))
    try:
        paths = []
        for fname, text in entry.sources:
            _write_new(work / fname, text)
            paths.append(str(work / fname))
        keyfile = work / f"{entry.name}_vigen_cache_key.c"
        _write_new(keyfile, _KEY_SOURCE.format(name=entry.name, key=KEY_PREFIX + entry.key).encode("ascii"))
        out = work / "lib.so"
        argv = [*entry.command, "-o", str(out), str(keyfile), paths[0], "-lm"]
        try:
            proc = subprocess.run(argv, capture_output=True, text=True, errors="replace",
                                  stdin=subprocess.DEVNULL, timeout=_COMPILE_TIMEOUT, check=False)
        except subprocess.TimeoutExpired as exc:
            raise VigenError(f"compiling {entry.folder / paths[0]} took over {_COMPILE_TIMEOUT} s") from exc
        except OSError as exc:
            raise CompilerNotFound(f"{entry.command[0]}: cannot run ({exc.strerror or exc})") from exc
        src = entry.folder / f"{entry.name}.c"
        if proc.returncode != 0:
            raise VigenError(f"compiling {src} failed ({entry.command[0]} exit {proc.returncode}):\n"
                             f"{proc.stderr.strip()[-4000:]}")
        data = _read_regular(out, _MAX_LIBRARY_BYTES)
        if data is None or not data:
            raise VigenError(f"compiling {src}: {entry.command[0]} wrote no library")
        if _key_bytes(entry.key) not in data or not _elf_complete(data):
            raise VigenError(f"compiling {src}: the library {entry.command[0]} wrote does not carry the cache "
                             f"key {entry.name}_vigen_cache_key (is CC a C compiler? are the flags "
                             f"stripping symbols?)")
        with contextlib.suppress(OSError):  # durable before its checksum vouches for it
            fd = os.open(out, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        tmp_check = work / "check"
        _write_new(tmp_check, (hashlib.sha256(data).hexdigest() + "\n").encode("ascii"))
        _remove(entry.check)  # the entry is incomplete from here until the last rename
        _replace(out, entry.lib)
        _replace(tmp_check, entry.check)
        _fsync_dir(entry.root)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _ensure(entry: _Entry) -> Path:
    """The entry's library path, building it under the entry lock if it is not valid."""
    if entry.valid():
        return entry.lib
    try:
        with _locked(entry):
            if not entry.valid():  # another process may have built it meanwhile
                _build(entry)
    except OSError as exc:
        raise VigenError(f"cannot write the C compile cache entry {entry.lib} ({exc.strerror or exc}); "
                         f"check the cache folder, or set VIGEN_CACHE to another one") from exc
    return entry.lib


def shared_library(folder: Path, name: str, extra_flags: tuple[str, ...] = ()) -> Path:
    """Path of the compiled ``<name>.c`` of ``folder``, building it if the cache lacks it.

    The path is a regular file directly inside the real cache folder, its checksum file
    vouches for its bytes, it is a complete ELF file and it carries this build's cache
    key (see the module docstring); it has not been ``dlopen``\\ ed: prefer
    :func:`load_library`, which also checks the loaded symbols. Raises
    :class:`CompilerNotFound`, :class:`UserError` (an unusable ``VIGEN_CACHE``) or
    :class:`VigenError` (a failed compile, an unwritable entry)."""
    return _ensure(_entry(folder, name, tuple(extra_flags)))


def _dlclose(lib: ctypes.CDLL) -> None:
    """Unload ``lib`` (so that a rebuilt file at the same path is really loaded anew)."""
    import _ctypes

    close = getattr(_ctypes, "dlclose", None)
    handle = getattr(lib, "_handle", None)
    if close is not None and handle:
        with contextlib.suppress(OSError):
            close(handle)


def _mismatch(lib: ctypes.CDLL, entry: _Entry, symbols: Sequence[str]) -> str | None:
    """What the loaded ``lib`` lacks to be this entry, or None."""
    want = _key_bytes(entry.key)
    try:
        got = (ctypes.c_char * len(want)).in_dll(lib, f"{entry.name}_vigen_cache_key").raw
    except (ValueError, AttributeError):
        return f"it does not export {entry.name}_vigen_cache_key"
    if got != want:
        return f"its {entry.name}_vigen_cache_key is not the cache key of these sources"
    missing = [f"{entry.name}_{s}" for s in symbols if not hasattr(lib, f"{entry.name}_{s}")]
    return f"it does not export {', '.join(missing)}" if missing else None


def load_library(folder: Path, name: str, symbols: Sequence[str] = RUNTIME_SYMBOLS,
                 extra_flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """Compile (or reuse from the cache) ``<name>.c`` of ``folder``, ``dlopen`` it and
    prove it is this stepper built from these bytes.

    Returns a :class:`ctypes.CDLL` loaded from a regular file inside the cache folder
    whose ``<name>_vigen_cache_key`` equals the cache key of the current sources,
    compiler and flags, and which exports ``<name>_<s>`` for every ``s`` in ``symbols``
    (suffixes; default :data:`RUNTIME_SYMBOLS`). An entry that does not load or fails
    these checks is unloaded, removed and rebuilt once; if the rebuilt one fails too,
    raises :class:`VigenError` naming what is wrong. Also raises what
    :func:`shared_library` raises."""
    symbols = tuple(symbols)
    bad = [s for s in symbols if not isinstance(s, str) or not _SUFFIX.fullmatch(s)]
    if bad:
        raise VigenError(f"not symbol suffixes (expected [a-z0-9_]+): {bad!r}")
    entry = _entry(folder, name, tuple(extra_flags))
    problem = ""
    for attempt in range(2):
        path = _ensure(entry)
        seen: os.stat_result | None = None
        try:
            seen = os.lstat(path)
            lib = ctypes.CDLL(str(path))
        except OSError as exc:
            problem = f"it does not load ({exc})"
        else:
            found = _mismatch(lib, entry, symbols)
            if found is None:
                return lib
            problem = found
            _dlclose(lib)
            del lib
        if attempt == 0:
            try:
                with _locked(entry):
                    now = os.lstat(path)
                    if seen is None or (now.st_dev, now.st_ino) == (seen.st_dev, seen.st_ino):  # not rebuilt yet
                        _remove(entry.check)
                        _remove(entry.lib)
            except OSError:
                pass  # the rebuild below reports what is wrong with the folder
    raise VigenError(f"{entry.lib}: the compiled C stepper {name} from {entry.folder} is unusable even after a "
                     f"rebuild: {problem} (is CC a C compiler, and the cache folder not mounted noexec? "
                     f"set VIGEN_CACHE to another folder to retry)")
