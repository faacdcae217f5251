"""``vigen.fsio``: output checks, no links followed, atomic folders, leftovers, interrupts.

What each group proves:

1. *Links are refused, never followed*: a symbolic link at ``OUT/.<name>.lock``,
   ``OUT/<name>``, ``OUT/.<name>.tmp-*`` or inside the stage makes the write fail with a
   :class:`UserError` (``vigen build``: exit 2) and creates or changes nothing outside OUT;
   the stage's files are written through its descriptor, so moving it mid-run cannot
   redirect them.
2. *Bad output folders*: ``''``, ``/dev/null``, ``FILE/sub``, a dangling link and a
   read-only folder are refused with ``vigen: <path>: <what is wrong>; expected ...`` and
   exit 2 by ``vigen build`` and ``vigen simulate``, with nothing written. The read-only
   case is real: a read-only bind mount in a private mount namespace when running as
   root (root ignores permission bits), mode 0555 otherwise.
3. *Atomicity*: an interrupt before the commit keeps the old folder; one during the
   commit is deferred and the new folder goes in complete; the two-rename fallback rolls
   back.
4. *Leftovers* of killed runs are removed by the next run (without following links in
   them); private temporary folders of dead processes are removed, live ones kept.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from vigen import fsio
from vigen.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "examples" / "paper_triangle.yaml"


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


@pytest.fixture
def victim(tmp_path: Path) -> Path:
    """A folder outside OUT with one file: nothing may appear in it or change."""
    v = tmp_path / "victim"
    v.mkdir()
    (v / "precious").write_bytes(b"keep me")
    return v


def assert_untouched(victim: Path) -> None:
    assert tree(victim) == {"precious": b"keep me"}


# ------------------------------------------------------------- 1. links refused


def test_lock_link_is_refused_not_followed(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    for link_to in (victim / "created-by-lock", victim / "precious"):  # dangling, then an existing file
        lock = out / ".x.lock"
        lock.unlink(missing_ok=True)
        lock.symlink_to(link_to)
        with pytest.raises(UserError, match=r"\.x\.lock: a symbolic link .*does not follow links"):
            fsio.write_folder(out / "x", {"a": b"1"})
        assert_untouched(victim)
        assert not (out / "x").exists() and hidden(out) == [".x.lock"]


def test_lock_that_is_not_a_regular_file_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / ".x.lock")  # opened O_NONBLOCK: refused, not waited on
    with pytest.raises(UserError, match="named pipe"):
        fsio.write_folder(out / "x", {"a": b"1"})


@pytest.mark.parametrize("kind", ["link_to_folder", "dangling_link", "file"])
def test_target_that_is_not_a_real_folder_is_refused(tmp_path: Path, victim: Path, kind: str) -> None:
    out = tmp_path / "out"
    out.mkdir()
    target = out / "x"
    if kind == "link_to_folder":
        target.symlink_to(victim)
    elif kind == "dangling_link":
        target.symlink_to(victim / "new")
    else:
        target.write_bytes(b"mine")
    with pytest.raises(UserError, match="symbolic link" if "link" in kind else "regular file"):
        fsio.write_folder(target, {"a": b"1"})
    assert_untouched(victim)
    assert target.is_symlink() if "link" in kind else target.read_bytes() == b"mine"
    assert hidden(out) == []  # refused before the lock was even made


def test_planted_temporary_sibling_link_is_refused(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    (out / ".x.tmp-planted").symlink_to(victim)
    with pytest.raises(UserError, match=r"\.x\.tmp-planted: a symbolic link"):
        fsio.write_folder(out / "x", {"a": b"new"})
    assert_untouched(victim)
    assert tree(out / "x") == {"a": b"old"}


def test_link_planted_inside_the_stage_is_refused(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(UserError, match="refusing"), fsio.staged_folder(out / "x") as stage:
        (stage.path / "a").symlink_to(victim / "precious")
        (stage.path / "sub").symlink_to(victim)
        try:
            stage.write("sub/b", b"evil")
        except UserError:
            pass
        else:  # pragma: no cover - the assertion below reports it
            raise AssertionError("wrote through a planted link to a folder")
        stage.write("a", b"evil")
    assert_untouched(victim)
    assert not (out / "x").exists()
    assert hidden(out) == [".x.lock"]  # the stage is removed


def test_stage_moved_mid_run_cannot_redirect_writes(tmp_path: Path, victim: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """An attacker who swaps the temporary folder for a link gets nothing written outside OUT."""
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    real = fsio._make_temp

    def swapped(dfd: int, where: Path, name: str) -> tuple[str, int]:
        tmp, fd = real(dfd, where, name)
        os.rename(where / tmp, where / "moved-away")
        (where / tmp).symlink_to(victim)
        return tmp, fd

    monkeypatch.setattr(fsio, "_make_temp", swapped)
    with pytest.raises(UserError, match="moved or replaced"):
        fsio.write_folder(out / "x", {"a": b"new", "b": b"new"})
    assert_untouched(victim)
    assert tree(out / "x") == {"a": b"old"}
    assert tree(out / "moved-away") == {"a": b"new", "b": b"new"}  # the writes stayed inside OUT


def test_files_are_created_exclusively_with_the_documented_modes(tmp_path: Path) -> None:
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"1", "sub/b": b"2"})
    umask = fsio._umask()
    assert stat.S_IMODE((out / "x" / "a").stat().st_mode) == fsio.FILE_MODE & ~umask
    assert stat.S_IMODE((out / "x").stat().st_mode) == 0o777 & ~umask
    assert stat.S_IMODE((out / ".x.lock").stat().st_mode) == fsio.LOCK_MODE & ~umask
    assert tree(out / "x") == {"a": b"1", "sub/b": b"2"}
    with pytest.raises(ValueError):
        fsio.write_folder(out / "x", {"../escape": b"1"})
    assert not (out / "escape").exists()


@pytest.mark.slow
def test_build_cli_refuses_a_lock_link_with_exit_2(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / ".paper_triangle.lock").symlink_to(victim / "created")
    proc = run_cli("build", str(SPEC), "-o", str(out))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"vigen: {out}/.paper_triangle.lock: a symbolic link"), proc.stderr
    assert "Traceback" not in proc.stderr
    assert_untouched(victim)
    assert sorted(p.name for p in out.iterdir()) == [".paper_triangle.lock"]


# ---------------------------------------------------------- 2. bad output folders


def run_cli(*args: str, prefix: tuple[str, ...] = (), cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*prefix, sys.executable, "-m", "vigen.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, check=False)


def read_only(folder: Path) -> tuple[str, ...]:
    """Make ``folder`` read-only for the command run with the returned prefix.

    Root ignores permission bits, so for root the command runs in a private mount
    namespace where ``folder`` is a read-only bind mount of itself (nothing changes
    outside that process); other users get mode 0555.
    """
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return ()
    unshare = shutil.which("unshare")
    assert unshare, "running as root, a read-only folder needs unshare(1) for a read-only bind mount"
    prefix = (unshare, "-m", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', str(folder))
    probe = subprocess.run([*prefix, "sh", "-c", f"touch '{folder}/probe'"], capture_output=True, check=False)
    assert probe.returncode != 0 and not (folder / "probe").exists(), "the read-only bind mount did not work"
    return prefix


@pytest.fixture(scope="module")
def bad_outs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bad-out")
    (root / "FILE").write_bytes(b"a file")
    (root / "ro").mkdir()
    (root / "dangling").symlink_to(root / "nowhere")
    return root


def bad_out_cases(root: Path) -> list[tuple[str, str, tuple[str, ...]]]:
    """(the -o value, the expected message after 'vigen: ', the command prefix)."""
    ro = read_only(root / "ro")
    why_ro = "read-only file system" if os.geteuid() == 0 else "permission denied"
    return [
        ("/dev/null", "/dev/null: a character device, not a folder; expected a folder", ()),
        (f"{root}/FILE/sub", f"{root}/FILE/sub: {root}/FILE is a regular file, not a folder; expected a folder", ()),
        (f"{root}/FILE", f"{root}/FILE: a regular file, not a folder; expected a folder", ()),
        (f"{root}/dangling", f"{root}/dangling: a symbolic link to a missing {root}/nowhere; expected a folder", ()),
        (f"{root}/ro", f"{root}/ro: not writable ({why_ro}); expected a folder", ro),
        (f"{root}/ro/new/deeper", f"{root}/ro/new/deeper: {root}/ro is not writable ({why_ro}); expected a folder",
         ro),
    ]


@pytest.mark.slow
@pytest.mark.parametrize("command", ["build", "simulate"])
def test_bad_output_folders_exit_2_and_write_nothing(bad_outs: Path, command: str) -> None:
    before = sorted(str(p.relative_to(bad_outs)) for p in bad_outs.rglob("*"))
    extra = ("--horizon", "0.05", "--compare", "none", "--quiet") if command == "simulate" else ()
    for out, message, prefix in bad_out_cases(bad_outs):
        proc = run_cli(command, str(SPEC), "-o", out, *extra, prefix=prefix)
        # click refuses an existing regular file itself (exit 2, its own wording).
        if out.endswith("/FILE") and "is a file" in proc.stderr:
            assert proc.returncode == 2
            continue
        assert proc.returncode == 2, (out, proc.returncode, proc.stderr)
        assert proc.stderr.strip() == f"vigen: {message} vigen can write to, or a path where one can be made", \
            (out, proc.stderr)
        assert (bad_outs / "FILE").read_bytes() == b"a file"
        assert sorted(str(p.relative_to(bad_outs)) for p in bad_outs.rglob("*")) == before, out


def test_output_folder_checks(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"^'': an empty output path; expected a folder \(give \. for"):
        fsio.output_folder("")
    with pytest.raises(UserError, match="^/dev/null: a character device, not a folder; expected"):
        fsio.output_folder("/dev/null")
    with pytest.raises(UserError, match="^/dev/null: a character device"):
        fsio.write_folder(Path("/dev/null/x"), {"a": b"1"})
    assert fsio.output_folder(tmp_path / "a" / "b", create=False) == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()
    assert fsio.output_folder(tmp_path / "a" / "b").is_dir()


def test_output_folder_not_writable_by_access(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Writability is asked of the kernel for the effective ids (access(2)), not guessed
    from the mode bits, so root is told the truth too."""
    monkeypatch.setattr(fsio.os, "access", lambda *a, **k: False)
    with pytest.raises(UserError, match=r"not writable \(permission denied\); expected"):
        fsio.output_folder(tmp_path)
    with pytest.raises(UserError, match=r"is not writable"):
        fsio.write_folder(tmp_path / "new" / "x", {"a": b"1"})
    assert list(tmp_path.iterdir()) == []


def test_write_errors_at_the_lock_become_user_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the access(2) check (ACLs, a race): EROFS at the first write is still exit 2."""
    real = os.open

    def erofs(path: str, flags: int, mode: int = 0o777, *, dir_fd: int | None = None) -> int:
        if str(path).endswith(".lock"):
            raise OSError(30, "Read-only file system", path)
        return real(path, flags, mode, dir_fd=dir_fd)

    monkeypatch.setattr(fsio.os, "open", erofs)
    with pytest.raises(UserError, match=r"not writable \(read-only file system\)"):
        fsio.write_folder(tmp_path / "x", {"a": b"1"})
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ 3. atomicity


def test_interrupt_before_the_commit_keeps_the_old_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    real = fsio.Stage.write

    def write(self: fsio.Stage, name: str, data: bytes) -> None:
        if name == "b":
            raise KeyboardInterrupt
        real(self, name, data)

    monkeypatch.setattr(fsio.Stage, "write", write)
    with pytest.raises(KeyboardInterrupt):
        fsio.write_folder(out / "x", {"a": b"new", "b": b"new"})
    assert tree(out / "x") == {"a": b"old"}
    assert hidden(out) == [".x.lock"]


def test_interrupt_during_the_commit_is_deferred(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """SIGINT in the middle of the swap: the swap completes and no KeyboardInterrupt says
    'nothing was changed' about a folder that did change."""
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    real = fsio._exchange

    def exchange(a: tuple[int, str], b: tuple[int, str]) -> bool:
        os.kill(os.getpid(), signal.SIGINT)
        return real(a, b)

    monkeypatch.setattr(fsio, "_exchange", exchange)
    fsio.write_folder(out / "x", {"a": b"new"})
    assert tree(out / "x") == {"a": b"new"}
    assert "interrupt received while the new outputs were being put in place; they are complete" in \
        capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the usual handler is back


@pytest.mark.parametrize("fail_second", [False, True])
def test_two_rename_fallback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fail_second: bool) -> None:
    """Without RENAME_EXCHANGE: old aside, new in; a failure of the second rename rolls back."""
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    monkeypatch.setattr(fsio, "_exchange", lambda a, b: False)
    real = fsio._rename
    calls: list[str] = []

    def rename(a: tuple[int, str], b: tuple[int, str]) -> None:
        calls.append(b[1])
        if fail_second and len(calls) == 2:
            raise KeyboardInterrupt
        real(a, b)

    monkeypatch.setattr(fsio, "_rename", rename)
    if fail_second:
        with pytest.raises(KeyboardInterrupt):
            fsio.write_folder(out / "x", {"a": b"new", "b": b"x"})
        assert tree(out / "x") == {"a": b"old"}
    else:
        fsio.write_folder(out / "x", {"a": b"new", "b": b"x"})
        assert tree(out / "x") == {"a": b"new", "b": b"x"}
    assert calls[0].startswith(".x.old-") and calls[1] == "x"
    assert hidden(out) == [".x.lock"]


def test_first_write_into_a_new_output_folder(tmp_path: Path) -> None:
    fsio.write_folder(tmp_path / "a" / "b" / "x", {"a": b"1"})
    assert tree(tmp_path / "a" / "b" / "x") == {"a": b"1"}
    assert hidden(tmp_path / "a" / "b") == [".x.lock"]


# ------------------------------------------------------------------ 4. leftovers


def test_leftovers_of_killed_runs_are_removed_without_following_links(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"old"})
    for name in (".x.tmp-dead1", ".x.old-dead2"):
        (out / name / "stepper").mkdir(parents=True)
        (out / name / "simulation.npz").write_bytes(b"half an archive")
        (out / name / "link").symlink_to(victim)
        (out / name / "stepper" / "link").symlink_to(victim / "precious")
    (out / ".y.tmp-other").mkdir()  # another name's: not ours to remove
    fsio.write_folder(out / "x", {"a": b"new"})
    assert tree(out / "x") == {"a": b"new"}
    assert hidden(out) == [".x.lock", ".y.tmp-other"]
    assert_untouched(victim)


def test_read_folder_reads_only_regular_files_without_links(tmp_path: Path, victim: Path) -> None:
    out = tmp_path / "out"
    fsio.write_folder(out / "x", {"a": b"1", "b": b"2"})
    assert fsio.read_folder(out / "x", below=out) == {"a": b"1", "b": b"2"}
    os.mkfifo(out / "x" / "fifo")  # would block a plain open()
    assert fsio.read_folder(out / "x", below=out) is None
    (out / "x" / "fifo").unlink()
    (out / "x" / "c").symlink_to(victim / "precious")
    assert fsio.read_folder(out / "x", below=out) is None
    (out / "x" / "c").unlink()
    (out / "y").symlink_to(out / "x")
    assert fsio.read_folder(out / "y", below=out) is None
    assert fsio.read_folder(out / "missing", below=out) is None


def test_private_temp_folders_of_dead_processes_are_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    import fcntl
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(fsio, "_PRIVATE", {})
    dead = tmp_path / "vigen-test-dead"
    dead.mkdir()
    (dead / ".owner").write_bytes(b"")
    (dead / "fontlist.json").write_bytes(b"{}")
    alive = tmp_path / "vigen-test-alive"
    alive.mkdir()
    (alive / ".owner").write_bytes(b"")
    fd = os.open(alive / ".owner", os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as its live owner does
    link = tmp_path / "vigen-test-link"
    link.symlink_to(alive)
    try:
        mine = fsio.private_temp_folder("test")
        assert fsio.private_temp_folder("test") == mine
        assert mine.parent == tmp_path and stat.S_IMODE(mine.stat().st_mode) == 0o700
        assert not dead.exists()
        assert alive.is_dir() and link.is_symlink()
    finally:
        os.close(fd)
        fsio._drop_private("test")
    assert not mine.exists()


def test_lock_that_is_a_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / ".x.lock").mkdir(parents=True)
    with pytest.raises(UserError, match=r"\.x\.lock: a folder; expected vigen's lock file"):
        fsio.write_folder(out / "x", {"a": b"1"})
