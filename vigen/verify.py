"""Check a generated stepper against the hand-written reference, in numbers.

The reference (:mod:`vigen.reference`) is written by hand from docs/math.md: it does not
use the SymPy derivation. For the built-in model it is the reference's own
:class:`~vigen.reference.Formation`; for expression-valued models the continuous
gradients come from the parsed expressions (the discrete mechanics is still the
reference's own), so the derivation of the discrete equations is checked either way.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import reference as ref
from .errors import StepFailure
from .reference_compose import ComposedVI, GalerkinVI, _MomentumForm
from .runtime import Stepper
from .spec_model import Spec

Array = NDArray[np.float64]
Reference = ref.ResidualVI | ComposedVI | GalerkinVI
"""The reference of a spec: the base integrator, or its composition."""


@dataclass(frozen=True)
class Report:
    """Measured agreement of a stepper with the reference over ``steps`` steps.

    ``one_step``: max over k of |step(q_{k-1}, q_k) - q_{k+1}| / max|q| along the
    reference trajectory (no amplification of round-off), and of the relative gaps of the
    stepper's momentum, residual and energies from the reference's (:func:`functions_gap`);
    ``start``: the same for q_1; ``trajectory``: max relative difference of the whole
    simulated trajectory; ``momentum_drift``: max |sum_i p_k,i - sum_i p_1,i| over the
    largest sum_i |p_k,i| (the scale of the sum's round-off, which grows with the number
    of agents) of the stepper's own trajectory (None when external forces act).

    For a formation too large for the reference's dense Newton (:data:`REFERENCE_MAX_UNKNOWNS`)
    ``one_step`` is the reference's DEL residual along the stepper's trajectory (relative to
    the terms that cancel in it), ``start`` that of the start, and ``trajectory`` None
    (shown n/a): the reference's equations are checked, not its integrator's states.
    """

    name: str
    backend: str
    steps: int
    one_step: float
    start: float
    trajectory: float | None
    momentum_drift: float | None
    slack: float = 0.0
    """A wider bound for every figure of a stepper whose iterations stop at a loose newton.tolerance
    (:func:`~vigen.selfcheck.iteration_slack`) or whose position form's round-off is larger at a
    tiny step (:func:`~vigen.check.position_form_floor`); 0 for none."""

    def ok(self, one_step_tol: float = 1e-10, trajectory_tol: float = 1e-8,
           momentum_tol: float = 1e-10) -> bool:
        one_step_tol, trajectory_tol = max(one_step_tol, self.slack), max(trajectory_tol, self.slack)
        momentum_tol = max(momentum_tol, self.slack)
        good = self.one_step <= one_step_tol and self.start <= one_step_tol and (
            self.trajectory is None or self.trajectory <= trajectory_tol)
        return good and (self.momentum_drift is None or self.momentum_drift <= momentum_tol)

    def line(self) -> str:
        mom = "n/a" if self.momentum_drift is None else f"{self.momentum_drift:.1e}"
        whole = "n/a" if self.trajectory is None else f"{self.trajectory:.1e}"
        within = (f" (checked within {self.slack:.1e}: newton.tolerance or the position form's round-off at this "
                  "step)") if self.slack > 1e-10 else ""
        return (f"{self.name} [{self.backend}]: {self.steps} steps, one-step {self.one_step:.1e}, "
                f"start {self.start:.1e}, trajectory {whole}, momentum drift {mom}{within}")


def formation_of(spec: Spec) -> ref.Formation:
    """The reference's model for a spec with the built-in potential and force."""
    m = len(spec.edges)
    pot, frc = spec.potential, spec.force
    d = pot.distances if pot.kind == "distance" else (1.0,) * m
    w = frc.gains if frc.kind == "consensus" else (1.0,) * m
    mu = pot.mismatch if pot.kind == "distance" else None
    return ref.Formation.build(spec.masses, np.array(spec.edges, dtype=np.int64).reshape(-1, 2), d, w,
                               spec.dimension, distances_ji=pot.distances_ji if pot.kind == "distance" else None,
                               mismatch_ij=None if mu is None else mu[0], mismatch_ji=None if mu is None else mu[1],
                               gains_ji=frc.gains_ji if frc.kind == "consensus" else None)


def reference_integrator(spec: Spec) -> Reference:
    """The hand-written residual-based integrator with the spec's model and rules, composed as the
    spec composes it (:class:`~vigen.reference_compose.ComposedVI`), or the Galerkin one
    (:class:`~vigen.reference_compose.GalerkinVI`)."""
    base = _base_integrator(spec)
    d = spec.discretization
    if d.galerkin is not None:
        return GalerkinVI(base, d.galerkin.family, d.galerkin.degree, d.galerkin.force)
    return base if d.composition is None else ComposedVI(base, d.composition)


def _base_integrator(spec: Spec) -> ref.ResidualVI:
    d = spec.discretization
    builtin = spec.potential.kind in ("distance", "none") and spec.force.kind in ("consensus", "none")
    # (an agent Lagrangian m|v|^2/2 - U(q) goes through expression_callables as U)
    if builtin and spec.agent_force is None and spec.lagrangian is None:
        f = formation_of(spec)
        zero = np.zeros((spec.agents, spec.dimension))

        def grad_v(q: Array) -> Array:
            return f.grad_potential(q) if spec.potential.kind == "distance" else zero.copy()

        def hess_v(q: Array) -> Array:
            return f.hess_potential(q) if spec.potential.kind == "distance" else np.zeros((q.size, q.size))

        consensus = spec.force.kind == "consensus"
        # The ends' targets of a distance potential leave a remainder force (Formation.remainder).
        remainder = spec.potential.kind == "distance" and bool(np.any(f.targets[0] != f.targets[1]))

        def force(q: Array, v: Array) -> Array:
            out = f.consensus_force(v) if consensus else zero.copy()
            return out + f.remainder(q) if remainder else out

        def force_jac(q: Array, v: Array) -> tuple[Array, Array]:
            fq, fv = f.force_jac(q, v)
            return (fq if remainder else np.zeros_like(fq)), (fv if consensus else np.zeros_like(fv))

        def agent_potential(q: Array) -> Array:
            return f.agent_potential(q) if spec.potential.kind == "distance" else np.zeros(spec.agents)

        return ref.ResidualVI(np.asarray(spec.masses, dtype=np.float64), grad_v, force, float(d.step),
                              d.lagrangian, d.force, hess_V=hess_v, force_jac=force_jac,
                              agent_potential=agent_potential, **_leaders(spec))
    from .reference_expr import expression_callables, time_dependent

    grad_v2, force2 = expression_callables(spec)
    return ref.ResidualVI(np.asarray(spec.masses, dtype=np.float64), grad_v2, force2, float(d.step),
                          d.lagrangian, d.force, time_dependent=time_dependent(spec), **_leaders(spec))


def _leaders(spec: Spec) -> dict[str, Any]:
    """The reference's prescribed agents: a velocity v gives q_i + h v each step, a path its
    expressions (parsed by the whitelist parser, evaluated by numpy) at t."""
    if not spec.leaders:
        return {}
    from .reference_expr import path_functions

    h = float(spec.discretization.step)
    velocity = {x.agent: np.asarray(x.velocity, dtype=np.float64) for x in spec.leaders if x.velocity is not None}
    paths = path_functions(spec)

    def prescribed(i: int, t: float, q_i: Array) -> Array:
        if i in velocity:
            return np.asarray(q_i + h * velocity[i], dtype=np.float64)
        return paths[i](t)

    return {"leaders": tuple(x.agent for x in spec.leaders), "prescribed": prescribed}


def initial_data(spec: Spec, seed: int = 7) -> tuple[Array, Array]:
    """The spec's initial data, or a fixed pseudo-random configuration when it has none."""
    if spec.initial is not None:
        return (np.array(spec.initial.positions, dtype=np.float64),
                np.array(spec.initial.velocities, dtype=np.float64))
    q0, v0 = _random_initial(spec, seed)
    return _on_prescription(spec, q0, v0)


def _on_prescription(spec: Spec, q0: Array, v0: Array) -> tuple[Array, Array]:
    """(q0, v0) with each prescribed agent on its prescription at t = 0: a path's position, a
    prescribed velocity."""
    if not spec.leaders:
        return q0, v0
    from .reference_expr import path_functions

    paths = path_functions(spec)
    for x in spec.leaders:
        if x.velocity is not None:
            v0[x.agent] = x.velocity
        else:
            q0[x.agent] = paths[x.agent](0.0)
    return q0, v0


def _random_initial(spec: Spec, seed: int) -> tuple[Array, Array]:
    rng = np.random.default_rng(seed)
    scale = max(spec.potential.distances) if spec.potential.distances else 1.0
    q0 = rng.normal(size=(spec.agents, spec.dimension)) * scale
    v0 = rng.normal(size=(spec.agents, spec.dimension))
    return q0, v0


def at(stepper: Any, t: float) -> dict[str, float]:
    """``{"t": t}`` for a time-dependent stepper, else nothing: what a call at time t passes
    (a stepper object of another kind, a test's double, need not take the keyword)."""
    return {"t": t} if getattr(stepper, "TIME_DEPENDENT", False) else {}


def against(stepper: Any, traj: Array, q0: Array, v0: Array) -> tuple[float, float]:
    """max over k of |step(traj[k-1], traj[k]) - traj[k+1]|, and |start(q0, v0) - traj[1]|:
    one step at a time from the given states, so round-off is not amplified."""
    one = 0.0
    h = float(stepper.STEP)
    for k in range(1, len(traj) - 1):
        try:
            got = stepper.step(traj[k - 1], traj[k], **at(stepper, k * h))
        except StepFailure as exc:  # name the state it failed on, so that a check can stop before it
            raise StepFailure(f"{exc} (computing q_{k + 1})", step=k + 1) from None
        one = max(one, float(np.max(np.abs(got - traj[k + 1]))))
    return one, float(np.max(np.abs(stepper.start(q0, v0) - traj[1])))


REFERENCE_MAX_UNKNOWNS = 1200
"""Above this s*n the reference integrator (dense Newton matrices, (s n)^2 numbers) is not
run; :func:`verify` checks the reference's residual along the stepper instead."""


def conserves_momentum(spec: Spec) -> bool:
    """Whether the spec's total momentum is conserved: no agent force or agent Lagrangian
    (external forces may act), every edge the same at both ends (a directed edge's forces on
    i and j do not cancel, docs/math.md section 10) and no prescribed agent (section 11)."""
    return (spec.agent_force is None and spec.lagrangian is None and not spec.potential.directed
            and not spec.force.directed and not spec.leaders)


def _drift(stepper: Stepper, traj: Array, steps: int) -> float:
    moms = [stepper.momentum(traj[k - 1], traj[k], **at(stepper, k * stepper.STEP)) for k in range(1, steps + 1)]
    totals = np.array([p.sum(axis=0) for p in moms])
    pscale = max(1.0, max(float(np.max(np.abs(p).sum(axis=0))) for p in moms))
    return float(np.max(np.abs(totals - totals[0]))) / pscale


def residual_scale(integ: Reference, a: Array, b: Array, c: Array) -> float:
    """1 + the largest of the terms that cancel in the DEL residual at (a, b, c): the scale
    a residual is relative to (not only p, which can be small where the terms are not)."""
    terms = [integ.D2_Ld(a, b), integ.D1_Ld(b, c), integ.Fd_plus(a, b), integ.Fd_minus(b, c)]
    return 1.0 + max(float(np.max(np.abs(x))) for x in terms)


def relative_residual(integ: Reference, traj: Array, v0: Array | None = None) -> float:
    """max over k of the reference's DEL residual along ``traj``, relative (:func:`residual_scale`).

    A composed or Galerkin reference (:class:`~vigen.reference_compose.ComposedVI`,
    :class:`~vigen.reference_compose.GalerkinVI`) has a residual only through a shooting solve per
    state; given ``v0`` it is checked instead by its own trajectory from (traj[0], v0), relative to
    the largest position (the same question, an independent integrator's answer, no nested solve)."""
    if isinstance(integ, _MomentumForm) and v0 is not None:
        ref_traj = integ.run(traj[0], v0, len(traj) - 1)
        return float(np.max(np.abs(ref_traj - traj))) / (1.0 + float(np.max(np.abs(traj))))
    worst = 0.0
    for k in range(1, len(traj) - 1):
        r = integ.residual(traj[k - 1], traj[k], traj[k + 1], k * integ.h)
        worst = max(worst, float(np.max(np.abs(r))) / residual_scale(integ, traj[k - 1], traj[k], traj[k + 1]))
    return worst


def _rel_gap(got: Array, want: Array) -> float:
    return float(np.max(np.abs(np.asarray(got) - want))) / (1.0 + float(np.max(np.abs(want))))


def functions_gap(stepper: Stepper, integ: Reference, traj: Array, samples: int = 8) -> float:
    """The largest relative difference between the stepper's own ``momentum``, ``residual``
    and energies and the reference's, at a few points of the trajectory ``traj``: the
    entry points other than the step (a wrong momentum or a residual that is always 0
    must fail a check as a wrong step does). Energies only where the reference has the
    model's potential."""
    worst = 0.0
    last = len(traj) - 1
    if last < 2:
        return worst
    for k in sorted({max(1, min(last - 1, round(x))) for x in np.linspace(1, last - 1, samples)}):
        a, b, c = traj[k - 1], traj[k], traj[k + 1]
        # Off the trajectory too, where the residual is not zero (a residual that is
        # always 0 would match along it).
        c = c + 1e-3 * (1.0 + float(np.max(np.abs(c)))) * np.sin(np.arange(c.size, dtype=np.float64)).reshape(c.shape)
        t = k * integ.h
        worst = max(worst, _rel_gap(stepper.momentum(a, b, **at(stepper, t)), integ.momentum_plus(a, b, t)))
        gap = float(np.max(np.abs(stepper.residual(a, b, c, **at(stepper, t)) - integ.residual(a, b, c, t))))
        worst = max(worst, gap / residual_scale(integ, a, b, c))
        if integ.agent_potential is not None:
            worst = max(worst, _rel_gap(stepper.energy_discrete(b, c), integ.energy(b, c)))
            worst = max(worst, _rel_gap(stepper.energy_paper(b, c), integ.energy_paper(b, c)))
    return worst


def residual_report(stepper: Stepper, spec: Spec, steps: int) -> Report:
    """The reference's forced DEL residual along the stepper's trajectory (no dense matrix):
    for formations above :data:`REFERENCE_MAX_UNKNOWNS`."""
    q0, v0 = initial_data(spec)
    integ = reference_integrator(spec)
    traj = stepper.simulate(q0, v0, steps)
    if isinstance(integ, _MomentumForm):
        return _own_residual_report(stepper, spec, traj, steps)
    worst = relative_residual(integ, traj)
    first = 0.0
    if steps >= 1:
        if spec.discretization.start.value == "legendre":
            p0 = integ.momentum_minus(q0, traj[1]) - np.asarray(spec.masses)[:, None] * v0
            first = float(np.max(np.abs(p0))) / (1.0 + float(np.max(np.abs(integ.momentum_minus(q0, traj[1])))))
        else:
            step = float(spec.discretization.step)
            first = float(np.max(np.abs(traj[1] - q0 - step * v0))) / max(1.0, float(np.max(np.abs(q0))))
    worst = max(worst, functions_gap(stepper, integ, traj))
    drift = _drift(stepper, traj, steps) if conserves_momentum(spec) else None
    return Report(spec.name, f"{stepper.backend}: reference residual", steps, worst, first, None, drift)


def _own_residual_report(stepper: Stepper, spec: Spec, traj: Array, steps: int) -> Report:
    """A composed or Galerkin stepper above :data:`REFERENCE_MAX_UNKNOWNS`: the references' shooting
    solves are dense there, so the stepper's own residual (its position form against its momentum
    form, docs/math.md section 12.3) at a few states of its trajectory, and its momentum drift."""
    worst = 0.0
    last = len(traj) - 1
    for k in sorted({max(1, min(last - 1, round(x))) for x in np.linspace(1, last - 1, 4)}) if last >= 2 else ():
        t = k * stepper.STEP
        r = stepper.residual(traj[k - 1], traj[k], traj[k + 1], **at(stepper, t))
        p = stepper.momentum(traj[k - 1], traj[k], **at(stepper, t))
        worst = max(worst, float(np.max(np.abs(r))) / (1.0 + float(np.max(np.abs(p)))))
    drift = _drift(stepper, traj, min(steps, 3)) if conserves_momentum(spec) else None
    return Report(spec.name, f"{stepper.backend}: own residual", steps, worst, 0.0, None, drift)


SHOOTING_MAX_UNKNOWNS = 24
"""Above this s*n a composed or Galerkin reference does not shoot (its momentum between two
given positions: a hybr solve whose finite-difference Jacobian runs the composed map s*n times,
over a 50-agent chain a check of 15 minutes): :func:`verify` then compares the stepper's
momentum and residual with the momenta the reference carries along its own trajectory."""


def verify(stepper: Stepper, spec: Spec, steps: int = 200) -> Report:
    """Compare ``stepper`` with the reference on the spec's initial data."""
    if spec.agents * spec.dimension > REFERENCE_MAX_UNKNOWNS:
        return residual_report(stepper, spec, steps)
    q0, v0 = initial_data(spec)
    integ = reference_integrator(spec)
    if isinstance(integ, _MomentumForm) and q0.size > SHOOTING_MAX_UNKNOWNS:
        return _carried_report(stepper, spec, integ, q0, v0, steps)
    start = spec.discretization.start.value
    traj_ref = reference_run(integ, q0, v0, steps, start)
    scale = float(np.max(np.abs(traj_ref)))
    one, first = against(stepper, traj_ref, q0, v0)
    traj = stepper.simulate(q0, v0, steps)
    whole = float(np.max(np.abs(traj - traj_ref))) / scale
    one = max(one / scale, functions_gap(stepper, integ, traj_ref)) * scale
    drift: float | None = None
    if conserves_momentum(spec):
        drift = _drift(stepper, traj, steps)
    return Report(spec.name, stepper.backend, steps, one / scale, first / scale, whole, drift)


def _carried_report(stepper: Stepper, spec: Spec, integ: _MomentumForm, q0: Array, v0: Array,
                    steps: int) -> Report:
    """:func:`verify` for a composed or Galerkin reference above :data:`SHOOTING_MAX_UNKNOWNS`:
    the step from the reference's states, the trajectory, and at a few of its states the
    stepper's momentum against the momentum p_k the reference carries there and its residual
    (zero along the reference's trajectory, relative to 1 + max|p_k|)."""
    traj_ref, p_ref = _drain(integ.carried(q0, v0, steps), (q0, np.asarray(spec.masses)[:, None] * v0), steps)
    scale = float(np.max(np.abs(traj_ref)))
    one, first = against(stepper, traj_ref, q0, v0)
    traj = stepper.simulate(q0, v0, steps)
    whole = float(np.max(np.abs(traj - traj_ref))) / scale
    gap = 0.0
    for k in sorted({max(1, min(steps - 1, round(x))) for x in np.linspace(1, steps - 1, 8)}) if steps >= 2 else ():
        a, b, c = traj_ref[k - 1], traj_ref[k], traj_ref[k + 1]
        t = k * integ.h
        gap = max(gap, _rel_gap(stepper.momentum(a, b, **at(stepper, t)), p_ref[k]))
        r = stepper.residual(a, b, c, **at(stepper, t))
        gap = max(gap, float(np.max(np.abs(r))) / (1.0 + float(np.max(np.abs(p_ref[k])))))
        if integ.agent_potential is not None:
            gap = max(gap, _rel_gap(stepper.energy_discrete(b, c), integ.energy(b, c)))
    drift = _drift(stepper, traj, steps) if conserves_momentum(spec) else None
    return Report(spec.name, stepper.backend, steps, max(one / scale, gap), first / scale, whole, drift)


REFERENCE_FAILS = (ArithmeticError, RuntimeError, ValueError, np.linalg.LinAlgError)
"""What the reference raises where the model blows up along the initial data (a Newton or hybr
solve that fails, a pole): the check then stops there, as where the stepper raises StepFailure."""


def reference_run(integ: Reference, q0: Array, v0: Array, steps: int, start: str) -> Array:
    """The reference's trajectory q_0 .. q_steps; where it cannot go on (a solve that fails, a
    non-finite state: the model blows up there) StepFailure names the state, as a stepper's would,
    so that the check verifies the states before it."""
    states = integ.states(q0, v0, steps, start)  # type: ignore[arg-type]
    return _drain(((x,) for x in states), (q0,), steps)[0]


def _drain(states: Iterator[tuple[Array, ...]], first: tuple[Array, ...], steps: int) -> tuple[Array, ...]:
    """Arrays (steps + 1, ...) of what ``states`` yields for k = 1 .. steps (its first item q_k),
    row 0 ``first``; a reference that cannot go on, or a q_k that is not finite, a StepFailure
    naming the state."""
    out = tuple(np.empty((steps + 1, *np.shape(a))) for a in first)
    for column, a in zip(out, first, strict=True):
        column[0] = a
    with np.errstate(all="ignore"):
        for k in range(1, steps + 1):
            try:
                row = next(states)
            except REFERENCE_FAILS as exc:
                raise StepFailure(f"the reference cannot compute q_{k} ({' '.join(str(exc).split())})",
                                  step=k) from None
            for column, a in zip(out, row, strict=True):
                column[k] = a
            if not np.isfinite(out[0][k]).all():
                raise StepFailure(f"the reference's q_{k} is not finite", step=k)
    return out


def cross_verify(stepper: Stepper, baseline: Stepper, spec: Spec, steps: int = 200) -> Report:
    """Where the reference cannot model the spec: compare ``stepper`` with ``baseline``
    (another backend of the same folder) step by step along the baseline's trajectory,
    and require the stepper's own DEL residual to vanish along its trajectory.

    The report's ``backend`` reads ``<backend> vs <baseline>``; ``one_step``/``start``/
    ``trajectory`` are the relative differences from the baseline, and the residual
    check is folded into ``one_step`` (the larger of the two).
    """
    q0, v0 = initial_data(spec)
    base = baseline.simulate(q0, v0, steps)
    scale = max(1.0, float(np.max(np.abs(base))))
    one, first = against(stepper, base, q0, v0)
    traj = stepper.simulate(q0, v0, steps)
    whole = float(np.max(np.abs(traj - base))) / scale
    res = 0.0
    for k in range(1, steps):
        t = k * stepper.STEP
        r = stepper.residual(traj[k - 1], traj[k], traj[k + 1], **at(stepper, t))
        p = stepper.momentum(traj[k - 1], traj[k], **at(stepper, t))
        res = max(res, float(np.max(np.abs(r))) / (1.0 + float(np.max(np.abs(p)))))
    same = stepper.backend == baseline.backend
    label = f"{stepper.backend}: own residual" if same else f"{stepper.backend} vs {baseline.backend}"
    return Report(spec.name, label, steps, max(one / scale, res), first / scale, whole, None)
