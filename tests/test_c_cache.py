"""The C compile cache (``vigen.backends.c.compile``): an entry is only ever used when
it is provably this stepper built from these bytes, hostile cache contents are rebuilt
and never followed, an unusable cache gives a clear error (or, for the default cache, a
private temporary one), and concurrent loads compile once."""

from __future__ import annotations

import ctypes
import hashlib
import os
import re
import shutil
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.backends.c import compile as cc
from vigen.build import build
from vigen.errors import UserError, VigenError

ROOT = Path(__file__).resolve().parent.parent
NAME = "paper_triangle"
GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
Q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
V0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])
KEY_RE = re.compile(rb"vigen-c-cache-key:[0-9a-f]{64}")


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gen")
    build(ROOT / "examples" / f"{NAME}.yaml", out)
    return out / NAME


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "cache"
    monkeypatch.setenv("VIGEN_CACHE", str(path))
    monkeypatch.delenv("CC", raising=False)
    return path


def _entry(folder: Path) -> tuple[Path, Path]:
    lib = cc.shared_library(folder, NAME)
    return lib, lib.with_suffix(".sha256")


def _gcc(tmp: Path, sources: dict[str, str], *flags: str, include: Path | None = None) -> bytes:
    """Compile ``sources`` (file name -> text) into a shared object and return its bytes."""
    work = tmp / f"foreign-{len(list(tmp.glob('foreign-*')))}"
    work.mkdir()
    for fname, text in sources.items():
        (work / fname).write_text(text, encoding="utf-8")
    out = work / "out.so"
    inc = ["-I", str(include)] if include else []
    subprocess.run([GCC, *cc.FLAGS, *flags, *inc, "-o", str(out), *[str(work / f) for f in sources], "-lm"],
                   check=True, capture_output=True, timeout=300)
    return out.read_bytes()


def _plant(lib: Path, data: bytes, matching_checksum: bool = True) -> None:
    """Put ``data`` at the entry path as a new file (never rewriting a mapped one in place),
    with a checksum file that matches it."""
    tmp = lib.with_name(lib.name + ".planting")
    tmp.write_bytes(data)
    os.replace(tmp, lib)
    if matching_checksum:
        lib.with_suffix(".sha256").write_text(hashlib.sha256(data).hexdigest() + "\n", encoding="ascii")


def _works(lib: ctypes.CDLL) -> None:
    fn = getattr(lib, f"{NAME}_start")
    dp = ctypes.POINTER(ctypes.c_double)
    fn.argtypes, fn.restype = [dp, dp, dp], ctypes.c_int
    q0, v0, q1 = np.ascontiguousarray(Q0), np.ascontiguousarray(V0), np.empty((3, 2))
    assert fn(q0.ctypes.data_as(dp), v0.ctypes.data_as(dp), q1.ctypes.data_as(dp)) == cc.OK
    assert np.all(np.isfinite(q1)) and np.max(np.abs(q1 - Q0)) < 1


def _key_of(lib: Path) -> bytes:
    found = KEY_RE.search(lib.read_bytes())
    assert found, "the cache entry carries no cache key"
    return found.group(0)


def _assert_private_entry(cache: Path, lib: Path) -> None:
    """The entry is a regular file of ours directly inside the (real) cache folder."""
    st = os.lstat(lib)
    assert stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid()
    assert lib.parent == Path(os.path.realpath(cache))
    check = lib.with_suffix(".sha256")
    assert stat.S_ISREG(os.lstat(check).st_mode) and check.stat().st_size < 200
    assert cc._loadable(lib, check)


# --------------------------------------------------- 1. an entry is *this* stepper


def test_load_library_verifies_key_and_symbols(folder: Path, cache: Path) -> None:
    lib = cc.load_library(folder, NAME)
    path = Path(lib._name)
    _assert_private_entry(cache, path)
    for suffix in cc.RUNTIME_SYMBOLS:
        assert hasattr(lib, f"{NAME}_{suffix}"), suffix
    key = _key_of(path)
    value = (ctypes.c_char * (len(key) + 1)).in_dll(lib, f"{NAME}_vigen_cache_key")
    assert value.raw == key + b"\0"
    _works(lib)
    # Another flag set is another entry with another key.
    other = cc.shared_library(folder, NAME, ("-O1",))
    assert other != path and _key_of(other) != key


def test_foreign_library_with_matching_checksum_is_rebuilt(folder: Path, cache: Path, tmp_path: Path) -> None:
    """A valid shared object that is not this stepper never passes for the entry."""
    lib, check = _entry(folder)
    foreign = _gcc(tmp_path, {"other.c": "int paper_triangle_other(void) { return 1; }\n"})
    _plant(lib, foreign)
    again = cc.shared_library(folder, NAME)
    assert again == lib and lib.read_bytes() != foreign
    _works(ctypes.CDLL(str(again)))
    _plant(lib, foreign)
    st = vigen.load(folder, backend="c")
    assert st.simulate(Q0, V0, 3).shape == (4, 3, 2)


@pytest.mark.slow
@pytest.mark.parametrize("forgery", ["wrong_key_value", "missing_symbol"])
def test_forged_entry_is_rebuilt_after_dlopen(folder: Path, cache: Path, tmp_path: Path, forgery: str) -> None:
    """An entry that carries the right key bytes but is the wrong object is caught after
    dlopen, unloaded, removed and rebuilt once, in the same process at the same path."""
    lib, _ = _entry(folder)
    key = _key_of(lib).decode()
    src = (folder / f"{NAME}.c").read_text(encoding="utf-8")
    if forgery == "wrong_key_value":  # the real key only as a decoy; the symbol lies
        extra = (f'const char {NAME}_vigen_cache_key[] = "vigen-c-cache-key:{"0" * 64}";\n'
                 f'const char decoy[] = "{key}";\n')
        flags: tuple[str, ...] = ()
    else:  # right key, but a function the runtime needs is not there
        extra = f'const char {NAME}_vigen_cache_key[] = "{key}";\n'
        flags = (f"-D{NAME}_energy=renamed_energy",)
    forged = _gcc(tmp_path, {f"{NAME}.c": src, "key.c": extra}, *flags, include=folder)
    _plant(lib, forged)
    assert cc._loadable(lib, lib.with_suffix(".sha256"))  # passes every byte-level check
    loaded = cc.load_library(folder, NAME)
    assert Path(loaded._name) == lib and lib.read_bytes() != forged
    assert hasattr(loaded, f"{NAME}_energy")
    value = (ctypes.c_char * (len(key) + 1)).in_dll(loaded, f"{NAME}_vigen_cache_key")
    assert value.raw == key.encode() + b"\0"
    _works(loaded)


def _fake_cc(tmp_path: Path, body: str) -> Path:
    script = tmp_path / "fakecc"
    script.write_text("#!/bin/sh\n" + textwrap.dedent(body), encoding="utf-8")
    script.chmod(0o755)
    return script


def test_a_compiler_that_never_produces_the_stepper_fails_clearly(folder: Path, cache: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    foreign = tmp_path / "foreign.so"
    foreign.write_bytes(_gcc(tmp_path, {"other.c": "int paper_triangle_other(void) { return 1; }\n"}))
    script = _fake_cc(tmp_path, f"""
        if [ "$1" = "--version" ]; then echo "fakecc 1.0"; exit 0; fi
        out=""
        while [ $# -gt 0 ]; do if [ "$1" = "-o" ]; then out="$2"; fi; shift; done
        cp {foreign} "$out"
        """)
    monkeypatch.setenv("CC", str(script))
    with pytest.raises(VigenError, match="cache key"):
        cc.load_library(folder, NAME)
    with pytest.raises(VigenError, match="cache key"):
        cc.shared_library(folder, NAME)
    assert not list(cache.glob(f"{NAME}-*.so"))


def test_missing_symbol_is_rebuilt_once_then_a_clear_error(folder: Path, cache: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    log = tmp_path / "log"
    script = _fake_cc(tmp_path, f"""
        echo "$*" >> {log}
        exec {GCC} -D{NAME}_step=renamed_step "$@"
        """)
    monkeypatch.setenv("CC", str(script))
    with pytest.raises(VigenError, match=f"{NAME}_step") as info:
        cc.load_library(folder, NAME)
    assert "Traceback" not in str(info.value) and "VIGEN_CACHE" in str(info.value)
    compiles = [line for line in log.read_text().splitlines() if "--version" not in line]
    assert len(compiles) == 2  # built, found wrong, rebuilt once, refused
    with pytest.raises(VigenError, match=f"{NAME}_nonexistent"):
        cc.load_library(folder, NAME, ("start", "nonexistent"))
    with pytest.raises(VigenError, match="symbol"):
        cc.load_library(folder, NAME, ("../start",))


# ------------------------------------------------------- 2. an unusable cache folder


def test_cache_below_a_file_is_a_clear_user_error(folder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                  ) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    for where in (afile / "cache", afile):
        monkeypatch.setenv("VIGEN_CACHE", str(where))
        with pytest.raises(UserError, match="VIGEN_CACHE") as info:
            cc.shared_library(folder, NAME)
        assert str(where) in str(info.value) and "expected" in str(info.value)
    assert afile.read_text() == "x"


def test_cache_under_proc_is_a_clear_user_error(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VIGEN_CACHE", "/proc/vigen-cache-test")
    with pytest.raises(UserError, match="VIGEN_CACHE"):
        cc.load_library(folder, NAME)


def test_read_only_cache_is_a_clear_user_error(folder: Path, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache.mkdir(mode=0o700)
    real_access = os.access
    target = os.path.realpath(cache)

    def access(path: object, mode: int, **kwargs: object) -> bool:
        if os.path.realpath(str(path)) == target and mode & os.W_OK:
            return False  # what a read-only mount says (root ignores permission bits)
        return real_access(path, mode, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "access", access)
    with pytest.raises(UserError, match="VIGEN_CACHE.*not writable"):
        cc.shared_library(folder, NAME)


def test_shared_or_foreign_owned_cache_is_refused(folder: Path, cache: Path) -> None:
    cache.mkdir()
    cache.chmod(0o777)  # anyone could plant a library with the predictable entry name
    with pytest.raises(UserError, match="VIGEN_CACHE.*every user"):
        cc.shared_library(folder, NAME)
    cache.chmod(0o700)
    with pytest.MonkeyPatch.context() as mp:
        if os.geteuid() == 0:
            os.chown(cache, 4242, 4242)
        else:  # without root, the folder is someone else's if we are someone else
            real = os.geteuid()
            mp.setattr(cc.os, "geteuid", lambda: real + 1)
        with pytest.raises(UserError, match="VIGEN_CACHE.*owned by"):
            cc.shared_library(folder, NAME)


def test_unusable_default_cache_falls_back_with_one_warning(folder: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    home = tmp_path / "home-is-a-file"
    home.write_text("x")
    monkeypatch.delenv("VIGEN_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setattr(cc, "_FALLBACK", None)
    lib = cc.shared_library(folder, NAME)
    again = cc.load_library(folder, NAME)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning" in err and "VIGEN_CACHE" in err, err
    assert lib == Path(again._name) and lib.parent == cc._FALLBACK
    assert stat.S_IMODE(os.stat(lib.parent).st_mode) == 0o700
    _works(again)


# --------------------------------------------------------- 3. hostile cache contents


def test_symlinked_entry_to_a_valid_library_outside_is_not_loaded(folder: Path, cache: Path, tmp_path: Path
                                                                  ) -> None:
    lib, check = _entry(folder)
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(lib, outside / "lib.so")
    shutil.copy(check, outside / "check")
    before = (outside / "lib.so").read_bytes(), os.stat(outside / "lib.so").st_mtime_ns
    lib.unlink()
    lib.symlink_to(outside / "lib.so")
    got = cc.shared_library(folder, NAME)
    assert got == lib
    _assert_private_entry(cache, got)
    check.unlink()
    check.symlink_to(outside / "check")  # a checksum through a link is no proof either
    loaded = cc.load_library(folder, NAME)
    _assert_private_entry(cache, Path(loaded._name))
    assert before == ((outside / "lib.so").read_bytes(), os.stat(outside / "lib.so").st_mtime_ns)


@pytest.mark.slow
@pytest.mark.parametrize("where", ["lib", "check", "lock"])
def test_planted_symlink_never_redirects_a_write(folder: Path, cache: Path, tmp_path: Path, where: str) -> None:
    lib, check = _entry(folder)
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    path = {"lib": lib, "check": check, "lock": lib.with_suffix(".lock")}[where]
    check.unlink()  # force a rebuild
    path.unlink(missing_ok=True)
    path.symlink_to(victim)
    got = cc.shared_library(folder, NAME)
    _assert_private_entry(cache, got)
    _works(ctypes.CDLL(str(got)))
    assert victim.read_bytes() == b"precious"
    assert not path.is_symlink()


@pytest.mark.slow
@pytest.mark.parametrize("where", ["lib", "check", "lock"])
def test_directory_or_fifo_in_place_of_a_file_is_replaced(folder: Path, cache: Path, where: str) -> None:
    lib, check = _entry(folder)
    path = {"lib": lib, "check": check, "lock": lib.with_suffix(".lock")}[where]
    path.unlink(missing_ok=True)
    path.mkdir()
    (path / "inside").write_text("x")
    _works(ctypes.CDLL(str(cc.shared_library(folder, NAME))))
    _assert_private_entry(cache, lib)
    shutil.rmtree(path, ignore_errors=True)
    path.unlink(missing_ok=True)
    os.mkfifo(path)  # opening it for reading must not block
    _works(cc.load_library(folder, NAME))
    _assert_private_entry(cache, lib)


def test_huge_checksum_file_is_not_read_and_is_rebuilt(folder: Path, cache: Path) -> None:
    lib, check = _entry(folder)
    sha = hashlib.sha256(lib.read_bytes()).hexdigest()
    with open(check, "w", encoding="ascii") as f:
        f.write(sha + "\n")
        f.write(" " * (16 << 20))  # strips to the right checksum, but no checksum is 16 MiB
    assert not cc._loadable(lib, check)
    cc.shared_library(folder, NAME)
    _assert_private_entry(cache, lib)


@pytest.mark.slow
def test_truncated_library_with_matching_checksum_is_rebuilt_not_mapped(folder: Path, cache: Path) -> None:
    """dlopen of a truncated ELF file dies of SIGBUS: it must be caught before."""
    lib, check = _entry(folder)
    data = lib.read_bytes()
    for cut in (64, 4000, len(data) // 2, len(data) - 1):
        _plant(lib, data[:cut])
        assert not cc._loadable(lib, check)
        code = f"import vigen; print(vigen.load({str(folder)!r}, backend='c').simulate([[5.03, -6.56], " \
               f"[2.02, 2.22], [-2.33, 12.28]], [[2.8, -2.9], [0.19, 2.07], [-0.67, 1.67]], 2).shape)"
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert proc.returncode == 0 and "(3, 3, 2)" in proc.stdout, (cut, proc.returncode, proc.stderr)
        _assert_private_entry(cache, lib)


def test_entry_owned_by_another_user_is_rebuilt(folder: Path, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lib, check = _entry(folder)
    if os.geteuid() == 0:
        os.chown(lib, 4242, 4242)
        assert not cc._loadable(lib, check)
    else:  # without root: the entry is foreign to a process of another user
        real = os.geteuid()
        monkeypatch.setattr(cc.os, "geteuid", lambda: real + 1)
        assert not cc._loadable(lib, check)
        monkeypatch.undo()
    _works(cc.load_library(folder, NAME))
    _assert_private_entry(cache, lib)


def test_stale_build_folders_are_swept(folder: Path, cache: Path) -> None:
    lib, check = _entry(folder)
    stale, fresh = cache / f".{NAME}-build-stale", cache / f".{NAME}-build-fresh"
    for d in (stale, fresh):
        d.mkdir()
        (d / "lib.so").write_bytes(b"\x7fELF")
    old = time.time() - 2 * 3600
    os.utime(stale, (old, old))
    check.unlink()
    cc.shared_library(folder, NAME)
    assert not stale.exists() and fresh.exists()  # fresh may be a compile in progress


# --------------------------------------------------------------- 4. concurrent loads


def test_four_concurrent_loads_compile_once(folder: Path, cache: Path, tmp_path: Path) -> None:
    log = tmp_path / "compiles.log"
    script = _fake_cc(tmp_path, f"""
        case "$*" in *--version*) ;; *) echo "$*" >> {log} ;; esac
        exec {GCC} "$@"
        """)
    go = tmp_path / "go"
    code = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        import vigen
        Path(sys.argv[1]).touch()
        while not Path({str(go)!r}).exists():
            time.sleep(0.002)
        st = vigen.load({str(folder)!r}, backend="c")
        print(st.simulate([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]],
                          [[2.8, -2.9], [0.19, 2.07], [-0.67, 1.67]], 3).shape)
        """)
    env = {**os.environ, "CC": str(script), "PYTHONPATH": str(ROOT)}
    ready = [tmp_path / f"ready{i}" for i in range(4)]
    procs = [subprocess.Popen([sys.executable, "-c", code, str(r)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for r in ready]
    deadline = time.monotonic() + 120
    while not all(r.exists() for r in ready) and time.monotonic() < deadline:
        time.sleep(0.01)
    go.touch()
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    for out, err, rc in results:
        assert rc == 0 and "(4, 3, 2)" in out, err
    assert len(log.read_text().splitlines()) == 1  # one compile, three waited for it
    libs = list(cache.glob(f"{NAME}-*.so"))
    assert len(libs) == 1 and len(list(cache.glob(f"{NAME}-*.sha256"))) == 1
    assert not list(cache.glob(f".{NAME}-build-*"))
    _assert_private_entry(cache, libs[0])


# ------------------------------------------------------------ 5. no shell, ever


def test_every_compiler_call_is_an_argument_list(folder: Path, cache: Path, monkeypatch: pytest.MonkeyPatch
                                                 ) -> None:
    calls: list[tuple[object, dict[str, object]]] = []
    real = subprocess.run

    def spy(args: object, **kwargs: object) -> subprocess.CompletedProcess[str]:
        calls.append((args, kwargs))
        return real(args, **kwargs)  # type: ignore[call-overload, no-any-return]

    monkeypatch.setattr(cc.subprocess, "run", spy)
    cc._compiler_identity.cache_clear()
    cc.load_library(folder, NAME)
    assert len(calls) == 2  # --version, then one compile
    for args, kwargs in calls:
        assert isinstance(args, list) and all(isinstance(a, str) for a in args), args
        assert not kwargs.get("shell")
    compile_args = calls[-1][0]
    assert isinstance(compile_args, list)
    assert compile_args[-2].endswith(f"/{NAME}.c") and compile_args[-1] == "-lm"
    assert any(a.endswith(f"/{NAME}_vigen_cache_key.c") for a in compile_args)


def test_unbalanced_cc_is_a_clear_error(folder: Path, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from vigen.errors import CompilerNotFound

    monkeypatch.setenv("CC", "gcc '-O2")
    with pytest.raises(CompilerNotFound, match="CC="):
        cc.shared_library(folder, NAME)
