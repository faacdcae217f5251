"""``vigen check``'s test of a C stepper's sweep kernel (docs/contract.md section 4.6).

Runs ``<name>_sweep`` of the embedded library (no OpenMP, the flags of section 4.5) on a
few runs around the spec's initial data and requires, run by run: the state where it
stopped equal to ``simulate_batch`` for ``steps_run`` steps (bit for bit: the lanes do the
step's operations), ``v_final`` the backward difference there, and ``steps_run`` and the
outcome those of the rule written out in numpy (:mod:`vigen.sweep_rule`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .spec_model import Spec
from .sweep_rule import DIVERGED, reference_outcome


@dataclass(frozen=True)
class SweepReport:
    name: str
    runs: int
    problems: tuple[str, ...]

    def ok(self) -> bool:
        return not self.problems

    def line(self) -> str:
        state = "agree" if self.ok() else f"{len(self.problems)} disagreements"
        return f"{self.name} [c sweep]: {self.runs} runs, states, stops and outcomes {state} with the rule"


def sweep_report(folder: Path, spec: Spec, runs: int = 40, steps: int = 1500, seed: int = 3) -> SweepReport | None:
    """The report, or None when the stepper has no sweep to test (no edges, no initial data, a
    composed stepper: docs/math.md section 12)."""
    from .backends.c.sweep import sweep_kernel

    if not spec.edges or spec.initial is None or spec.discretization.composition is not None or \
            spec.discretization.galerkin is not None:
        return None
    name = spec.name
    kernel = sweep_kernel(folder, name)  # the embedded library (contract 4.5 flags, no OpenMP)
    stepper = kernel.stepper
    rng = np.random.default_rng(seed)
    q = np.asarray(spec.initial.positions, dtype=np.float64)
    v = np.asarray(spec.initial.velocities, dtype=np.float64)
    if spec.potential.kind == "distance":
        d = [float(x) for x in spec.potential.distances]
    else:  # no target in the model: the initial edge lengths serve
        d = [float(np.linalg.norm(q[i] - q[j])) or 1.0 for i, j in spec.edges]
    scale = max(d)
    # Runs meant to end in different ways: around the initial data (settle), collinear at
    # rest (an equilibrium that is not the target, in dimension >= 2), blown up (diverged
    # by the bound), and wide random ones.
    q0s = q + 0.3 * scale * rng.uniform(-1, 1, (runs,) + q.shape)
    v0s = v + 0.3 * rng.uniform(-1, 1, (runs,) + v.shape)
    q0s[0], v0s[0] = q, v
    line = np.zeros_like(q)
    line[:, 0] = scale * np.arange(len(q))
    q0s[1:4], v0s[1:4] = line, 0.0
    q0s[4:7] = 10.0 * q0s[4:7]
    q0s[runs // 2:] = q + 2.0 * scale * rng.uniform(-1, 1, (runs - runs // 2,) + q.shape)
    h = float(stepper.STEP)
    # Tolerances and a bound such that runs end in several ways within the steps tested; K = 37 puts
    # checks off the horizon's multiple, so the final check is exercised too.
    k_every, shape_tol, speed_tol, bound = 37, 0.05, 0.05, 3.0
    problems: list[str] = []
    targets = np.asarray(d)
    for early in (True, False):
        res = kernel.run(np.ascontiguousarray(q0s), np.ascontiguousarray(v0s), None, targets, 0, steps=steps,
                         early_exit=early, threads=1, check_every=k_every, shape_tol=shape_tol,
                         speed_tol=speed_tol, bound=bound)
        for b in range(runs):
            try:
                traj = stepper.simulate(q0s[b], v0s[b], steps)
            except Exception:  # a run the stepper itself refuses: the kernel must say diverged or failed
                if int(res.outcome[b]) < DIVERGED:
                    problems.append(f"run {b}: the stepper fails, the sweep says outcome {int(res.outcome[b])}")
                continue
            want_k, want = reference_outcome(traj, spec.edges, d, h, k_every, early, shape_tol, speed_tol, bound)
            k = int(res.steps_run[b])
            if (k, int(res.outcome[b])) != (want_k, want):
                problems.append(f"run {b} (early exit {early}): stopped at {k} as {int(res.outcome[b])}, the rule "
                                f"says {want_k} as {want}")
                continue
            if not np.array_equal(res.q_final[b], traj[k]):
                problems.append(f"run {b}: q_final differs from simulate's q_{k}")
            if not np.array_equal(res.v_final[b], (traj[k] - traj[k - 1]) / h):
                problems.append(f"run {b}: v_final is not (q_k - q_(k-1)) / h")
    return SweepReport(name, 2 * runs, tuple(problems))
