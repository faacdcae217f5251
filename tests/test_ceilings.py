"""Real specs built through vigen's size ceilings and solve paths (vigen.build.build):

- the implicit C ceiling (IMPLICIT_MAX_UNKNOWNS, lowered here so that one above it stays
  small; the real one is 60000): one unknown above it the folder has no C files, the
  manifest says why, the Python stepper still runs and verifies, and
  ``vigen.load(folder, "c")`` fails with a clear error; at the ceiling C is generated;
- a non-Kronecker B (an anisotropic, coupled kinetic term): manifest ``"kronecker": false``,
  python, c and casadi agree per step, and the trajectory satisfies a hand-written
  reference residual with that kinetic term (vigen's own reference needs m|v|^2/2);
- explicit-global formations above UNROLL_MAX_TERMS: the looped factor path (Kronecker and
  not), python equal to c;
- the factor ceiling through a build: refused with FactorTooLarge, nothing written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen import factor
from vigen import reference as ref
from vigen.backends.c import files as c_files
from vigen.build import Artifacts, build
from vigen.check import check_folder
from vigen.errors import CheckFailure, UserError
from vigen.plan import UNROLL_MAX_TERMS, UNROLL_MAX_UNKNOWNS
from vigen.runtime import Stepper
from vigen.spec import load_spec
from vigen.spec_model import Spec
from vigen.verify import formation_of, verify

PER_STEP = 1e-12
KINETIC = np.array([[2.0, 0.5], [0.5, 1.0]])
"""L_i = m (2 v0^2 + v1^2 + v0 v1) / 2 = m v^T K v / 2: positive definite, not a multiple of I."""
KINETIC_EXPR = "m*(2*v[0]**2 + v[1]**2 + v[0]*v[1])/2"


IMPLICIT_MAX_UNKNOWNS = 96
"""The implicit C ceiling for this module's builds and checks (vigen's own is far larger)."""


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A private compile cache for the C steppers of this module, and the lowered ceiling."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VIGEN_CACHE", str(tmp_path_factory.mktemp("vigen-cache")))
        mp.setattr(c_files, "IMPLICIT_MAX_UNKNOWNS", IMPLICIT_MAX_UNKNOWNS)
        yield


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (1.0 + np.abs(np.asarray(b)))))


def _flow(rows: list[list[float]] | list[list[int]]) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(x) for x in r) + "]" for r in rows) + "]"


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


@dataclasses.dataclass(frozen=True)
class Built:
    art: Artifacts
    folder: Path
    spec: Spec
    q0: np.ndarray
    v0: np.ndarray

    @property
    def manifest(self) -> dict[str, object]:
        return json.loads((self.folder / "manifest.json").read_text())

    def load(self, backend: str = "python") -> Stepper:
        return vigen.load(self.folder, backend)


def _build(tmp: Path, name: str, text: str) -> Built:
    path = _write(tmp, name, text)
    art = build(path, tmp / "out")
    spec = load_spec(path)
    assert spec.initial is not None
    return Built(art, tmp / "out" / name, spec, np.array(spec.initial.positions, dtype=float),
                 np.array(spec.initial.velocities, dtype=float))


# ------------------------------------------------------------------ specs


def line_1d(name: str, agents: int) -> str:
    """A 1-D chain with chords (i, i+3), shape from a target, midpoint/midpoint: implicit, s*n = agents."""
    edges = [[i, i + 1] for i in range(agents - 1)] + [[i, i + 3] for i in range(0, agents - 3, 4)]
    target = [[2.0 * i] for i in range(agents)]
    q0 = [[2.0 * i + 0.2 * math.sin(1.3 * i)] for i in range(agents)]
    v0 = [[0.3 * math.cos(0.7 * i)] for i in range(agents)]
    return f"""name: {name}
dimension: 1
agents: {agents}
graph:
  edges: {_flow(edges)}
potential: {{type: distance, target: {_flow(target)}}}
force: {{type: consensus, gain: 0.5}}
discretization: {{step: 0.005, lagrangian: midpoint, force: midpoint, start: legendre}}
initial:
  positions: {_flow(q0)}
  velocities: {_flow(v0)}
"""


def ring_2d(name: str, agents: int, chord: int, lagrangian: str | None = None) -> str:
    """A planar ring with chords (i, i+chord) every 5th agent, distances from the circle it sits on,
    trapezoidal/trapezoidal (explicit-global), unequal masses and per-edge gains."""
    radius = 2.0 / (2 * math.sin(math.pi / agents))
    edges = [[i, (i + 1) % agents] for i in range(agents)] + [[i, (i + chord) % agents]
                                                              for i in range(0, agents, 5)]
    angle = [2 * math.pi * i / agents for i in range(agents)]
    target = [[round(radius * math.cos(a), 12), round(radius * math.sin(a), 12)] for a in angle]
    q0 = [[x + 0.1 * math.sin(3.0 * i), y + 0.1 * math.cos(2.0 * i)] for i, (x, y) in enumerate(target)]
    v0 = [[0.4 * math.sin(1.1 * i), -0.3 * math.cos(0.9 * i)] for i in range(agents)]
    masses = ", ".join(f"{{mass: {1.0 + (i % 3) * 0.5}}}" for i in range(agents))
    gains = ", ".join(repr(0.5 + (k % 4) * 0.25) for k in range(len(edges)))
    extra = f"lagrangian: {{type: expression, expr: \"{lagrangian}\"}}\n" if lagrangian else ""
    return f"""name: {name}
dimension: 2
agents: [{masses}]
graph:
  edges: {_flow(edges)}
potential: {{type: distance, target: {_flow(target)}}}
force: {{type: consensus, gain: [{gains}]}}
{extra}discretization: {{step: 0.004, lagrangian: trapezoidal, force: trapezoidal, start: legendre}}
initial:
  positions: {_flow(q0)}
  velocities: {_flow(v0)}
"""


# ------------------------------------------------------------------ the implicit C ceiling


@pytest.fixture(scope="module")
def above(tmp_path_factory: pytest.TempPathFactory) -> Built:
    agents = IMPLICIT_MAX_UNKNOWNS + 1
    return _build(tmp_path_factory.mktemp("above"), "line_above", line_1d("line_above", agents))


@pytest.fixture(scope="module")
def below(tmp_path_factory: pytest.TempPathFactory) -> Built:
    agents = IMPLICIT_MAX_UNKNOWNS
    return _build(tmp_path_factory.mktemp("below"), "line_below", line_1d("line_below", agents))


def test_implicit_above_the_ceiling_has_no_c_files(above: Built) -> None:
    m = above.manifest
    assert m["scheme"] == "implicit"
    names = {p.name for p in above.folder.iterdir()}
    assert names == {"line_above.py", "spec.yaml", "equations.md", "manifest.json"}
    assert set(m["files"]) == {"line_above.py", "spec.yaml", "equations.md"}
    c_backend = str(m["c_backend"])
    assert c_backend.startswith("skipped:")
    n = IMPLICIT_MAX_UNKNOWNS + 1
    assert "implicit" in c_backend and str(IMPLICIT_MAX_UNKNOWNS) in c_backend and str(n) in c_backend
    assert m["backends"] == ["python", "casadi"]
    assert any(note.startswith("no C stepper:") for note in above.art.notes)


def test_implicit_above_the_ceiling_loading_c_fails_clearly(above: Built) -> None:
    with pytest.raises(UserError) as exc:
        above.load("c")
    text = str(exc.value)
    assert "no c backend" in text and "skipped:" in text
    assert str(IMPLICIT_MAX_UNKNOWNS) in text and "python" in text


def test_implicit_above_the_ceiling_python_runs_and_verifies(above: Built) -> None:
    py = above.load()
    assert (py.AGENTS, py.DIM, py.SCHEME) == (IMPLICIT_MAX_UNKNOWNS + 1, 1, "implicit")
    traj = py.simulate(above.q0, above.v0, 40)
    assert traj.shape == (41, py.AGENTS, 1) and np.all(np.isfinite(traj))
    assert float(np.max(np.abs(py.residual(traj[9], traj[10], traj[11])))) < 1e-9
    report = verify(py, above.spec, steps=30)
    assert report.ok(), report.line()


def test_implicit_above_the_ceiling_casadi_matches_python(above: Built) -> None:
    py, cas = above.load(), above.load("casadi")
    traj = py.simulate(above.q0, above.v0, 12)
    assert _rel(cas.start(above.q0, above.v0), traj[1]) < PER_STEP
    for k in range(1, 12):
        assert _rel(cas.step(traj[k - 1], traj[k]), traj[k + 1]) < PER_STEP, k


@pytest.mark.slow
def test_implicit_above_the_ceiling_passes_vigen_check(above: Built) -> None:
    """vigen check rebuilds the folder byte for byte and skips the absent C backend."""
    result = check_folder(above.folder, backends=("python", "c"), steps=30)
    assert result.ok, (result.diffs, result.failures)
    assert [r.backend for r in result.reports] == ["python"]


@pytest.mark.slow
def test_implicit_at_the_ceiling_gets_c(below: Built) -> None:
    m = below.manifest
    assert m["scheme"] == "implicit" and m["c_backend"] == "generated"
    assert {"line_below.c", "line_below.h"} <= {p.name for p in below.folder.iterdir()}
    assert m["backends"] == ["python", "c", "casadi"]
    assert not any(n.startswith("no C stepper") for n in below.art.notes)
    py, c = below.load(), below.load("c")
    traj = py.simulate(below.q0, below.v0, 40)
    assert _rel(c.start(below.q0, below.v0), traj[1]) < PER_STEP
    for k in range(1, 40):
        assert _rel(c.step(traj[k - 1], traj[k]), traj[k + 1]) < PER_STEP, k
    assert _rel(c.simulate(below.q0, below.v0, 40), traj) < 1e-10


# ------------------------------------------------------------------ a non-Kronecker B


@dataclasses.dataclass(frozen=True)
class AnisotropicVI(ref.ResidualVI):
    """vigen's hand-written residual VI with the kinetic term m v^T K v / 2 instead of m |v|^2 / 2
    (dL/dv = m K v); the potential and force are the reference's own (vigen.reference.Formation)."""

    kinetic: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(2))

    def _mv(self, v: np.ndarray) -> np.ndarray:
        return self.masses[:, None] * (v @ self.kinetic.T)


def _reference(spec: Spec, kinetic: np.ndarray) -> AnisotropicVI:
    f = formation_of(spec)
    d = spec.discretization
    return AnisotropicVI(np.asarray(spec.masses, dtype=float), f.grad_potential, f.force, float(d.step),
                         d.lagrangian, d.force, kinetic=kinetic)


def _worst_residual(vi: ref.ResidualVI, traj: np.ndarray, q0: np.ndarray, v0: np.ndarray) -> float:
    """max over k of |R(q_{k-1}, q_k, q_{k+1})| / (1 + |p_k|), and the Legendre start p^-(q0, q1) = dL/dv(q0, v0)."""
    worst = float(np.max(np.abs(vi.momentum_minus(q0, traj[1]) - vi._mv(v0)))) / (1 + float(np.max(np.abs(vi._mv(v0)))))
    for k in range(1, len(traj) - 1):
        r = vi.residual(traj[k - 1], traj[k], traj[k + 1])
        p = vi.momentum_plus(traj[k - 1], traj[k])
        worst = max(worst, float(np.max(np.abs(r))) / (1.0 + float(np.max(np.abs(p)))))
    return worst


NONKRON = {
    # 6 agents + 8 edges: the unrolled step (a full 12 x 12 factor folded in).
    "aniso_small": lambda: ring_2d("aniso_small", 6, 3, KINETIC_EXPR),
    # 40 agents + 48 edges: the looped kernels and the envelope solve on the 80 x 80 B.
    "aniso_ring40": lambda: ring_2d("aniso_ring40", 40, 17, KINETIC_EXPR),
}


@pytest.fixture(scope="module", params=sorted(NONKRON))
def nonkron(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Built:
    name = request.param
    return _build(tmp_path_factory.mktemp(name), name, NONKRON[name]())


@pytest.mark.slow
def test_nonkronecker_manifest_and_solve(nonkron: Built) -> None:
    m = nonkron.manifest
    s, n = nonkron.spec.agents, nonkron.spec.dimension
    assert m["scheme"] == "explicit-global"
    assert m["kronecker"] is False
    assert m["c_backend"] == "generated"
    eq = (nonkron.folder / "equations.md").read_text()
    assert f"the full {s * n} x {s * n} matrix" in eq
    c_text = (nonkron.folder / f"{nonkron.spec.name}.c").read_text()
    assert f"the full {s * n} x {s * n} matrix" in c_text
    module = nonkron.load().module
    unrolled = s + len(nonkron.spec.edges) <= UNROLL_MAX_TERMS and s * n <= UNROLL_MAX_UNKNOWNS
    assert hasattr(module, "_step_flat") == unrolled
    # The factor is of the full s*n x s*n B, with off-diagonal entries (an explicit-global solve).
    assert len(module._LU_INV_DIAG) == s * n and len(module._LU_L) > 0


def test_nonkronecker_python_c_casadi_agree_per_step(nonkron: Built) -> None:
    py, c, cas = nonkron.load(), nonkron.load("c"), nonkron.load("casadi")
    q0, v0 = nonkron.q0, nonkron.v0
    steps = 60
    traj = py.simulate(q0, v0, steps)
    for other in (c, cas):
        assert _rel(other.start(q0, v0), traj[1]) < PER_STEP, other.backend
        for k in range(1, steps):
            assert _rel(other.step(traj[k - 1], traj[k]), traj[k + 1]) < PER_STEP, (other.backend, k)
        assert _rel(other.momentum(traj[10], traj[11]), py.momentum(traj[10], traj[11])) < PER_STEP
    assert _rel(c.simulate(q0, v0, steps), traj) < 1e-10
    assert _rel(cas.simulate(q0, v0, steps), traj) < 1e-10


def test_nonkronecker_satisfies_the_anisotropic_reference(nonkron: Built) -> None:
    py = nonkron.load()
    traj = py.simulate(nonkron.q0, nonkron.v0, 60)
    assert _worst_residual(_reference(nonkron.spec, KINETIC), traj, nonkron.q0, nonkron.v0) < 1e-10
    # The check has teeth: the isotropic kinetic term misses the trajectory by far.
    assert _worst_residual(_reference(nonkron.spec, np.eye(2)), traj, nonkron.q0, nonkron.v0) > 1e-4
    # The momentum is the anisotropic one: p_k^+ = m K v + ..., as the reference has it.
    vi = _reference(nonkron.spec, KINETIC)
    assert _rel(py.momentum(traj[20], traj[21]), vi.momentum_plus(traj[20], traj[21])) < 1e-10


def test_nonkronecker_conserves_total_momentum(nonkron: Built) -> None:
    """No external force (the Lagrangian has no q): sum_i p_k,i is constant to round-off
    (vigen.verify's bound, 1e-10 relative; measured about 2e-11 over 2000 steps on the 40-ring,
    as for the Kronecker ring)."""
    for backend in ("python", "c"):
        st = nonkron.load(backend)
        traj = st.simulate(nonkron.q0, nonkron.v0, 400)
        p = np.array([st.momentum(traj[k - 1], traj[k]) for k in range(1, 401)])
        totals = p.sum(axis=1)
        scale = max(1.0, float(np.max(np.abs(p))))
        assert float(np.max(np.abs(totals - totals[0]))) / scale < 1e-10, backend


def test_verify_cannot_check_a_nonkronecker_kinetic_term(nonkron: Built) -> None:
    """vigen.verify's reference needs m*dot(v, v)/2 - U(q): it says so instead of passing."""
    with pytest.raises(CheckFailure, match=r"m\*dot\(v, v\)/2"):
        verify(nonkron.load(), nonkron.spec, steps=5)


def test_vigen_check_accepts_what_vigen_build_wrote(nonkron: Built) -> None:
    result = check_folder(nonkron.folder, backends=("python",), steps=20)
    assert result.ok, result.failures


# ------------------------------------------------------------------ the looped factor path


@pytest.fixture(scope="module")
def ring40(tmp_path_factory: pytest.TempPathFactory) -> Built:
    return _build(tmp_path_factory.mktemp("ring40"), "ceil_ring40", ring_2d("ceil_ring40", 40, 17))


def test_ring40_takes_the_looped_factor_path(ring40: Built) -> None:
    s, edges = ring40.spec.agents, len(ring40.spec.edges)
    assert s + edges > UNROLL_MAX_TERMS
    m = ring40.manifest
    assert m["scheme"] == "explicit-global" and m["kronecker"] is True and m["c_backend"] == "generated"
    module = ring40.load().module
    assert not hasattr(module, "_step_flat")
    assert len(module._LU_INV_DIAG) == s and len(module._LU_L) > 0   # the s x s factor of B_s
    c_text = (ring40.folder / "ceil_ring40.c").read_text()
    assert "ceil_ring40_lu_l[" in c_text and "ceil_ring40_k_step_rhs_edge" in c_text
    assert f"the {s} x {s} factor acts on the 2 coordinates" in c_text


def test_ring40_python_equals_c(ring40: Built) -> None:
    py, c = ring40.load(), ring40.load("c")
    q0, v0 = ring40.q0, ring40.v0
    steps = 300
    traj = py.simulate(q0, v0, steps)
    assert _rel(c.start(q0, v0), traj[1]) < PER_STEP
    for k in range(1, steps):
        assert _rel(c.step(traj[k - 1], traj[k]), traj[k + 1]) < PER_STEP, k
    assert _rel(c.simulate(q0, v0, steps), traj) < 1e-10
    assert _rel(c.momentum(traj[50], traj[51]), py.momentum(traj[50], traj[51])) < PER_STEP


def test_ring40_verifies_against_the_reference(ring40: Built) -> None:
    for backend in ("python", "c"):
        report = verify(ring40.load(backend), ring40.spec, steps=100)
        assert report.ok(), report.line()


# ------------------------------------------------------------------ the factor ceiling in a build


def test_factor_ceiling_refuses_the_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Over FACTOR_MAX_ENTRIES the whole build is refused (a UserError, exit 2): the plan is shared
    by every backend, so there is no Python-only fallback; nothing is written."""
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", 10)
    path = _write(tmp_path, "small_ring", ring_2d("small_ring", 12, 5))
    with pytest.raises(factor.FactorTooLarge, match="ceilings") as exc:
        build(path, tmp_path / "out")
    assert isinstance(exc.value, UserError)
    assert not (tmp_path / "out" / "small_ring").exists()
    assert not list((tmp_path / "out").glob(".small_ring.tmp-*"))


@pytest.mark.slow
def test_factor_ceiling_via_the_command_line_is_exit_2(tmp_path: Path) -> None:
    """The same refusal through `vigen build` (ceiling lowered in the child process only)."""
    import subprocess
    import sys

    path = _write(tmp_path, "small_ring", ring_2d("small_ring", 12, 5))
    code = ("import sys, vigen.factor as f; f.FACTOR_MAX_WORK = 5; from vigen.cli import main; "
            "main(args=sys.argv[1:], prog_name='vigen')")
    env = dict(os.environ)
    res = subprocess.run([sys.executable, "-c", code, "build", str(path), "-o", str(tmp_path / "out")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "ceilings" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out" / "small_ring").exists()
