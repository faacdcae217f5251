"""``vigen simulate``: the npz against direct reference runs, figures, errors, quietness."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import vigen
from tests.helpers import EXAMPLES, initial
from vigen import reference as ref
from vigen.errors import UserError
from vigen.plots import FIGURES
from vigen.simulate import Progress, edge_length_errors, parse_compare, run_simulation
from vigen.spec import load_spec
from vigen.verify import formation_of

SPEC = EXAMPLES / "paper_triangle.yaml"
HORIZON = 0.5  # 100 steps of 0.005: inside the violent transient, where methods differ
STEPS = 100


def _cli():  # type: ignore[no-untyped-def]
    from vigen.cli import main
    from vigen.cli_study import register

    register(main)
    return main


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One output folder for the module: later runs reuse its stepper (no rebuild)."""
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="module")
def run(shared: Path) -> tuple[Path, dict[str, np.ndarray]]:
    out = shared
    folder = run_simulation(SPEC, out, "euler,rk4,exact", HORIZON, "python", quiet=True)
    with np.load(folder / "simulation.npz") as z:
        return folder, {k: z[k] for k in z.files}


@pytest.mark.slow
def test_shapes(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    _, d = run
    assert list(d["methods"]) == ["vi", "euler", "rk4", "exact"]
    assert d["t"].shape == (STEPS + 1,)
    assert np.allclose(d["t"], 0.005 * np.arange(STEPS + 1))
    for m in d["methods"]:
        assert d[f"q_{m}"].shape == (STEPS + 1, 3, 2)
        assert d[f"energy_{m}"].shape == (STEPS, 3)
        assert d[f"energy_total_{m}"].shape == (STEPS,)
        assert d[f"energy_paper_{m}"].shape == (STEPS, 3)
        assert d[f"momentum_{m}"].shape == (STEPS, 2)
        assert d[f"edge_error_{m}"].shape == (STEPS + 1, 3)
        assert d[f"position_error_{m}"].shape == (STEPS + 1,)
    assert np.all(d["position_error_exact"] == 0)


def test_trajectories_equal_direct_runs(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    folder, d = run
    spec = load_spec(SPEC)
    q0, v0 = initial(spec)
    f, h = formation_of(spec), spec.discretization.step
    stepper = vigen.load(folder / "stepper")
    assert np.array_equal(d["q_vi"], stepper.simulate(q0, v0, STEPS))
    assert np.max(np.abs(d["q_euler"] - ref.euler(f, h, q0, v0, STEPS))) <= 1e-12
    assert np.max(np.abs(d["q_rk4"] - ref.rk4(f, h, q0, v0, STEPS))) <= 1e-12
    exact = ref.exact_solution(f, q0, v0, HORIZON)(d["t"])
    assert np.max(np.abs(d["q_exact"] - exact)) <= 1e-12
    # The methods really differ (the comparison is not a copy of the VI).
    assert np.max(np.abs(d["q_euler"] - d["q_vi"])) > 1e-2


@pytest.mark.slow
def test_long_vi_run_equals_simulate(run: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    """Beyond one chunk the Python VI runs through ``step`` (for progress): same numbers."""
    folder = run_simulation(SPEC, run[0].parent, "none", 2500 * 0.005, "python", quiet=True)
    with np.load(folder / "simulation.npz") as z:
        q = z["q_vi"]
        assert list(z["methods"]) == ["vi"]
    spec = load_spec(SPEC)
    q0, v0 = initial(spec)
    assert np.array_equal(q, vigen.load(folder / "stepper").simulate(q0, v0, 2500))


def test_energy_and_momentum_are_the_steppers(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    folder, d = run
    stepper = vigen.load(folder / "stepper")
    spec = load_spec(SPEC)
    integ = ref.ResidualVI.from_formation(formation_of(spec), spec.discretization.step)
    for m in d["methods"]:
        q = d[f"q_{m}"]
        for k in (0, 37, STEPS - 1):
            e = stepper.energy_discrete(q[k], q[k + 1])
            assert np.allclose(d[f"energy_{m}"][k], e, rtol=1e-12, atol=1e-9)
            assert np.allclose(d[f"energy_{m}"][k], integ.energy(q[k], q[k + 1]), rtol=1e-12, atol=1e-9)
            assert np.allclose(d[f"energy_paper_{m}"][k], stepper.energy_paper(q[k], q[k + 1]), rtol=1e-12)
            assert np.allclose(d[f"energy_paper_{m}"][k], integ.energy_paper(q[k], q[k + 1]), rtol=1e-12)
        assert np.allclose(d[f"energy_total_{m}"], d[f"energy_{m}"].sum(axis=1))
        p = stepper.momentum(q[STEPS - 1], q[STEPS]).sum(axis=0)
        assert np.allclose(d[f"momentum_{m}"][-1], p, rtol=1e-12, atol=1e-10)
    # The VI conserves the total momentum to round-off; the energy decays (forced system).
    p = d["momentum_vi"]
    assert np.max(np.abs(p - p[0])) < 1e-10 * max(1.0, float(np.max(np.abs(p))))
    assert d["energy_total_vi"][-1] < d["energy_total_vi"][0]


def test_edge_errors(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    _, d = run
    q = d["q_rk4"][7]
    r = np.linalg.norm(q[0] - q[1])
    assert d["edge_error_rk4"][7, 0] == pytest.approx(abs(r - 10.0), rel=1e-14)
    assert np.allclose(edge_length_errors(d["q_vi"], d["edges"], d["distances"]), d["edge_error_vi"])


def test_figures_written(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    folder, _ = run
    for name in ("trajectories", "energy", "energy_paper", "edge_error", "momentum"):
        png = folder / f"{name}.png"
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
        import matplotlib.image as mpimg

        img = mpimg.imread(png)
        assert np.std(img[..., :3]) > 0.05, f"{name}.png looks blank"


def test_missing_initial_exits_2_with_line(tmp_path: Path) -> None:
    text = SPEC.read_text().split("initial:")[0] + "horizon: 1.0\n"
    bad = tmp_path / "no_initial.yaml"
    bad.write_text(text)
    res = CliRunner().invoke(_cli(), ["simulate", str(bad), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2
    # A missing key has no line of its own: the top-level mapping's first line (name:) is given.
    line = next(k for k, t in enumerate(text.splitlines(), 1) if t.startswith("name:"))
    assert f"{bad}:{line}: initial: missing" in res.output


def test_missing_horizon_and_bad_compare_exit_2(tmp_path: Path) -> None:
    text = SPEC.read_text().replace("horizon: 10.0", "")
    spec = tmp_path / "no_horizon.yaml"
    spec.write_text(text)
    res = CliRunner().invoke(_cli(), ["simulate", str(spec), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "no horizon" in res.output
    res = CliRunner().invoke(_cli(), ["simulate", str(SPEC), "--compare", "euler,leapfrog"])
    assert res.exit_code == 2 and "leapfrog" in res.output
    assert parse_compare("exact, EULER,none") == ("exact", "euler")


@pytest.mark.slow
def test_quiet_is_silent(run: tuple[Path, dict[str, np.ndarray]]) -> None:
    tmp_path = run[0].parent
    runner = CliRunner()
    res = runner.invoke(_cli(), ["simulate", str(SPEC), "-o", str(tmp_path), "--horizon", "0.05",
                                 "--compare", "euler", "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.output == ""
    with np.load(tmp_path / "paper_triangle" / "simulation.npz") as z:
        assert z["q_vi"].shape == (11, 3, 2)
    loud = runner.invoke(_cli(), ["simulate", str(SPEC), "-o", str(tmp_path), "--horizon", "0.05",
                                  "--compare", "euler"])
    assert loud.exit_code == 0 and "simulation.npz" in loud.output


def test_progress_bar() -> None:
    buf = io.StringIO()
    p = Progress(10, quiet=False, stream=buf, delay=0.0)
    p.advance(10, "vi")
    p.close()
    assert "100.0%" in buf.getvalue() and "#" in buf.getvalue()
    buf = io.StringIO()
    p = Progress(10, quiet=True, stream=buf, delay=0.0)
    p.advance(10, "vi")
    p.close()
    assert buf.getvalue() == ""


def test_c_backend(tmp_path: Path) -> None:
    # A C compiler is part of the test environment: a compile failure must fail here.
    folder = run_simulation(SPEC, tmp_path, "none", HORIZON, "c", quiet=True)
    with np.load(folder / "simulation.npz") as z:
        q, backend = z["q_vi"], str(z["backend"])
    spec = load_spec(SPEC)
    q0, v0 = initial(spec)
    assert backend == "c"
    py = vigen.load(folder / "stepper").simulate(q0, v0, STEPS)
    assert np.max(np.abs(q - py)) / np.max(np.abs(py)) < 1e-9


# ------------------------------------------------ outputs: atomic, locked, no links

SIM_DRIVER = r"""
import io, os, sys, time
import numpy as np

marker = sys.argv[1]
real_savez = np.savez

def half_written(file, **data):
    # Pause half-way through writing simulation.npz (that half on disk, fsynced) until signalled.
    buf = io.BytesIO()
    real_savez(buf, **data)
    raw = buf.getvalue()
    fh = open(file, "wb") if isinstance(file, (str, os.PathLike)) else file
    fh.write(raw[: len(raw) // 2])
    fh.flush()
    os.fsync(fh.fileno())
    open(marker, "w").close()
    time.sleep(120)
    fh.write(raw[len(raw) // 2:])
    if fh is not file:
        fh.close()

np.savez = half_written
from vigen.cli import main
main(sys.argv[2:])
"""


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def _steps_if_consistent(files: dict[str, bytes]) -> int:
    """The step count of ``simulation.npz`` after checking that every figure was drawn from it."""
    import hashlib

    from PIL import Image

    from vigen.plots import SOURCE_KEY

    digest = hashlib.sha256(files["simulation.npz"]).hexdigest()
    figures = sorted(n for n in files if n.endswith(".png"))
    assert figures == ["edge_error.png", "energy.png", "energy_paper.png", "momentum.png", "trajectories.png"]
    for name in figures:
        with Image.open(io.BytesIO(files[name])) as img:
            assert img.text.get(SOURCE_KEY) == digest, f"{name} was not drawn from this simulation.npz"
    with np.load(io.BytesIO(files["simulation.npz"])) as z:
        steps = int(z["q_vi"].shape[0]) - 1
        assert z["t"].shape == (steps + 1,) and float(z["horizon"]) == pytest.approx(0.005 * steps)
    return steps


def _sim_cli(out: Path, horizon: str) -> list[str]:
    return [sys.executable, "-m", "vigen.cli", "simulate", str(SPEC), "-o", str(out), "--horizon", horizon,
            "--compare", "none", "--quiet"]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_signal_while_writing_the_npz_keeps_the_old_outputs(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "out"
    folder = run_simulation(SPEC, out, "none", 0.05, "python", quiet=True)
    before = _tree(folder)
    assert _steps_if_consistent(before) == 10
    marker = tmp_path / "marker"
    proc = subprocess.Popen([sys.executable, "-c", SIM_DRIVER, str(marker), *_sim_cli(out, "0.1")[3:]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never reached simulation.npz"
            time.sleep(0.02)
        assert _tree(folder) == before  # mid-write, readers see the old complete outputs
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _tree(folder) == before
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["paper_triangle"]
    if sig == signal.SIGINT:
        assert proc.returncode == 130, stderr
        assert stderr.strip() == "vigen: interrupted; nothing was changed", stderr
        assert _hidden(out) == [".paper_triangle.lock"]  # an orderly exit removes its stage
        return
    assert proc.returncode == -signal.SIGKILL
    assert any(h.startswith(".paper_triangle.tmp-") for h in _hidden(out))
    # The next run removes the leftover (never reading it) and writes the new outputs.
    run_simulation(SPEC, out, "none", 0.1, "python", quiet=True)
    assert _steps_if_consistent(_tree(folder)) == 20
    assert _hidden(out) == [".paper_triangle.lock"]


def _reader(folder: Path, stop: threading.Event, seen: list[int], problems: list[str]) -> None:
    """Read the whole folder through one descriptor, as a reader would, whenever it or its
    archive changed (a new folder, or a file replaced inside it)."""
    last = None
    while not stop.is_set():
        time.sleep(0.02)
        try:
            fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:
            continue
        try:
            st, npz = os.fstat(fd), os.stat("simulation.npz", dir_fd=fd)
            now = (st.st_ino, npz.st_ino, npz.st_mtime_ns, npz.st_size)
            if now == last:
                continue
            files = {}
            for name in ("simulation.npz", *FIGURES):
                ffd = os.open(name, os.O_RDONLY, dir_fd=fd)
                with os.fdopen(ffd, "rb") as fh:
                    files[name] = fh.read()
        except FileNotFoundError:  # an old folder being removed after a swap
            continue
        finally:
            os.close(fd)
        try:
            seen.append(_steps_if_consistent(files))
            last = now
        except Exception as exc:  # noqa: BLE001 - reported by the test
            problems.append(repr(exc))


@pytest.mark.slow
def test_concurrent_runs_leave_complete_consistent_outputs(tmp_path: Path) -> None:
    """Two runs at once into one OUT, four times: each exits 0, and the folder (also read
    while they run) always holds one run's archive with that run's figures."""
    out = tmp_path / "out"
    folder = run_simulation(SPEC, out, "none", 0.05, "python", quiet=True)
    for trial in range(4):
        stop, seen, problems = threading.Event(), [], []  # type: ignore[var-annotated]
        reader = threading.Thread(target=_reader, args=(folder, stop, seen, problems))
        reader.start()
        try:
            procs = [subprocess.Popen(_sim_cli(out, h), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                     for h in ("0.05", "0.1")]
            results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
        finally:
            stop.set()
            reader.join()
        for stdout, stderr, rc in results:
            assert rc == 0 and stdout == "" and "Traceback" not in stderr, (trial, rc, stderr)
        assert _steps_if_consistent(_tree(folder)) in (10, 20), trial
        assert not problems, problems
        assert seen and set(seen) <= {10, 20}, (trial, seen)
        assert _hidden(out) == [".paper_triangle.lock"], trial
        assert sorted(p.name for p in folder.iterdir()) == sorted({"stepper", "simulation.npz", *FIGURES})


@pytest.mark.slow
def test_nothing_under_home_and_a_users_mplconfigdir_is_kept(tmp_path: Path) -> None:
    home, tmp = tmp_path / "home", tmp_path / "tmp"
    home.mkdir()
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_CACHE_HOME")}
    env.update(HOME=str(home), TMPDIR=str(tmp), MPLBACKEND="TkAgg")  # figures use Agg whatever MPLBACKEND says
    proc = subprocess.run(_sim_cli(tmp_path / "out", "0.05"), env=env, capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    assert sorted(home.rglob("*")) == []
    assert sorted(tmp.iterdir()) == []  # the private matplotlib folder is gone with the process
    assert _steps_if_consistent(_tree(tmp_path / "out" / "paper_triangle")) == 10
    env["MPLCONFIGDIR"] = str(tmp_path / "mine")
    proc = subprocess.run(_sim_cli(tmp_path / "out", "0.05"), env=env, capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    assert list((tmp_path / "mine").glob("fontlist-*.json")), "the user's MPLCONFIGDIR was not used"
    assert sorted(home.rglob("*")) == []


@pytest.mark.slow
def test_environment_is_restored_after_a_run(run: tuple[Path, dict[str, np.ndarray]],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MPLCONFIGDIR", raising=False)
    before = dict(os.environ)
    run_simulation(SPEC, run[0].parent, "none", 0.05, "python", quiet=True)
    assert dict(os.environ) == before
    monkeypatch.setenv("MPLCONFIGDIR", str(run[0].parent / "mine"))
    run_simulation(SPEC, run[0].parent, "none", 0.05, "python", quiet=True)
    assert os.environ["MPLCONFIGDIR"] == str(run[0].parent / "mine")


@pytest.mark.slow
def test_links_and_pipes_in_the_old_outputs_are_not_followed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    folder = run_simulation(SPEC, out, "none", 0.05, "python", quiet=True)
    victim = tmp_path / "victim"
    victim.write_bytes(b"keep me")
    for name in ("simulation.npz", "energy.png", "stepper/manifest.json"):
        (folder / name).unlink()
        (folder / name).symlink_to(victim)
    spec_yaml = (folder / "stepper" / "spec.yaml").read_bytes()
    (folder / "stepper" / "spec.yaml").unlink()
    fifo = folder / "stepper" / "spec.yaml"
    os.mkfifo(fifo)  # a plain open() would wait here forever
    hung: list[bool] = []

    def unblock() -> None:  # a watchdog, so that a regression fails instead of hanging
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            hung.append(True)
        except OSError:  # no reader waiting: fine
            pass

    watchdog = threading.Timer(60, unblock)
    watchdog.start()
    try:
        run_simulation(SPEC, out, "none", 0.1, "python", quiet=True)
    finally:
        watchdog.cancel()
    assert not hung, "the run waited on a planted pipe"
    assert victim.read_bytes() == b"keep me"
    files = _tree(folder)
    assert _steps_if_consistent(files) == 20
    assert files["stepper/spec.yaml"] == spec_yaml  # regenerated: the pipe was not taken for a stepper
    assert not any(p.is_symlink() for p in folder.rglob("*"))


def test_refuses_a_linked_or_foreign_output_folder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "paper_triangle").symlink_to(elsewhere)
    res = CliRunner().invoke(_cli(), ["simulate", str(SPEC), "-o", str(out), "--horizon", "0.05", "--compare", "none"])
    assert res.exit_code == 2, res.output
    assert f"vigen: {out}/paper_triangle: a symbolic link (to {elsewhere})" in res.output
    assert list(elsewhere.iterdir()) == [] and _hidden(out) == []
    # A folder vigen simulate did not write (here: a vigen build folder) is not replaced.
    (out / "paper_triangle").unlink()
    from vigen.fsio import write_folder

    write_folder(out / "paper_triangle", {"manifest.json": b"{}", "paper_triangle.py": b"# mine\n"})
    before = _tree(out / "paper_triangle")
    with pytest.raises(UserError, match=r"holds manifest.json, paper_triangle.py, which vigen simulate does not"):
        run_simulation(SPEC, out, "none", 0.05, "python", quiet=True)
    assert _tree(out / "paper_triangle") == before
    with pytest.raises(UserError, match="^'': an empty output path"):
        run_simulation(SPEC, "", "none", 0.05, "python", quiet=True)


@pytest.mark.slow
def test_a_fresh_stepper_is_reused_and_a_stale_one_rebuilt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    import vigen.build as vb

    out = tmp_path / "out"
    folder = run_simulation(SPEC, out, "none", 0.05, "python", quiet=True)
    stepper = _tree(folder / "stepper")
    real_generate = vb.generate

    def no_generate(spec: object) -> object:
        raise AssertionError("a fresh stepper was generated again")

    monkeypatch.setattr(vb, "generate", no_generate)
    run_simulation(SPEC, out, "none", 0.1, "python", quiet=True)
    assert _tree(folder / "stepper") == stepper
    # Written by other tool versions: generated again (the manifest is not in its own hash list).
    manifest = json.loads(stepper["manifest.json"])
    manifest["tools"]["sympy"] = "0.0"
    old = folder / "stepper" / "manifest.json"
    old.unlink()
    old.write_text(json.dumps(manifest))
    with pytest.raises(AssertionError, match="generated again"):
        run_simulation(SPEC, out, "none", 0.1, "python", quiet=True)
    monkeypatch.setattr(vb, "generate", real_generate)
    run_simulation(SPEC, out, "none", 0.1, "python", quiet=True)
    assert _tree(folder / "stepper") == stepper
