"""``vigen consistency``: the Taylor expansion of the DEL residual names the continuous equation."""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tests.helpers import EXAMPLES, SPECS
from vigen import reference as ref
from vigen.consistency import consistency_of, consistency_report
from vigen.discrete import derive
from vigen.model import build_model
from vigen.quadrature import builtin, custom
from vigen.scheme import scheme_for
from vigen.spec import load_spec

BASE = (EXAMPLES / "paper_triangle.yaml").read_text()
MODEL_EQ = "m qddot_i = -sum_j (|q_ij|^2 - d_ij^2) q_ij - sum_j w_ij (qdot_i - qdot_j)"
PAPER_EQ = "m qddot_i = -1/2 sum_j (|q_ij|^2 - d_ij^2) q_ij - 2 sum_j w_ij (qdot_i - qdot_j)"


def _spec(tmp_path: Path, discretization: str, name: str = "case") -> Path:
    head, _, tail = BASE.partition("discretization:")
    rest = tail[tail.index("initial:"):]
    path = tmp_path / f"{name}.yaml"
    path.write_text(head + "discretization:\n" + discretization + rest)
    return path


def _cli():  # type: ignore[no-untyped-def]
    from vigen.cli import main
    from vigen.cli_study import register

    register(main)
    return main


@pytest.mark.parametrize(("lag", "frc", "order"), [
    ("trapezoidal", "trapezoidal", 2), ("midpoint", "midpoint", 2), ("simpson", "simpson", 2),
    ("left", "left", 1), ("right", "right", 1), ("trapezoidal", "right", 1),
])
def test_builtin_rules_are_consistent(tmp_path: Path, lag: str, frc: str, order: int) -> None:
    spec = load_spec(_spec(tmp_path, f"  step: 0.005\n  lagrangian: {lag}\n  force: {frc}\n"))
    r = consistency_report(spec)
    assert r.consistent, r.text()
    assert r.difference == "0"
    assert r.scheme_equation == MODEL_EQ == r.model_equation
    assert r.leading_power == 1
    # Symmetric pairs are second order; a one-sided force rule costs an order.
    assert r.order == order


def test_wrong_weights_are_inconsistent(tmp_path: Path) -> None:
    path = _spec(tmp_path, '  step: 0.005\n  lagrangian: {nodes: [0, 1], weights: ["1/2", "1"]}\n'
                           "  force: trapezoidal\n  allow_inconsistent: true\n")
    r = consistency_report(load_spec(path))
    assert not r.consistent
    # Kinetic and potential carry 3/2, the force 1: after dividing by 3/2 the force is 2/3.
    assert r.scale == "3/2"
    assert r.scheme_equation == ("m qddot_i = -sum_j (|q_ij|^2 - d_ij^2) q_ij - 2/3 sum_j w_ij (qdot_i - qdot_j)")
    assert r.difference.startswith("1/3 sum_j w_ij (qdot_i - qdot_j)")
    runner = CliRunner()
    loose = runner.invoke(_cli(), ["consistency", str(path)])
    assert loose.exit_code == 0 and "consistent with the model: NO" in loose.output
    strict = runner.invoke(_cli(), ["consistency", str(path), "--strict"])
    assert strict.exit_code == 1
    ok = runner.invoke(_cli(), ["consistency", str(EXAMPLES / "paper_triangle.yaml"), "--strict"])
    assert ok.exit_code == 0 and "consistent with the model: yes" in ok.output


def test_paper_scheme_from_a_halved_potential() -> None:
    """The printed scheme without the spec key: potential weight 1/2 (V/2 under trapezoidal),
    force weights 1, 1; compared with the original model."""
    model = build_model(load_spec(EXAMPLES / "paper_triangle.yaml"))
    half = replace(model, edge=replace(model.edge, potential=model.edge.potential / 2))
    system = derive(half, builtin("trapezoidal"), custom([Fraction(0), Fraction(1)], [Fraction(1), Fraction(1)]))
    r = consistency_of(system, model)
    assert not r.consistent
    assert r.scheme_equation == PAPER_EQ


PAPER_SPECS = {
    "preset": "  step: 0.005\n  preset: paper-eq20\n",
    "rules": ('  step: 0.005\n  lagrangian: trapezoidal\n  potential: {nodes: [0, 1], weights: ["1/4", "1/4"]}\n'
              "  force: {nodes: [0, 1], weights: [1, 1]}\n  start: euler\n  allow_inconsistent: true\n"),
}


@pytest.mark.parametrize("kind", sorted(PAPER_SPECS))
def test_paper_eq20(tmp_path: Path, kind: str) -> None:
    import vigen
    from vigen.build import build

    path = _spec(tmp_path, PAPER_SPECS[kind], name=f"paper_{kind}")
    spec = load_spec(path)
    art = build(path, tmp_path / "gen")
    stepper = vigen.load(tmp_path / "gen" / art.name)
    f = ref.paper_triangle()[0]
    q0 = np.array(spec.initial.positions)  # type: ignore[union-attr]
    v0 = np.array(spec.initial.velocities)  # type: ignore[union-attr]
    steps = 400
    traj = ref.paper_eq20(f, 0.005, q0, v0, steps)
    scale = float(np.max(np.abs(traj)))
    assert np.max(np.abs(stepper.start(q0, v0) - traj[1])) / scale < 1e-12
    one = max(float(np.max(np.abs(stepper.step(traj[k - 1], traj[k]) - traj[k + 1]))) for k in range(1, steps))
    assert one / scale < 1e-12
    r = consistency_report(spec)
    assert not r.consistent
    assert r.scheme_equation == PAPER_EQ


# --------------------------------------------------------------------------------------
# The verdicts and texts below were recorded from the symbolic implementation (sp.expand
# and sp.simplify) that the truncated-series evaluation replaced; they must not change.

RULES = ("left", "right", "midpoint", "trapezoidal", "simpson")


@pytest.mark.slow
@pytest.mark.parametrize("start", ["legendre", "euler"])
@pytest.mark.parametrize("lag", RULES)
@pytest.mark.parametrize("frc", RULES)
def test_every_builtin_pair_unchanged(tmp_path: Path, lag: str, frc: str, start: str) -> None:
    spec = load_spec(_spec(tmp_path, f"  step: 0.005\n  lagrangian: {lag}\n  force: {frc}\n  start: {start}\n"))
    r = consistency_report(spec)
    assert (r.consistent, r.scheme_equation, r.difference, r.leading_power, r.scale) == (True, MODEL_EQ, "0", 1, "1")
    # One-sided force rules are first order, every other pair second (whatever the start).
    assert r.order == (1 if frc in ("left", "right") else 2)
    lead = consistency_of(derive(build_model(spec), spec.discretization.lagrangian, spec.discretization.force),
                          extra_orders=0)
    assert lead.consistent and lead.scheme_equation == MODEL_EQ and lead.order is None


ZERO_WEIGHTS_RAW = (
    "[0] 0 + sum_j (-qddot_i0*w + qddot_j0*w) = 0; [1] 0 + sum_j (-qddot_i1*w + qddot_j1*w) = 0")
ZERO_WEIGHTS_DIFF = (
    "[0] m*qddot_i0 + sum_j (-d**2*q_i0 + d**2*q_j0 + q_i0**3 - 3*q_i0**2*q_j0 + q_i0*q_i1**2 - "
    "2*q_i0*q_i1*q_j1 + 3*q_i0*q_j0**2 + q_i0*q_j1**2 - q_i1**2*q_j0 + 2*q_i1*q_j0*q_j1 - q_j0**3 - "
    "q_j0*q_j1**2 - qddot_i0*w + qddot_j0*w + qdot_i0*w - qdot_j0*w) = 0; [1] m*qddot_i1 + sum_j "
    "(-d**2*q_i1 + d**2*q_j1 + q_i0**2*q_i1 - q_i0**2*q_j1 - 2*q_i0*q_i1*q_j0 + 2*q_i0*q_j0*q_j1 + "
    "q_i1**3 - 3*q_i1**2*q_j1 + q_i1*q_j0**2 + 3*q_i1*q_j1**2 - q_j0**2*q_j1 - q_j1**3 - qddot_i1*w + "
    "qddot_j1*w + qdot_i1*w - qdot_j1*w) = 0")


def test_degenerate_rules_print_the_raw_leading_terms(tmp_path: Path) -> None:
    """Weights summing to 0 everywhere: the h^1 terms cancel, the leading h^2 terms are no
    combination of the model's terms and are printed raw (expanded, being small)."""
    path = _spec(tmp_path, '  step: 0.005\n  lagrangian: {nodes: [0, 1], weights: ["1", "-1"]}\n'
                           '  potential: {nodes: [0, 1], weights: ["1", "-1"]}\n'
                           '  force: {nodes: [0, 1], weights: ["1", "-1"]}\n  allow_inconsistent: true\n')
    system = scheme_for(load_spec(path)).system
    lead = consistency_of(system, extra_orders=0)
    assert not lead.consistent and lead.scheme_equation.startswith("0 = 0") and lead.leading_power == 1
    r = consistency_of(system)
    assert (r.consistent, r.scheme_equation, r.difference, r.order, r.leading_power, r.scale) == (
        False, ZERO_WEIGHTS_RAW, ZERO_WEIGHTS_DIFF, None, 2, "1")
    assert r.notes == ("the scheme's leading equation has no acceleration term: not a second-order equation",
                       "the leading terms are not a combination of the model's terms; printed raw")


EXPRESSION_EQS = {
    "barrier_triangle.yaml": ("m qddot_i = -sum_j dV_ij/dq_i [V = (dot(r, r) - d**2)**2/4 + k/dot(r, r)] + "
                              "sum_j f_ij [f = -c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)]"),
    "readme_expr.yaml": ("d/dt dL_i/dv [L_i = m*dot(v, v)/2 - m*g*q[1]] = dL_i/dq [L_i = m*dot(v, v)/2 - "
                         "m*g*q[1]] + F_i [F = -b*v] - sum_j dV_ij/dq_i [V = (dot(r, r) - d**2)**2/4 + "
                         "k/dot(r, r)] + sum_j f_ij [f = -c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)]"),
    "pentagon_mixed.yaml": MODEL_EQ,
    "tetra3d.yaml": MODEL_EQ,
}


@pytest.mark.parametrize("name", sorted(EXPRESSION_EQS))
def test_expression_models_unchanged(name: str) -> None:
    path = EXAMPLES / name if (EXAMPLES / name).exists() else SPECS / name
    r = consistency_report(load_spec(path))
    assert (r.consistent, r.scheme_equation, r.difference, r.order, r.scale, r.notes) == (
        True, EXPRESSION_EQS[name], "0", 2, "1", ())
