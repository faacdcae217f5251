"""The build's own numeric check, before anything is written.

``vigen build`` must never write a stepper that ``vigen check`` would fail. Before the
folder is swapped in, :func:`self_check` runs the generated files from a private
temporary folder:

- the Python module for a few steps from the spec's initial data (or a fixed
  pseudo-random configuration), and the hand-written reference's forced DEL residual
  ``p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1})`` along that trajectory, which must vanish to
  round-off relative to the momenta (the reference is written from the spec's numbers,
  not from the plan, so a name or a parameter bound to the wrong value shows here);
- the compiled C, when there is a C file and a compiler, against the Python module
  step for step (the library lands in the compile cache, so a later load reuses it);
  with run-time parameters, again at values moved off the defaults, through the C
  init and the module's ``set_params``.

A disagreement is a vigen bug, reported as :class:`~vigen.errors.VigenError` (exit 1)
with nothing written.
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CheckFailure, CompilerNotFound, StepFailure, VigenError
from .fsio import private_temp_folder
from .runtime import load_python_module
from .spec_model import Spec

STEPS = 12
"""Steps of the self check (enough to exercise start, step and the solve)."""
RESIDUAL_TOL = 1e-8
C_TOL = 1e-9
"""Agreement expected of a well-conditioned model (relative)."""
WRONG = 1e-6
"""Disagreement that is a wrong stepper, not round-off: a name bound to the wrong value or a
misprinted kernel is off by O(1) (0.25 .. 18 in the cases found). Between the two bounds the
model is ill-conditioned (huge terms that cancel, Newton at its tolerance); the build
writes the stepper and says so."""


ITERATION_SLACK = 10.0
"""A stepper that iterates (a Newton solve, a composed stepper's momentum iteration) stops at
newton.tolerance: two correct ones then differ by up to about that, so the bound of a wrong one
is at least ITERATION_SLACK times the tolerance (docs/math.md section 12.3)."""


def iteration_slack(spec: Spec, module: Any) -> float:
    """How far a correct stepper may be from the exact solution of its equations:
    :data:`ITERATION_SLACK` times newton.tolerance where the stepper iterates, else 0."""
    d = spec.discretization
    iterates = getattr(module, "SCHEME", "") == "implicit" or d.composition is not None or d.galerkin is not None
    return ITERATION_SLACK * d.newton.tolerance if iterates else 0.0


def wrong_bound(spec: Spec, module: Any) -> float:
    """The disagreement above which a stepper is wrong: :data:`WRONG`, or the
    :func:`iteration_slack` of a loose Newton tolerance."""
    return max(WRONG, iteration_slack(spec, module))


def _why(spec: Spec, wrong: float) -> str:
    """What a disagreement between the bounds means (``wrong`` from :func:`wrong_bound`)."""
    if wrong > WRONG:
        return (f"newton.tolerance {spec.discretization.newton.tolerance:g} stops the iterations there, or an "
                "ill-conditioned model")
    return "an ill-conditioned model"


def _trajectory(module: Any, q0: np.ndarray, v0: np.ndarray) -> np.ndarray | StepFailure:
    """The first steps from (q0, v0), or what was computed before a failure but its last state
    when that leaves at least three states (enough to check); else the failure itself. The last
    state is left out as ``vigen check`` leaves it out: it is where the model starts to blow up,
    where a stage's equations may have two nearby solutions (a fold: the solve after it fails),
    and two correct solvers may pick either."""
    try:
        return np.asarray(module.simulate(q0, v0, STEPS))
    except StepFailure as failure:  # the spec's initial data blow up: check what was computed
        traj = getattr(failure, "trajectory", None)
        return failure if traj is None or len(traj) < 4 else np.asarray(traj)[:-1]


def unverifiable(spec: Spec, failure: StepFailure) -> str:
    """The note of a stepper whose first steps from the initial data fail (a model or data that
    overflow there, a Newton solve that cannot start): its numbers cannot be checked there, by the
    build's self check or by ``vigen check``, which say so in the same words and do not fail."""
    where = "the spec's initial data" if spec.initial is not None else \
        "the check's own initial data (the spec has no initial:)"
    advice = ("give initial: positions and velocities where the model's forces, paths and potentials are "
              "finite to have it checked")
    cap = spec.discretization.newton.max_iterations
    if failure.iterations is not None and failure.iterations >= cap:
        # a solve stopped by its cap, not a model that blows up
        advice = f"discretization.newton.max_iterations is {cap}: raise it to have the stepper checked"
    return f"not verified: from {where} the first steps fail ({failure}); {advice}"


@contextmanager
def quiet_numbers() -> Iterator[None]:
    """No floating-point warnings while a check runs: an overflow along the initial data is a
    result the check reports (a StepFailure, a gap), not noise for the user's terminal."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def self_check(spec: Spec, files: dict[str, bytes]) -> list[str]:
    with quiet_numbers():
        return _self_check(spec, files)


def _self_check(spec: Spec, files: dict[str, bytes]) -> list[str]:
    """Check the generated ``files`` of ``spec`` numerically (module docstring).

    Returns notes (what could not be checked, e.g. no C compiler); raises VigenError on
    a wrong stepper.
    """
    from .verify import against, initial_data, reference_integrator, relative_residual

    notes: list[str] = []
    name = spec.name
    q0, v0 = initial_data(spec)
    # Below a private folder that a later run removes if this one is killed.
    with tempfile.TemporaryDirectory(prefix="check-", dir=private_temp_folder("selfcheck")) as tmp:
        folder = Path(tmp) / name
        folder.mkdir()
        for fname, data in files.items():
            (folder / fname).write_bytes(data)
        module = load_python_module(folder / f"{name}.py")
        traj = _trajectory(module, q0, v0)
        if isinstance(traj, StepFailure):
            return [f"self check {unverifiable(spec, traj)}"]
        if len(traj) < STEPS + 1:
            notes.append(f"self check on the first {len(traj) - 1} steps only: step {len(traj) + 1} fails from the "
                         "initial data (the model blows up there; the step before it is not compared either)")
        d = spec.discretization
        wrong = wrong_bound(spec, module)
        # (a Galerkin spec's rules are its quadrature in decimals: its reference is its own)
        comparable = d.galerkin is not None or (d.potential_rule == d.lagrangian and d.lagrangian.consistent)
        if comparable:
            try:
                ref = reference_integrator(spec)
            except CheckFailure as exc:
                ref = None
                notes.append(f"no reference residual: {exc}")
            if ref is not None:
                # Relative to the terms that cancel in the residual, not only to p (a composed or Galerkin
                # reference: its own trajectory from the same initial data).
                worst = relative_residual(ref, traj, v0)
                if RESIDUAL_TOL < worst <= wrong:
                    notes.append(f"the reference's DEL residual along the Python stepper is {worst:.1e} (relative), "
                                 f"above {RESIDUAL_TOL}: {_why(spec, wrong)}; results carry that error")
                elif not worst <= wrong:
                    raise VigenError(
                        f"{name}: internal error: the generated Python stepper does not satisfy the reference's "
                        f"discrete Euler-Lagrange equations (relative residual {worst:.3e} > {wrong:g}); "
                        "nothing was written. Please report this spec.")
        if f"{name}.c" in files:
            from .backends.c.runtime import load_c

            try:
                c = load_c(folder, {"name": name})
            except CompilerNotFound as exc:
                notes.append(f"C stepper not compiled for the self check: {exc}")
                return notes
            # Step by step from the Python states: round-off is not amplified over the run.
            try:
                diff = max(against(c, traj, q0, v0)) / (1.0 + float(np.max(np.abs(traj))))
            except StepFailure as exc:
                diff = _both_fail(name, module, c, traj, q0, v0, exc, notes)
            if C_TOL < diff <= wrong and (d.composition is not None or d.galerkin is not None):
                # the trajectory is the momentum form's, step() the position form's (docs/math.md 12.3)
                notes.append(f"the C stepper's step() from the Python trajectory's states differs from it by "
                             f"{diff:.1e} (relative), above {C_TOL}: {_why(spec, wrong)}")
            elif C_TOL < diff <= wrong:
                notes.append(f"the C and Python steppers differ by {diff:.1e} per step (relative), above "
                             f"{C_TOL}: {_why(spec, wrong)}")
            elif not diff <= wrong:
                raise VigenError(f"{name}: internal error: the generated C and Python steppers differ by "
                                 f"{diff:.3e} (relative) in one step; nothing was written")
            notes += _runtime_check(name, module, c, folder, q0, v0, wrong)
    return notes


def _moved(value: Any) -> Any:
    """A run-time value moved off its default, inside its range (a step shortened, others
    scaled up), so the init path is run at values no table holds."""
    if isinstance(value, float):
        return 0.9 * value
    return np.asarray(value, dtype=np.float64) * 1.1


def _runtime_check(name: str, module: Any, c: Any, folder: Path, q0: np.ndarray, v0: np.ndarray,
                   wrong: float = WRONG) -> list[str]:
    """With run-time parameters: the C init and the Python set_params at moved values
    (:func:`_moved`) must step alike, as at the defaults (the folded tables hide a wrong
    init; this does not)."""
    from .verify import against

    names = tuple(getattr(module, "PARAMS", ()))
    if not names:
        return []
    values = {k: _moved(v) for k, v in module.params().items()}
    try:
        other = load_python_module(folder / f"{name}.py")
        other.set_params(**values)
        c_other = c.with_params(values)
    except ValueError as exc:  # e.g. B singular at the moved values: nothing to compare there
        return [f"self check of run-time parameters skipped at moved values: {exc}"]
    traj = _trajectory(other, q0, v0)
    if isinstance(traj, StepFailure):
        return ["self check of run-time parameters skipped: the initial data fail at moved values"]
    notes: list[str] = []
    try:
        diff = max(against(c_other, traj, q0, v0)) / (1.0 + float(np.max(np.abs(traj))))
    except StepFailure as exc:
        diff = _both_fail(name, other, c_other, traj, q0, v0, exc, notes, " at run-time values")
    if not diff <= wrong:
        raise VigenError(f"{name}: internal error: at run-time values the generated C and Python steppers differ "
                         f"by {diff:.3e} (relative) in one step; nothing was written")
    return notes


def _both_fail(name: str, module: Any, c: Any, traj: np.ndarray, q0: np.ndarray, v0: np.ndarray,
               failure: StepFailure, notes: list[str], where: str = "") -> float:
    """The C step failed at a state of the Python trajectory: a vigen bug (VigenError) unless the
    Python module's own step fails there too, as a composed stepper's position form does when
    its momentum iteration cannot converge within newton.max_iterations (docs/math.md section
    12.3; the trajectory, in momentum form, needs no such solve). Then a note, and the
    disagreement of the states before it and of the start."""
    from .verify import against, at

    k = failure.step - 1  # step() computed q_{k+1} from (traj[k-1], traj[k])
    own: StepFailure | None = None
    if 1 <= k < len(traj):
        try:
            module.step(traj[k - 1], traj[k], **at(module, k * float(module.STEP)))
        except StepFailure as exc:
            own = exc
    if own is None:
        raise VigenError(f"{name}: internal error: the generated C stepper fails{where} where the Python one does "
                         f"not ({failure}); nothing was written") from failure
    notes.append(f"self check{where}: the C and Python steppers' step both fail at q_{k + 1} ({own}); compared "
                 "before it")
    before = traj[:k + 1] if k >= 2 else traj[:2]
    return max(against(c, before, q0, v0)) / (1.0 + float(np.max(np.abs(traj))))
