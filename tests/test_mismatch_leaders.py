"""Directed edge values and distance mismatch, prescribed agents (leaders), time in forces
(docs/math.md sections 10 and 11): the spec, the exact split, the Python stepper against the
hand-written reference, the leaders' motion, the time keyword of the protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import vigen
from tests.helpers import SPECS, run_vigen
from vigen import reference as ref
from vigen.build import generate
from vigen.errors import SpecError, SpecErrors, UserError
from vigen.model import build_model
from vigen.reference_expr import path_functions
from vigen.runtime import Stepper
from vigen.spec import load_spec, normalized_yaml, parse_spec_text
from vigen.verify import formation_of, initial_data, reference_integrator

TRIANGLE = """\
name: mm
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 10, mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}}
force: {type: consensus, gain: 1}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
"""

EXPRESSION = """\
name: mme
dimension: 2
agents: 4
graph: {edges: [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]}
potential: {type: expression, expr: "k*(norm(r) - a)**2/2", parameters: {k: 1.0,
  a: {ij: [3, 3, 3, 3, 4.2], ji: [3.1, 3, 2.9, 3, 4.3]}}}
force: {type: expression, expr: "-c*(v_i - v_j)", parameters: {c: {ij: 0.5, ji: 0.7}}}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
"""


def _folder(spec_text: str | Path, tmp: Path) -> Path:
    """The generated folder of a spec (text or file), without the C self check of a build."""
    spec = load_spec(spec_text) if isinstance(spec_text, Path) else parse_spec_text(spec_text, str(tmp / "s.yaml"))
    art = generate(spec)
    folder = tmp / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in art.files.items():
        (folder / name).write_bytes(data)
    return folder


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Stepper, object]]:
    tmp = tmp_path_factory.mktemp("mm")
    out: dict[str, tuple[Stepper, object]] = {}
    for key, text in (("triangle", TRIANGLE), ("expression", EXPRESSION)):
        folder = _folder(text, tmp)
        out[key] = (vigen.load(folder), parse_spec_text(text, str(tmp / "s.yaml")))
    for name in ("lead_velocity", "lead_path", "time_force_implicit", "mismatch_local"):
        folder = _folder(SPECS / f"{name}.yaml", tmp)
        out[name] = (vigen.load(folder), load_spec(SPECS / f"{name}.yaml"))
    return out


# ----------------------------------------------------------------------- the spec


def test_directed_values_round_trip_through_the_normalized_spec() -> None:
    spec = parse_spec_text(TRIANGLE.replace("gain: 1}", "gain: {ij: 1, ji: [1, 2, 1]}}"), "a.yaml")
    assert spec.potential.mismatch == ((0.1, 0.0, 0.0), (0.0, 0.0, -0.05))
    assert spec.force.gains_ji == (1.0, 2.0, 1.0)
    text = normalized_yaml(spec)
    assert "mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}" in text
    assert parse_spec_text(text, "a.yaml") == spec
    # ends that agree are one value per edge
    same = parse_spec_text(TRIANGLE.replace("gain: 1}", "gain: {ij: 2, ji: 2}}"), "a.yaml")
    assert same.force.gains_ji is None and not same.force.directed


@pytest.mark.parametrize(("edit", "where", "words"), [
    ("mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}", "mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -10.0]}",
     "potential.mismatch.ji: the target distance d + mu of edge 2 (edge [0, 2]) at end ji is 0.0; expected d + mu > 0"),
    ("mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}", "mismatch: {ij: [0.1, 0.0], ji: [0.0, 0.0, -0.05]}",
     "potential.mismatch.ij: got a list of 2; expected one number or a list of 3 (one per edge)"),
    ("discretization: {step: 0.005,", "runtime: [d]\ndiscretization: {step: 0.005,", None),
])
def test_bad_directed_values_are_refused_with_the_field(edit: str, where: str, words: str | None) -> None:
    text = TRIANGLE.replace(edit, where)
    if words is None:  # a directed distance cannot be a run-time parameter
        text = text.replace("distance: 10,", "distance: {ij: 10, ji: 10.5},")
        words = "runtime[0]: 'd' is given per edge end"
    with pytest.raises((SpecError, SpecErrors)) as info:
        parse_spec_text(text, "a.yaml")
    assert words in str(info.value)


LEADER = """\
name: ld
dimension: 2
agents: [{mass: 1.0, prescribed: {path: ["cos(t)", "sin(t)"]}}, {mass: 1.0}, {mass: 1.0}]
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 1}
force: {type: consensus, gain: 1}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
"""


@pytest.mark.parametrize(("old", "new", "words"), [
    ('path: ["cos(t)", "sin(t)"]', 'path: ["cos(t)"]', "agents[0].prescribed.path: got 1 entries; expected 2"),
    ('path: ["cos(t)", "sin(t)"]', 'path: ["cos(t)", "sin(t)"], velocity: [1, 0]',
     "agents[0].prescribed: both of velocity and path given"),
    ("trapezoidal}", "trapezoidal, start: euler}", "discretization.start: start 'euler' with prescribed agents"),
    ("gain: 1}", "gain: 1}\ncontrol: {type: force}",
     "control: control inputs with prescribed agents are not supported"),
    ('path: ["cos(t)", "sin(t)"]', 'path: ["cos(q)", "sin(t)"]', "agents[0].prescribed.path[0]"),
    ("{mass: 1.0}, {mass: 1.0}]", "{mass: 1.0, prescribed: {velocity: [0, 0]}}, {mass: 1.0, prescribed: "
                                  "{velocity: [0, 0]}}]", "every agent has a prescribed motion"),
])
def test_bad_prescriptions_are_refused_with_the_field(old: str, new: str, words: str) -> None:
    text = LEADER.replace(old, new)
    assert text != LEADER
    with pytest.raises(UserError) as info:
        build_model(parse_spec_text(text, "a.yaml"))
    assert words in str(info.value)


def test_a_path_must_start_at_the_initial_position() -> None:
    text = LEADER + "initial:\n  positions: [[1.0, 0.5], [0, 1], [1, 1]]\n  velocities: [[0, 1], [0, 0], [0, 0]]\n"
    with pytest.raises(SpecError) as info:
        build_model(parse_spec_text(text, "a.yaml"))
    assert "agents[0].prescribed.path[1]: the path starts at 0.0 (t = 0) but initial.positions[0][1] is 0.5" \
        in str(info.value)


def test_a_force_parameter_may_not_be_called_t() -> None:
    text = LEADER.replace("force: {type: consensus, gain: 1}",
                          'force: {type: expression, expr: "-t*(v_i - v_j)", parameters: {t: 1.0}}')
    with pytest.raises(SpecError, match=r"a.yaml:6: force.parameters.t: parameter name 't' is the time in force"):
        parse_spec_text(text, "a.yaml")
    # a potential may have a parameter t (the potential does not depend on time)
    text = LEADER.replace("potential: {type: distance, distance: 1}",
                          'potential: {type: expression, expr: "t*dot(r, r)", parameters: {t: 1.0}}')
    assert build_model(parse_spec_text(text, "a.yaml")).edge.params


# ----------------------------------------------------------------------- the split


def test_builtin_remainder_is_the_difference_of_the_squared_targets() -> None:
    """r_i = r_j = (a_ij^2 - a_ji^2)/2 (q_i - q_j), factored: no cancelling terms left."""
    model = build_model(parse_spec_text(TRIANGLE.replace("{type: consensus, gain: 1}", "{type: none}"), "a.yaml"))
    ed = model.edge
    d, mu = ed.params[0], ed.params[1]
    mu_j = ed.params[2]
    want = ((d + mu) ** 2 - (d + mu_j) ** 2) / 2
    for a in range(2):
        r = ed.qi[a] - ed.qj[a]
        assert sp.expand(ed.force_i[a] - want * r) == 0
        assert sp.expand(ed.force_j()[a] - want * r) == 0
        assert ed.force_i[a].is_Mul  # factored


def test_split_forces_are_the_per_end_forces() -> None:
    """Conservative gradient plus remainder is, on each end, the end's own force (numbers)."""
    spec = parse_spec_text(TRIANGLE, "a.yaml")
    f = formation_of(spec)
    rng = np.random.default_rng(3)
    q, v = rng.normal(size=(3, 2)) * 5, rng.normal(size=(3, 2))
    split = -f.grad_potential(q) + f.force(q, v)
    by_hand = np.zeros((3, 2))
    for e, (i, j) in enumerate(spec.edges):
        r = q[i] - q[j]
        a_i = 10 + spec.potential.mismatch[0][e]  # type: ignore[index]
        a_j = 10 + spec.potential.mismatch[1][e]  # type: ignore[index]
        by_hand[i] += -(r @ r - a_i**2) * r - (v[i] - v[j])
        by_hand[j] += (r @ r - a_j**2) * r - (v[j] - v[i])
    assert np.allclose(split, by_hand, rtol=1e-13, atol=1e-12)
    assert np.allclose(f.acceleration(q, v), by_hand, rtol=1e-13, atol=1e-12)


def test_expression_reference_splits_by_numbers() -> None:
    spec = parse_spec_text(EXPRESSION, "a.yaml")
    integ = reference_integrator(spec)
    rng = np.random.default_rng(4)
    q, v = rng.normal(size=(4, 2)) * 3, rng.normal(size=(4, 2))
    got = -integ.grad_V(q) + integ.force(q, v)
    want = np.zeros((4, 2))
    a_ij, a_ji = (3, 3, 3, 3, 4.2), (3.1, 3, 2.9, 3, 4.3)
    for e, (i, j) in enumerate(spec.edges):
        r = q[i] - q[j]
        n = np.linalg.norm(r)
        want[i] += -(n - a_ij[e]) * r / n - 0.5 * (v[i] - v[j])
        want[j] += (n - a_ji[e]) * r / n - 0.7 * (v[j] - v[i])
    assert np.allclose(got, want, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------- the steppers


@pytest.mark.parametrize("key", ["triangle", "expression", "lead_velocity", "lead_path", "time_force_implicit",
                                 "mismatch_local"])
def test_python_stepper_matches_the_reference(built: dict[str, tuple[Stepper, object]], key: str) -> None:
    stepper, spec = built[key]
    integ = reference_integrator(spec)  # type: ignore[arg-type]
    q0, v0 = initial_data(spec)  # type: ignore[arg-type]
    t0 = 0.25 if stepper.TIME_DEPENDENT else 0.0
    if t0 and spec.leaders:  # type: ignore[attr-defined]
        for x in spec.leaders:  # type: ignore[attr-defined]
            if x.path is not None:
                q0[x.agent] = path_functions(spec)[x.agent](t0)  # type: ignore[arg-type]
    want = integ.run(q0, v0, 150, t0=t0)
    got = stepper.simulate(q0, v0, 150, t0=t0)
    tol = 1e-9 if stepper.SCHEME == "implicit" else 1e-12
    assert np.max(np.abs(got - want)) <= tol * np.max(np.abs(want))
    h = stepper.STEP
    for k in (1, 70, 149):
        t = t0 + k * h
        assert np.allclose(stepper.step(got[k - 1], got[k], t=t), integ.step(want[k - 1], want[k], t=t),
                           rtol=0, atol=tol * np.max(np.abs(want)))
        assert np.max(np.abs(stepper.residual(got[k - 1], got[k], got[k + 1], t=t))) <= \
            1e-9 * (1 + np.max(np.abs(stepper.momentum(got[k - 1], got[k], t=t))))


def test_leaders_follow_their_prescription(built: dict[str, tuple[Stepper, object]]) -> None:
    stepper, spec = built["lead_path"]
    q0, v0 = initial_data(spec)  # type: ignore[arg-type]
    path = path_functions(spec)[0]  # type: ignore[arg-type]
    traj = stepper.simulate(q0, v0, 400)
    h = stepper.STEP
    worst = max(float(np.max(np.abs(traj[k, 0] - path(k * h)))) for k in range(401))
    assert worst <= 4 * np.finfo(float).eps * 4  # the path's own value, to round-off
    stepper, spec = built["lead_velocity"]
    q0, v0 = initial_data(spec)  # type: ignore[arg-type]
    traj = stepper.simulate(q0, v0, 400)
    h = stepper.STEP
    drift = traj[:, 0] - (q0[0] + np.arange(401)[:, None] * h * np.array([1.0, 0.5]))
    assert np.max(np.abs(drift)) <= 1e-12 * (1 + np.max(np.abs(traj[:, 0])))
    assert stepper.LEADERS == (0,)


def test_mismatch_breaks_momentum_conservation_and_keeps_order_two(tmp_path: Path) -> None:
    """The total momentum drifts (the remainder is an external-like force on each edge) and
    the trajectory converges to DOP853 of the per-end forces at order 2."""
    folder = _folder(TRIANGLE + "runtime: [h]\n", tmp_path)
    spec = parse_spec_text(TRIANGLE, "a.yaml")
    q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
    v0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])
    horizon = 2.0
    truth = ref.exact_solution(formation_of(spec), q0, v0, horizon)(horizon)[0]
    errors = []
    for h in (0.00125, 0.000625):  # past the transient's pre-asymptotic steps
        st = vigen.load(folder, params={"h": h})
        traj = st.simulate(q0, v0, int(round(horizon / h)))
        errors.append(float(np.max(np.abs(traj[-1] - truth))))
        p = [st.momentum(traj[k - 1], traj[k]).sum(axis=0) for k in (1, len(traj) - 1)]
        assert np.max(np.abs(p[1] - p[0])) > 1e-3
    assert 1.9 < np.log2(errors[0] / errors[1]) < 2.15


def test_time_keyword(built: dict[str, tuple[Stepper, object]]) -> None:
    stepper, spec = built["time_force_implicit"]
    q0, v0 = initial_data(spec)  # type: ignore[arg-type]
    traj = stepper.simulate(q0, v0, 3)
    with pytest.raises(ValueError, match="step\\(\\) depends on time; give t="):
        stepper.step(traj[0], traj[1])
    with pytest.raises(ValueError, match="momentum\\(\\) depends on time"):
        stepper.momentum(traj[0], traj[1])
    with pytest.raises(ValueError, match="must be finite"):
        stepper.step(traj[0], traj[1], t=float("nan"))
    with pytest.raises(TypeError, match="must be a real number"):
        stepper.step(traj[0], traj[1], t=True)
    # the time matters: the same states at another time step elsewhere
    a = stepper.step(traj[0], traj[1], t=stepper.STEP)
    assert np.array_equal(a, traj[2])
    assert not np.allclose(stepper.step(traj[0], traj[1], t=1.0), a)
    # an autonomous stepper takes t and ignores it
    other, spec2 = built["triangle"]
    q, v = initial_data(spec2)  # type: ignore[arg-type]
    tr = other.simulate(q, v, 2)
    assert not other.TIME_DEPENDENT
    assert np.array_equal(other.step(tr[0], tr[1], t=123.0), other.step(tr[0], tr[1]))


def test_build_says_what_the_mismatch_does(tmp_path: Path) -> None:
    path = tmp_path / "mm.yaml"
    path.write_text(TRIANGLE)
    run = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
    assert run.returncode == 0, run.stderr
    assert "the two ends of an edge steer to different targets" in run.stderr
    assert "total momentum is not conserved" in run.stderr
    equations = (tmp_path / "out" / "mm" / "equations.md").read_text()
    assert "per edge end: the two ends of an edge steer to different targets" in equations
    check = run_vigen("check", str(tmp_path / "out"), "--backend", "python")
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.parametrize(("name", "words"), [
    ("lead_velocity", "vigen sweep does not support prescribed agents"),
    ("mismatch_local", "vigen sweep does not support values per edge end"),
    ("time_force_implicit", "vigen sweep does not support forces that depend on time"),
])
def test_sweep_refuses_what_it_cannot_judge(name: str, words: str) -> None:
    from vigen.sweeper import settings_for

    with pytest.raises(UserError, match=words):
        settings_for(load_spec(SPECS / f"{name}.yaml"), samples=10)


def test_estimate_refuses_leaders_and_time(tmp_path: Path) -> None:
    from vigen.estimation import estimate

    text = (SPECS / "lead_velocity.yaml").read_text() + (
        "initial:\n  positions: [[0, 0], [10, 0], [5, 8]]\n  velocities: [[1, 0.5], [0, 0], [0, 0]]\n")
    path = tmp_path / "lead.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match="vigen estimate does not support prescribed agents"):
        estimate(path, None, steps=5)


def test_consistency_names_the_remainder_force() -> None:
    from vigen.consistency import consistency_report

    r = consistency_report(parse_spec_text(TRIANGLE, "a.yaml"))
    assert r.consistent
    assert "sum_j f_ij [f = -w (v_i - v_j) + r_ij, r_ij = ((mu - mu[ji])*(qi0 - qj0)*(2*d + mu + mu[ji])/2" \
        in r.model_equation
