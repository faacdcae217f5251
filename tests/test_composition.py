"""Symmetric composition (docs/math.md section 12): the spec, the coefficients and their order,
the Python stepper against the hand-written composed reference, momentum, and measured orders."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import EXAMPLES, SPECS, build_and_load, run_vigen, tight_truth
from helpers import write_spec as write

from vigen import reference as ref
from vigen.composition import NAMES, composition_order, named
from vigen.errors import SpecError, SpecErrors
from vigen.reference_compose import ComposedVI
from vigen.spec import load_spec, normalized_yaml, parse_spec_text
from vigen.verify import formation_of, initial_data, reference_integrator

TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()


def composed_text(base: str, composition: str, name: str | None = None, **rules: str) -> str:
    """``base`` with ``composition`` added after its rules (and any rule replaced)."""
    text = base
    for key, rule in rules.items():
        text = re.sub(rf"(?m)^  {key}: .*$", f"  {key}: {rule}", text)
    text = re.sub(r"(?m)^(  force: .*)$", rf"\1\n  composition: {composition}", text, count=1)
    if name is not None:
        text = re.sub(r"(?m)^name: .*$", f"name: {name}", text)
    return text



# ---------------------------------------------------------------- coefficients


@pytest.mark.parametrize("name", NAMES)
def test_named_coefficients_are_palindromic_and_sum_to_one(name: str) -> None:
    comp = named(name)
    g = comp.gammas
    assert g == tuple(reversed(g))
    assert abs(math.fsum(g) - 1.0) < 1e-15
    assert comp.offsets[0] == 0.0 and comp.offsets[-1] == 1.0 and len(comp.offsets) == comp.stages + 1
    assert comp.sizes[-1] == 1.0 and comp.sizes[comp.full] == 1.0
    assert [comp.sizes[j] for j in comp.stage_size] == list(g)


@pytest.mark.parametrize(("name", "order", "stages"), [("yoshida4", 4, 3), ("suzuki4", 4, 5), ("yoshida6", 6, 7),
                                                      ("suzuki6", 6, 25), ("kahan-li8", 8, 15)])
def test_named_orders_are_measured(name: str, order: int, stages: int) -> None:
    comp = named(name)
    assert comp.order == order and comp.stages == stages
    assert composition_order(comp.gammas) == order


def test_order_conditions_of_the_named_methods() -> None:
    """The odd power sums vanish up to the order (necessary conditions, independent of the
    Strang test): sum gamma^3 = 0 for order 4, and sum gamma^5 = 0 too for 6 and 8."""
    for name in NAMES:
        comp = named(name)
        for power in range(3, comp.order, 2):
            assert abs(math.fsum(g ** power for g in comp.gammas)) < 1e-13, (name, power)
        assert abs(math.fsum(g ** (comp.order + 1) for g in comp.gammas)) > 1e-6, name


@pytest.mark.parametrize(("gammas", "order"), [((1.0,), 2), ((0.5, 0.5), 2), ((0.25, 0.5, 0.25), 2),
                                               ((0.4, 0.2, 0.4), 2), ((1000.0, -1999.0, 1000.0), 2),
                                               ((100.0, -199.0, 100.0), 2), ((1.351, -1.702, 1.351), 2)])
def test_order_of_user_coefficients(gammas: tuple[float, ...], order: int) -> None:
    assert composition_order(gammas) == order


def test_triple_jump_of_yoshida6_is_order_8() -> None:
    """A hand-made composition whose order is not in the table: Yoshida's triple jump over
    yoshida6 has order 8 (and the measurement says so)."""
    inner = named("yoshida6").gammas
    root = 2 ** (1 / 7)
    outer = (1 / (2 - root), -root / (2 - root), 1 / (2 - root))
    assert composition_order(tuple(o * i for o in outer for i in inner)) == 8


# ---------------------------------------------------------------- the spec


def test_spec_takes_a_composition_and_makes_the_step_run_time(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path, composed_text(TRIANGLE, "yoshida4")))
    assert spec.discretization.composition == named("yoshida4")
    assert spec.runtime == ("h",)
    again = parse_spec_text(normalized_yaml(spec), "again.yaml")
    assert again.discretization.composition == spec.discretization.composition and again.runtime == ("h",)


def test_user_coefficients_round_trip(tmp_path: Path) -> None:
    g = named("suzuki4").gammas
    text = composed_text(TRIANGLE, "{coefficients: [" + ", ".join(repr(x) for x in g) + "]}")
    spec = load_spec(write(tmp_path, text))
    comp = spec.discretization.composition
    assert comp is not None and comp.name == "coefficients" and comp.gammas == g and comp.order == 4
    again = parse_spec_text(normalized_yaml(spec), "again.yaml")
    assert again.discretization.composition == comp


@pytest.mark.parametrize(("composition", "rules", "says"), [
    ("yoshida4", {"force": "left"}, "discretization.force: left (nodes 0; weights 1) is not symmetric"),
    ("yoshida4", {"lagrangian": "right"}, "discretization.lagrangian: right (nodes 1; weights 1) is not symmetric"),
    ("yoshida4", {"start": "euler"}, "start 'euler' with a composition; expected start: legendre"),
    ("{coefficients: [0.3, 0.5, 0.2]}", {}, "expected palindromic coefficients"),
    ("{coefficients: [0.5, 0.6]}", {}, "the coefficients sum to 1.1; expected a sum of 1"),
    ("{coefficients: []}", {}, "expected a non-empty list of finite numbers"),
    ("{coefficients: [.nan]}", {}, "coefficients[0]"),
    ("{coefficients: [1e12, -2e12, 1e12]}", {}, "expected fractions of the step of size at most 100"),
    ("{coefficients: [0.0, 1.0, 0.0]}", {}, "coefficient 0 is 0.0; expected fractions of the step of size at least"),
    ("{coefficients: [1e-300, 1.0, 1e-300]}", {}, "coefficient 0 is 1e-300; expected fractions of the step of size"),
    ("yoshida5", {}, "unknown composition 'yoshida5' (did you mean 'yoshida6'?)"),
    ("{order: 4}", {}, "discretization.composition"),
])
def test_bad_compositions_are_refused_with_the_line(tmp_path: Path, composition: str, rules: dict[str, str],
                                                    says: str) -> None:
    path = write(tmp_path, composed_text(TRIANGLE, composition, **rules))
    with pytest.raises((SpecError, SpecErrors)) as err:
        load_spec(path)
    text = str(err.value)
    assert says in text, text
    assert re.search(r"spec\.yaml:\d+: discretization", text), text
    if composition == "yoshida4" and "force" in rules:  # the command line, once: exit 2, nothing written
        out = run_vigen("build", str(path), "-o", str(tmp_path / "out"))
        assert out.returncode == 2 and "Traceback" not in out.stderr and not (tmp_path / "out").exists()


def test_composition_refuses_leaders_and_control(tmp_path: Path) -> None:
    for spec_file in ("lead_velocity.yaml", "control_global.yaml"):
        text = re.sub(r"(?m)^discretization: \{", "discretization: {composition: yoshida4, ",
                      (SPECS / spec_file).read_text(), count=1)
        assert "composition: yoshida4" in text
        path = write(tmp_path, text, spec_file[:-5])
        with pytest.raises((SpecError, SpecErrors)) as err:
            load_spec(path)
        assert "a composition with" in str(err.value) and "not supported" in str(err.value), str(err.value)


# ---------------------------------------------------------------- the stepper against the reference


def _check_against_reference(tmp_path: Path, text: str, steps: int = 30, tol: float = 1e-11,
                             points: tuple[int, ...] = ()) -> None:
    path = write(tmp_path, text)
    st, spec = build_and_load(path, tmp_path / "out")
    integ = reference_integrator(spec)
    assert isinstance(integ, ComposedVI)
    q0, v0 = initial_data(spec)
    tr = integ.run(q0, v0, steps)
    scale = 1.0 + float(np.max(np.abs(tr)))
    got = st.simulate(q0, v0, steps)
    assert np.max(np.abs(got - tr)) / scale < 1e-9
    assert np.max(np.abs(st.start(q0, v0) - tr[1])) / scale < tol
    for k in points or (1, steps // 2, steps - 1):
        kw = {"t": k * st.STEP} if st.TIME_DEPENDENT else {}
        assert np.max(np.abs(st.step(tr[k - 1], tr[k], **kw) - tr[k + 1])) / scale < tol
        p_ref = integ.momentum_plus(tr[k - 1], tr[k], k * st.STEP)
        pscale = 1.0 + float(np.max(np.abs(p_ref)))
        assert np.max(np.abs(st.momentum(tr[k - 1], tr[k], **kw) - p_ref)) / pscale < tol
        assert np.max(np.abs(st.residual(tr[k - 1], tr[k], tr[k + 1], **kw))) / pscale < tol
        off = tr[k + 1] + 1e-3
        assert np.max(np.abs(st.residual(tr[k - 1], tr[k], off, **kw) - integ.residual(tr[k - 1], tr[k], off,
                                                                                        k * st.STEP))) / pscale < tol
    assert st.ORDER == spec.discretization.composition.order  # type: ignore[union-attr]


@pytest.mark.parametrize("comp", ["yoshida4", "kahan-li8", "{coefficients: [0.2, 0.3, 0.3, 0.2]}"])
def test_explicit_base_against_the_reference(tmp_path: Path, comp: str) -> None:
    _check_against_reference(tmp_path, composed_text(TRIANGLE, comp), points=(1, 20) if "kahan" in comp else ())


def test_implicit_base_against_the_reference(tmp_path: Path) -> None:
    """Midpoint rules: the distance potential at the midpoint makes every stage a Newton solve."""
    text = composed_text(TRIANGLE, "yoshida4", lagrangian="midpoint", force="midpoint")
    _check_against_reference(tmp_path, text, steps=20, points=(1, 10))


def test_time_dependent_force_against_the_reference(tmp_path: Path) -> None:
    base = (SPECS / "time_force_implicit.yaml").read_text()
    text = base.replace("lagrangian: midpoint, force: midpoint}", "lagrangian: midpoint, force: midpoint, "
                        "composition: yoshida4}")
    text += "initial:\n  positions: [[0, 0], [2.1, 0], [1, 1.6]]\n  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]\n"
    _check_against_reference(tmp_path, text, steps=8, points=(4,))


def test_3d_with_the_step_and_a_gain_at_run_time(tmp_path: Path) -> None:
    text = composed_text((SPECS / "tetra3d.yaml").read_text(), "yoshida6") + "runtime: [w]\n"
    path = write(tmp_path, text)
    st, spec = build_and_load(path, tmp_path / "out")
    assert st.PARAMS == ("w", "h")
    q0, v0 = initial_data(spec)
    other = st.with_params(h=0.005, w=0.3)
    folded = composed_text((SPECS / "tetra3d.yaml").read_text().replace("step: 0.01", "step: 0.005")
                           .replace("gain: 0.7", "gain: 0.3"), "yoshida6", name="tetra3d_folded")
    st2, _ = build_and_load(write(tmp_path, folded, "folded"), tmp_path / "out2")
    a, b = other.simulate(q0, v0, 100), st2.simulate(q0, v0, 100)
    assert np.max(np.abs(a - b)) < 1e-12
    assert st.STEP == 0.01 and other.STEP == 0.005


def test_total_momentum_is_conserved(tmp_path: Path) -> None:
    """Distance potential and consensus (internal forces): each stage conserves the total, and so
    does the composed momentum the position form reports."""
    st, spec = build_and_load(write(tmp_path, composed_text(TRIANGLE, "kahan-li8")), tmp_path / "out")
    q0, v0 = initial_data(spec)
    tr = st.simulate(q0, v0, 200)
    total = np.array([st.momentum(tr[k - 1], tr[k]).sum(axis=0) for k in (1, 100, 200)])
    expect = (np.asarray(spec.masses)[:, None] * v0).sum(axis=0)
    assert np.max(np.abs(total - expect)) < 1e-11 * (1 + np.max(np.abs(expect)))


def test_derivatives_are_refused_with_the_reason(tmp_path: Path) -> None:
    st, spec = build_and_load(write(tmp_path, composed_text(TRIANGLE, "yoshida4")), tmp_path / "out")
    q0, v0 = initial_data(spec)
    for call in (lambda: st.jacobian(q0, q0), lambda: st.start_jacobian(q0, v0)):
        with pytest.raises(ValueError, match="composed stepper: the derivatives of the composed map"):
            call()


def test_a_failing_momentum_solve_raises_step_failure(tmp_path: Path) -> None:
    """One iteration cap: the position form's momentum cannot converge in one update."""
    text = composed_text(TRIANGLE, "yoshida4", "capped").replace("  start: legendre",
                                                                 "  start: legendre\n  newton: {max_iterations: 1}")
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    q0, v0 = initial_data(spec)
    tr = st.simulate(q0, v0, 3)  # the momentum form needs no solve of its own
    from vigen.errors import StepFailure

    with pytest.raises(StepFailure, match="did not converge in 1 iterations") as err:
        st.step(tr[0], tr[1])
    assert err.value.iterations == 1
    # momentum() and residual() say which call failed, not "step()"
    with pytest.raises(StepFailure, match=r"^capped: momentum\(\): the composed step's momentum did not"):
        st.momentum(tr[0], tr[1])
    with pytest.raises(StepFailure, match=r"^capped: residual\(\), p\^\+ at q: the composed"):
        st.residual(tr[0], tr[1], tr[2])


def test_non_finite_stage_names_the_state(tmp_path: Path) -> None:
    st, spec = build_and_load(write(tmp_path, composed_text(TRIANGLE, "yoshida4")), tmp_path / "out")
    q0, v0 = initial_data(spec)
    from vigen.errors import StepFailure

    with pytest.raises(StepFailure) as err:
        st.simulate(q0, v0 * 1e155, 5)
    assert err.value.step >= 1 and len(err.value.trajectory) == err.value.step


# ---------------------------------------------------------------- measured orders


def _errors(st, f: ref.Formation, q0: np.ndarray, v0: np.ndarray, horizon: float,  # type: ignore[no-untyped-def]
            steps: tuple[int, ...]) -> list[float]:
    exact = tight_truth(f, q0, v0, horizon)
    out = []
    for n in steps:
        h = horizon / n
        tr = st.with_params(h=h).simulate(q0, v0, n)
        out.append(float(np.max(np.linalg.norm(tr - exact(np.arange(n + 1) * h), axis=2))))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("comp", "order", "steps", "consensus"), [("yoshida4", 4, (200, 400), True),
                                                                   ("yoshida6", 6, (200, 400), False),
                                                                   ("kahan-li8", 8, (50, 100), True),
                                                                   ("kahan-li8", 8, (50, 100), False)])
def test_measured_order_on_the_triangle(tmp_path: Path, comp: str, order: int, steps: tuple[int, ...],
                                        consensus: bool) -> None:
    """Against DOP853 (:func:`helpers.tight_truth`) on the triangle over T = 0.5 (inside the transient):
    the last halving's slope is the method's order to +-0.35."""
    text = composed_text(TRIANGLE, comp)
    if not consensus:
        text = text.replace("  type: consensus\n  gain: 1.0", "  type: none")
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    q0, v0 = initial_data(spec)
    f = formation_of(spec)
    if not consensus:
        f = ref.Formation.build(spec.masses, np.array(spec.edges), [10.0] * 3, [0.0] * 3, 2)
    errs = _errors(st, f, q0, v0, 0.5, steps)
    slope = math.log2(errs[-2] / errs[-1])
    assert abs(slope - order) < 0.35, (errs, slope)


@pytest.mark.slow
@pytest.mark.parametrize(("comp", "order"), [("yoshida4", 4), ("yoshida6", 6)])
def test_measured_order_in_3d(tmp_path: Path, comp: str, order: int) -> None:
    text = composed_text((SPECS / "tetra3d.yaml").read_text(), comp)
    st, spec = build_and_load(write(tmp_path, text), tmp_path / "out")
    q0, v0 = initial_data(spec)
    errs = _errors(st, formation_of(spec), q0, v0, 2.0, (100, 200))
    slope = math.log2(errs[-2] / errs[-1])
    assert abs(slope - order) < 0.35, (errs, slope)
