"""Generated Python steppers against the hand-written reference, in numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import EXAMPLES, SPECS, build_and_load, initial, rel
from vigen import reference as ref
from vigen.verify import formation_of

EXPLICIT_SPECS = [EXAMPLES / "paper_triangle.yaml", SPECS / "tetra3d.yaml", SPECS / "pentagon_mixed.yaml",
                  SPECS / "pentagon_local.yaml"]


def _reference(spec, q0, v0, steps, start="legendre"):  # type: ignore[no-untyped-def]
    f = formation_of(spec)
    h = spec.discretization.step
    if spec.discretization.force.name == "right":
        return ref.vi_trapezoidal_right(f, h, q0, v0, steps, start=start)
    return ref.vi_trapezoidal(f, h, q0, v0, steps, start=start)


@pytest.mark.slow
@pytest.mark.parametrize("spec_path", EXPLICIT_SPECS, ids=lambda p: p.stem)
def test_matches_handwritten_reference(spec_path: Path, tmp_path: Path) -> None:
    stepper, spec = build_and_load(spec_path, tmp_path)
    q0, v0 = initial(spec)
    steps = 2000
    traj_ref = _reference(spec, q0, v0, steps)
    scale = np.max(np.abs(traj_ref))
    # One step at a time along the reference trajectory: agreement to round-off.
    assert np.max(np.abs(stepper.start(q0, v0) - traj_ref[1])) / scale < 1e-12
    worst = max(np.max(np.abs(stepper.step(traj_ref[k - 1], traj_ref[k]) - traj_ref[k + 1]))
                for k in range(1, steps))
    assert worst / scale < 1e-12
    # Whole trajectories: round-off is amplified by the transient, still far below 1e-8.
    assert rel(stepper.simulate(q0, v0, steps), traj_ref) < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("spec_path", EXPLICIT_SPECS, ids=lambda p: p.stem)
def test_momentum_is_conserved(spec_path: Path, tmp_path: Path) -> None:
    stepper, spec = build_and_load(spec_path, tmp_path)
    q0, v0 = initial(spec)
    traj = stepper.simulate(q0, v0, 2000)
    p = np.array([stepper.momentum(traj[k - 1], traj[k]) for k in range(1, 2001)])
    totals = p.sum(axis=1)
    scale = np.max(np.abs(p))
    assert np.max(np.abs(totals - totals[0])) / scale < 1e-11
    # p_0^+ of the Legendre start is M v_0: the discrete momentum starts where the continuous one does.
    m = np.array(spec.masses)[:, None]
    assert np.allclose(totals[0], (m * v0).sum(axis=0), rtol=0, atol=1e-9 * scale)


def test_euler_start_is_the_paper_start(tmp_path: Path) -> None:
    text = (EXAMPLES / "paper_triangle.yaml").read_text().replace("start: legendre", "start: euler")
    spec_path = tmp_path / "euler.yaml"
    spec_path.write_text(text)
    stepper, spec = build_and_load(spec_path, tmp_path / "out")
    q0, v0 = initial(spec)
    assert np.array_equal(stepper.start(q0, v0), q0 + spec.discretization.step * v0)
    assert rel(stepper.simulate(q0, v0, 500), _reference(spec, q0, v0, 500, start="euler")) < 1e-10


def test_energy_matches_reference_and_decays(tmp_path: Path) -> None:
    stepper, spec = build_and_load(EXAMPLES / "paper_triangle.yaml", tmp_path)
    q0, v0 = initial(spec)
    traj = stepper.simulate(q0, v0, 2000)
    integ = ref.ResidualVI.from_formation(formation_of(spec), spec.discretization.step)
    e = np.array([stepper.energy(traj[k], traj[k + 1]) for k in range(2000)])
    e_ref = np.array([integ.energy(traj[k], traj[k + 1]) for k in range(2000)])
    assert rel(e, e_ref) < 1e-12
    total = e.sum(axis=1)
    assert total[-1] < 0.01 * total[0]  # dissipated by the consensus force
    assert np.all(np.diff(total[200:]) < 1e-9 * total[0])  # monotone once the transient is over


def test_bad_state_shapes_and_nonfinite(tmp_path: Path) -> None:
    from vigen.errors import StepFailure

    stepper, spec = build_and_load(EXAMPLES / "paper_triangle.yaml", tmp_path)
    q0, v0 = initial(spec)
    with pytest.raises(ValueError, match="shape"):
        stepper.start(q0[:2], v0)
    bad = q0.copy()
    bad[1, 0] = np.nan
    with pytest.raises(StepFailure) as info:
        stepper.simulate(bad, v0, 10)
    assert info.value.step == 1
    assert info.value.trajectory.shape == (1, 3, 2)  # type: ignore[attr-defined]


@pytest.mark.slow
@pytest.mark.parametrize("spec_path", EXPLICIT_SPECS, ids=lambda p: p.stem)
def test_scalar_step_equals_vectorized_step(spec_path: Path, tmp_path: Path) -> None:
    """Small formations step on plain floats; the vectorized kernels give the same numbers."""
    stepper, spec = build_and_load(spec_path, tmp_path)
    m = stepper.module
    assert hasattr(m, "_step_flat")  # these formations are small enough to be unrolled
    q0, v0 = initial(spec)
    traj = stepper.simulate(q0, v0, 300)
    for k in (1, 50, 299):
        vectorized = traj[k] + m._solve(m._step_rhs(traj[k - 1], traj[k]))
        assert np.max(np.abs(m._advance(traj[k - 1], traj[k], k + 1) - vectorized)) <= 1e-13 * np.max(np.abs(traj))


def test_scalar_step_reports_float_overflow(tmp_path: Path) -> None:
    """Python floats raise OverflowError where numpy gives inf: still a StepFailure, never a crash."""
    from vigen.errors import StepFailure

    stepper, spec = build_and_load(EXAMPLES / "paper_triangle.yaml", tmp_path)
    q0, v0 = initial(spec)
    with pytest.raises(StepFailure) as info:
        stepper.simulate(q0 * 1e120, v0, 5)
    assert info.value.step >= 1


def test_generated_python_lines_stay_under_100_characters() -> None:
    """Generated code is read by reviewers: lines stay under about 100 characters."""
    root = Path(__file__).resolve().parent.parent / "generated"
    long = [f"{p.name}:{n}" for p in sorted(root.glob("*/*.py"))
            for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if len(line) > 100]
    assert not long, long
