"""``vigen consistency``: the Taylor expansion of the DEL residual names the continuous equation."""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tests.helpers import EXAMPLES
from vigen import reference as ref
from vigen.consistency import consistency_of, consistency_report
from vigen.discrete import derive
from vigen.model import build_model
from vigen.quadrature import builtin, custom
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
