"""The rigid C stepper (templates/c/rigid.c.jinja, docs/math.md section 14) against the generated
Python module, which is its specification: the same trapezoidal-split LGVI, the same Newton starts
and stopping rules, so the trajectories agree to round-off (1e-12 relative over 100 steps), and both
agree with the hand-written reference (vigen.rigid_verify). Also: the strict and sanitized builds,
the status codes and the errors they become, the input checks of the wrapper, and the ceiling.
"""

from __future__ import annotations

import ctypes
import importlib.util
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from vigen.backends.c.rigid_files import DENSE_MAX_UNKNOWNS, generate_rigid_c, rigid_unsupported
from vigen.backends.c.rigid_runtime import FAILED_CAYLEY, FAILED_INPUT, FAILED_NONE, CRigidStepper
from vigen.backends.python.rigid_files import generate_python
from vigen.errors import StepFailure
from vigen.rigid_kernels import derive_rigid
from vigen.rigid_verify import compare, initial_data
from vigen.spec import load_spec

GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
TIGHT = 1e-12
"""Agreement of the C and Python trajectories (relative to max(1, max|x|)) over STEPS steps."""
REFERENCE = 1e-9
"""Agreement with the reference LGVI (vigen.rigid_build.TOLERANCE)."""
STEPS = 100

Q3: list[list[float]] = [[1, 0, 0, 0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
      [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]


def _ring(name: str, agents: int) -> str:
    """A 3-D ring with consensus (velocity forces): a Newton matrix of (3 s)^2, static work above 64 KiB."""
    rows = ", ".join(f"{{mass: {1.0 + 0.01 * k!r}, inertia: [1.0, 1.5, 2.0]}}" for k in range(agents))
    edges = ", ".join(f"[{k}, {(k + 1) % agents}]" for k in range(agents))
    ang = 2 * math.pi / agents
    pos = ", ".join(f"[{math.cos(ang * k)!r}, {math.sin(ang * k)!r}, {0.01 * k!r}]" for k in range(agents))
    vel = ", ".join(f"[0.0, {0.01 * (k % 3)!r}, 0.0]" for k in range(agents))
    return (f"name: {name}\ndimension: 3\nagents: [{rows}]\ngraph: {{edges: [{edges}]}}\n"
            f"potential: {{type: distance, distance: {2 * math.sin(ang / 2)!r}}}\n"
            "force: {type: consensus, gain: 0.4}\n"
            "attitude:\n  potential: {type: alignment, gain: 0.3}\n  force: {type: damping, gain: 0.1}\n"
            "discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}\n"
            f"initial:\n  positions: [{pos}]\n  velocities: [{vel}]\n")


SPECS: dict[str, str] = {
    # 3-D: distance, consensus (velocity forces), alignment, damping (an implicit torque)
    "cr_triangle": f"""name: cr_triangle
dimension: 3
agents: [{{mass: 1.0, inertia: [1.0, 2.0, 3.0]}}, {{mass: 1.0, inertia: [1.0, 2.0, 3.0]}},
         {{mass: 1.5, inertia: [2, 2, 3]}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {{type: distance, distance: 2.0}}
force: {{type: consensus, gain: 0.5}}
attitude:
  potential: {{type: alignment, gain: 0.8}}
  force: {{type: damping, gain: 0.3}}
discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}
initial:
  positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: {Q3}
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
""",
    # 3-D free bodies: no potential, no force, no attitude model (only the inertias)
    "cr_free": """name: cr_free
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 2.0, 3.0]}, {mass: 2.0, inertia: [2.0, 2.5, 3.5]}]
graph: {edges: []}
potential: {type: none}
force: {type: none}
discretization: {step: 0.05, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [1, 0, 0]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0]]
  attitudes: [[1, 0, 0, 0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417]]
  angular_velocities: [[0.5, 1.1, -0.2], [0, 0.3, 2.1]]
""",
    # 2-D, no consensus (the chord velocity in closed form), alignment and damping
    "cr_plane": """name: cr_plane
dimension: 2
agents: [{mass: 1.0, inertia: 0.5}, {mass: 1.5, inertia: 0.7}, {mass: 0.8, inertia: 0.4}, {mass: 1.2, inertia: 0.6}]
graph: {edges: [[0, 1], [1, 2], [2, 3], [3, 0]]}
potential: {type: distance, distance: 1.5}
force: {type: none}
attitude:
  potential: {type: alignment, gain: 0.6}
  force: {type: damping, gain: 0.1}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0], [1.4, 0.1], [1.5, 1.6], [-0.1, 1.4]]
  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0], [0, -0.1]]
  attitudes: [0.1, -0.4, 0.8, 1.2]
  angular_velocities: [0.3, -0.2, 0.5, 0.0]
""",
    # 2-D with no iterating solve at all (no velocity force, no torque): the outside review found its
    # C did not compile under -Werror (an unused helper)
    "cr_plane_explicit": """name: cr_plane_explicit
dimension: 2
agents: [{mass: 1.0, inertia: 0.5}, {mass: 1.5, inertia: 0.7}, {mass: 0.8, inertia: 0.4}]
graph: {edges: [[0, 1], [1, 2], [2, 0]]}
potential: {type: distance, distance: 1.5}
force: {type: none}
attitude:
  potential: {type: alignment, gain: 0.6}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0], [1.4, 0.1], [0.6, 1.3]]
  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]
  attitudes: [0.1, -0.4, 0.8]
  angular_velocities: [0.3, -0.2, 0.5]
""",
    # 3-D expression torque -c Omega (no matrix), per-edge alignment gains, no consensus
    "cr_torque": """name: cr_torque
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 2.0, 2.5]}, {mass: 1.2, inertia: [1.5, 1.5, 2.0]}, {mass: 0.9, inertia: 1.0}]
graph: {edges: [[0, 1], [1, 2]]}
potential: {type: distance, distance: 1.0}
force: {type: none}
attitude:
  potential: {type: alignment, gain: [0.5, 0.9]}
  force: {type: expression, expr: "-c*Omega", parameters: {c: 0.2}}
discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [1.1, 0, 0], [1.2, 0.9, 0.2]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
""",
    # 3-D, everything nonlinear: cubic edge and agent drag (Newton on the chord velocities), a force in t,
    # a matrix attitude potential coupled to the positions, a torque nonlinear in Omega with a matrix row
    "cr_cubic": f"""name: cr_cubic
dimension: 3
agents: [{{mass: 1.0, inertia: [1.0, 2.0, 2.5]}}, {{mass: 1.2, inertia: [1.5, 1.5, 2.0]}}, {{mass: 0.9, inertia: 1.0}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {{type: distance, distance: 1.0}}
force: {{type: expression, expr: "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)", parameters: {{c: 0.5}}}}
agent_force: {{type: expression, expr: "-b*v*dot(v, v) + 0.1*sin(t)*q", parameters: {{b: 0.3}}}}
attitude:
  potential: {{type: expression, expr: "k*(3 - frob(R_i, R_j)) + e*dot(r, r)", parameters: {{k: 0.4, e: 0.05}}}}
  force: {{type: expression, expr: "-c*Omega*(1 + dot(Omega, Omega)) + 0.05*R[2]", parameters: {{c: 0.3}}}}
discretization: {{step: 0.02, lagrangian: trapezoidal, force: trapezoidal}}
initial:
  positions: [[0, 0, 0], [1.1, 0, 0], [0.5, 0.9, 0.2]]
  velocities: [[0.5, 0, 0], [0, 0.6, 0], [0, 0, -0.7]]
  attitudes: {Q3}
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
""",
    # 2-D, nonlinear: cubic drag (velocity forces), a torque cubic in omega with the angle through R
    "cr_plane_cubic": """name: cr_plane_cubic
dimension: 2
agents: [{mass: 1.0, inertia: 0.5}, {mass: 1.5, inertia: 0.7}, {mass: 0.8, inertia: 0.4}]
graph: {edges: [[0, 1], [1, 2]]}
potential: {type: distance, distance: 1.2}
force: {type: expression, expr: "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)", parameters: {c: 0.4}}
attitude:
  potential: {type: alignment, gain: 0.6}
  force: {type: expression, expr: "-c*omega*(1 + omega**2) + 0.05*R[1][0]", parameters: {c: 0.2}}
discretization: {step: 0.02, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0], [1.1, 0.1], [1.5, 1.0]]
  velocities: [[0.6, 0], [0, 0.7], [-0.5, 0]]
  attitudes: [0.1, -0.4, 0.8]
  angular_velocities: [0.9, -0.6, 1.1]
""",
    # a spin that grows (c > 0 feeds Omega) until the Cayley solve fails, a few steps in
    "cr_spinup": """name: cr_spinup
dimension: 3
agents: [{mass: 1.0, inertia: [1.0, 1.2, 1.4]}, {mass: 1.0, inertia: [1.0, 1.1, 1.3]}]
graph: {edges: [[0, 1]]}
potential: {type: distance, distance: 1.0}
force: {type: none}
attitude:
  force: {type: expression, expr: "c*Omega", parameters: {c: 3.0}}
discretization: {step: 0.2, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0, 0], [1, 0, 0]]
  velocities: [[0, 0, 0], [0, 0, 0]]
  angular_velocities: [[0.3, 0.2, 0.1], [0.1, -0.2, 0.3]]
""",
    "cr_ring": _ring("cr_ring", 30),
}

AGREEMENT = ["cr_triangle", "cr_free", "cr_plane", "cr_plane_explicit", "cr_torque", "cr_cubic", "cr_plane_cubic"]


class Built:
    """Each spec's Python module and C files in a folder of their own, generated once per module."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.folders: dict[tuple[str, str, int], Path] = {}

    def __call__(self, name: str, text: str | None = None, max_iterations: int = 50, tag: str = "") -> Path:
        key = (name, tag, max_iterations)
        if key not in self.folders:
            folder = self.root / f"{name}{tag}-{max_iterations}"
            folder.mkdir()
            spec_path = folder / "spec.yaml"
            spec_path.write_text(SPECS[name] if text is None else text, encoding="utf-8")
            spec = load_spec(spec_path)
            kernels = derive_rigid(spec)
            assert spec.rigid is not None
            common: dict[str, Any] = dict(
                name=spec.name, step=spec.discretization.step, masses=spec.masses, inertias=spec.rigid.inertias,
                edges=spec.edges, newton_tolerance=1e-12, newton_max_iterations=max_iterations,
                reason=f"test stepper {name}")
            (folder / f"{name}.py").write_text(generate_python(kernels, preamble="Generated for tests", **common),
                                               encoding="utf-8")
            files = generate_rigid_c(kernels, preamble="Generated for tests with templates/c/rigid.c.jinja",
                                     **common)
            for fname, data in files.items():
                (folder / fname).write_text(data, encoding="utf-8")
            self.folders[key] = folder
        return self.folders[key]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Built:
    return Built(tmp_path_factory.mktemp("crigid"))


def _python(folder: Path, name: str) -> ModuleType:
    unique = f"_crigid_{folder.name.replace('-', '_')}"
    spec = importlib.util.spec_from_file_location(unique, folder / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[unique] = module
    spec.loader.exec_module(module)
    return module


def _both(folder: Path, name: str) -> tuple[ModuleType, CRigidStepper]:
    return _python(folder, name), CRigidStepper.from_files(folder, name)


def _rel(a: Any, b: Any) -> float:
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert x.shape == y.shape, (x.shape, y.shape)
    return float(np.max(np.abs(x - y))) / max(float(np.max(np.abs(y))), 1.0)


def _strict_compile(folder: Path, name: str) -> None:
    proc = subprocess.run([GCC, *STRICT, "-O2", "-c", str(folder / f"{name}.c"), "-o", os.devnull],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr


# ----------------------------------------------------------------- against the Python module


@pytest.mark.parametrize("name", AGREEMENT)
def test_c_matches_the_python_module_and_the_reference(built: Built, name: str) -> None:
    folder = built(name)
    _strict_compile(folder, name)
    text = (folder / f"{name}.c").read_text() + (folder / f"{name}.h").read_text()
    assert max(len(line) for line in text.splitlines()) <= 110
    assert "malloc" not in text
    py, c = _both(folder, name)
    for key in ("NAME", "AGENTS", "DIM", "ROT", "MOM", "STEP", "EDGES", "SCHEME", "ORDER", "RIGID",
                "NEWTON_TOLERANCE", "NEWTON_MAX_ITERATIONS", "VELOCITY_FORCES", "IMPLICIT_TORQUE", "TIME_DEPENDENT"):
        assert getattr(c, key) == getattr(py, key), key
    for key in ("MASSES", "INERTIA", "EDGE_I", "EDGE_J"):
        assert np.array_equal(getattr(c, key), getattr(py, key)), key
    spec = load_spec(folder / "spec.yaml")
    q0, v0, R0, W0 = initial_data(spec)
    t0 = 0.25 if py.TIME_DEPENDENT else 0.0
    want = py.trajectory(q0, v0, STEPS, R0, W0, t0=t0)
    got = c.trajectory(q0, v0, STEPS, R0, W0, t0=t0)
    assert np.array_equal(got.t, want.t)
    for field in ("q", "p", "R", "Pi"):
        assert _rel(getattr(got, field), getattr(want, field)) <= TIGHT, field
    assert _rel(c.energy(got), py.energy(want)) <= TIGHT
    assert _rel(c.momentum(got), py.momentum(want)) <= TIGHT
    assert _rel(c.angular_momentum(got), py.angular_momentum(want)) <= TIGHT
    mid = py.State(*(x[STEPS // 2] for x in want))
    one_c, one_py = c.step(mid), py.step(mid)
    assert one_c.t == one_py.t
    for field in ("q", "p", "R", "Pi"):
        assert _rel(getattr(one_c, field), getattr(one_py, field)) <= TIGHT, field
    assert c.energy(mid) == pytest.approx(py.energy(mid), rel=TIGHT, abs=TIGHT)
    qs, Rs = c.simulate(q0, v0, 3, R0, W0, t0=t0)
    assert np.array_equal(qs, got.q[:4]) and np.array_equal(Rs, got.R[:4])
    report = compare(c, spec, STEPS)
    assert report.worst <= REFERENCE, report.line()
    if spec.dimension == 3:
        assert c.orthogonality_error(got.R) < 1e-12


def test_flags_cover_both_branches(built: Built) -> None:
    """The specs above take every branch of the template: closed-form and Newton chord velocities,
    explicit and implicit end torques, 2-D and 3-D, with and without time."""
    seen, timed = set(), set()
    for name in AGREEMENT:
        c = CRigidStepper.from_files(built(name), name)
        seen.add((c.DIM, c.VELOCITY_FORCES, c.IMPLICIT_TORQUE))
        timed.add(c.TIME_DEPENDENT)
    assert {(3, True, True), (3, False, False), (2, False, True), (3, False, True), (2, True, True)} <= seen
    assert timed == {True, False}


@pytest.mark.slow
def test_static_work_ring_matches_python(built: Built) -> None:
    """30 agents with consensus: the dense 90 x 90 Newton matrix puts the work in static storage."""
    folder = built("cr_ring")
    header = (folder / "cr_ring.h").read_text()
    assert "#define CR_RING_STATIC_WORK 1" in header
    _strict_compile(folder, "cr_ring")
    py, c = _both(folder, "cr_ring")
    q0, v0, R0, W0 = initial_data(load_spec(folder / "spec.yaml"))
    want, got = py.trajectory(q0, v0, 40, R0, W0), c.trajectory(q0, v0, 40, R0, W0)
    for field in ("q", "p", "R", "Pi"):
        assert _rel(getattr(got, field), getattr(want, field)) <= TIGHT, field


# ----------------------------------------------------------------- the wrapper's API and checks


def test_inputs_are_checked_and_converted_as_the_module_does(built: Built) -> None:
    folder = built("cr_triangle")
    py, c = _both(folder, "cr_triangle")
    q0, v0, _, W0 = initial_data(load_spec(folder / "spec.yaml"))
    from_quat, from_matrix = c.start(q0, v0, Q3, W0), c.start(q0, v0, py.quat_to_matrix(np.asarray(Q3)), W0)
    assert np.array_equal(from_quat.R, from_matrix.R)
    assert np.array_equal(from_quat.R, py.start(q0, v0, Q3, W0).R)
    assert np.array_equal(c.quat_to_matrix(Q3), py.quat_to_matrix(Q3))
    assert np.array_equal(c.matrix_to_quat(from_quat.R), py.matrix_to_quat(from_quat.R))
    ident = c.start(q0, v0)
    assert np.array_equal(ident.R, np.tile(np.eye(3), (3, 1, 1))) and np.array_equal(ident.Pi, np.zeros((3, 3)))
    assert np.array_equal(ident.p, py.MASSES[:, None] * np.asarray(v0))
    # tuples are states too, as in the module
    assert np.array_equal(c.step(tuple(ident)).q, c.step(ident).q)
    bad = np.asarray(q0, dtype=np.float64).copy()
    bad[1, 2] = np.nan
    cases = [lambda: c.start(bad, v0), lambda: c.start(q0[:2], v0), lambda: c.start(q0, v0, 2.0 * np.asarray(Q3)),
             lambda: c.start(q0, v0, -py.quat_to_matrix(np.asarray(Q3))), lambda: c.trajectory(q0, v0, -1),
             lambda: c.step(ident._replace(p=bad)), lambda: c.start(q0, v0, np.zeros((3, 2)))]
    for call in cases:
        with pytest.raises(ValueError):
            call()
    for call in [lambda: py.start(bad, v0), lambda: py.start(q0, v0, 2.0 * np.asarray(Q3)),
                 lambda: py.trajectory(q0, v0, -1)]:  # the module refuses the same
        with pytest.raises(ValueError):
            call()


def test_two_dimensional_shapes(built: Built) -> None:
    folder = built("cr_plane")
    py, c = _both(folder, "cr_plane")
    q0, v0, R0, W0 = initial_data(load_spec(folder / "spec.yaml"))
    st = c.start(q0, v0, R0, W0)
    assert st.R.shape == (4,) and st.Pi.shape == (4,) and st.q.shape == (4, 2)
    tr = c.trajectory(q0, v0, 5, R0, W0)
    assert tr.R.shape == (6, 4) and tr.Pi.shape == (6, 4) and tr.t.shape == (6,)
    assert c.angular_momentum(st).shape == (1,) and c.angular_momentum(tr).shape == (6, 1)
    assert isinstance(c.energy(st), float) and c.energy(tr).shape == (6,)
    assert c.momentum(tr).shape == (6, 2)
    assert np.array_equal(c.start(q0, v0).R, np.zeros(4))
    ptr = py.trajectory(q0, v0, 5, R0, W0)
    assert _rel(c.angular_momentum(tr), py.angular_momentum(ptr)) <= TIGHT


# ----------------------------------------------------------------- statuses


def _dp(a: np.ndarray | None) -> Any:
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _raw_simulate(c: CRigidStepper, steps: int, q0: Any, v0: Any, R0: Any, W0: Any) -> tuple[int, list[np.ndarray]]:
    s, n = c.AGENTS, c.DIM
    arrays = [np.ascontiguousarray(x, dtype=np.float64) if x is not None else None for x in (q0, v0, R0, W0)]
    out = [np.full((steps + 1, s * k), np.nan) for k in (n, n, c.ROT, c.MOM)]
    st = c._simulate(steps, 0.0, *map(_dp, arrays), *map(_dp, out))
    return int(st), out


def _failure(c: CRigidStepper) -> tuple[int, int, int, float]:
    step, agent, value = ctypes.c_long(0), ctypes.c_int(0), ctypes.c_double(0.0)
    kind = c._last_failure(ctypes.byref(step), ctypes.byref(agent), ctypes.byref(value))
    return int(kind), int(step.value), int(agent.value), float(value.value)


def test_cayley_failure_is_a_step_failure_and_keeps_the_states_before(built: Built) -> None:
    folder = built("cr_spinup")
    py, c = _both(folder, "cr_spinup")
    q0, v0, R0, W0 = initial_data(load_spec(folder / "spec.yaml"))
    with pytest.raises(StepFailure) as pe:
        py.trajectory(q0, v0, 60, R0, W0)
    with pytest.raises(StepFailure) as ce:
        c.trajectory(q0, v0, 60, R0, W0)
    k = pe.value.step
    assert k >= 3 and ce.value.step == k and "Cayley" in str(ce.value)
    assert str(ce.value) == str(pe.value)
    status, (qs, ps, Rs, Pis) = _raw_simulate(c, 60, q0, v0, R0, W0)
    assert status == 2
    kind, step, agent, gmax = _failure(c)
    # StepFailure.step is the state that could not be computed; the record names the step from k - 1
    assert (kind, step) == (FAILED_CAYLEY, k - 1) and f"agent {agent} " in str(pe.value)
    assert f"{gmax:.3e}" in str(pe.value)
    want = py.trajectory(q0, v0, k - 1, R0, W0)
    assert _rel(qs[:k].reshape(want.q.shape), want.q) <= TIGHT
    assert _rel(Pis[:k].reshape(want.Pi.shape), want.Pi) <= TIGHT
    assert np.all(np.isnan(qs[k:])), "nothing is written past the failure"
    # a huge step fails at once, in step() too
    huge = SPECS["cr_triangle"].replace("step: 0.01", "step: 3.0")
    pyh, ch = _both(built("cr_triangle", huge, tag="_huge"), "cr_triangle")
    qh, vh, Rh, Wh = initial_data(load_spec(built("cr_triangle", huge, tag="_huge") / "spec.yaml"))
    with pytest.raises(StepFailure) as pe:
        pyh.step(pyh.start(qh, vh, Rh, Wh))
    with pytest.raises(StepFailure) as ce:
        ch.step(ch.start(qh, vh, Rh, Wh))
    assert ce.value.step == pe.value.step == -1 and str(ce.value) == str(pe.value)
    ch.start(qh, vh, Rh, Wh)
    assert _failure(ch)[0] == FAILED_NONE


OVERFLOW = """name: cr_overflow
dimension: 2
agents: [{mass: 1.0, inertia: 0.5}, {mass: 1.5, inertia: 0.7}]
graph: {edges: [[0, 1]]}
potential: {type: expression, expr: "exp(dot(r, r))"}
force: {type: none}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
initial:
  positions: [[0, 0], [30, 0]]
  velocities: [[0, 0], [0, 0]]
"""
"""exp(900) overflows: the first step's chord velocity is infinite, the state non-finite."""


@pytest.mark.parametrize("what", ["angle", "positions", "torque", "state"])
def test_the_other_failures_name_their_solve(built: Built, what: str) -> None:
    """2-D: no arcsin for a huge step; one Newton iteration is too few for a cubic drag (positions) or
    a cubic torque (with the positions in closed form); an overflowing potential: the C and the module
    fail alike."""
    text = SPECS["cr_plane_cubic"]
    name = "cr_plane_cubic"
    if what == "state":
        text, iterations, needle, name = OVERFLOW, 50, "non-finite state at step 1", "cr_overflow"
    elif what == "angle":
        text, iterations, needle = text.replace("step: 0.02", "step: 2.0"), 50, "has no solution"
    elif what == "positions":
        iterations, needle = 1, "position step's Newton"
    else:
        text = text.replace('force: {type: expression, expr: "-c*(v_i - v_j)', 'force: {type: none}\n#')
        iterations, needle = 1, "end torque's Newton"
    folder = built(name, text, iterations, tag=f"_{what}")
    py, c = _both(folder, name)
    q0, v0, R0, W0 = initial_data(load_spec(folder / "spec.yaml"))
    with pytest.raises(StepFailure) as pe, np.errstate(all="ignore"):
        py.trajectory(q0, v0, 10, R0, W0)
    with pytest.raises(StepFailure) as ce:
        c.trajectory(q0, v0, 10, R0, W0)
    assert needle in str(ce.value) and ce.value.step == pe.value.step
    with pytest.raises(StepFailure) as pe1, np.errstate(all="ignore"):
        py.step(py.start(q0, v0, R0, W0))
    with pytest.raises(StepFailure) as ce1:
        c.step(c.start(q0, v0, R0, W0))
    assert "in step()" in str(ce1.value) and ce1.value.step == pe1.value.step == -1
    if what in ("angle", "state"):
        assert str(ce.value) == str(pe.value) and str(ce1.value) == str(pe1.value)
    else:  # the residuals are the same to round-off
        assert type(ce.value.residual) is float and ce.value.residual == pytest.approx(pe.value.residual, rel=1e-6)


def test_bad_arguments_in_c(built: Built) -> None:
    folder = built("cr_triangle")
    c = CRigidStepper.from_files(folder, "cr_triangle")
    q0, v0, R0, W0 = (np.ascontiguousarray(x, dtype=np.float64) for x in initial_data(load_spec(folder / "spec.yaml")))
    assert _raw_simulate(c, 2, q0, v0, R0, W0)[0] == 0 and _failure(c)[0] == FAILED_NONE
    assert _raw_simulate(c, 2, q0, v0, None, None)[0] == 0
    assert _raw_simulate(c, -1, q0, v0, R0, W0)[0] == 3 and _failure(c)[0] == FAILED_INPUT
    bad = q0.copy()
    bad[0, 0] = np.inf
    assert _raw_simulate(c, 2, bad, v0, R0, W0)[0] == 3
    skew = R0.copy()
    skew[1, 0, 0] += 1e-6
    assert _raw_simulate(c, 2, q0, v0, skew, W0)[0] == 3
    out = [np.empty_like(q0), np.empty_like(q0), np.empty_like(R0), np.empty_like(W0)]
    W = W0.copy()
    W[2, 1] = np.nan
    assert c._step(0.0, _dp(q0), _dp(v0), _dp(R0), _dp(W), *map(_dp, out)) == 3
    assert c._step(np.inf, _dp(q0), _dp(v0), _dp(R0), _dp(W0), *map(_dp, out)) == 3
    assert c._step(0.0, _dp(q0), _dp(v0), _dp(R0), _dp(W0), *map(_dp, out)) == 0


def test_ceiling(built: Built) -> None:
    """Velocity forces over s * n = 256 unknowns: no C stepper, and a sentence saying why."""
    many = _ring("cr_many", 90)
    path = built.root / "cr_many.yaml"
    path.write_text(many, encoding="utf-8")
    spec = load_spec(path)
    kernels = derive_rigid(spec)
    why = rigid_unsupported(kernels, spec.agents, spec.dimension)
    assert why is not None and str(DENSE_MAX_UNKNOWNS) in why and "270" in why and "velocity" in why
    assert rigid_unsupported(kernels, 85, 3) is None
    assert rigid_unsupported(derive_rigid(load_spec(built("cr_plane") / "spec.yaml")), 10_000, 2) is None
    assert spec.rigid is not None
    with pytest.raises(ValueError):
        generate_rigid_c(kernels, name="cr_many", preamble="x", step=0.02, masses=spec.masses,
                         inertias=spec.rigid.inertias, edges=spec.edges, newton_tolerance=1e-12,
                         newton_max_iterations=50, reason="x")


# ----------------------------------------------------------------- sanitizers

SANITIZED_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "cr_triangle.h"
#include "cr_plane.h"
#include "cr_ring.h"

/* Every entry point of three rigid steppers linked together (stack work 3-D and 2-D, static work),
 * good and bad arguments, under ASan and UBSan. */
#define CHECK(cond) do { if (!(cond)) { printf("failed: %s (line %d)\n", #cond, __LINE__); return 1; } } while (0)

#define RUN(P, p, STEPS) do { \
    static double q0[P##_AGENTS * P##_DIM], v0[P##_AGENTS * P##_DIM], W0[P##_AGENTS * P##_MOM]; \
    static double qs[(STEPS + 1) * P##_AGENTS * P##_DIM], ps[(STEPS + 1) * P##_AGENTS * P##_DIM]; \
    static double Rs[(STEPS + 1) * P##_AGENTS * P##_ROT], Pis[(STEPS + 1) * P##_AGENTS * P##_MOM]; \
    static double q1[P##_AGENTS * P##_DIM], p1[P##_AGENTS * P##_DIM], R1[P##_AGENTS * P##_ROT]; \
    static double Pi1[P##_AGENTS * P##_MOM], lin[P##_DIM], ang[3]; \
    long k, step; int agent; double value, e; \
    for (k = 0; k < P##_AGENTS * P##_DIM; ++k) { q0[k] = 1.3 * (double)(k % 7) - 0.2 * (double)k; \
        v0[k] = 0.05 * (double)(k % 5); } \
    for (k = 0; k < P##_AGENTS * P##_MOM; ++k) { W0[k] = 0.1 * (double)(k % 4) - 0.1; } \
    CHECK(p##_simulate(STEPS, 0.5, q0, v0, NULL, W0, qs, ps, Rs, Pis) == P##_OK); \
    CHECK(p##_last_failure(&step, &agent, &value) == P##_FAILED_NONE); \
    CHECK(p##_step(0.5 + P##_STEP, qs + P##_AGENTS * P##_DIM, ps + P##_AGENTS * P##_DIM, \
                   Rs + P##_AGENTS * P##_ROT, Pis + P##_AGENTS * P##_MOM, q1, p1, R1, Pi1) == P##_OK); \
    CHECK(memcmp(q1, qs + 2 * P##_AGENTS * P##_DIM, sizeof q1) == 0 || P##_TIME_DEPENDENT); \
    e = p##_energy(qs + STEPS * P##_AGENTS * P##_DIM, ps + STEPS * P##_AGENTS * P##_DIM, \
                   Rs + STEPS * P##_AGENTS * P##_ROT, Pis + STEPS * P##_AGENTS * P##_MOM); \
    CHECK(isfinite(e)); \
    p##_momentum(qs, ps, Rs, Pis, lin, ang); \
    CHECK(isfinite(lin[0]) && isfinite(ang[0])); \
    CHECK(p##_simulate(-1, 0.0, q0, v0, NULL, NULL, qs, ps, Rs, Pis) == P##_BAD_ARGUMENT); \
    CHECK(p##_last_failure(NULL, NULL, NULL) == P##_FAILED_INPUT); \
    q0[0] = NAN; \
    CHECK(p##_start(q0, v0, NULL, NULL, q1, p1, R1, Pi1) == P##_BAD_ARGUMENT); \
    CHECK(p##_step(0.0, q0, v0, R1, Pi1, qs, ps, Rs, Pis) == P##_BAD_ARGUMENT); \
    printf("%s %.17g\n", #p, e); \
} while (0)

int main(void) {
    RUN(CR_TRIANGLE, cr_triangle, 20);
    RUN(CR_PLANE, cr_plane, 20);
    RUN(CR_RING, cr_ring, 5);
    return 0;
}
"""


def test_entry_points_are_clean_under_the_sanitizers(built: Built, tmp_path: Path) -> None:
    names = ("cr_triangle", "cr_plane", "cr_ring")
    folders = [built(n) for n in names]
    assert "STATIC_WORK 0" in (folders[0] / "cr_triangle.h").read_text()
    assert "STATIC_WORK 1" in (folders[2] / "cr_ring.h").read_text()
    (tmp_path / "main.c").write_text(SANITIZED_MAIN, encoding="utf-8")
    exe = tmp_path / "main"
    cmd = [GCC, *STRICT, "-g", "-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
           "-fno-omit-frame-pointer", *[f"-I{f}" for f in folders], str(tmp_path / "main.c"),
           *[str(f / f"{n}.c") for f, n in zip(folders, names)], "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=False, timeout=120,
                         env={**os.environ, "ASAN_OPTIONS": "detect_leaks=1", "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert run.returncode == 0 and run.stderr == "", run.stdout + run.stderr
    lines = run.stdout.split()
    assert lines[::2] == list(names)
    # the energies are those of the Python module along the same run
    for name, printed in zip(names, lines[1::2]):
        py = _python(built(name), name)
        s, n, mom = py.AGENTS, py.DIM, py.MOM
        k = np.arange(s * n)
        q0 = (1.3 * (k % 7) - 0.2 * k).reshape(s, n)
        v0 = (0.05 * (k % 5)).reshape(s, n)
        W0 = (0.1 * (np.arange(s * mom) % 4) - 0.1).reshape(s, mom)
        steps = 5 if name == "cr_ring" else 20
        tr = py.trajectory(q0, v0, steps, None, W0, t0=0.5)
        last = py.State(*(x[-1] for x in tr))
        assert float(printed) == pytest.approx(py.energy(last), rel=1e-12)
