"""The C wrapper honours the status of every C function (momentum, energy, residual)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build
from vigen.errors import StepFailure

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def c_stepper(tmp_path_factory: pytest.TempPathFactory) -> vigen.Stepper:
    out = tmp_path_factory.mktemp("cstatus")
    build(ROOT / "examples" / "paper_triangle.yaml", out)
    return vigen.load(out / "paper_triangle", "c")


def test_finite_inputs_whose_results_overflow_fail_in_c(c_stepper: vigen.Stepper) -> None:
    """Finite states whose momentum or energy overflow: the C status, not a silent inf."""
    raw = c_stepper.module  # the ctypes wrapper itself, below the protocol's own checks
    big = np.array([[1e120, 0.0], [0.0, 1e120], [-1e120, 0.0]])
    for call in (lambda: raw.momentum(big, big * 1.5), lambda: raw.energy(big, big * 1.5),
                 lambda: raw.energy_discrete(big, big * 1.5), lambda: raw.energy_paper(big, big * 1.5),
                 lambda: raw.residual(big, big * 1.5, big * 2.0)):
        with pytest.raises(StepFailure, match="C status 1"):
            call()
    # The same through the protocol.
    with pytest.raises(StepFailure):
        c_stepper.momentum(big, big * 1.5)


def test_ordinary_results_pass(c_stepper: vigen.Stepper) -> None:
    q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
    traj = c_stepper.simulate(q0, np.zeros((3, 2)), 3)
    assert np.all(np.isfinite(c_stepper.momentum(traj[0], traj[1])))
    assert np.max(np.abs(c_stepper.residual(traj[0], traj[1], traj[2]))) < 1e-9
