"""``vigen simulate``: the npz against direct reference runs, figures, errors, quietness."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import vigen
from tests.helpers import EXAMPLES, initial
from vigen import reference as ref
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
