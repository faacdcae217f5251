"""Measured convergence order of generated steppers against DOP853 (docs/math.md section 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import EXAMPLES, build_and_load
from vigen import reference as ref

STEPS_H = [0.005, 0.0025, 0.00125, 0.000625]
T = 10.0


@pytest.fixture(scope="module")
def exact_triangle():  # type: ignore[no-untyped-def]
    f, q0, v0 = ref.paper_triangle()
    return ref.exact_solution(f, q0, v0, T), q0, v0


def _errors(tmp_path: Path, start: str, exact) -> list[float]:  # type: ignore[no-untyped-def]
    sol, q0, v0 = exact
    errors = []
    text = (EXAMPLES / "paper_triangle.yaml").read_text().replace("start: legendre", f"start: {start}")
    for h in STEPS_H:
        path = tmp_path / f"tri_{start}_{h}.yaml"
        path.write_text(text.replace("step: 0.005", f"step: {h}").replace("name: paper_triangle", "name: tri"))
        stepper, spec = build_and_load(path, tmp_path / f"out_{h}")
        steps = round(T / h)
        traj = stepper.simulate(q0, v0, steps)
        errors.append(float(np.max(np.linalg.norm(traj - sol(np.arange(steps + 1) * h), axis=2))))
    return errors


def _slopes(errors: list[float]) -> list[float]:
    return [float(np.log2(a / b)) for a, b in zip(errors, errors[1:])]


@pytest.mark.parametrize(("start", "expected", "figures"), [
    ("legendre", 2, [2.78, 0.53, 0.125, 0.031]),
    ("euler", 1, [3.40, 1.69, 0.74, 0.33]),
], ids=["legendre", "euler"])
@pytest.mark.slow
def test_measured_order(tmp_path: Path, exact_triangle, start: str, expected: int,  # type: ignore[no-untyped-def]
                        figures: list[float]) -> None:
    errors = _errors(tmp_path, start, exact_triangle)
    # docs/math.md section 5 figures (max position error over the run), to about 5 %.
    for got, want in zip(errors, figures):
        assert abs(got - want) / want < 0.06, (errors, figures)
    # Asymptotic order from the two finest pairs (the coarsest is still pre-asymptotic).
    slopes = _slopes(errors)
    assert all(abs(s - expected) < 0.35 for s in slopes[1:]), slopes
    stepper_order = build_and_load(tmp_path / f"tri_{start}_0.005.yaml", tmp_path / "o")[0].ORDER
    assert stepper_order == expected
