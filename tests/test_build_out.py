"""Where ``vigen build`` writes: bad ``-o`` values, foreign folders, bounded simulate memory."""

from __future__ import annotations

import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build
from vigen.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "examples" / "paper_triangle.yaml"


def _vigen(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "vigen.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=300, check=False)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["build", "simulate"])
def test_empty_out_is_refused_from_the_command_line(tmp_path: Path, command: str) -> None:
    extra = ["--quiet", "--compare", "none", "--horizon", "0.05"] if command == "simulate" else []
    res = _vigen(command, str(SPEC), "-o", "", *extra, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "empty output path" in res.stderr and "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written into the current folder


def test_a_foreign_folder_is_not_replaced(tmp_path: Path) -> None:
    victim = tmp_path / "out" / "paper_triangle"
    victim.mkdir(parents=True)
    (victim / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(UserError, match="vigen did not write"):
        build(SPEC, tmp_path / "out")
    assert (victim / "notes.txt").read_text(encoding="utf-8") == "mine"
    # Some other program's manifest.json does not make it a stepper folder.
    (victim / "manifest.json").write_text('{"name": "my chrome extension"}', encoding="utf-8")
    with pytest.raises(UserError, match="not a vigen stepper's manifest"):
        build(SPEC, tmp_path / "out")
    assert (victim / "notes.txt").is_file()
    (victim / "manifest.json").unlink()
    # An empty folder, or an earlier stepper folder, is replaced.
    (victim / "notes.txt").unlink()
    build(SPEC, tmp_path / "out")
    build(SPEC, tmp_path / "out")
    assert (victim / "manifest.json").is_file()
    # A user's results kept beside a stepper (a file, a folder) are not lost either.
    for extra in ("mine.txt", "results/run1.csv"):
        path = victim / extra
        path.parent.mkdir(exist_ok=True)
        path.write_text("42", encoding="utf-8")
        with pytest.raises(UserError, match="not the stepper's"):
            build(SPEC, tmp_path / "out")
        assert path.read_text(encoding="utf-8") == "42"
        path.unlink()
        if path.parent != victim:
            path.parent.rmdir()
    # A bare copied manifest with none of the stepper's files is refused the same way.
    manifest = (victim / "manifest.json").read_bytes()
    other = tmp_path / "out2" / "paper_triangle"
    (other / "results").mkdir(parents=True)
    (other / "manifest.json").write_bytes(manifest)
    (other / "results" / "run1.csv").write_text("42", encoding="utf-8")
    with pytest.raises(UserError, match="not the stepper's"):
        build(SPEC, tmp_path / "out2")
    assert (other / "results" / "run1.csv").is_file()


@pytest.mark.slow
def test_python_simulate_memory_is_bounded_by_the_result(tmp_path: Path) -> None:
    """The small-formation path steps on floats; it must not hold every state as a list."""
    build(SPEC, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "paper_triangle")
    q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
    v0 = np.zeros((3, 2))
    steps = 30_000
    tracemalloc.start()
    try:
        traj = st.simulate(q0, v0, steps)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert traj.shape == (steps + 1, 3, 2)
    assert peak < 3 * traj.nbytes, f"peak {peak / 1e6:.1f} MB for a {traj.nbytes / 1e6:.1f} MB result"


def test_a_finished_vigen_program_ignores_a_late_ctrl_c() -> None:
    """Once its outcome is decided the program ignores SIGINT (no shutdown traceback), but a
    command run inside a caller's process leaves the caller's handler alone."""
    code = ("import signal, vigen.cli_run as r; r._settled(); a = signal.getsignal(signal.SIGINT); "
            "r.STANDALONE = True; r._settled(); b = signal.getsignal(signal.SIGINT); "
            "print(a is signal.default_int_handler, b == signal.SIG_IGN)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert res.stdout.split() == ["True", "True"], res.stdout + res.stderr
