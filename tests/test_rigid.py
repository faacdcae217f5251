"""Rigid agents (docs/math.md section 14): the spec, the kernels and the generated Python LGVI.

The generated module is checked against the hand-written reference LGVI (vigen/reference_rigid.py)
to round-off, and against the continuous equations (DOP853) for the order; orthogonality, the
conservation of linear and spatial angular momentum of free bodies and the intermediate-axis flip
are measured on the generated code itself.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vigen.backends.python.rigid_files import generate_python
from vigen.errors import SpecError, SpecErrors, StepFailure
from vigen.reference_rigid import exact, quat_to_matrix
from vigen.rigid_kernels import derive_rigid
from vigen.rigid_verify import compare, formation_of, initial_data, reference_of
from vigen.runtime import load_python_module
from vigen.spec import normalized_yaml, parse_spec_text

QUATS = [[1.0, 0.0, 0.0, 0.0], [0.923380516877, 0.102597835209, 0.307793505626, 0.205195670417],
         [0.763762615826, -0.327326835354, 0.109108945118, 0.54554472559]]

BASE3 = """\
name: {name}
dimension: 3
agents: [{{mass: 1.0, inertia: [1.0, 2.0, 2.5]}}, {{mass: 1.3, inertia: [1.5, 1.5, 2.0]}},
         {{mass: 0.8, inertia: [0.7, 1.1, 1.6]}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {potential}
force: {force}
{attitude}
discretization: {{step: {step}, lagrangian: trapezoidal, force: trapezoidal}}
initial:
  positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]
  velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]
  attitudes: {quats}
  angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]
"""

BASE2 = """\
name: {name}
dimension: 2
agents: [{{mass: 1.0, inertia: 1.0}}, {{mass: 1.3, inertia: 2.0}}, {{mass: 0.8, inertia: [0.7]}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {potential}
force: {force}
{attitude}
discretization: {{step: {step}, lagrangian: trapezoidal, force: trapezoidal}}
initial:
  positions: [[0, 0], [2, 0.1], [1, 1.7]]
  velocities: [[0.1, 0], [0, 0.2], [0, -0.1]]
  attitudes: [0.3, -0.5, 1.2]
  angular_velocities: [0.5, -0.2, 0.1]
"""


def spec_text(dim: int = 3, *, name: str = "rig", potential: str = "{type: distance, distance: 2.0}",
              force: str = "{type: consensus, gain: 0.5}",
              attitude: str = "attitude: {potential: {type: alignment, gain: 0.8}, force: {type: damping, gain: 0.3}}",
              step: float = 0.01) -> str:
    base = BASE3 if dim == 3 else BASE2
    return base.format(name=name, potential=potential, force=force, attitude=attitude, step=step,
                       quats=QUATS)


def module_of(text: str, tmp_path: Path, **kw: Any) -> tuple[Any, Any]:
    """The generated Python module of the spec ``text`` and the spec."""
    spec = parse_spec_text(text, str(tmp_path / "spec.yaml"))
    k = derive_rigid(spec)
    assert spec.rigid is not None
    d = spec.discretization
    src = generate_python(k, name=spec.name, preamble="test", step=d.step, masses=spec.masses,
                          inertias=spec.rigid.inertias, edges=spec.edges, newton_tolerance=d.newton.tolerance,
                          newton_max_iterations=d.newton.max_iterations, reason="test")
    path = tmp_path / f"{spec.name}.py"
    path.write_text(src)
    return load_python_module(path), spec


# ---------------------------------------------------------------------------- the spec


def test_spec_reads_rigid_agents_and_round_trips() -> None:
    spec = parse_spec_text(spec_text(), "s.yaml")
    assert spec.rigid is not None
    assert spec.rigid.inertias[0] == (1.0, 2.0, 2.5)
    assert spec.rigid.attitude.alignment_gains == (0.8, 0.8, 0.8)
    assert spec.rigid.attitude.damping == (0.3, 0.3, 0.3)
    assert spec.initial is not None and spec.initial.attitudes is not None
    again = parse_spec_text(normalized_yaml(spec), "s.yaml")
    assert again == spec
    two = parse_spec_text(spec_text(2), "s.yaml")
    assert two.rigid is not None and two.rigid.inertias == ((1.0,), (2.0,), (0.7,))
    assert parse_spec_text(normalized_yaml(two), "s.yaml") == two


def test_point_mass_specs_are_unchanged() -> None:
    text = spec_text().replace("inertia: [1.0, 2.0, 2.5]", "").replace(", inertia: [1.5, 1.5, 2.0]", "")
    assert "inertia" in text  # one agent keeps its inertia: mixed agents are refused
    with pytest.raises((SpecError, SpecErrors), match="has no inertia"):
        parse_spec_text(text, "s.yaml")


def _error(text: str) -> str:
    with pytest.raises((SpecError, SpecErrors)) as info:
        parse_spec_text(text, "s.yaml")
    return str(info.value)


@pytest.mark.parametrize("old, new, words", [
    ("inertia: [1.0, 2.0, 2.5]", "inertia: [1.0, 2.0, 3.5]", "triangle inequality"),
    ("inertia: [1.0, 2.0, 2.5]", "inertia: [1.0, 2.0]", "expected 3"),
    ("inertia: [1.0, 2.0, 2.5]", "inertia: [1.0, -2.0, 2.5]", "s.yaml:3"),
    ("[1.0, 0.0, 0.0, 0.0]", "[1.0, 0.1, 0.0, 0.0]", "unit quaternion"),
    ("[1.0, 0.0, 0.0, 0.0]", "[1.0, 0.0, 0.0]", "expected a unit quaternion"),
    ("lagrangian: trapezoidal", "lagrangian: midpoint", "expected trapezoidal"),
    ("force: trapezoidal}", "force: left}", "expected trapezoidal"),
    ("force: trapezoidal}", "force: trapezoidal, composition: yoshida4}", "composition"),
    ("force: trapezoidal}", "force: trapezoidal, start: euler}", "start: legendre"),
    ("type: alignment, gain: 0.8", "type: alignment, gain: -0.8", "gain"),
    ("type: damping, gain: 0.3", "type: damping, gain: [0.3, 0.3]", "one per agent"),
    ("type: damping, gain: 0.3", "type: spin, gain: 0.3", "attitude force type"),
    ("type: damping, gain: 0.3", "type: expression, expr: '-c*Omega', parameters: {Omega: 1.0}",
     "variable or function"),
    ("type: alignment, gain: 0.8", "type: expression, expr: 'k*tr(R_i)', parameters: {k: {ij: 1, ji: 2}}",
     "per edge end"),
])
def test_bad_rigid_specs_are_refused_with_their_line(old: str, new: str, words: str) -> None:
    text = spec_text()
    assert old in text
    msg = _error(text.replace(old, new, 1))
    assert words in msg
    assert "s.yaml:" in msg


def test_rigid_keys_without_rigid_agents_are_refused() -> None:
    text = spec_text()
    for J in ("[1.0, 2.0, 2.5]", "[1.5, 1.5, 2.0]", "[0.7, 1.1, 1.6]"):
        text = text.replace(f", inertia: {J}", "")
    assert "without rigid agents" in _error(text)


def test_rigid_agents_refuse_runtime_control_and_dimension_one() -> None:
    assert "run-time parameters" in _error(spec_text() + "runtime: [w]\n")
    assert "control inputs" in _error(spec_text() + "control: {type: force}\n")
    two = spec_text(2).replace("inertia: 1.0", "inertia: [1.0, 2.0]")
    assert "one number in 2-D" in _error(two)


# ---------------------------------------------------------------------------- the kernels


def test_kernels_are_per_agent_and_per_edge() -> None:
    spec = parse_spec_text(spec_text(), "s.yaml")
    k = derive_rigid(spec)
    assert k.velocity_forces and k.implicit_torque and not k.time_dependent
    assert [len(o) for _, o in k.att_edge.outputs] == [3, 3, 3, 3]
    # alignment: the moment on i is vee(A - A^T), A = G^T R_i with G = -ka R_j
    Ri, Rj = quat_to_matrix(QUATS[1]), quat_to_matrix(QUATS[2])
    env = {s: v for s, v in zip(k.att_edge.inputs[0][1], Ri.ravel())}
    env.update({s: v for s, v in zip(k.att_edge.inputs[1][1], Rj.ravel())})
    env[k.att_edge.params[0]] = 0.8
    Mi = np.array([float(e.subs(env)) for e in k.att_edge.output("Mi")])
    A = (-0.8 * Rj).T @ Ri
    want = np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])
    assert np.allclose(Mi, want, atol=1e-14)
    # free bodies with no consensus: the position step is closed form, the torque explicit
    free = parse_spec_text(spec_text(force="{type: none}", attitude=""), "s.yaml")
    kf = derive_rigid(free)
    assert not kf.velocity_forces and not kf.implicit_torque and kf.att_edge.zero and kf.torque.zero


# ------------------------------------------------------------------ against the reference


CASES = {
    "3d": dict(dim=3),
    "3d_free": dict(dim=3, potential="{type: none}", force="{type: none}", attitude=""),
    "3d_no_consensus": dict(dim=3, force="{type: none}"),
    "3d_torque_expr": dict(dim=3, attitude="attitude: {potential: {type: alignment, gain: 0.5}, force: "
                                           "{type: expression, expr: '-c*Omega', parameters: {c: 0.2}}}"),
    "3d_expression_positions": dict(
        dim=3, potential="{type: expression, expr: 'k*(dot(r, r) - 4)**2/4', parameters: {k: 0.7}}",
        force="{type: expression, expr: '-w*(v_i - v_j)*(1 + dot(v_i - v_j, v_i - v_j))', parameters: {w: 0.4}}"),
    "3d_bearing": dict(dim=3, attitude="attitude: {potential: {type: expression, expr: "
                                       "'k*(norm(r) + mtv(R_i, r)[0]) + a*(3 - frob(R_i, R_j))', "
                                       "parameters: {k: 0.3, a: [0.2, 0.4, 0.6]}}}"),
    "3d_matrix_torque": dict(dim=3, force="{type: none}",
                             attitude="attitude: {force: {type: expression, expr: "
                                      "'-c*Omega*(1 + dot(Omega, Omega)) + b*mtv(R, R[2])*sin(t)', "
                                      "parameters: {c: 0.2, b: [0.1, 0.2, 0.3]}}}"),
    "2d": dict(dim=2),
    "2d_expression": dict(dim=2, attitude="attitude: {potential: {type: expression, expr: "
                                          "'k*(2 - tr(R_i)*tr(R_j)/2) + k*norm(r)*(1 + R_i[1][0])', "
                                          "parameters: {k: 0.5}}, force: {type: expression, "
                                          "expr: '-c*omega + 0.1*cos(t)*R[0][1]', parameters: {c: 0.3}}}"),
    "2d_free": dict(dim=2, potential="{type: none}", force="{type: none}", attitude=""),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_generated_python_matches_the_reference(case: str, tmp_path: Path) -> None:
    module, spec = module_of(spec_text(**CASES[case]), tmp_path)  # type: ignore[arg-type]
    long = [n for n, line in enumerate(Path(module.__file__).read_text().splitlines(), 1) if len(line) > 100]
    assert not long, f"generated lines over 100 characters: {long}"
    rep = compare(module, spec, steps=150)
    assert rep.worst <= 1e-12, rep.line()
    assert rep.orthogonality <= 1e-13
    if rep.momentum_drift is not None:
        assert rep.momentum_drift <= 1e-12, rep.line()


def test_simulate_returns_positions_and_attitudes(tmp_path: Path) -> None:
    module, spec = module_of(spec_text(), tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    pos, att = module.simulate(q0, v0, 5, attitudes=np.array(QUATS), angular_velocities=W0)
    assert pos.shape == (6, 3, 3) and att.shape == (6, 3, 3, 3)
    assert np.allclose(att[0], R0, atol=1e-12)
    st = module.start(q0, v0, R0, W0)
    one = module.step(st)
    assert np.allclose(one.q, pos[1], atol=1e-15) and np.allclose(one.R, att[1], atol=1e-15)
    module2, spec2 = module_of(spec_text(2, name="flat"), tmp_path)
    q0, v0, th0, w0 = initial_data(spec2)
    pos2, ang2 = module2.simulate(q0, v0, 4, th0, w0)
    assert pos2.shape == (5, 3, 2) and ang2.shape == (5, 3)
    with pytest.raises(ValueError, match="rotation matrices"):
        module.start(q0=np.zeros((3, 3)), v0=np.zeros((3, 3)), attitudes=2 * np.tile(np.eye(3), (3, 1, 1)))
    with pytest.raises(ValueError, match="unit norm"):
        module.start(np.zeros((3, 3)), np.zeros((3, 3)), attitudes=2 * np.array(QUATS))


def test_three_d_about_z_is_the_two_d_formation(tmp_path: Path) -> None:
    """Rotations about z only: the 3-D LGVI (J_3 about z) is the 2-D one (docs/math.md 14)."""
    three = spec_text(force="{type: none}", potential="{type: distance, distance: 2.0}").replace(
        "attitudes: " + str(QUATS), "attitudes: [[1, 0, 0, 0], [0.9, 0, 0, 0.435889894354], [0.6, 0, 0, 0.8]]"
    ).replace("angular_velocities: [[0.5, 0.1, -0.2], [0, 0.3, 0.1], [0.2, 0.2, 0.2]]",
              "angular_velocities: [[0, 0, 0.5], [0, 0, -0.2], [0, 0, 0.1]]")
    three = three.replace("positions: [[0, 0, 0], [2, 0, 0.1], [1, 1.7, -0.1]]",
                          "positions: [[0, 0, 0], [2, 0.1, 0], [1, 1.7, 0]]")
    three = three.replace("velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.1]]",
                          "velocities: [[0.1, 0, 0], [0, 0.2, 0], [0, -0.1, 0]]")
    m3, s3 = module_of(three, tmp_path)
    J3 = [J[2] for J in s3.rigid.inertias]
    two = spec_text(2, name="flat", force="{type: none}").replace(
        "inertia: 1.0}", f"inertia: {J3[0]}}}").replace("inertia: 2.0}", f"inertia: {J3[1]}}}").replace(
        "inertia: [0.7]}", f"inertia: {J3[2]}}}")
    angles = [0.0, float(2 * np.arctan2(0.435889894354, 0.9)), float(2 * np.arctan2(0.8, 0.6))]
    two = two.replace("attitudes: [0.3, -0.5, 1.2]", f"attitudes: {angles}").replace(
        "angular_velocities: [0.5, -0.2, 0.1]", "angular_velocities: [0.5, -0.2, 0.1]")
    m2, s2 = module_of(two, tmp_path)
    q3, v3, R3, W3 = initial_data(s3)
    q2, v2, th, w2 = initial_data(s2)
    tr3 = m3.trajectory(q3, v3, 300, R3, W3)
    tr2 = m2.trajectory(q2, v2, 300, th, w2)
    assert np.abs(tr3.q[..., :2] - tr2.q).max() <= 1e-12
    ang3 = np.arctan2(tr3.R[..., 1, 0], tr3.R[..., 0, 0])
    assert np.abs(np.angle(np.exp(1j * (ang3 - tr2.R)))).max() <= 1e-12


# --------------------------------------------------------------------- the mechanics


def test_order_two_against_dop853_with_damping(tmp_path: Path) -> None:
    errs = []
    T = 1.0
    for h in (0.04, 0.02, 0.01):
        (tmp_path / str(h)).mkdir()
        module, spec = module_of(spec_text(step=h), tmp_path / str(h))
        q0, v0, R0, W0 = initial_data(spec)
        N = int(round(T / h))
        pos, att = module.simulate(q0, v0, N, R0, W0)
        qe, Re = exact(formation_of(spec), q0, v0, R0, W0, h, N)
        errs.append(max(np.abs(pos[-1] - qe[-1]).max(), np.abs(att[-1] - Re[-1]).max()))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 2.0) < 0.05), (errs, orders)


def test_free_bodies_keep_momenta_and_stay_on_the_rotation_group(tmp_path: Path) -> None:
    module, spec = module_of(spec_text(potential="{type: none}", force="{type: none}", attitude="", step=0.05),
                             tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    tr = module.trajectory(q0, v0, 4000, R0, W0)
    L = module.angular_momentum(tr)
    P = module.momentum(tr)
    assert np.abs(L - L[0]).max() <= 1e-13 * max(1.0, np.abs(L[0]).max())
    assert np.abs(P - P[0]).max() <= 1e-14
    assert module.orthogonality_error(tr.R) <= 1e-12
    E = module.energy(tr)
    assert np.abs(E - E[0]).max() <= 1e-3 * abs(E[0])  # bounded, not drifting


def test_coupled_formation_keeps_momenta_without_damping(tmp_path: Path) -> None:
    """Distance and alignment potentials keep the linear and the spatial angular momentum (consensus
    keeps only the linear one: its pair forces are parallel to v_i - v_j, not to q_i - q_j)."""
    module, spec = module_of(spec_text(force="{type: none}",
                                       attitude="attitude: {potential: {type: alignment, gain: 0.8}}"), tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    tr = module.trajectory(q0, v0, 2000, R0, W0)
    L = module.angular_momentum(tr)
    assert np.abs(L - L[0]).max() <= 1e-12 * max(1.0, np.abs(L[0]).max())
    assert np.abs(module.momentum(tr) - module.momentum(tr)[0]).max() <= 1e-13


def test_intermediate_axis_flip(tmp_path: Path) -> None:
    """Dzhanibekov: a spin about the intermediate axis flips; the LGVI's first flip time matches DOP853's."""
    one = textwrap.dedent("""\
        name: tee
        dimension: 3
        agents: [{mass: 1.0, inertia: [1.0, 2.0, 3.0]}]
        graph: {edges: []}
        potential: {type: none}
        force: {type: none}
        discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
        initial:
          positions: [[0, 0, 0]]
          velocities: [[0, 0, 0]]
          angular_velocities: [[0.01, 2.0, 0.01]]
        """)
    module, spec = module_of(one, tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    N = 4000
    tr = module.trajectory(q0, v0, N, R0, W0)
    W = tr.Pi[:, 0, 1] / 2.0
    k = int(np.flatnonzero(W < 0)[0])
    _, Re = exact(formation_of(spec), q0, v0, R0, W0, 0.005, N)
    ref = reference_of(spec).trajectory(q0, v0, R0, W0, N)
    assert np.abs(ref.R - tr.R).max() <= 1e-10
    # the exact body angular velocity's sign change, from the exact attitudes' derivative
    assert abs(k * 0.005 - _first_flip(spec, q0, v0, R0, W0)) <= 0.02


def _first_flip(spec: Any, q0: Any, v0: Any, R0: Any, W0: Any) -> float:
    from vigen.reference_rigid import exact_solution

    sol = exact_solution(formation_of(spec), q0, v0, R0, W0, 20.0)
    ts = np.linspace(0, 20, 20001)
    W = sol(ts)[3][:, 0, 1]
    return float(ts[np.flatnonzero(W < 0)[0]])


def test_a_step_too_large_fails_with_a_status(tmp_path: Path) -> None:
    module, spec = module_of(spec_text(step=40.0), tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    with pytest.raises(StepFailure):
        module.simulate(q0, v0, 50, R0, W0 * 100)


@pytest.mark.parametrize("dim", [2, 3])
def test_frobenius_expression_is_the_builtin_alignment(dim: int, tmp_path: Path) -> None:
    """``k*(n - frob(R_i, R_j))`` written as an expression gives the built-in alignment's numbers."""
    n = dim
    builtin = spec_text(dim, name="a")
    written = spec_text(dim, name="b", attitude="attitude: {potential: {type: expression, expr: "
                        f"'k*({n} - frob(R_i, R_j))', parameters: {{k: 0.8}}}}, force: {{type: damping, gain: 0.3}}}}")
    ma, sa = module_of(builtin, tmp_path)
    mb, sb = module_of(written, tmp_path)
    data = initial_data(sa)
    ta, tb = ma.trajectory(*data[:2], 100, *data[2:]), mb.trajectory(*data[:2], 100, *data[2:])
    assert np.abs(ta.R - tb.R).max() <= 1e-13 and np.abs(ta.q - tb.q).max() <= 1e-13


def test_a_matrix_in_arithmetic_is_a_spec_error_with_its_line(tmp_path: Path) -> None:
    text = spec_text(attitude="attitude: {potential: {type: expression, expr: 'k*R_i', parameters: {k: 1.0}}}")
    spec = parse_spec_text(text, "s.yaml")
    with pytest.raises(SpecError, match="s.yaml:8: attitude.potential.expr: .*3 x 3 matrix"):
        derive_rigid(spec)


@pytest.mark.slow
def test_large_formations_solve_the_position_step_matrix_free(tmp_path: Path) -> None:
    """Above DENSE_MAX unknowns the Newton matrix is applied by blocks (BiCGSTAB): same numbers."""
    s = 205
    agents = ", ".join("{mass: 1.0, inertia: [1, 2, 2.5]}" for _ in range(s))
    edges = [[i, (i + 1) % s] for i in range(s)] + [[i, (i + 7) % s] for i in range(0, s, 5)]
    text = textwrap.dedent(f"""\
        name: ring
        dimension: 3
        agents: [{agents}]
        graph: {{edges: {edges}}}
        potential: {{type: distance, distance: 1.0}}
        force: {{type: expression, expr: '-w*(v_i - v_j)*(1 + dot(v_i - v_j, v_i - v_j))', parameters: {{w: 3.0}}}}
        attitude: {{potential: {{type: alignment, gain: 0.5}}, force: {{type: damping, gain: 0.1}}}}
        discretization: {{step: 0.02, lagrangian: trapezoidal, force: trapezoidal}}
        """)
    module, spec = module_of(text, tmp_path)
    assert s * 3 > module.DENSE_MAX
    rng = np.random.default_rng(3)
    ang = np.linspace(0, 2 * np.pi, s, endpoint=False)
    q0 = np.stack([s / (2 * np.pi) * np.cos(ang), s / (2 * np.pi) * np.sin(ang), np.zeros(s)], 1)
    q0 += rng.normal(0, 0.1, (s, 3))
    quats = rng.normal(size=(s, 4))
    data = (q0, rng.normal(0, 0.5, (s, 3)), quat_to_matrix(quats / np.linalg.norm(quats, axis=1, keepdims=True)),
            rng.normal(0, 0.3, (s, 3)))
    free = module.trajectory(data[0], data[1], 3, data[2], data[3])
    module.DENSE_MAX = 10**9
    dense = module.trajectory(data[0], data[1], 3, data[2], data[3])
    assert np.abs(free.q - dense.q).max() <= 1e-13 and np.abs(free.p - dense.p).max() <= 1e-12
    rep = compare(module, spec, steps=2, data=data)
    assert rep.worst <= 1e-11, rep.line()


def test_a_blow_up_expression_is_refused_before_it_is_differentiated() -> None:
    e = "*".join(f"(frob(R_i, R_j) + {k})" for k in range(40))
    spec = parse_spec_text(spec_text(attitude=f"attitude: {{potential: {{type: expression, expr: '{e}'}}}}"),
                           "s.yaml")
    with pytest.raises(SpecError, match="s.yaml:8: attitude.potential.expr: the derivatives .* VIGEN_MAX_JACOBIAN_OPS"):
        derive_rigid(spec)


def test_inputs_are_checked_on_every_call(tmp_path: Path) -> None:
    """Outside review: step() refuses attitudes that are not rotations, arrays of another shape are
    refused (not reshaped), step counts are integers."""
    module, spec = module_of(spec_text(), tmp_path)
    q0, v0, R0, W0 = initial_data(spec)
    st = module.start(q0, v0, R0, W0)
    with pytest.raises(ValueError, match="rotation matrices"):
        module.step(st._replace(R=2 * st.R))
    with pytest.raises(ValueError, match="rotation matrices"):
        module.step(st._replace(R=-st.R))
    with pytest.raises(ValueError, match="q0 has shape"):
        module.start(q0.reshape(9), v0, R0, W0)
    with pytest.raises(ValueError, match="has shape"):
        module.start(q0, v0, R0.reshape(3, 9), W0)
    with pytest.raises(TypeError, match="integer"):
        module.trajectory(q0, v0, 1.9, R0, W0)
    with pytest.raises(TypeError, match="integer"):
        module.trajectory(q0, v0, True, R0, W0)
    with pytest.raises(ValueError, match="steps must be in"):
        module.trajectory(q0, v0, 2**64, R0, W0)
    with pytest.raises(ValueError, match="not finite"):
        module.step(st._replace(t=float("nan")))


def test_a_quaternion_typed_to_seven_digits_builds(tmp_path: Path) -> None:
    """Outside review: a norm off 1 by 2.4e-8 is within the spec's 1e-6; the self check normalizes it."""
    from vigen.build import build

    text = spec_text().replace("[1.0, 0.0, 0.0, 0.0]", "[0.7071068, 0.7071068, 0, 0]")
    (tmp_path / "spec.yaml").write_text(text)
    art = build(tmp_path / "spec.yaml", tmp_path / "out")
    assert art.name == "rig"
    assert "energy 'paper' with rigid agents" in _error(spec_text().replace(
        "force: trapezoidal}", "force: trapezoidal, energy: paper}"))


def test_a_bad_inertia_is_one_error_not_two() -> None:
    """Outside review: an inertia the schema refuses is not also reported as 'no rigid agents'."""
    msg = _error(spec_text().replace("inertia: [1.0, 2.0, 2.5]", "inertia: [1.0, -2.0, 2.5]", 1))
    assert "without rigid agents" not in msg
