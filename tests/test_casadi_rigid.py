"""The CasADi stepper of rigid agents (vigen.backends.casadi.rigid) against the generated Python module.

Every spec is written here: the trajectory of the CasADi stepper matches the generated Python
module's to round-off, ``ca.jacobian`` through ``step_function`` matches central differences, and
the solves that cannot succeed raise StepFailure naming the solve and the step.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from vigen.backends.casadi.rigid import CasadiRigidStepper, State
from vigen.backends.python.rigid_files import generate_python
from vigen.errors import StepFailure
from vigen.rigid_kernels import derive_rigid
from vigen.spec import parse_spec_text

QUATS = [[1.0, 0.0, 0.0, 0.0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
         [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]

SPEC3 = """\
name: {name}
dimension: 3
agents: [{{mass: 1.0, inertia: [1.0, 2.0, 2.5]}}, {{mass: 1.3, inertia: [1.5, 1.5, 2.0]}},
         {{mass: 0.8, inertia: [0.7, 1.1, 1.6]}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {potential}
force: {force}
{attitude}
discretization: {{step: {step}, lagrangian: trapezoidal, force: trapezoidal{newton}}}
initial:
  positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: {quats}
  angular_velocities: {omega}
"""

SPEC2 = """\
name: {name}
dimension: 2
agents: [{{mass: 1.0, inertia: 1.0}}, {{mass: 1.3, inertia: 2.0}}, {{mass: 0.8, inertia: 0.7}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {potential}
force: {force}
{attitude}
discretization: {{step: {step}, lagrangian: trapezoidal, force: trapezoidal{newton}}}
initial:
  positions: [[0, 0], [2, 0.1], [1, 1.7]]
  velocities: [[0.1, 0], [0, 0.2], [0, -0.1]]
  attitudes: [0.3, -0.5, 1.2]
  angular_velocities: {omega}
"""

FULL = "attitude: {potential: {type: alignment, gain: 0.8}, force: {type: damping, gain: 0.3}}"
OMEGA3 = "[[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]"


def text_of(dim: int = 3, *, name: str = "rig", potential: str = "{type: distance, distance: 2.0}",
            force: str = "{type: consensus, gain: 0.5}", attitude: str = FULL, step: float = 0.01,
            omega: str | None = None, newton: str = "") -> str:
    base = SPEC3 if dim == 3 else SPEC2
    if omega is None:
        omega = OMEGA3 if dim == 3 else "[0.5, -0.2, 0.1]"
    return base.format(name=name, potential=potential, force=force, attitude=attitude, step=step,
                       quats=QUATS, omega=omega, newton=newton)


CASES: dict[str, dict[str, Any]] = {
    # alignment + damping + consensus + distance: all three Newton solves
    "3d": dict(dim=3),
    # inertia only: closed-form positions, explicit end momentum; one body at rest (g = 0)
    "3d_free": dict(dim=3, potential="{type: none}", force="{type: none}", attitude="",
                    omega="[[0.5, 0.1, -0.2], [0, 0, 0], [0.2, 0.2, 0.2]]"),
    "3d_no_consensus": dict(dim=3, force="{type: none}"),
    "3d_torque_expr": dict(dim=3, attitude="attitude: {potential: {type: alignment, gain: 0.5}, force: "
                                           "{type: expression, expr: '-c*Omega', parameters: {c: 0.2}}}"),
    # a torque nonlinear in Omega and time dependent, forces nonlinear in the velocity
    "3d_nonlinear": dict(
        dim=3, potential="{type: expression, expr: 'k*(dot(r, r) - 4)**2/4', parameters: {k: 0.7}}",
        force="{type: expression, expr: '-w*(v_i - v_j)*(1 + dot(v_i - v_j, v_i - v_j))', parameters: {w: 0.4}}",
        attitude="attitude: {potential: {type: alignment, gain: 0.5}, force: {type: expression, "
                 "expr: '-c*Omega*(1 + dot(Omega, Omega)) + a*sin(t)*Omega', parameters: {c: 0.2, a: 0.1}}}"),
    "2d": dict(dim=2),
    "2d_free": dict(dim=2, potential="{type: none}", force="{type: none}", attitude=""),
    "2d_torque_time": dict(dim=2, force="{type: none}",
                           attitude="attitude: {potential: {type: alignment, gain: 0.8}, force: {type: expression, "
                                    "expr: '-c*omega + a*sin(t)', parameters: {c: 0.2, a: 0.1}}}"),
}


def build(text: str, tmp_path: Path) -> tuple[Any, CasadiRigidStepper, Any]:
    """The generated Python module, the CasADi stepper and the spec of ``text``."""
    spec = parse_spec_text(text, str(tmp_path / "spec.yaml"))
    assert spec.rigid is not None
    d = spec.discretization
    src = generate_python(derive_rigid(spec), name=spec.name, preamble="test", step=d.step, masses=spec.masses,
                          inertias=spec.rigid.inertias, edges=spec.edges, newton_tolerance=1e-12,
                          newton_max_iterations=d.newton.max_iterations, reason="test")
    path = tmp_path / f"{spec.name}.py"
    path.write_text(src)
    mspec = importlib.util.spec_from_file_location(f"_rigid_{tmp_path.name}_{spec.name}", path)
    assert mspec is not None and mspec.loader is not None
    module = importlib.util.module_from_spec(mspec)
    mspec.loader.exec_module(module)
    return module, CasadiRigidStepper.from_spec(spec), spec


def initial(spec: Any) -> tuple[Any, ...]:
    ini = spec.initial
    return ini.positions, ini.velocities, ini.attitudes, ini.angular_velocities


def relative(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b))))


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request: Any, tmp_path_factory: Any) -> tuple[str, Any, CasadiRigidStepper, Any]:
    tmp = tmp_path_factory.mktemp(request.param)
    return (request.param, *build(text_of(**CASES[request.param]), tmp))


# ---------------------------------------------------------------- against the Python module


def test_constants_match_the_module(case: Any) -> None:
    _, module, cas, _ = case
    for name in ("NAME", "AGENTS", "DIM", "ROT", "MOM", "STEP", "EDGES", "SCHEME", "ORDER", "RIGID",
                 "VELOCITY_FORCES", "IMPLICIT_TORQUE", "TIME_DEPENDENT"):
        assert getattr(cas, name) == getattr(module, name), name
    assert np.array_equal(cas.MASSES, module.MASSES) and np.array_equal(cas.INERTIA, module.INERTIA)


def test_trajectory_matches_the_python_module(case: Any) -> None:
    name, module, cas, spec = case
    q0, v0, R0, W0 = initial(spec)
    a = cas.trajectory(q0, v0, 50, R0, W0, t0=0.3)
    b = module.trajectory(q0, v0, 50, R0, W0, t0=0.3)
    assert isinstance(a, State)
    for field, x, y in zip(a._fields, a, b):
        err = relative(x, y)
        assert err <= 1e-11, (name, field, err)
    assert relative(cas.energy(a), module.energy(b)) <= 1e-11
    assert relative(cas.momentum(a), module.momentum(b)) <= 1e-11
    assert relative(cas.angular_momentum(a), module.angular_momentum(b)) <= 1e-11
    last, last_b = State(*(x[-1] for x in a)), State(*(x[-1] for x in b))
    assert isinstance(cas.energy(last), float)
    assert abs(cas.energy(last) - module.energy(last_b)) <= 1e-11 * max(1.0, abs(module.energy(last_b)))
    assert cas.angular_momentum(last).shape == module.angular_momentum(last_b).shape == (3 if cas.DIM == 3 else 1,)
    assert cas.momentum(last).shape == (cas.DIM,)
    if cas.DIM == 3:
        assert cas.orthogonality_error(a.R) <= 1e-13
        assert a.R.shape == (51, 3, 3, 3) and a.Pi.shape == (51, 3, 3)
    else:
        assert a.R.shape == (51, 3) and a.Pi.shape == (51, 3)
        assert cas.orthogonality_error(a.R) == 0.0
    # one step, simulate and start are the module's too
    st = cas.start(q0, v0, R0, W0, t0=0.3)
    one = cas.step(st)
    for x, y in zip(one, module.step(module.start(q0, v0, R0, W0, t0=0.3))):
        assert relative(x, y) <= 1e-13
    pos, att = cas.simulate(q0, v0, 5, R0, W0, t0=0.3)
    assert relative(pos, a.q[:6]) == 0.0 and relative(att, a.R[:6]) == 0.0
    assert relative(one.q, pos[1]) == 0.0


def test_the_comparison_can_fail(tmp_path: Path) -> None:
    """The comparison sees a change of the model in the 12th digit (a damping gain off by 1e-10)."""
    module, _, spec = build(text_of(), tmp_path)
    other = parse_spec_text(text_of().replace("gain: 0.3", "gain: 0.3000000001"), "other.yaml")
    cas = CasadiRigidStepper.from_spec(other)
    q0, v0, R0, W0 = initial(spec)
    a, b = cas.trajectory(q0, v0, 50, R0, W0), module.trajectory(q0, v0, 50, R0, W0)
    assert relative(a.Pi, b.Pi) > 1e-11


def test_step_function_is_the_numeric_step(case: Any) -> None:
    _, _, cas, spec = case
    q0, v0, R0, W0 = initial(spec)
    st = cas.start(q0, v0, R0, W0, t0=0.7)
    flat = [np.asarray(x, dtype=np.float64).reshape(-1) for x in st[1:]]
    out = cas.step_function(st.t, *flat)
    one = cas.step(st)
    for x, y in zip(out, one[1:]):
        assert relative(np.asarray(x).reshape(-1), np.asarray(y).reshape(-1)) <= 1e-15
    assert cas.step_function.name_in() == ["t", "q", "p", "R", "Pi"]
    assert cas.step_function.name_out() == ["q1", "p1", "R1", "Pi1"]


# ---------------------------------------------------------------------------- derivatives


def test_jacobian_of_the_step_matches_central_differences(case: Any) -> None:
    name, _, cas, spec = case
    q0, v0, R0, W0 = initial(spec)
    st = cas.start(q0, v0, R0, W0, t0=0.2)
    parts = [np.atleast_1d(np.asarray(x, dtype=np.float64)).reshape(-1) for x in st]
    sizes = [x.size for x in parts]
    x0 = np.concatenate(parts)
    X = ca.MX.sym("x", x0.size)
    out = ca.vertcat(*cas.step_function(*ca.vertsplit(X, list(np.cumsum([0, *sizes])))))
    jac = np.asarray(ca.Function("step_jacobian", [X], [ca.jacobian(out, X)])(x0))
    f = ca.Function("step_flat", [X], [out])
    d = 1e-6
    fd = np.zeros_like(jac)
    for c in range(x0.size):
        e = np.zeros_like(x0)
        e[c] = d
        fd[:, c] = (np.asarray(f(x0 + e)).ravel() - np.asarray(f(x0 - e)).ravel()) / (2 * d)
    err = float(np.max(np.abs(jac - fd))) / max(1.0, float(np.max(np.abs(fd))))
    assert err <= 1e-8, (name, err)
    # the derivative is not trivial: the attitude moves with the angular momentum
    assert np.max(np.abs(jac)) > 0.5


# -------------------------------------------------------------------------------- failures


def test_a_failing_cayley_solve_raises_step_failure(tmp_path: Path) -> None:
    module, cas, spec = build(text_of(step=0.5, omega="[[0.5, 0.1, -0.2], [0, 30.0, 0.1], [0.2, 0.2, 0.2]]"),
                              tmp_path)
    q0, v0, R0, W0 = initial(spec)
    with pytest.raises(StepFailure) as py_info:
        module.trajectory(q0, v0, 5, R0, W0)
    with pytest.raises(StepFailure, match=r"Cayley Newton\) of agent 1 did not converge") as info:
        cas.trajectory(q0, v0, 5, R0, W0)
    assert info.value.step == py_info.value.step == 1  # state 1 could not be computed
    assert "at step 0" in str(info.value)
    with pytest.raises(StepFailure, match=r"in step\(\).*Cayley"):
        cas.step(cas.start(q0, v0, R0, W0))
    st = cas.start(q0, v0, R0, W0)
    with pytest.raises(RuntimeError, match="rootfinder"):
        cas.step_function(st.t, *[np.asarray(x).reshape(-1) for x in st[1:]])


def test_a_cayley_failure_names_the_step_and_agent_it_happens_at(tmp_path: Path) -> None:
    """A torque that pumps the spin up (``a t Omega``): the first steps succeed, a later one fails, at
    the step and for the agent where the Python module fails."""
    module, cas, spec = build(text_of(step=0.1, potential="{type: none}", force="{type: none}",
                                      attitude="attitude: {force: {type: expression, expr: 'a*t*Omega', "
                                               "parameters: {a: 5.0}}}"), tmp_path)
    q0, v0, R0, W0 = initial(spec)
    with pytest.raises(StepFailure) as py_info:
        module.trajectory(q0, v0, 200, R0, W0)
    with pytest.raises(StepFailure, match="Cayley Newton") as info:
        cas.trajectory(q0, v0, 200, R0, W0)
    k = py_info.value.step
    assert info.value.step == k and k > 5  # the state that could not be computed
    assert f"at step {k - 1}" in str(info.value)
    agent = str(py_info.value).split("of agent ")[1].split()[0]
    assert f"of agent {agent} did not converge" in str(info.value)
    # the steps before are the module's
    a, b = cas.trajectory(q0, v0, k - 1, R0, W0), module.trajectory(q0, v0, k - 1, R0, W0)
    assert relative(a.Pi, b.Pi) <= 1e-11


def test_a_two_d_step_without_solution_raises_step_failure(tmp_path: Path) -> None:
    module, cas, spec = build(text_of(2, step=0.5, omega="[0.5, 5.0, 0.1]"), tmp_path)
    q0, v0, R0, W0 = initial(spec)
    with pytest.raises(StepFailure):
        module.trajectory(q0, v0, 5, R0, W0)
    with pytest.raises(StepFailure, match="attitude step of agent 1 has no solution") as info:
        cas.trajectory(q0, v0, 5, R0, W0)
    assert info.value.step == 1


def test_a_failing_position_solve_raises_step_failure(tmp_path: Path) -> None:
    """One Newton iteration allowed: bodies at rest solve the Cayley equation at once, the chord velocity
    of a force cubic in the velocity does not."""
    module, cas, spec = build(text_of(
        potential="{type: none}", attitude="", omega="[[0, 0, 0], [0, 0, 0], [0, 0, 0]]", step=0.5,
        force="{type: expression, expr: '-w*(v_i - v_j)*(1 + dot(v_i - v_j, v_i - v_j))', parameters: {w: 4.0}}",
        newton=", newton: {max_iterations: 1}"), tmp_path)
    q0, v0, R0, W0 = initial(spec)
    with pytest.raises(StepFailure, match="position step"):
        module.trajectory(q0, v0, 3, R0, W0)
    with pytest.raises(StepFailure, match="position step's Newton solve did not converge") as info:
        cas.trajectory(q0, v0, 3, R0, W0)
    assert info.value.step == 1 and info.value.iterations == 1


def test_start_reads_quaternions_and_matrices_and_refuses_others(tmp_path: Path) -> None:
    module, cas, spec = build(text_of(), tmp_path)
    q0, v0, R0, W0 = initial(spec)
    a, b = cas.start(q0, v0, R0, W0), module.start(q0, v0, R0, W0)
    assert relative(a.R, b.R) == 0.0 and a.R.shape == (3, 3, 3)
    again = cas.start(q0, v0, a.R, W0)
    assert relative(again.R, a.R) == 0.0
    plain = cas.start(q0, v0)
    assert np.array_equal(plain.R, np.tile(np.eye(3), (3, 1, 1))) and not plain.Pi.any()
    with pytest.raises(ValueError, match="rotation matrices"):
        cas.start(q0, v0, attitudes=2 * np.tile(np.eye(3), (3, 1, 1)))
    with pytest.raises(ValueError, match="unit norm"):
        cas.start(q0, v0, attitudes=2 * np.array(QUATS))
    with pytest.raises(ValueError, match="steps must be in 0"):
        cas.trajectory(q0, v0, -1, R0, W0)
    with pytest.raises(ValueError, match="q0 has shape"):
        cas.start(np.zeros((2, 3)), v0)
