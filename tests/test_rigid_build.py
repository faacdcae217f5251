"""``vigen build``, ``vigen check`` and ``vigen.load_rigid`` on rigid specs (docs/contract.md 1.21, 3.10)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.errors import UserError
from vigen.manifest import ManifestError, parse_manifest
from vigen.rigid_verify import initial_data
from vigen.spec import load_spec

SPEC = """\
name: rigid_trio
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 2.0, 2.5]}, {mass: 1.3, inertia: [1.5, 1.5, 2.0]},
         {mass: 0.8, inertia: [0.7, 1.1, 1.6]}]
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2.0}
force: {type: consensus, gain: 0.5}
attitude:
  potential: {type: expression, expr: "k*(norm(r) + mtv(R_i, r)[0]) + a*(3 - frob(R_i, R_j))",
              parameters: {k: 0.3, a: 0.5}}
  force: {type: damping, gain: [0.2, 0.3, 0.4]}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: [[1, 0, 0, 0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
              [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
horizon: 2.0
"""


def vigen_cli(*args: str, env: dict[str, str] | None = None,
              cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vigen.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rigid_build")
    (root / "spec.yaml").write_text(SPEC)
    r = vigen_cli("build", str(root / "spec.yaml"), "-o", str(root / "out"))
    assert r.returncode == 0, r.stderr
    assert "Lie group variational integrator" in r.stdout and "expected order 2" in r.stdout
    return root / "out" / "rigid_trio"


def test_build_writes_every_backend(built: Path) -> None:
    names = sorted(p.name for p in built.iterdir())
    assert names == ["equations.md", "manifest.json", "rigid_trio.c", "rigid_trio.h", "rigid_trio.py", "spec.yaml"]
    manifest = json.loads((built / "manifest.json").read_text())
    assert manifest["rigid"] is True and manifest["backends"] == ["python", "c", "casadi"]
    assert manifest["order"] == 2 and manifest["scheme"] == "implicit"


def test_the_same_bytes_under_two_hash_seeds(built: Path, tmp_path: Path) -> None:
    (tmp_path / "spec.yaml").write_text(SPEC)
    r = vigen_cli("build", str(tmp_path / "spec.yaml"), "-o", str(tmp_path / "a"), env={"PYTHONHASHSEED": "12345"})
    assert r.returncode == 0, r.stderr
    for f in built.iterdir():
        assert (tmp_path / "a" / "rigid_trio" / f.name).read_bytes() == f.read_bytes(), f.name


def test_check_verifies_every_backend_and_finds_a_stale_file(built: Path, tmp_path: Path) -> None:
    r = vigen_cli("check", str(built), "--steps", "100")
    assert r.returncode == 0, r.stderr
    for backend in ("python", "c", "casadi"):
        assert f"ok    [{backend}] rigid_trio 100 steps against the reference LGVI" in r.stdout
    copy = tmp_path / "rigid_trio"
    copy.mkdir()
    for f in built.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    src = (copy / "rigid_trio.py").read_text().replace("ORDER = 2", "ORDER = 3")
    (copy / "rigid_trio.py").write_text(src)
    r = vigen_cli("check", str(copy))
    assert r.returncode == 1 and "STALE" in r.stderr


def test_load_rigid_gives_the_same_numbers_on_every_backend(built: Path) -> None:
    spec = load_spec(built / "spec.yaml")
    data = initial_data(spec)
    py = vigen.load_rigid(built, "python")
    assert vigen.load(built) is not None and py.RIGID
    want = py.trajectory(data[0], data[1], 50, data[2], data[3])
    for backend in ("c", "casadi"):
        got = vigen.load_rigid(built, backend).trajectory(data[0], data[1], 50, data[2], data[3])
        for k in ("q", "p", "R", "Pi"):
            a, b = np.asarray(getattr(got, k)), np.asarray(getattr(want, k))
            assert np.abs(a - b).max() <= 1e-12 * max(1.0, np.abs(b).max()), (backend, k)


def test_load_rigid_refuses_point_masses(tmp_path: Path) -> None:
    repo = Path(__file__).resolve().parents[1]
    with pytest.raises(UserError, match="not one of rigid agents"):
        vigen.load_rigid(repo / "generated" / "paper_triangle")
    with pytest.raises(UserError, match="unknown backend"):
        vigen.load_rigid(repo / "generated" / "paper_triangle", "fortran")


def test_manifest_rigid_field(built: Path) -> None:
    data = (built / "manifest.json").read_bytes()
    assert parse_manifest(data).rigid
    obj = json.loads(data)
    obj["rigid"] = False
    with pytest.raises(ManifestError, match="rigid"):
        parse_manifest(json.dumps(obj).encode())
    obj["rigid"] = "yes"
    with pytest.raises(ManifestError, match="rigid"):
        parse_manifest(json.dumps(obj).encode())


def test_a_bad_rigid_spec_is_exit_two_and_writes_nothing(tmp_path: Path) -> None:
    bad = SPEC.replace("mtv(R_i, r)[0]", "R_i + r")
    (tmp_path / "spec.yaml").write_text(bad)
    r = vigen_cli("build", str(tmp_path / "spec.yaml"), "-o", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "spec.yaml:9: attitude.potential.expr" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out" / "rigid_trio").exists()


@pytest.mark.parametrize("command", ["sweep", "estimate"])
def test_sweep_and_estimate_refuse_rigid_specs(command: str, tmp_path: Path) -> None:
    (tmp_path / "spec.yaml").write_text(SPEC)
    r = vigen_cli(command, str(tmp_path / "spec.yaml"), "-o", str(tmp_path / "out"))
    assert r.returncode == 2 and "rigid agents" in r.stderr and "Traceback" not in r.stderr


FREE = """\
name: free_trio
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 2.0, 2.5]}, {mass: 1.3, inertia: [1.5, 1.5, 2.0]},
         {mass: 0.8, inertia: [0.7, 1.1, 1.6]}]
graph: {edges: [[0, 1], [1, 2]]}
potential: {type: distance, distance: 2.0}
force: {type: none}
attitude: {potential: {type: alignment, gain: 0.4}}
discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: [[1, 0, 0, 0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
              [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
"""


def test_hundred_thousand_steps_stay_on_the_rotation_group_and_keep_the_momenta(tmp_path: Path) -> None:
    """10^5 steps of the generated C LGVI (distance and alignment potentials, no damping): the
    attitudes stay rotations and the linear and spatial angular momenta are kept, to round-off."""
    from vigen.build import build

    (tmp_path / "spec.yaml").write_text(FREE)
    build(tmp_path / "spec.yaml", tmp_path / "out")
    st = vigen.load_rigid(tmp_path / "out" / "free_trio", "c")
    spec = load_spec(tmp_path / "spec.yaml")
    q0, v0, R0, W0 = initial_data(spec)
    m = np.asarray(spec.masses)[:, None]
    v0 = v0 - (m * v0).sum(axis=0) / m.sum()  # centre-of-mass frame: the formation stays where q x p is O(1)
    tr = st.trajectory(q0, v0, 100_000, R0, W0)
    assert st.orthogonality_error(tr.R) <= 1e-12
    L, P = st.angular_momentum(tr), st.momentum(tr)
    assert np.abs(L - L[0]).max() <= 1e-12 * max(1.0, np.abs(L[0]).max())
    assert np.abs(P - P[0]).max() <= 1e-13
    every = st.State(tr.t[::50], tr.q[::50], tr.p[::50], tr.R[::50], tr.Pi[::50])  # energy: one state in 50
    E = st.energy(every)
    assert np.abs(E - E[0]).max() <= 1e-3 * abs(E[0])
    half = len(E) // 2  # no drift: the second half strays no farther than the first
    assert np.abs(E[half:] - E[0]).max() <= 2.0 * np.abs(E[:half] - E[0]).max()
