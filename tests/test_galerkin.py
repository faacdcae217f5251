"""Galerkin discrete Lagrangians (docs/math.md section 13): the spec, the nodes, the Python stepper
against the hand-written Galerkin reference, momentum, and measured orders 2r."""

from __future__ import annotations

import math
import re
from fractions import Fraction
from pathlib import Path

import mpmath
import numpy as np
import pytest
from helpers import EXAMPLES, SPECS, build_and_load, run_vigen, tight_truth
from helpers import write_spec as write

from vigen import reference as ref
from vigen.errors import SpecError, SpecErrors, StepFailure
from vigen.quadrature import galerkin_nodes, galerkin_rule
from vigen.reference_compose import GalerkinVI, _nodes
from vigen.spec import load_spec, normalized_yaml, parse_spec_text
from vigen.verify import formation_of, initial_data, reference_integrator

TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()


def galerkin_text(base: str, family: str, degree: int, force: str | None = None, name: str | None = None) -> str:
    text = re.sub(r"(?m)^  lagrangian: .*$", f"  lagrangian: {{galerkin: {family}, degree: {degree}}}", base)
    text = re.sub(r"(?m)^  force: .*\n", "" if force is None else f"  force: {force}\n", text)
    if name is not None:
        text = re.sub(r"(?m)^name: .*$", f"name: {name}", text)
    return text



# ---------------------------------------------------------------- nodes


@pytest.mark.parametrize("family", ["gauss", "lobatto"])
@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_nodes_are_exact_to_degree_2r_minus_1(family: str, degree: int) -> None:
    nodes, weights = galerkin_nodes(family, degree)
    assert len(nodes) == (degree if family == "gauss" else degree + 1)
    with mpmath.workdps(40):
        for j in range(2 * degree):
            assert abs(sum(w * t ** j for t, w in zip(nodes, weights)) - mpmath.mpf(1) / (j + 1)) < 1e-35
        assert abs(sum(w * t ** (2 * degree) for t, w in zip(nodes, weights)) - mpmath.mpf(1) / (2 * degree + 1)) \
            > 1e-10
    # the reference's own nodes (numpy's Legendre module) agree with them
    x, w = _nodes(family, degree)
    assert np.max(np.abs(x - np.array([float(t) for t in nodes]))) < 1e-14
    assert np.max(np.abs(w - np.array([float(t) for t in weights]))) < 1e-14


def test_the_rule_the_manifest_records() -> None:
    rule = galerkin_rule("gauss", 2)
    assert rule.name == "gauss2" and rule.symmetric
    assert abs(float(rule.nodes[0]) - (0.5 - math.sqrt(3) / 6)) < 1e-16
    assert rule.weights == (Fraction(1, 2), Fraction(1, 2))


# ---------------------------------------------------------------- the spec


def test_spec_round_trips_and_makes_the_step_run_time(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path, galerkin_text(TRIANGLE, "lobatto", 3)))
    g = spec.discretization.galerkin
    assert g is not None and (g.family, g.degree, g.force) == ("lobatto", 3, None) and g.order == 6
    assert spec.runtime == ("h",)
    text = normalized_yaml(spec)
    assert "lagrangian: {galerkin: lobatto, degree: 3}" in text and "\n  force:" not in text
    again = parse_spec_text(text, "again.yaml")
    assert again.discretization.galerkin == g


def test_a_force_rule_along_the_polynomial_round_trips(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path, galerkin_text(TRIANGLE, "gauss", 2, force="simpson")))
    g = spec.discretization.galerkin
    assert g is not None and g.force is not None and g.force.name == "simpson"
    again = parse_spec_text(normalized_yaml(spec), "again.yaml")
    assert again.discretization.galerkin == g


@pytest.mark.parametrize(("lagrangian", "extra", "says"), [
    ("{galerkin: gauss, degree: 0}", "", "expected the polynomial degree"),
    ("{galerkin: gauss, degree: 6}", "", "expected the polynomial degree"),
    ("{galerkin: radau, degree: 2}", "", "unknown Galerkin quadrature 'radau'"),
    ("{galerkin: gauss}", "", "degree"),
    ("{galerkin: gauss, degree: 2, nodes: [0]}", "", "nodes"),
    ("{galerkin: gauss, degree: 2}", "  start: euler\n", "start 'euler' with a Galerkin discrete Lagrangian"),
    ("{galerkin: gauss, degree: 2}", "  potential: midpoint\n", "a separate potential rule"),
    ("{galerkin: gauss, degree: 2}", "  composition: yoshida4\n", "a composition of a Galerkin"),
    ("lobatto", "", "unknown quadrature rule 'lobatto'; expected quadrature rule: one of left, right, midpoint, "
     "trapezoidal, simpson, or under lagrangian a Galerkin Lagrangian {galerkin: lobatto, degree: r}"),
])
def test_bad_galerkin_specs_are_refused_with_the_line(tmp_path: Path, lagrangian: str, extra: str, says: str) -> None:
    text = re.sub(r"(?m)^  lagrangian: .*$", f"  lagrangian: {lagrangian}", TRIANGLE)
    text = re.sub(r"(?m)^  force: .*\n", "", text).replace("  start: legendre\n", extra or "  start: legendre\n")
    path = write(tmp_path, text)
    with pytest.raises((SpecError, SpecErrors)) as err:
        load_spec(path)
    assert says in str(err.value), str(err.value)
    assert re.search(r"spec\.yaml:\d+: discretization", str(err.value)), str(err.value)
    if "radau" in lagrangian:  # the command line, once: exit 2, nothing written
        out = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
        assert out.returncode == 2 and "Traceback" not in out.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize(("change", "says"), [
    (("  force: trapezoidal", "  force: simpson"), "integrates exactly only to degree 3 (to 1e-12), below the 7"),
    (("potential:\n  type: distance\n  distance: 10.0", "potential: {type: none}"), "linear in the states"),
    (("potential:\n  type: distance\n  distance: 10.0",
      'potential: {type: expression, expr: "(dot(r, r) - h**2)**2/4", parameters: {h: 10.0}}'), "a parameter named h"),
])
def test_galerkin_refusals_from_the_outside_review(tmp_path: Path, change: tuple[str, str], says: str) -> None:
    """A force rule below the quadrature's degree (it measured order 2 at degree 4 with Simpson), a
    linear model (its explicit path crashed), a parameter named h (the folder did not round-trip)."""
    text = re.sub(r"(?m)^  lagrangian: .*$", "  lagrangian: {galerkin: lobatto, degree: 4}", TRIANGLE)
    if "force" not in change[1]:
        text = re.sub(r"(?m)^  force: .*\n", "", text)
    text = text.replace(*change)
    out = run_vigen("build", str(write(tmp_path, text)), "-o", str(tmp_path / "out"))
    assert out.returncode == 2 and says in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not (tmp_path / "out").exists()


def test_galerkin_refuses_leaders_and_control(tmp_path: Path) -> None:
    for spec_file in ("lead_velocity.yaml", "control_global.yaml"):
        text = re.sub(r"lagrangian: \w+, force: \w+", "lagrangian: {galerkin: gauss, degree: 2}",
                      (SPECS / spec_file).read_text())
        assert "galerkin" in text, spec_file
        with pytest.raises((SpecError, SpecErrors)) as err:
            load_spec(write(tmp_path, text, spec_file[:-5]))
        assert "a Galerkin discrete Lagrangian with" in str(err.value), str(err.value)


# ---------------------------------------------------------------- against the reference


def _check_against_reference(tmp_path: Path, text: str, steps: int = 40, tol: float = 1e-11,
                             points: tuple[int, ...] = ()) -> None:
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    integ = reference_integrator(spec)
    assert isinstance(integ, GalerkinVI)
    q0, v0 = initial_data(spec)
    tr = integ.run(q0, v0, steps)
    scale = 1.0 + float(np.max(np.abs(tr)))
    got = st.simulate(q0, v0, steps)
    assert got.shape == (steps + 1, spec.agents, spec.dimension)
    assert np.max(np.abs(got - tr)) / scale < 1e-9
    assert np.max(np.abs(st.start(q0, v0) - tr[1])) / scale < tol
    for k in points or (1, steps // 2, steps - 1):
        kw = {"t": k * st.STEP} if st.TIME_DEPENDENT else {}
        assert np.max(np.abs(st.step(tr[k - 1], tr[k], **kw) - tr[k + 1])) / scale < tol
        p_ref = integ.momentum_plus(tr[k - 1], tr[k], k * st.STEP)
        pscale = 1.0 + float(np.max(np.abs(p_ref)))
        assert np.max(np.abs(st.momentum(tr[k - 1], tr[k], **kw) - p_ref)) / pscale < tol
        assert np.max(np.abs(st.residual(tr[k - 1], tr[k], tr[k + 1], **kw))) / pscale < tol
    e = st.energy(tr[1], tr[2], **({"t": st.STEP} if st.TIME_DEPENDENT else {}))
    assert e.shape == (spec.agents,)
    if integ.agent_potential is not None:  # the built-in potential (the reference's energy needs it)
        assert np.allclose(e, integ.energy(tr[1], tr[2]), rtol=1e-12)


@pytest.mark.parametrize(("family", "degree"), [("gauss", 2), ("lobatto", 2), ("lobatto", 3)])
def test_triangle_against_the_reference(tmp_path: Path, family: str, degree: int) -> None:
    _check_against_reference(tmp_path, galerkin_text(TRIANGLE, family, degree), steps=20, points=(1, 10))


def test_3d_against_the_reference(tmp_path: Path) -> None:
    _check_against_reference(tmp_path, galerkin_text((SPECS / "tetra3d.yaml").read_text(), "gauss", 2), steps=6,
                             points=(3,))


def test_force_rule_and_time_dependent_force_against_the_reference(tmp_path: Path) -> None:
    base = (SPECS / "time_force_implicit.yaml").read_text()
    text = base.replace("lagrangian: midpoint, force: midpoint}", "lagrangian: {galerkin: lobatto, degree: 2}, "
                        "force: simpson}")
    text += "initial:\n  positions: [[0, 0], [2.1, 0], [1, 1.6]]\n  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]\n"
    _check_against_reference(tmp_path, text, steps=8, points=(4,))


def test_total_momentum_is_conserved(tmp_path: Path) -> None:
    st, spec = build_and_load(write(tmp_path, galerkin_text(TRIANGLE, "gauss", 2)), tmp_path / "out")
    q0, v0 = initial_data(spec)
    tr = st.simulate(q0, v0, 100)
    total = np.array([st.momentum(tr[k - 1], tr[k]).sum(axis=0) for k in (1, 50, 100)])
    expect = (np.asarray(spec.masses)[:, None] * v0).sum(axis=0)
    assert np.max(np.abs(total - expect)) < 1e-11 * (1 + np.max(np.abs(expect)))


def test_with_params_equals_a_folded_build(tmp_path: Path) -> None:
    st, spec = build_and_load(write(tmp_path, galerkin_text(TRIANGLE, "gauss", 2)), tmp_path / "out")
    folded = galerkin_text(TRIANGLE.replace("step: 0.005", "step: 0.0025"), "gauss", 2, name="folded")
    st2, _ = build_and_load(write(tmp_path, folded, "folded"), tmp_path / "out2")
    q0, v0 = initial_data(spec)
    assert np.max(np.abs(st.with_params(h=0.0025).simulate(q0, v0, 80) - st2.simulate(q0, v0, 80))) < 1e-12


def test_derivatives_refused_and_a_failing_solve_reported(tmp_path: Path) -> None:
    text = galerkin_text(TRIANGLE, "gauss", 2).replace("  start: legendre",
                                                       "  start: legendre\n  newton: {max_iterations: 1}")
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    q0, v0 = initial_data(spec)
    with pytest.raises(ValueError, match="a Galerkin stepper: the derivatives of its step are not generated"):
        st.jacobian(q0, q0)
    with pytest.raises(StepFailure) as err:  # one Newton iteration cannot solve the stage equations
        st.simulate(q0, v0, 3)
    assert err.value.step == 1 and err.value.iterations == 1


# ---------------------------------------------------------------- measured orders


@pytest.mark.slow
@pytest.mark.parametrize(("family", "degree", "consensus"), [("gauss", 1, True), ("gauss", 2, False),
                                                             ("gauss", 3, True), ("lobatto", 2, True),
                                                             ("lobatto", 3, False)])
def test_measured_order_on_the_triangle(tmp_path: Path, family: str, degree: int, consensus: bool) -> None:
    """Against DOP853 at 2.3e-14 on the triangle over T = 0.5: the last halving's slope is 2r +- 0.35."""
    text = galerkin_text(TRIANGLE, family, degree)
    if not consensus:
        text = text.replace("  type: consensus\n  gain: 1.0", "  type: none")
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    q0, v0 = initial_data(spec)
    f = formation_of(spec) if consensus else ref.Formation.build(spec.masses, np.array(spec.edges), [10.0] * 3,
                                                                 [0.0] * 3, 2)
    exact = tight_truth(f, q0, v0, 0.5)
    errs = []
    for n in (50, 100) if degree == 3 else (100, 200):  # the slope of the last halving
        h = 0.5 / n
        tr = st.with_params(h=h).simulate(q0, v0, n)
        errs.append(float(np.max(np.linalg.norm(tr - exact(np.arange(n + 1) * h), axis=2))))
    slope = math.log2(errs[-2] / errs[-1])
    assert abs(slope - 2 * degree) < 0.35, (errs, slope)
