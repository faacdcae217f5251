"""What outside tries of issue 15 (composition and Galerkin) found, each fixed at the root: valid
specs whose build failed in the self check's reference, loose Newton tolerances read as wrong
steppers, a stage solve seeded off its branch, CasADi's Newton at the round-off far from the
origin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import EXAMPLES, GENERATED, run_vigen
from helpers import write_spec as write

import vigen
from vigen.errors import SpecError, StepFailure
from vigen.reference_compose import GalerkinVI
from vigen.spec import parse_spec_text
from vigen.verify import initial_data, reference_integrator

TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()


def _galerkin(text: str, family: str, degree: int) -> str:
    return text.replace("  lagrangian: trapezoidal\n", f"  lagrangian: {{galerkin: {family}, degree: {degree}}}\n") \
        .replace("  force: trapezoidal\n", "")


def _chain(agents: int, lagrangian: str) -> str:
    rng = np.random.default_rng(1)
    pos = [[round(1.1 * i + 0.1 * rng.standard_normal(), 4), round(0.1 * rng.standard_normal(), 4)]
           for i in range(agents)]
    vel = [[round(0.1 * rng.standard_normal(), 4) for _ in range(2)] for _ in range(agents)]
    edges = ", ".join(f"[{i}, {i + 1}]" for i in range(agents - 1))
    return (f"name: chain\ndimension: 2\nagents: {agents}\ngraph:\n  edges: [{edges}]\n"
            "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 0.5}\n"
            f"discretization:\n  step: 0.02\n  lagrangian: {lagrangian}\n"
            f"initial:\n  positions: {pos}\n  velocities: {vel}\n")


def _reference_run(text: str, steps: int) -> np.ndarray:
    spec = parse_spec_text(text, "spec.yaml")
    integ = reference_integrator(spec)
    assert isinstance(integ, GalerkinVI)
    q0, v0 = initial_data(spec)
    return integ.run(q0, v0, steps)


@pytest.mark.parametrize("family", ["gauss", "lobatto"])
def test_the_galerkin_reference_solves_degree_5_to_its_round_off(family: str) -> None:
    """Degree 5's stage equations sum terms 1e5 times the momentum: hybr stops at their round-off
    (1.7e-12 here), which the reference now accepts; the build failed with exit 1. Degrees 5 and 4
    (orders 10 and 8) agree to far below the O(h^8) local error."""
    five = _reference_run(_galerkin(TRIANGLE, family, 5), 3)
    four = _reference_run(_galerkin(TRIANGLE, family, 4), 3)
    assert np.max(np.abs(five - four)) / (1.0 + np.max(np.abs(four))) < 1e-12


def test_the_galerkin_reference_solves_a_50_agent_chain() -> None:
    """The same floor over 200 unknowns (the 50-agent chain's build failed with exit 1)."""
    two = _reference_run(_chain(50, "{galerkin: gauss, degree: 2}"), 2)
    three = _reference_run(_chain(50, "{galerkin: gauss, degree: 3}"), 2)
    assert np.max(np.abs(two - three)) < 1e-9


@pytest.mark.slow
def test_a_loose_newton_tolerance_builds_and_checks(tmp_path: Path) -> None:
    """newton.tolerance 1e-2: the composed steppers stop their iterations there, so the backends and
    the reference differ by ~1e-5..1e-3, which the self check read as a wrong stepper (exit 1).
    Now a bound of ten times the tolerance applies, and the check says so on each line."""
    text = TRIANGLE.replace("  force: trapezoidal\n", "  force: trapezoidal\n  composition: yoshida4\n"
                            "  newton: {tolerance: 1e-2}\n")
    path = write(tmp_path, text.replace("name: paper_triangle", "name: loose"))
    out = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
    assert out.returncode == 0, out.stderr
    assert "newton.tolerance 0.01 stops the iterations there" in out.stderr
    check = run_vigen("check", str(tmp_path / "out" / "loose"))
    assert check.returncode == 0, check.stdout + check.stderr
    assert check.stdout.count("(checked within 1.0e-01: newton.tolerance or the position form's") == 3, check.stdout


@pytest.mark.slow
def test_a_force_steep_in_the_velocity_under_a_composition_builds(tmp_path: Path) -> None:
    """A cubic velocity force: yoshida4's negative stage has a second solution 0.4 from the first.
    The reference seeded its stage solves with p / m (p carries h F / 2 there), the generated
    steppers with the chord velocity, and the two found different ones (exit 1, "please report").
    Now both seed from the chord; the step before the model's blow-up is not compared."""
    text = TRIANGLE.replace("  type: consensus\n  gain: 1.0",
                            '  type: expression\n  expr: "-(v_i - v_j)*(1 + 0.01*dot(v_i - v_j, v_i - v_j))"')
    text = text.replace("  force: trapezoidal\n", "  force: trapezoidal\n  composition: yoshida4\n")
    path = write(tmp_path, text.replace("name: paper_triangle", "name: cubic"))
    out = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
    assert out.returncode == 0, out.stderr
    assert "self check on the first" in out.stderr and "the step before it is not compared" in out.stderr
    q0, v0 = initial_data(parse_spec_text(text, "spec.yaml"))
    st = vigen.load(tmp_path / "out" / "cubic", backend="casadi")
    with pytest.raises(StepFailure) as err:  # the model blows up: CasADi's message is no "success"
        st.simulate(q0, v0, 12)
    assert "did not converge" in str(err.value) and "success" not in str(err.value)


def test_casadi_galerkin_far_from_the_origin() -> None:
    """At 1e5 the momentum balance's round-off (|M/h| |x| eps ~ 1e-8) is above tol (1 + |p|): CasADi
    refused a solve whose last update was below the tolerance, where Python and C accept it."""
    folder = GENERATED / "paper_triangle_gauss2"
    q0, v0 = initial_data(parse_spec_text((folder / "spec.yaml").read_text(), "spec.yaml"))
    want = vigen.load(folder, backend="python").simulate(q0 + 1e5, v0, 20)
    got = vigen.load(folder, backend="casadi").simulate(q0 + 1e5, v0, 20)
    assert np.max(np.abs(got - want)) / 1e5 < 1e-13


@pytest.mark.slow
def test_a_capped_newton_is_named_as_the_reason_a_build_is_not_verified(tmp_path: Path) -> None:
    """One Newton iteration cannot solve the Galerkin stage equations: the note said to give
    initial data where the model is finite, which was no help; it names the cap now."""
    text = (EXAMPLES / "paper_triangle_gauss2.yaml").read_text().replace(
        "  start: legendre\n", "  start: legendre\n  newton: {max_iterations: 1}\n")
    out = run_vigen("build", str(write(tmp_path, text)), "-o", str(tmp_path / "out"))
    assert out.returncode == 0, out.stderr
    assert "Newton did not converge (1 iterations" in out.stderr, out.stderr
    assert "discretization.newton.max_iterations is 1: raise it to have the stepper checked" in out.stderr


def test_a_force_rule_in_decimals_keeps_its_degree() -> None:
    """Gauss's three nodes to 16 digits integrate to degree 5 to round-off, though only to degree
    1 in exact rationals: under a degree-3 Galerkin Lagrangian the spec was refused."""
    text = _galerkin(TRIANGLE, "gauss", 3).replace(
        "  start: legendre\n", "  start: legendre\n  force: {nodes: [0.1127016653792583, 0.5, 0.8872983346207417], "
                               "weights: [5/18, 4/9, 5/18]}\n")
    spec = parse_spec_text(text, "spec.yaml")
    rule = spec.discretization.galerkin.force
    assert rule is not None and rule.degree == 1 and rule.numeric_degree == 5
    coarse = text.replace("0.1127016653792583", "0.11270166").replace("0.8872983346207417", "0.88729834")
    with pytest.raises(SpecError, match=r"integrates exactly only to degree 1 \(to 1e-12\), below the 5"):
        parse_spec_text(coarse, "spec.yaml")


@pytest.mark.derivatives  # a rebuild of generated/ (built with them) is compared
def test_a_forged_bytecode_cache_or_a_subfolder_is_a_difference(tmp_path: Path) -> None:
    """A direct import of the module reads __pycache__ first: vigen check passed a folder whose
    .pyc said STEP = 123.0, and ignored subfolders; both are differences now."""
    import importlib.util
    import py_compile
    import shutil

    folder = tmp_path / "paper_triangle"
    shutil.copytree(GENERATED / "paper_triangle", folder)
    module = folder / "paper_triangle.py"
    forged = tmp_path / "paper_triangle.py"
    forged.write_text(module.read_text() + "\nSTEP = 123.0\n")
    cache = Path(importlib.util.cache_from_source(str(module)))
    py_compile.compile(str(forged), cfile=str(cache), dfile=str(module),
                       invalidation_mode=py_compile.PycInvalidationMode.UNCHECKED_HASH)
    out = run_vigen("check", str(folder))
    assert out.returncode == 1 and "not the compilation of paper_triangle.py" in out.stderr, out.stderr
    assert out.stderr.count("(delete __pycache__)") == 1 and "differs" not in out.stderr, out.stderr
    shutil.rmtree(cache.parent)
    (folder / "sub").mkdir()
    out = run_vigen("check", str(folder))
    assert out.returncode == 1 and "sub/: a folder the stepper does not have" in out.stderr, out.stderr


@pytest.mark.slow
@pytest.mark.derivatives
def test_a_genuine_bytecode_cache_passes(tmp_path: Path) -> None:
    import importlib.util
    import py_compile
    import shutil

    folder = tmp_path / "paper_triangle"
    shutil.copytree(GENERATED / "paper_triangle", folder)
    module = str(folder / "paper_triangle.py")
    for level in (0, 1):
        py_compile.compile(module, cfile=importlib.util.cache_from_source(module, optimization=level or ""),
                           optimize=level)
    out = run_vigen("check", str(folder))
    assert out.returncode == 0, out.stderr


def test_a_spec_name_ending_in_base_is_refused(tmp_path: Path) -> None:
    """A composed stepper main ships main_base.c, whose C symbols a stepper named main_base defines too."""
    path = write(tmp_path, TRIANGLE.replace("name: paper_triangle", "name: main_base"))
    out = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
    assert out.returncode == 2 and "ends in _base" in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not (tmp_path / "out").exists()


def test_coefficients_may_be_exact_rationals() -> None:
    """Quadrature rules took "1/3"; composition coefficients refused it, once per entry."""
    text = TRIANGLE.replace("  force: trapezoidal\n",
                            '  force: trapezoidal\n  composition: {coefficients: ["1/3", "1/3", "1/3"]}\n')
    comp = parse_spec_text(text, "spec.yaml").discretization.composition
    assert comp is not None and comp.gammas == (1 / 3,) * 3 and comp.order == 2
    with pytest.raises(SpecError, match=r"coefficients\[0\]: zero denominator in '1/0'"):
        parse_spec_text(text.replace('"1/3", "1/3", "1/3"', '"1/0", 1'), "spec.yaml")
