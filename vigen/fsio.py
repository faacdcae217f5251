"""Safe, atomic output for every vigen command.

Every command that writes (``vigen build``, ``vigen simulate``) goes through this module,
which guarantees, on Linux:

- **A bad output folder is refused before anything is written.** :func:`output_folder`
  raises :class:`~vigen.errors.UserError` (exit status 2, ``<path>: <what is wrong>;
  expected ...``) for an empty path, a path that is not a folder (``/dev/null``, a regular
  file), a path below a file (``FILE/sub``) and a folder that cannot be written (permissions,
  a read-only mount).
- **No link below OUT is followed.** ``OUT`` itself (and its ancestors) is the user's choice
  and is followed. Below it, ``OUT/<name>``, ``OUT/.<name>.lock``, ``OUT/.<name>.tmp-*``,
  ``OUT/.<name>.old-*`` and every file vigen creates are reached relative to a descriptor of
  ``OUT`` (or of vigen's own private temporary folder) and opened with ``O_NOFOLLOW``
  (new files also with ``O_EXCL``), so a symbolic link planted at any of those paths is
  refused with a :class:`UserError`, never followed: no file outside ``OUT`` is created or
  truncated. Every descriptor is ``O_CLOEXEC``.
- **Readers see the old folder or the new one, never a mix.** :func:`staged_folder` and
  :func:`write_folder` build the new ``OUT/<name>/`` in a private temporary sibling (files
  fsynced), then put it in place by one atomic exchange (``renameat2(RENAME_EXCHANGE)``)
  where the file system offers it, else by two renames that roll back on failure. SIGINT
  during that commit is deferred until the commit is complete (:func:`interrupts_deferred`),
  so an interrupt that surfaces as ``KeyboardInterrupt`` always means "nothing was changed".
  SIGKILL at any point leaves the previous folder or the new one.
- **One writer at a time.** Runs on the same ``OUT/<name>`` take turns on the
  ``flock`` of ``OUT/.<name>.lock``, held from before the temporary folder is made until
  after the commit.
- **Leftovers are cleaned, never used.** The temporary siblings of a killed run
  (``.<name>.tmp-*``, ``.<name>.old-*``) are removed by the next run on the same folder,
  under the lock; :func:`private_temp_folder` removes the folders of dead processes.
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import fcntl
import functools
import hashlib
import os
import secrets
import shutil
import signal
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from pathlib import Path
from types import FrameType
from typing import Any, BinaryIO

from .errors import UserError

__all__ = ["Stage", "interrupts_deferred", "output_folder", "private_temp_folder", "read_folder",
           "staged_folder", "write_folder"]

_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC
_DIR_NOFOLLOW = _DIR | os.O_NOFOLLOW
_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
_READ = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
FILE_MODE = 0o644
"""Mode of every file vigen writes (before the umask): outputs are for others to read."""
LOCK_MODE = 0o644
"""Mode of ``.<name>.lock`` (opened read-only: ``flock`` needs no write access)."""
_NOT_WRITABLE = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})
_RENAME_EXCHANGE = 2
_EXPECTED = "expected a folder vigen can write to, or a path where one can be made"


# ----------------------------------------------------------------- messages


def _kind(mode: int) -> str:
    for test, what in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISREG, "a regular file"),
                       (stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file or folder"


def _why_not_writable(folder: str | Path, exc: OSError | None = None) -> str:
    if (exc is not None and exc.errno == errno.EROFS) or _read_only_mount(folder):
        return "not writable (read-only file system)"
    return "not writable (permission denied)"


def _read_only_mount(folder: str | Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _user_error(path: str | Path, exc: OSError, where: str | Path | None = None) -> UserError:
    """``exc`` (from writing at ``path``) as the one-line message of a bad output path."""
    if exc.errno in _NOT_WRITABLE:
        what = _why_not_writable(where if where is not None else path, exc)
    elif exc.errno == errno.ENOTDIR:
        what = "a part of it is not a folder"
    elif exc.errno == errno.ELOOP:
        what = "too many levels of symbolic links"
    else:
        what = (exc.strerror or str(exc)).lower()
    return UserError(f"{path}: {what}; {_EXPECTED}")


# ------------------------------------------------------------ output folder


def output_folder(out: str | os.PathLike[str], create: bool = True) -> Path:
    """Check that ``out`` can receive vigen's outputs and return it as a :class:`Path`.

    ``out`` must be an existing folder that this process can write into, or a path whose
    deepest existing part is such a folder. With ``create`` the missing part is made
    (``mkdir -p``); without it nothing at all is written. Anything else raises
    :class:`UserError` with ``<out>: <what is wrong>; expected ...``, before anything is
    written: an empty path (it would silently mean the current folder), a non-folder
    (``/dev/null``, a file), a path through a file (``FILE/sub``), a folder that is not
    writable (permission bits for non-root users, a read-only mount or an immutable
    folder for everyone), a dangling link.
    """
    text = os.fspath(out)
    if text == "":
        raise UserError("'': an empty output path; expected a folder (give . for the current folder)")
    if "\0" in text:
        raise UserError(f"{text!r}: contains a NUL character; expected a folder path")
    path = Path(text)
    existing, missing = path, False
    while True:
        try:
            st = os.stat(existing)
            break
        except (FileNotFoundError, NotADirectoryError) as exc:
            if os.path.lexists(existing) and isinstance(exc, FileNotFoundError):
                raise UserError(f"{text}: {'' if existing == path else f'{existing} is '}a symbolic link "
                                f"to a missing {os.readlink(existing)}; {_EXPECTED}") from None
            if existing.parent == existing:
                raise _user_error(text, exc) from None
            existing, missing = existing.parent, True
        except OSError as exc:
            raise _user_error(text, exc) from None
    if not stat.S_ISDIR(st.st_mode):
        if existing == path:
            raise UserError(f"{text}: {_kind(st.st_mode)}, not a folder; {_EXPECTED}")
        raise UserError(f"{text}: {existing} is {_kind(st.st_mode)}, not a folder; {_EXPECTED}")
    if not _writable(existing):
        where = "" if existing == path else f"{existing} is "
        raise UserError(f"{text}: {where}{_why_not_writable(existing)}; {_EXPECTED}")
    if missing and create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _user_error(text, exc, existing) from None
        if not path.is_dir():  # a race, or a link made meanwhile to something else
            raise UserError(f"{text}: not a folder after it was made; {_EXPECTED}")
    return path


def _writable(folder: Path) -> bool:
    """Whether this process (its effective ids) may create entries in ``folder``."""
    eff = os.access in os.supports_effective_ids
    return os.access(folder, os.W_OK | os.X_OK, effective_ids=eff)


# ------------------------------------------------------------ small helpers


def _lstat_at(dfd: int, name: str) -> os.stat_result | None:
    try:
        return os.stat(name, dir_fd=dfd, follow_symlinks=False)
    except FileNotFoundError:
        return None


def _refusal(path: Path, dfd: int, name: str, st: os.stat_result, expected: str) -> UserError:
    what = _kind(st.st_mode)
    if stat.S_ISLNK(st.st_mode):
        try:
            what += f" (to {os.readlink(name, dir_fd=dfd)})"
        except OSError:
            pass
        return UserError(f"{path}: {what}; {expected}; vigen does not follow links in its output folder "
                         "(remove the link)")
    return UserError(f"{path}: {what}; {expected}")


def _check_name(name: str) -> str:
    if name in ("", ".", "..") or "/" in name or "\0" in name:
        raise UserError(f"{name!r}: not a folder name; expected a name such as paper_triangle")
    return name


def _parts(relpath: str) -> list[str]:
    parts = relpath.split("/")
    if any(p in ("", ".", "..") or "\0" in p for p in parts):
        raise ValueError(f"{relpath!r}: expected a relative path of plain names")
    return parts


def _umask() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def read_at_most(fd: int, limit: int, block: int = 1 << 20) -> bytes:
    """The bytes of ``fd`` up to its end, but never more than ``limit + 1``: a result longer
    than ``limit`` says the file is (or grew) over the limit, without reading all of it."""
    chunks: list[bytes] = []
    left = limit + 1
    while left > 0:
        chunk = os.read(fd, min(left, block))
        if not chunk:
            break
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_fd(fd: int, size_hint: int = 0) -> bytes:
    chunks: list[bytes] = []
    while True:
        block = os.read(fd, max(size_hint, 1 << 20))
        if not block:
            return b"".join(chunks)
        chunks.append(block)


def _remove_tree(dfd: int, name: str) -> None:
    """Remove ``name`` (in the folder ``dfd``) and everything below it, following no link;
    best effort: what cannot be removed stays (and is tried again by the next run)."""
    try:
        if sys.version_info >= (3, 11):
            shutil.rmtree(name, dir_fd=dfd)
        else:  # pragma: no cover - Python 3.10
            shutil.rmtree(os.path.join(f"/proc/self/fd/{dfd}", name))
    except FileNotFoundError:
        pass
    except OSError:
        try:
            os.unlink(name, dir_fd=dfd)  # a link or a file: remove the entry, never its target
        except OSError:
            pass


@functools.lru_cache(maxsize=1)
def _renameat2() -> Any:
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def _exchange(a: tuple[int, str], b: tuple[int, str]) -> bool:
    """Atomically swap the entries ``a`` and ``b`` (each a folder descriptor and a name).

    Returns False, having changed nothing, where the C library or the file system offers
    no ``RENAME_EXCHANGE``; raises :class:`OSError` on any other failure.
    """
    fn = _renameat2()
    if fn is None:
        return False
    if fn(a[0], os.fsencode(a[1]), b[0], os.fsencode(b[1]), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), b[1])


def _rename(a: tuple[int, str], b: tuple[int, str]) -> None:
    """Rename the entry ``a`` to ``b`` (each a folder descriptor and a name)."""
    os.rename(a[1], b[1], src_dir_fd=a[0], dst_dir_fd=b[0])


# --------------------------------------------------------------- interrupts

_deferring = threading.local()


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Run the block to its end even if SIGINT arrives meanwhile.

    A SIGINT received inside the block is held, not raised: the block (a commit) is not
    cut in half, and ``KeyboardInterrupt`` never reports "nothing was changed" after
    something was. If one arrived and the block completed, a note saying that the outputs
    are complete goes to stderr and the run goes on. Nested blocks defer to the outermost.
    Outside the main thread, or when SIGINT is not handled by Python, this does nothing.
    """
    previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    if getattr(_deferring, "active", False) or not callable(previous):
        yield
        return
    got: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        del frame
        got.append(signum)

    signal.signal(signal.SIGINT, hold)
    _deferring.active = True
    try:
        yield
    finally:
        _deferring.active = False
        signal.signal(signal.SIGINT, previous)
    if got:
        sys.stderr.write("vigen: interrupt received while the new outputs were being put in place; "
                         "they are complete\n")
        sys.stderr.flush()


# ----------------------------------------------------------- staged folders


class Stage:
    """The private temporary folder that :func:`staged_folder` turns into ``target``.

    Files are created only through :meth:`write` and :meth:`open`: relative to the
    folder's descriptor, with ``O_EXCL | O_NOFOLLOW``, mode :data:`FILE_MODE`, fsynced.
    :attr:`path` names the folder for reading (e.g. to load a stepper from it); it stops
    existing after :meth:`commit`.
    """

    def __init__(self, target: Path, out_fd: int, tmp_name: str, tmp_fd: int) -> None:
        self.target = target
        self._out_fd = out_fd
        self._tmp_name = tmp_name
        self._dirs: dict[tuple[str, ...], int] = {(): tmp_fd}
        self.committed = False

    @property
    def path(self) -> Path:
        """The temporary folder (a hidden sibling of :attr:`target`)."""
        return self.target.parent / self._tmp_name

    def _folder(self, parts: tuple[str, ...]) -> int:
        fd = self._dirs.get(parts)
        if fd is not None:
            return fd
        parent = self._folder(parts[:-1])
        try:
            os.mkdir(parts[-1], 0o777, dir_fd=parent)
        except FileExistsError:
            pass
        fd = os.open(parts[-1], _DIR_NOFOLLOW, dir_fd=parent)
        self._dirs[parts] = fd
        return fd

    def _create(self, relpath: str) -> int:
        if self.committed:
            raise ValueError(f"{self.target}: already committed")
        parts = _parts(relpath)
        try:
            parent = self._folder(tuple(parts[:-1]))
            return os.open(parts[-1], _NEW_FILE, FILE_MODE, dir_fd=parent)
        except (FileExistsError, NotADirectoryError) as exc:
            raise UserError(f"{self.path / relpath}: something was put into vigen's private temporary "
                            f"folder ({exc.strerror}); expected nothing there: refusing to follow or "
                            "overwrite it") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise UserError(f"{self.path / relpath}: a symbolic link was put into vigen's private "
                                "temporary folder; refusing to follow it") from None
            raise

    @contextmanager
    def open(self, relpath: str) -> Iterator[BinaryIO]:
        """A new file ``relpath`` (``a/b`` makes the folder ``a``) to write; fsynced on exit."""
        fh = os.fdopen(self._create(relpath), "wb")
        try:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        finally:
            fh.close()

    def write(self, relpath: str, data: bytes) -> None:
        """Write ``data`` to the new file ``relpath``, fsynced."""
        with self.open(relpath) as fh:
            fh.write(data)

    def sha256(self, relpath: str) -> str:
        """The sha256 of a file written into the stage (read back without following links)."""
        parts = _parts(relpath)
        fd = os.open(parts[-1], _READ, dir_fd=self._folder(tuple(parts[:-1])))
        try:
            digest = hashlib.sha256()
            while block := os.read(fd, 1 << 20):
                digest.update(block)
            return digest.hexdigest()
        finally:
            os.close(fd)

    def commit(self) -> None:
        """Put the stage in place of :attr:`target` atomically (idempotent).

        Sub-folders and the folder are fsynced and made ``0o777 & ~umask``; then, with
        SIGINT deferred, the stage and the old ``target`` are exchanged (or, without
        ``RENAME_EXCHANGE``, the old folder is renamed aside and the stage into place,
        rolled back if the second rename fails), the parent is fsynced and the old folder
        removed. Refuses (:class:`UserError`), changing nothing, if ``target`` became a link
        or a non-folder, or if the stage's own entry is no longer the folder it wrote into.
        """
        if self.committed:
            return
        for parts, fd in sorted(self._dirs.items(), key=lambda kv: -len(kv[0])):
            if parts:
                os.fsync(fd)
        top = self._dirs[()]
        os.fchmod(top, 0o777 & ~_umask())
        os.fsync(top)
        out, name, tmp = self._out_fd, self.target.name, self._tmp_name
        mine, there = os.fstat(top), _lstat_at(out, tmp)
        if there is None or (there.st_dev, there.st_ino) != (mine.st_dev, mine.st_ino):
            raise UserError(f"{self.path}: vigen's temporary folder was moved or replaced during the run; "
                            f"expected it in place: {self.target} was left as it was")
        with interrupts_deferred():
            st = _check_target(out, self.target, None)
            old: str | None = None
            if st is None:
                _rename((out, tmp), (out, name))
            elif _exchange((out, tmp), (out, name)):
                old = tmp
            else:
                old = _unused_name(out, f".{name}.old-")
                _rename((out, name), (out, old))
                try:
                    _rename((out, tmp), (out, name))
                except BaseException:
                    _rename((out, old), (out, name))
                    raise
            self.committed = True
            os.fsync(out)
            if old is not None:
                _remove_tree(out, old)

    def _close(self) -> None:
        for fd in self._dirs.values():
            os.close(fd)
        self._dirs.clear()


def _unused_name(dfd: int, prefix: str) -> str:
    while True:
        name = prefix + secrets.token_hex(6)
        if _lstat_at(dfd, name) is None:
            return name


def _make_temp(dfd: int, out: Path, name: str) -> tuple[str, int]:
    """Make the private (0700) folder ``.<name>.tmp-<random>`` in ``dfd``; its name and descriptor."""
    for _ in range(100):
        tmp = f".{name}.tmp-{secrets.token_hex(6)}"
        try:
            os.mkdir(tmp, 0o700, dir_fd=dfd)
        except FileExistsError:
            continue
        except OSError as exc:
            raise _user_error(out, exc) from None
        return tmp, os.open(tmp, _DIR_NOFOLLOW, dir_fd=dfd)
    raise FileExistsError(errno.EEXIST, "no unused temporary name", str(out / f".{name}.tmp-*"))


def _check_target(dfd: int, target: Path, replaceable: Callable[[list[str]], str | None] | None
                  ) -> os.stat_result | None:
    """The lstat of ``target`` (None when absent); refuses a link, a non-folder, and a folder
    that ``replaceable`` says (given its entry names) must not be replaced."""
    st = _lstat_at(dfd, target.name)
    if st is None:
        return None
    expected = "expected a folder written by vigen, or nothing"
    if not stat.S_ISDIR(st.st_mode):
        raise _refusal(target, dfd, target.name, st, expected)
    if replaceable is not None:
        fd = os.open(target.name, _DIR_NOFOLLOW, dir_fd=dfd)
        try:
            with os.scandir(fd) as it:
                names = sorted(e.name for e in it)
        finally:
            os.close(fd)
        problem = replaceable(names)
        if problem:
            raise UserError(f"{target}: {problem}")
    return st


def _leftovers(dfd: int, out: Path, name: str) -> list[str]:
    """Names of the temporary siblings of ``name``; refuses any that is not a folder
    (vigen makes only folders there: anything else was planted)."""
    prefixes = (f".{name}.tmp-", f".{name}.old-")
    with os.scandir(dfd) as it:
        found = sorted(e.name for e in it if e.name.startswith(prefixes))
    for entry in found:
        st = _lstat_at(dfd, entry)
        if st is not None and not stat.S_ISDIR(st.st_mode):
            raise _refusal(out / entry, dfd, entry, st,
                           "expected a folder left by an interrupted vigen run, or nothing")
    return found


def _open_lock(dfd: int, out: Path, name: str) -> int:
    lock = f".{name}.lock"
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                     LOCK_MODE, dir_fd=dfd)
    except OSError as exc:
        st = _lstat_at(dfd, lock)
        if st is not None and not stat.S_ISREG(st.st_mode):  # a link (ELOOP), a folder (EISDIR), ...
            raise _refusal(out / lock, dfd, lock, st, "expected vigen's lock file, or nothing") from None
        if exc.errno in _NOT_WRITABLE:
            raise _user_error(out, exc) from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise UserError(f"{out / lock}: {_kind(st.st_mode)}; expected vigen's lock file (a regular file), "
                        "or nothing")
    return fd


@contextmanager
def staged_folder(target: str | os.PathLike[str], *,
                  replaceable: Callable[[list[str]], str | None] | None = None,
                  on_wait: Callable[[Path], None] | None = None) -> Iterator[Stage]:
    """Lock ``target``'s name, stage a new ``target`` folder, and put it in place on exit.

    Before anything is written, ``target.parent`` is checked (and made) by
    :func:`output_folder`, and ``target`` must be absent or a real folder (not a link)
    that ``replaceable`` accepts (it gets the folder's entry names and returns a problem,
    or None). Then the lock ``.<name>.lock`` is taken (``on_wait(target)`` is called first
    if another run holds it), the leftovers of killed runs are removed, and the body gets
    a :class:`Stage` to write into. Leaving the block normally commits (see
    :meth:`Stage.commit`); leaving it by an exception, KeyboardInterrupt included, removes
    the stage and leaves ``target`` exactly as it was. The lock is held until the end.
    """
    target = Path(target)
    name = _check_name(target.name)
    out = output_folder(target.parent)
    try:
        dfd = os.open(out, _DIR)
    except OSError as exc:
        raise _user_error(out, exc) from None
    try:
        _check_target(dfd, target, replaceable)
        _leftovers(dfd, out, name)
        lock = _open_lock(dfd, out, name)
        try:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if on_wait is not None:
                    on_wait(target)
                fcntl.flock(lock, fcntl.LOCK_EX)
            _check_target(dfd, target, replaceable)
            for entry in _leftovers(dfd, out, name):
                _remove_tree(dfd, entry)
            tmp_name, tmp_fd = _make_temp(dfd, out, name)
            stage = Stage(target, dfd, tmp_name, tmp_fd)
            try:
                yield stage
                stage.commit()
            finally:
                stage._close()
                if not stage.committed:
                    _remove_tree(dfd, tmp_name)
        finally:
            os.close(lock)
    finally:
        os.close(dfd)


def write_folder(target: Path, files: Mapping[str, bytes]) -> None:
    """Write ``files`` (relative name -> bytes) as the folder ``target``, atomically.

    Readers see the old folder or the new one, never a mix, whatever happens (SIGINT,
    SIGKILL, a full disk, a concurrent run); see :func:`staged_folder`. A bad output
    folder, or a link or non-folder at ``target``, raises :class:`UserError` and writes
    nothing.
    """
    with ExitStack() as gate:
        with staged_folder(target) as stage:
            for name, data in sorted(files.items()):
                stage.write(name, data)
            gate.enter_context(interrupts_deferred())  # until the lock is released, too
            stage.commit()


# ------------------------------------------------------------------ reading


def read_folder(folder: str | os.PathLike[str], below: str | os.PathLike[str],
                max_bytes: int = 1 << 28) -> dict[str, bytes] | None:
    """The regular files directly in ``folder``, by name, read without following links.

    ``below`` is an ancestor of ``folder``; it is followed, every component from it down to
    ``folder`` is opened with ``O_NOFOLLOW``. Returns None (reads nothing more) when
    ``folder`` is missing or reached through a link, when it holds anything but regular
    files (a link, a pipe, a sub-folder), or more than ``max_bytes`` in all. Never blocks
    on a planted pipe or device.
    """
    rel = Path(folder).relative_to(below)
    try:
        fd = os.open(below, _DIR)
    except OSError:
        return None
    try:
        for part in rel.parts:
            sub = os.open(part, _DIR_NOFOLLOW, dir_fd=fd)
            os.close(fd)
            fd = sub
        with os.scandir(fd) as it:
            names = sorted(e.name for e in it)
        out: dict[str, bytes] = {}
        total = 0
        for entry in names:
            st = os.stat(entry, dir_fd=fd, follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode):
                return None
            ffd = os.open(entry, _READ, dir_fd=fd)
            try:
                fst = os.fstat(ffd)
                total += fst.st_size
                if (fst.st_ino, fst.st_dev) != (st.st_ino, st.st_dev) or total > max_bytes:
                    return None
                out[entry] = _read_fd(ffd, fst.st_size + 1)
            finally:
                os.close(ffd)
        return out
    except OSError:
        return None
    finally:
        os.close(fd)


# -------------------------------------------------- private temporary folders

_PRIVATE: dict[str, tuple[Path, int]] = {}
_PRIVATE_LOCK = threading.Lock()
_OWNER = ".owner"
_ORPHAN_AGE = 600.0
"""Seconds after which a private folder without an owner file (its maker was killed
between making it and locking it) counts as abandoned."""


def private_temp_folder(purpose: str) -> Path:
    """A folder only this process uses: ``<tempdir>/vigen-<purpose>-*``, mode 0700.

    Every call with the same ``purpose`` gives the same folder; it is removed when the
    process exits. The process holds an ``flock`` on the folder's ``.owner`` file for its
    lifetime, so the folders of killed processes (whose lock is free) are recognised and
    removed by the first call of any later process; folders of other users, links and
    folders of live processes are left alone.
    """
    with _PRIVATE_LOCK:
        known = _PRIVATE.get(purpose)
        if known is not None and known[0].is_dir():
            return known[0]
        base = Path(tempfile.gettempdir())
        prefix = f"vigen-{purpose}-"
        _remove_dead(base, prefix)
        path = Path(tempfile.mkdtemp(prefix=prefix, dir=base))
        fd = os.open(path / _OWNER, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        _PRIVATE[purpose] = (path, fd)
        if known is None:
            atexit.register(_drop_private, purpose)
        return path


def _drop_private(purpose: str) -> None:
    entry = _PRIVATE.pop(purpose, None)
    if entry is not None:
        shutil.rmtree(entry[0], ignore_errors=True)
        os.close(entry[1])


def _remove_dead(base: Path, prefix: str) -> None:
    """Remove ``base/<prefix>*`` folders of this user whose owner no longer runs."""
    try:
        bfd = os.open(base, _DIR)
    except OSError:
        return
    try:
        with os.scandir(bfd) as it:
            names = [e.name for e in it if e.name.startswith(prefix)]
        for entry in names:
            st = _lstat_at(bfd, entry)
            if st is None or not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid():
                continue
            if _abandoned(bfd, entry, st):
                _remove_tree(bfd, entry)
    except OSError:
        pass
    finally:
        os.close(bfd)


def _abandoned(bfd: int, entry: str, st: os.stat_result) -> bool:
    try:
        dfd = os.open(entry, _DIR_NOFOLLOW, dir_fd=bfd)
    except OSError:
        return False
    try:
        try:
            ofd = os.open(_OWNER, _READ, dir_fd=dfd)
        except FileNotFoundError:
            return time.time() - st.st_mtime > _ORPHAN_AGE
        try:
            fcntl.flock(ofd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # its owner is alive
        finally:
            os.close(ofd)
        return True
    except OSError:
        return False
    finally:
        os.close(dfd)
