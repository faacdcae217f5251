"""``vigen simulate`` on specs of rigid agents (vigen.simulate_rigid): the archive, the comparisons,
the figures, the checks and the errors."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import vigen
from vigen import reference_rigid as rr
from vigen.errors import UserError, VigenError
from vigen.plots import SOURCE_KEY
from vigen.rigid_verify import formation_of, initial_data
from vigen.simulate import run_simulation
from vigen.simulate_rigid import (
    check_against_stepper,
    measures,
    quaternion_matrix,
    rigid_methods,
    rotation_angle,
)
from vigen.spec import load_spec

DAMPED = """\
name: damped_trio
dimension: 3
agents:
  - {mass: 1.0, inertia: [1.0, 2.0, 2.5]}
  - {mass: 1.2, inertia: [1.5, 1.0, 2.0]}
  - {mass: 0.8, inertia: [1, 1, 1.5]}
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2.0}
force: {type: consensus, gain: 0.5}
attitude:
  potential: {type: alignment, gain: 1.0}
  force: {type: damping, gain: 2.0}
discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [2.2, 0, 0.1], [1, 1.6, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: [[1, 0, 0, 0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
              [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]
  angular_velocities: [[0.3, 0.1, -0.2], [0, 0.2, 0.1], [0.2, -0.1, 0.1]]
horizon: 3.0
"""
DAMPED_STEPS = 150

# No force, no torque: the energy and both total momenta are conserved. A large step and fast spins
# make RK4's energy drift and its matrices' drift off SO(3) visible within 1000 steps.
UNDAMPED = """\
name: undamped_pair
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 2.0, 2.5]}, {mass: 1.0, inertia: [1.5, 1.0, 2.0]}]
graph: {edges: [[0, 1]]}
potential: {type: distance, distance: 1.0}
force: {type: none}
attitude:
  potential: {type: alignment, gain: 0.5}
discretization: {step: 0.1, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [1.2, 0, 0]]
  velocities: [[0, 0.3, 0], [0, -0.3, 0]]
  angular_velocities: [[2.0, 0.5, -1.0], [-1.0, 1.5, 0.5]]
horizon: 100.0
"""

PLANAR = """\
name: planar_trio
dimension: 2
agents: [{mass: 1.0, inertia: [1.0]}, {mass: 1.5, inertia: [0.7]}, {mass: 0.8, inertia: [1.2]}]
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 1.5}
force: {type: consensus, gain: 0.4}
attitude:
  potential: {type: alignment, gain: 0.8}
  force: {type: damping, gain: 1.0}
discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0], [1.7, 0.1], [0.6, 1.4]]
  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]
  attitudes: [[0.3], [-1.2], [2.5]]
  angular_velocities: [[0.5], [-0.3], [0.2]]
horizon: 2.0
"""


def _write(folder: Path, text: str, name: str) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _load(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "simulation.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def specs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("specs")


@pytest.fixture(scope="module")
def damped(specs: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, np.ndarray]]:
    spec = _write(specs, DAMPED, "damped")
    out = tmp_path_factory.mktemp("sim")
    folder = run_simulation(spec, out, "euler,rk4,exact", None, "python", quiet=True)
    return spec, folder, _load(folder)


# ------------------------------------------------------------------ pieces


def test_rk4_is_two_methods_in_3d_and_one_in_2d() -> None:
    assert rigid_methods("euler,rk4,exact", 3) == ("euler", "rk4_quaternion", "rk4_matrix", "exact")
    assert rigid_methods("rk4,euler", 2) == ("rk4", "euler")
    assert rigid_methods("none", 3) == ()
    with pytest.raises(UserError, match="unknown method"):
        rigid_methods("rk4,quaternions", 3)


def test_quaternion_rate_is_the_body_rate() -> None:
    """quat' = 1/2 quat * (0, Omega) moves quaternion_matrix(quat) by R' = R hat(Omega); unnormalized,
    the matrix is |quat|^2 times the rotation."""
    rng = np.random.default_rng(3)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    W = rng.normal(size=3)
    w, u = quat[0], quat[1:]
    dquat = 0.5 * np.concatenate([[-u @ W], w * W + np.cross(u, W)])
    eps = 1e-6
    dR = (quaternion_matrix(quat + eps * dquat) - quaternion_matrix(quat - eps * dquat)) / (2 * eps)
    R = quaternion_matrix(quat)
    assert np.max(np.abs(dR - R @ rr.hat(W))) <= 1e-9
    assert np.allclose(R, rr.quat_to_matrix(quat), atol=1e-15)
    assert np.allclose(quaternion_matrix(2.0 * quat), 4.0 * R)


@pytest.mark.parametrize("theta", [1e-9, 0.3, 2.0, np.pi - 1e-7])
def test_rotation_angle(theta: float) -> None:
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = rr.quat_to_matrix(np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * axis]))
    assert abs(float(rotation_angle(R)) - theta) <= 1e-12 * max(1.0, theta) + 1e-15


# ------------------------------------------------------------- a 3-D run


def test_keys_and_shapes(damped: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    _, folder, d = damped
    K, s = DAMPED_STEPS + 1, 3
    assert list(d["methods"]) == ["vi", "euler", "rk4_quaternion", "rk4_matrix", "exact"]
    assert np.allclose(d["t"], 0.02 * np.arange(K))
    assert float(d["step"]) == 0.02 and float(d["horizon"]) == pytest.approx(3.0)
    for m in d["methods"]:
        assert d[f"q_{m}"].shape == (K, s, 3)
        assert d[f"R_{m}"].shape == (K, s, 3, 3)
        assert d[f"momentum_{m}"].shape == (K, 3)
        assert d[f"angular_momentum_{m}"].shape == (K, 3)
        for key in ("energy", "orthogonality", "alignment", "attitude_error", "position_error"):
            assert d[f"{key}_{m}"].shape == (K,), key
        assert d[f"edge_error_{m}"].shape == (K, 3)
        assert np.all(np.isfinite(d[f"energy_{m}"]))
    assert np.all(d["attitude_error_exact"] == 0) and np.all(d["position_error_exact"] == 0)
    assert sorted(p.name for p in folder.iterdir()) == ["attitude_error.png", "energy.png", "momentum.png",
                                                         "orthogonality.png", "simulation.npz", "stepper",
                                                         "trajectories.png"]


def test_figures_carry_the_archive_sha(damped: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    from PIL import Image

    _, folder, _ = damped
    digest = hashlib.sha256((folder / "simulation.npz").read_bytes()).hexdigest()
    for name in ("trajectories.png", "attitude_error.png", "energy.png", "orthogonality.png", "momentum.png"):
        with Image.open(io.BytesIO((folder / name).read_bytes())) as img:
            assert img.info.get(SOURCE_KEY) == digest, name


def test_vi_is_the_stepper_and_the_comparisons_the_model(damped: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    spec_path, folder, d = damped
    spec = load_spec(spec_path)
    stepper = vigen.load_rigid(folder / "stepper")
    q0, v0, R0, W0 = initial_data(spec)
    tr = stepper.trajectory(q0, v0, DAMPED_STEPS, R0, W0)
    assert np.array_equal(d["q_vi"], tr.q) and np.array_equal(d["R_vi"], tr.R)
    assert np.allclose(d["energy_vi"], stepper.energy(tr), rtol=1e-12, atol=1e-12)
    assert np.allclose(d["momentum_vi"], stepper.momentum(tr), atol=1e-14)
    assert np.allclose(d["angular_momentum_vi"], stepper.angular_momentum(tr), atol=1e-13)
    fm = formation_of(spec)
    states = [rr.RigidState(0.0, q, p, R, Pi)
              for q, p, R, Pi in zip(tr.q[::50], tr.p[::50], tr.R[::50], tr.Pi[::50], strict=True)]
    assert np.allclose(d["energy_vi"][::50], [fm.energy(st) for st in states], rtol=1e-12)
    exact = rr.exact_solution(fm, q0, v0, R0, W0, 3.0, rtol=1e-12, atol=1e-12)(d["t"])
    assert np.max(np.abs(d["q_exact"] - exact[0])) <= 1e-12
    # second order against fourth: the same model, its error shrinking with the order
    assert np.max(d["position_error_vi"]) <= 1e-3 and np.max(d["attitude_error_vi"]) <= 1e-3
    for m in ("rk4_quaternion", "rk4_matrix"):
        assert np.max(d[f"position_error_{m}"]) <= 1e-7 and np.max(d[f"attitude_error_{m}"]) <= 1e-7
    assert np.max(d["attitude_error_euler"]) >= 10 * np.max(d["attitude_error_vi"])


def test_orthogonality_and_alignment(damped: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    _, _, d = damped
    assert np.max(d["orthogonality_vi"]) <= 1e-12
    assert d["orthogonality_euler"][-1] >= 1e-4
    assert d["orthogonality_rk4_matrix"][-1] > 10 * np.max(d["orthogonality_vi"])
    # alignment and damping: the largest angle between neighbours goes down, the energy with it
    for m in ("vi", "exact"):
        a = d[f"alignment_{m}"]
        assert a[-1] <= 0.3 * a[0], m
        assert d[f"energy_{m}"][-1] < d[f"energy_{m}"][0]
    assert np.max(np.abs(d["momentum_vi"] - d["momentum_vi"][0])) <= 1e-13


def test_the_check_catches_a_wrong_array(damped: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    spec_path, folder, d = damped
    spec = load_spec(spec_path)
    stepper = vigen.load_rigid(folder / "stepper")
    initial = initial_data(spec)
    tr = stepper.trajectory(initial[0], initial[1], DAMPED_STEPS, initial[2], initial[3])
    run = (tr.q, tr.p, tr.R, tr.Pi)
    check_against_stepper(stepper, spec, run, dict(d), initial)
    for key in ("energy_vi", "angular_momentum_vi"):
        with pytest.raises(VigenError, match="of the VI run differs from the stepper's"):
            check_against_stepper(stepper, spec, run, {**d, key: d[key] * (1 + 1e-6) + 1e-6}, initial)
    # arrays that agree with the stepper's functions but are not the LGVI's states
    bad = (tr.q + 1e-6, tr.p, tr.R, tr.Pi)
    with pytest.raises(VigenError, match="reference LGVI"):
        check_against_stepper(stepper, spec, bad, measures(spec, {"vi": bad}, 0.02, DAMPED_STEPS, "python"), initial)


def test_reuse_and_summary(damped: tuple[Path, Path, dict[str, np.ndarray]], monkeypatch: pytest.MonkeyPatch) -> None:
    """A second run reuses the fresh stepper byte for byte (nothing is generated) and prints one line
    per method."""
    from vigen import build
    from vigen.cli import main
    from vigen.cli_study import register

    spec_path, folder, _ = damped
    before = {p.name: p.read_bytes() for p in (folder / "stepper").iterdir()}

    def refuse(spec: object) -> None:
        raise AssertionError("the stepper was regenerated")

    monkeypatch.setattr(build, "generate", refuse)
    register(main)
    res = CliRunner().invoke(main, ["simulate", str(spec_path), "-o", str(folder.parent), "--compare", "rk4",
                                    "--horizon", "0.4"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert lines[0].startswith("wrote ") and "(20 steps of 0.02)" in lines[0]
    assert [ln.split()[0] for ln in lines[1:]] == ["vi", "rk4_quaternion", "rk4_matrix"]
    assert all("final |R^T R - I|" in ln and "energy drift" in ln for ln in lines[1:])
    assert {p.name: p.read_bytes() for p in (folder / "stepper").iterdir()} == before
    assert list(_load(folder)["methods"]) == ["vi", "rk4_quaternion", "rk4_matrix"]


def test_bad_input_writes_nothing(specs: Path, tmp_path: Path) -> None:
    spec = _write(specs, DAMPED, "damped_bad")
    for kwargs in ({"compare": "euler,rk5"}, {"horizon": -1.0}, {"backend": "fortran"}):
        with pytest.raises(UserError):
            run_simulation(spec, tmp_path / "o", **{"quiet": True, **kwargs})  # type: ignore[arg-type]
    assert not (tmp_path / "o").exists()
    from vigen.cli import main
    from vigen.cli_study import register

    register(main)
    res = CliRunner().invoke(main, ["simulate", str(spec), "-o", str(tmp_path / "o"), "--compare", "rk5"])
    assert res.exit_code == 2 and "unknown method 'rk5'" in res.output


# ------------------------------------------------------------- conservation


@pytest.mark.slow
def test_undamped_energy_and_the_rotation_group(specs: Path, tmp_path: Path) -> None:
    """Without forces and torques: the LGVI's energy error stays bounded (O(h^2), no growth), RK4's
    grows with time; the LGVI stays on SO(3) to round-off while RK4 on matrices drifts off it above
    1e-10; the LGVI keeps both total momenta to round-off."""
    folder = run_simulation(_write(specs, UNDAMPED, "undamped"), tmp_path, "rk4", None, "python", quiet=True)
    d = _load(folder)
    K = d["t"].size
    q1, q4 = slice(0, K // 4), slice(3 * K // 4, K)
    e = np.abs(d["energy_vi"] - d["energy_vi"][0]) / d["energy_vi"][0]
    assert np.max(e) <= 1e-2 and np.max(e[q4]) <= 2 * np.max(e[q1])
    for m in ("rk4_matrix", "rk4_quaternion"):
        r = np.abs(d[f"energy_{m}"] - d[f"energy_{m}"][0]) / d[f"energy_{m}"][0]
        assert np.max(r[q4]) >= 3 * np.max(r[q1]), m
    assert np.max(d["orthogonality_vi"]) <= 1e-12
    assert d["orthogonality_rk4_matrix"][-1] > 1e-10 and d["orthogonality_rk4_quaternion"][-1] > 1e-10
    assert d["orthogonality_rk4_matrix"][-1] > 10 * d["orthogonality_rk4_matrix"][K // 10]
    for key in ("momentum", "angular_momentum"):
        p = d[f"{key}_vi"]
        assert np.max(np.abs(p - p[0])) <= 1e-12 * max(1.0, float(np.max(np.abs(p)))), key


# ------------------------------------------------------------------- 2-D


@pytest.mark.slow
def test_planar_run(specs: Path, tmp_path: Path) -> None:
    folder = run_simulation(_write(specs, PLANAR, "planar"), tmp_path, "euler,rk4,exact", None, "python", quiet=True)
    d = _load(folder)
    K = 101
    assert list(d["methods"]) == ["vi", "euler", "rk4", "exact"]
    for m in d["methods"]:
        assert d[f"q_{m}"].shape == (K, 3, 2) and d[f"R_{m}"].shape == (K, 3)
        assert d[f"momentum_{m}"].shape == (K, 2) and d[f"angular_momentum_{m}"].shape == (K, 1)
        assert f"orthogonality_{m}" not in d
        assert d[f"alignment_{m}"].shape == (K,) and d[f"attitude_error_{m}"].shape == (K,)
    assert np.max(d["attitude_error_vi"]) <= 1e-3 and np.max(d["attitude_error_rk4"]) <= 1e-7
    assert d["alignment_vi"][-1] < d["alignment_vi"][0]
    assert np.max(np.abs(d["momentum_vi"] - d["momentum_vi"][0])) <= 1e-13
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["attitude_error.png", "energy.png", "momentum.png", "simulation.npz", "stepper",
                     "trajectories.png"]


@pytest.mark.slow
def test_c_backend_matches_python(damped: tuple[Path, Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    spec_path, _, d = damped
    folder = run_simulation(spec_path, tmp_path, "none", None, "c", quiet=True)
    c = _load(folder)
    assert str(c["backend"]) == "c" and list(c["methods"]) == ["vi"]
    scale = float(np.max(np.abs(d["q_vi"])))
    assert np.max(np.abs(c["q_vi"] - d["q_vi"])) <= 1e-11 * scale
    assert np.max(np.abs(c["R_vi"] - d["R_vi"])) <= 1e-11


def test_vi_in_chunks_is_one_trajectory(damped: tuple[Path, Path, dict[str, np.ndarray]],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the first chunk the Python VI runs ``step`` after ``step`` (to show progress): bitwise the
    states of one ``trajectory`` call."""
    import vigen.simulate_rigid as sr
    from vigen.simulate import Progress

    spec_path, folder, _ = damped
    stepper = vigen.load_rigid(folder / "stepper")
    initial = initial_data(load_spec(spec_path))
    monkeypatch.setattr(sr, "CHUNK", 7)
    got = sr.run_vi(stepper, "python", initial, 30, Progress(30, quiet=True))
    tr = stepper.trajectory(initial[0], initial[1], 30, initial[2], initial[3])
    for a, b in zip(got, (tr.q, tr.p, tr.R, tr.Pi), strict=True):
        assert np.array_equal(a, b)
