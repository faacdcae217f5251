"""``vigen simulate``: run a generated stepper from the spec's initial data and compare.

For a spec with ``initial`` data and a horizon ``T`` (the spec's ``horizon`` or
``--horizon``), with ``h`` the spec's step and ``N = round(T / h)`` steps, this writes
``DIR/<name>/`` as a whole, atomically (:func:`vigen.fsio.staged_folder`): everything
is written into a private temporary sibling, which replaces the old folder only once it
is complete, so a reader sees the previous run's outputs or this run's, never a mix, and
an interrupted or killed run leaves the previous outputs as they were. Concurrent runs on
one folder take turns. The folder holds:

- ``stepper/``: the generated stepper folder (carried over from the previous run when its
  ``spec.yaml`` is the spec and its manifest's hashes match, else generated);
- ``simulation.npz`` with, for every method ``<m>`` in ``vi`` and the requested
  comparisons (``euler``, ``rk4``, ``exact``):

  - ``t`` (N+1,): ``t_k = k h``; ``methods``: the method names;
  - ``q_<m>`` (N+1, s, n): positions q_0 .. q_N;
  - ``energy_<m>`` (N, s) and ``energy_total_<m>`` (N,): the discrete energy of docs/math.md
    section 5 at k = 0 .. N-1, evaluated on the pair (q_k, q_{k+1}) with
    ``v_k = (q_{k+1} - q_k)/h``,
    ``E_{k,i} = 1/2 m_i |v_{k,i}|^2 + 1/2 sum_{j in N_i} 1/2 (V_ij(q_k) + V_ij(q_{k+1}))``;
  - ``energy_paper_<m>`` (N, s), ``energy_paper_total_<m>`` (N,): the paper's printed
    definition ``E^paper_{k,i} = h (1/2 m_i |v_{k,i}|^2 + sum_{j in N_i} V_ij(q_k))``
    (docs/math.md section 6, item 5; scaled by h, each edge counted for both agents);
  - ``momentum_<m>`` (N, n): the total discrete momentum ``sum_i p_{k,i}^+`` at k = 1 .. N,
    ``p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k)`` (every agent's, prescribed agents
    included; conserved only without prescribed agents, agent forces and directed edges, and
    nothing here assumes it is);
  - ``edge_error_<m>`` (N+1, E): ``| |q_i - q_j| - d_ij |`` per edge and step (distance
    potentials only);
  - ``position_error_<m>`` (N+1,): ``max_{i,a} |q_{k,i,a} - q^exact_{i,a}(t_k)|`` (with ``exact``);
  - ``edges``, ``distances``, ``step``, ``horizon``, ``backend``, ``energy_definition``
    (which of the two the stepper's ``energy`` reports).

  The energies and momenta of *every* method, the VI included, are the same formulas:
  the stepper's own symbolic kernels (``energy``, ``energy_paper``, ``p_plus`` of
  :class:`vigen.discrete.DiscreteSystem`) evaluated with numpy over the whole position
  sequence at once. For the VI this is what ``stepper.energy_discrete``,
  ``stepper.energy_paper`` and ``stepper.momentum`` return; the run checks that at sample
  steps and fails if they disagree. For Euler, RK4 and DOP853 it is the VI's discrete
  energy applied to their position sequences (not their own continuous energy), so all
  methods are measured with one ruler.

- PNG figures: ``trajectories.png`` (one panel per method; crosses at the initial
  positions; for n = 3 the x-y projection), ``energy.png`` (per-agent and total discrete
  energy), ``energy_paper.png``, ``edge_error.png`` (log scale), ``momentum.png`` (drift of
  the total momentum). Each carries the sha256 of the ``simulation.npz`` it was drawn
  from in its PNG text chunk ``vigen simulation.npz sha256`` (:data:`vigen.plots.SOURCE_KEY`).

Comparisons: explicit Euler and classical RK4 at the same step (:func:`vigen.reference.euler`,
:func:`vigen.reference.rk4`) on ``M qddot = -grad V(q) + F(q, qdot, t)``, and ``exact``: DOP853
with ``rtol = atol = 1e-12`` on the same continuous model (:func:`vigen.reference.exact_solution`).
Every force is evaluated at the time of its state (``t_k = k h``, RK4's stages at theirs); a
directed edge's ends each pull with their own target and gain. A prescribed agent (formation
leader) is not integrated by any of them: it is on its prescription ``P(t)`` (a velocity ``v``:
``q_l(0) + v t``) exactly, at every state and every stage (:func:`continuous_model`,
:func:`drive`). The VI runs from t = 0 and a time-dependent stepper is given the time of each
call's state (``t0=``, ``t=``).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from . import reference as ref
from .discrete import TIME_K, DiscreteSystem, H, Kernel
from .errors import UserError, VigenError
from .fsio import Stage, interrupts_deferred, output_folder, read_folder, staged_folder
from .plots import FIGURES, simulation_figures
from .simulate_common import (
    CHUNK,
    METHODS,
    Progress,
    _fresh_stepper,
    edge_length_errors,
    foreign_entries,
    lambdified,
    missing_initial,
    parse_compare,
    steps_for,
)
from .spec_model import Spec

Array = NDArray[np.float64]


# --------------------------------------------------------------------- progress




# ------------------------------------------------------------- vectorized kernels




@dataclass(frozen=True)
class KernelEvaluator:
    """A two-state kernel of a :class:`DiscreteSystem` (roles ``(a, b)``) over a time series.

    ``__call__(xa, xb, t)`` with arrays of shape (K, s, n) returns (K, s, c): the agent part
    plus the edge parts scattered to their agents, ``c`` the kernel's width. ``t`` (K,) is the
    time t_k of the state in the role ``q`` of each row (the kernels' ``t_k``; default 0: a
    kernel of an autonomous model does not depend on it).
    """

    system: DiscreteSystem
    kernel: Kernel
    step: float

    def __call__(self, xa: Array, xb: Array, t: Array | None = None) -> Array:
        sy, model = self.system.symbols, self.system.model
        ra, rb = self.kernel.roles
        n = model.dim
        tk = np.zeros((xa.shape[0], 1)) if t is None else np.asarray(t, dtype=np.float64).reshape(-1, 1)
        edges = np.asarray(model.edges, dtype=np.intp).reshape(-1, 2)
        I, J = edges[:, 0], edges[:, 1]
        agent_exprs = self.kernel.agent_out["i"]
        width = len(agent_exprs)
        a_args = [*sy.agent[ra], *sy.agent[rb], *model.agent.params, H, TIME_K]
        a_fn = lambdified(agent_exprs, a_args)
        a_par = [np.asarray(v, dtype=np.float64)[None, :] for v in model.agent.values]
        a_vals = a_fn(*(xa[:, :, k] for k in range(n)), *(xb[:, :, k] for k in range(n)), *a_par, self.step, tk)
        out = np.stack(a_vals, axis=-1).astype(np.float64, copy=True)
        if len(I) and self.kernel.edge_out:
            e_args = [*sy.edge_i[ra], *sy.edge_j[ra], *sy.edge_i[rb], *sy.edge_j[rb], *model.edge.params, H,
                      TIME_K]
            e_par = [np.asarray(v, dtype=np.float64)[None, :] for v in model.edge.values]
            states = [xa[:, I, k] for k in range(n)] + [xa[:, J, k] for k in range(n)]
            states += [xb[:, I, k] for k in range(n)] + [xb[:, J, k] for k in range(n)]
            s = xa.shape[1]
            scatter_i = np.zeros((len(I), s))
            scatter_i[np.arange(len(I)), I] = 1.0
            scatter_j = np.zeros((len(J), s))
            scatter_j[np.arange(len(J)), J] = 1.0
            for tag, scatter in (("i", scatter_i), ("j", scatter_j)):
                vals = lambdified(self.kernel.edge_out[tag], e_args)(*states, *e_par, self.step, tk)
                per_edge = np.stack(vals, axis=-1)  # (K, E, c)
                out += np.einsum("kec,es->ksc", per_edge, scatter)
        assert out.shape[-1] == width
        return out


def energies(system: DiscreteSystem, step: float, traj: Array, t: Array | None = None) -> tuple[Array, Array]:
    """(discrete, paper) per-agent energies, each (K-1, s), of a trajectory (K, s, n) at the
    times ``t`` (K,) (default ``k h``; the energy of (q_k, q_{k+1}) is at t_k)."""
    tt: Array = step * np.arange(traj.shape[0], dtype=np.float64) if t is None else t
    e = KernelEvaluator(system, system.energy, step)(traj[:-1], traj[1:], tt[:-1])[..., 0]
    p = KernelEvaluator(system, system.energy_paper, step)(traj[:-1], traj[1:], tt[:-1])[..., 0]
    return e, p


def total_momentum(system: DiscreteSystem, step: float, traj: Array, t: Array | None = None) -> Array:
    """``sum_i p_{k,i}^+`` for k = 1 .. K-1, shape (K-1, n), of a trajectory at the times ``t``
    (default ``k h``; p_k^+ of (q_{k-1}, q_k) is at t_k). Every agent's physical momentum,
    prescribed agents included: conserved only when no agent force, prescribed agent or
    directed edge acts."""
    tt: Array = step * np.arange(traj.shape[0], dtype=np.float64) if t is None else t
    p = KernelEvaluator(system, system.p_plus, step)(traj[:-1], traj[1:], tt[1:])
    out: Array = p.sum(axis=1)
    return out




# ----------------------------------------------------------------- the model


class _ExpressionModel:
    """Duck-typed stand-in for :class:`vigen.reference.Formation` (``s, n, acceleration, rhs``)
    for expression-valued potentials and forces: ``qddot = M^{-1}(-grad V(q) + F(q, v, t))``
    (a force without t ignores it; ``time_dependent`` says whether one has it)."""

    def __init__(self, spec: Spec) -> None:
        from .reference_expr import expression_callables, time_dependent

        self.s, self.n = spec.agents, spec.dimension
        self.masses = np.asarray(spec.masses, dtype=np.float64)
        self.grad_v, force = expression_callables(spec)
        self.f: Callable[..., Array] = force  # force(q, v, t)
        self.time_dependent = time_dependent(spec)

    def acceleration(self, q: Array, v: Array, t: float = 0.0) -> Array:
        out: Array = (-self.grad_v(q) + self.f(q, v, t)) / self.masses[:, None]
        return out

    def rhs(self, t: float, y: Array) -> Array:
        sn = self.s * self.n
        q, v = y[:sn].reshape(self.s, self.n), y[sn:].reshape(self.s, self.n)
        return np.concatenate([v.ravel(), self.acceleration(q, v, t).ravel()])


Motion = Callable[[float], tuple[Array, Array, Array]]
"""``t -> (P(t), P'(t), P''(t))``, each (L, n): the prescribed agents' motion, in their order."""


class _LeadModel:
    """A continuous model with prescribed agents (docs/math.md section 11): the ``base`` model
    (a Formation or an :class:`_ExpressionModel`) for the others, each leader on its prescribed
    motion. ``acceleration(q, v, t)`` is the base's for the followers (they feel the leaders where
    ``q``, ``v`` put them) and ``P''(t)`` for the leaders; ``rhs(t, y)`` has ``q_l' = P'(t)``,
    ``v_l' = P''(t)``. A velocity leader's position ``q_l(0) + v t`` needs its start:
    :meth:`motion` ``(q0)`` is the full motion ``P, P', P''`` the integrators pin the leaders to.

    Path derivatives are SymPy's of the parsed expressions (the whitelist parser, as
    :func:`vigen.reference_expr.path_expressions`), evaluated with numpy.
    """

    def __init__(self, spec: Spec, base: ref.Formation) -> None:
        from .model import TIME
        from .reference_expr import path_expressions

        paths = path_expressions(spec)
        self.base = base
        self.s, self.n = spec.agents, spec.dimension
        self.masses = np.asarray(spec.masses, dtype=np.float64)
        self.time_dependent = bool(getattr(base, "time_dependent", False))
        self.leaders = tuple(x.agent for x in spec.leaders)
        self._source = spec.source
        n = self.n
        self._velocity = np.zeros((len(self.leaders), n))
        self._is_path = np.zeros(len(self.leaders), dtype=bool)
        self._paths: list[tuple[int, Callable[..., Any]]] = []
        for row, lead in enumerate(spec.leaders):
            if lead.path is None:
                assert lead.velocity is not None
                self._velocity[row] = lead.velocity
                continue
            comps = paths[lead.agent]
            exprs = [*comps, *(sp.diff(c, TIME) for c in comps), *(sp.diff(c, TIME, 2) for c in comps)]
            self._is_path[row] = True
            self._paths.append((row, sp.lambdify([TIME], exprs, modules="numpy")))

    def _path_rows(self, t: float) -> tuple[Array, Array, Array]:
        """``(P, P', P'')`` (L, n) of the path leaders at t (zeros in the velocity leaders' rows)."""
        L, n = len(self.leaders), self.n
        pos, vel, acc = np.zeros((L, n)), np.zeros((L, n)), np.zeros((L, n))
        for row, fn in self._paths:
            try:
                with np.errstate(all="ignore"):
                    vals = [float(x) for x in fn(np.float64(t))]
            except (ArithmeticError, ValueError, TypeError, NameError):
                # a pole of P' or P'' (t**0.5 at 0), a complex value, a DiracDelta (a kink: sqrt(t*t))
                vals = [math.nan] * (3 * n)
            if not all(map(math.isfinite, vals)):
                raise UserError(f"{self._source}: agents[{self.leaders[row]}].prescribed.path: the path, its velocity "
                                f"or its acceleration is not finite at t = {t!r}; the comparisons (euler, rk4, exact) "
                                "move a leader on P, P' and P'', so they need a path twice differentiable there "
                                "(run with --compare none)")
            pos[row], vel[row], acc[row] = vals[:n], vals[n:2 * n], vals[2 * n:]
        return pos, vel, acc

    def motion(self, q0: Array) -> Motion:
        """The leaders' prescribed motion from the start ``q0`` (s, n) at t = 0."""
        start = np.asarray(q0, dtype=np.float64)[list(self.leaders)]
        velocity, is_path = self._velocity, self._is_path

        def at(t: float) -> tuple[Array, Array, Array]:
            pos, vel, acc = self._path_rows(t)
            lin = start + t * velocity
            return np.where(is_path[:, None], pos, lin), np.where(is_path[:, None], vel, velocity), acc

        return at

    def acceleration(self, q: Array, v: Array, t: float = 0.0) -> Array:
        base = self.base
        a = base.acceleration(q, v, t) if self.time_dependent else base.acceleration(q, v)  # type: ignore[call-arg]
        out = np.array(a, dtype=np.float64)
        out[list(self.leaders)] = self._path_rows(t)[2]
        return out

    def rhs(self, t: float, y: Array) -> Array:
        sn = self.s * self.n
        q, v = y[:sn].reshape(self.s, self.n), y[sn:].reshape(self.s, self.n)
        dq = v.copy()
        _, vel, _ = self._path_rows(t)
        rows = list(self.leaders)
        dq[rows] = np.where(self._is_path[:, None], vel, self._velocity)
        return np.concatenate([dq.ravel(), self.acceleration(q, v, t).ravel()])


def continuous_model(spec: Spec) -> ref.Formation:
    """The continuous model the comparisons integrate (a Formation, or a duck-typed one).

    Its ``acceleration(q, v)`` and ``rhs(t, y)`` are the model's; a model whose forces depend on
    time takes ``acceleration(q, v, t)``, and with prescribed agents it is a :class:`_LeadModel`.
    :func:`drive` gives the keyword arguments that make :func:`vigen.reference.euler`,
    :func:`~vigen.reference.rk4` and :func:`~vigen.reference.exact_solution` use the time and
    keep the leaders exactly on their prescribed motion.
    """
    from .verify import formation_of

    if spec.lagrangian is not None:
        raise UserError(f"{spec.source}: lagrangian: the comparisons (euler, rk4, exact) need the default "
                        "kinetic Lagrangian 1/2 m |v|^2; run with --compare none")
    builtin = spec.potential.kind in ("distance", "none") and spec.force.kind in ("consensus", "none")
    base: ref.Formation
    if builtin and spec.agent_force is None and spec.potential.kind == "distance" and spec.force.kind == "consensus":
        base = formation_of(spec)
    else:
        base = cast(ref.Formation, _ExpressionModel(spec))
    if spec.leaders:
        return cast(ref.Formation, _LeadModel(spec, base))
    return base


def drive(model: ref.Formation, q0: Array) -> dict[str, Any]:
    """The keyword arguments of :func:`vigen.reference.euler`, :func:`~vigen.reference.rk4` and
    :func:`~vigen.reference.exact_solution` for ``model`` (of :func:`continuous_model`) from the
    start ``q0`` at t = 0: ``acceleration(q, v, t)`` for a model that depends on time or has
    leaders, ``leaders`` and ``prescribed`` their motion. Empty for an autonomous model without
    leaders (the calls are then those of before)."""
    m: Any = model
    out: dict[str, Any] = {}
    if isinstance(m, _LeadModel):
        out["acceleration"] = m.acceleration
        out["leaders"] = m.leaders
        out["prescribed"] = m.motion(q0)
    elif isinstance(m, _ExpressionModel) and m.time_dependent:
        out["acceleration"] = m.acceleration
    return out


def _chunked(method: Callable[..., tuple[Array, Array]], model: ref.Formation, h: float, q0: Array, v0: Array,
             steps: int, progress: Progress, label: str) -> Array:
    """A one-step method run in chunks (bitwise the same as one call: a chunk from state k
    computes the times ``(k + j) h`` as one call does) with progress updates; the time and the
    prescribed agents as :func:`drive` says."""
    opts = drive(model, q0)
    out = np.empty((steps + 1, *q0.shape))
    q, v, k = q0, v0, 0
    with np.errstate(all="ignore"):  # an unstable Euler run is a result, not an error
        while k < steps:
            c = min(CHUNK, steps - k)
            qs, vs = method(model, h, q, v, c, return_velocities=True, k0=k, **opts)
            if k == 0:
                out[0] = qs[0]
            out[k + 1:k + c + 1] = qs[1:]
            q, v, k = qs[-1], vs[-1], k + c
            progress.advance(c, label)
    if steps == 0:
        out[0] = q0
    return out


def _timed(stepper: Any) -> bool:
    """Whether the stepper's model depends on time (then its calls take ``t=``/``t0=``)."""
    return bool(getattr(stepper, "TIME_DEPENDENT", False))


def _run_vi(stepper: Any, q0: Array, v0: Array, steps: int, progress: Progress, h: float = 0.0) -> Array:
    """The stepper's trajectory from t0 = 0. The Python backend runs ``simulate`` for the first
    chunk and then ``step`` (the same arithmetic as ``simulate``, at ``t = k h`` for the step
    from state k) so that progress can be shown; other backends run ``simulate`` in one call.
    A time-dependent stepper is given the time (``t0=``, ``t=``; h its step)."""
    timed = _timed(stepper)
    start: dict[str, float] = {"t0": 0.0} if timed else {}
    if stepper.backend != "python" or steps <= CHUNK:
        traj = np.asarray(stepper.simulate(q0, v0, steps, **start), dtype=np.float64)
        progress.advance(steps, "vi")
        return traj
    traj = np.empty((steps + 1, *q0.shape))
    traj[:CHUNK + 1] = stepper.simulate(q0, v0, CHUNK, **start)
    progress.advance(CHUNK, "vi")
    step = stepper.step
    for k in range(CHUNK + 1, steps + 1):
        # traj[k] from (q_{k-2}, q_{k-1}): the step at the time of q_{k-1}, 0 + (k - 1) h
        traj[k] = step(traj[k - 2], traj[k - 1], t=0.0 + (k - 1) * h) if timed else step(traj[k - 2], traj[k - 1])
        if (k - CHUNK) % CHUNK == 0:
            progress.advance(CHUNK, "vi")
    progress.advance((steps - CHUNK) % CHUNK, "vi")
    return traj


# --------------------------------------------------------------------- inputs








SIMULATION_ENTRIES = frozenset({"stepper", "simulation.npz", *FIGURES})
"""What ``OUT/<name>/`` holds after ``vigen simulate``; a folder holding anything else is
not replaced (it is not a simulation folder: e.g. a stepper folder of ``vigen build``)."""




def _replaceable(names: list[str]) -> str | None:
    """Why an existing ``OUT/<name>/`` holding ``names`` must not be replaced (None: it may)."""
    return foreign_entries(names, SIMULATION_ENTRIES, "vigen simulate")




def stage_stepper(spec: Spec, out: Path, stage: Stage) -> DiscreteSystem:
    """Write the stepper of ``spec`` into ``stage``'s ``stepper/`` and return its discrete system.

    The stepper of the previous run (``OUT/<name>/stepper/``, read without following
    links) is reused byte for byte when it is fresh (:func:`_fresh_stepper`); then only
    the symbolic derivation runs, for the kernels. Otherwise it is generated.
    """
    from .build import generate
    from .scheme import scheme_for as derive

    files = read_folder(out / spec.name / "stepper", below=out)
    if files is not None and _fresh_stepper(files, spec):
        system = derive(spec).system
    else:
        art = generate(spec)
        files, system = dict(art.files), art.scheme.system
    for name, data in sorted(files.items()):
        stage.write(f"stepper/{name}", data)
    return system


def load_stepper(folder: Path, backend: str) -> Any:
    """``vigen.load(folder, backend)`` without writing ``__pycache__`` into ``folder``."""
    import vigen

    before = sys.dont_write_bytecode
    sys.dont_write_bytecode = True
    try:
        return vigen.load(folder, backend=backend)
    finally:
        sys.dont_write_bytecode = before


# ------------------------------------------------------------------------ main


def run_simulation(spec_path: str | Path, out_dir: str | Path = "simulations",
                   compare: str | Sequence[str] = METHODS, horizon: float | None = None,
                   backend: str = "python", quiet: bool = False) -> Path:
    """``vigen simulate``: run, compare, write ``OUT/<name>/simulation.npz`` and the figures.

    Returns the folder ``OUT/<name>``. See the module docstring for the file contents.

    Every input is checked before any work (a bad spec, ``--compare``, horizon, backend or
    ``-o`` raises :class:`UserError` and writes nothing; see :func:`vigen.fsio.output_folder`).
    ``OUT/<name>/`` is then replaced as a whole (:func:`vigen.fsio.staged_folder`): the
    stepper, the archive and the figures are written into a private temporary sibling,
    which takes the place of the old folder only when all of them are complete. So readers
    see the old outputs or the new ones, never a mix; an interrupt or a failure before that
    point leaves the old folder as it was (and ``KeyboardInterrupt`` means just that); a
    concurrent run on the same folder waits for this one. An existing folder that holds
    files vigen simulate does not write is refused, not replaced.
    """
    from .spec import load_spec

    spec_path = Path(spec_path)
    spec = load_spec(spec_path)
    if spec.initial is None:
        raise missing_initial(spec_path)
    if spec.rigid is not None:  # rigid agents: the LGVI and its comparisons (vigen.simulate_rigid)
        from .simulate_rigid import run_rigid_simulation

        return run_rigid_simulation(spec, out_dir, compare, horizon, backend, quiet)
    if spec.discretization.galerkin is not None:
        # its kernels are the augmented formation's: the vectorized energies and momenta of this
        # command do not read them yet (the stepper itself does, vigen.load)
        raise UserError(f"{spec_path}: discretization.lagrangian: vigen simulate does not run a Galerkin stepper yet "
                        "(docs/math.md section 13); expected a quadrature rule, or vigen.load(folder).simulate(...)")
    methods = parse_compare(compare)
    steps, T = steps_for(spec, horizon)
    if backend not in ("python", "c"):
        raise UserError(f"--backend: got {backend!r}; expected python or c")
    model = continuous_model(spec) if methods else None
    out = output_folder(out_dir, create=False)
    target = out / spec.name

    def waiting(folder: Path) -> None:
        if not quiet:
            print(f"vigen: waiting for another vigen run on {folder}", file=sys.stderr, flush=True)

    with ExitStack() as gate, staged_folder(target, replaceable=_replaceable, on_wait=waiting) as stage:
        system = stage_stepper(spec, out, stage)
        stepper = load_stepper(stage.path / "stepper", backend)
        data = _simulate(spec, system, stepper, model, methods, steps, backend, quiet)
        with stage.open("simulation.npz") as fh:
            np.savez(fh, **data)
        digest = stage.sha256("simulation.npz")
        for name, png in simulation_figures(data, spec, digest).items():
            stage.write(name, png)
        # Past the commit an interrupt can undo nothing: hold it until the lock is released.
        gate.enter_context(interrupts_deferred())
        stage.commit()
        if not quiet:
            _summary(data, target)
    return target


def _simulate(spec: Spec, system: DiscreteSystem, stepper: Any, model: ref.Formation | None,
              methods: tuple[str, ...], steps: int, backend: str, quiet: bool) -> dict[str, Any]:
    """The arrays of ``simulation.npz`` (see the module docstring), checked against the stepper."""
    assert spec.initial is not None
    h = float(spec.discretization.step)
    q0 = np.array(spec.initial.positions, dtype=np.float64)
    v0 = np.array(spec.initial.velocities, dtype=np.float64)
    progress = Progress(steps * (1 + len(methods)), quiet)
    trajs: dict[str, Array] = {"vi": _run_vi(stepper, q0, v0, steps, progress, h)}
    t: Array = h * np.arange(steps + 1, dtype=np.float64)
    for m in methods:
        assert model is not None
        if m == "euler":
            trajs[m] = _chunked(ref.euler, model, h, q0, v0, steps, progress, m)
        elif m == "rk4":
            trajs[m] = _chunked(ref.rk4, model, h, q0, v0, steps, progress, m)
        else:
            trajs[m] = ref.exact_solution(model, q0, v0, float(t[-1]), **drive(model, q0))(t)
            progress.advance(steps, m)
    progress.close()

    data: dict[str, Any] = {"t": t, "methods": np.array(list(trajs)), "step": h, "horizon": float(t[-1]),
                            "backend": backend, "energy_definition": spec.discretization.energy.value,
                            "edges": np.asarray(spec.edges, dtype=np.int64).reshape(-1, 2)}
    distances = (np.asarray(spec.potential.distances, dtype=np.float64)
                 if spec.potential.kind == "distance" else None)
    if distances is not None:
        data["distances"] = distances
    with np.errstate(all="ignore"):
        for m, q in trajs.items():
            e, ep = energies(system, h, q, t)
            data[f"q_{m}"] = q
            data[f"energy_{m}"], data[f"energy_total_{m}"] = e, e.sum(axis=1)
            data[f"energy_paper_{m}"], data[f"energy_paper_total_{m}"] = ep, ep.sum(axis=1)
            data[f"momentum_{m}"] = total_momentum(system, h, q, t)
            if distances is not None:
                data[f"edge_error_{m}"] = edge_length_errors(q, data["edges"], distances)
            if "exact" in trajs:
                data[f"position_error_{m}"] = np.max(np.abs(q - trajs["exact"]), axis=(1, 2))
    _check_against_stepper(stepper, data)
    return data


def _check_against_stepper(stepper: Any, data: dict[str, Any]) -> None:
    """The vectorized kernels must give what the stepper's own functions give (sample steps;
    a time-dependent stepper is given the time of q, ``t=t_k``). Only the two evaluations of one
    formula are compared: the total momentum itself need not be conserved."""
    q = data["q_vi"]
    K = q.shape[0] - 1
    times = data["t"]
    timed = _timed(stepper)
    for k in sorted({0, K // 3, K - 1}):
        at: dict[str, float] = {"t": float(times[k])} if timed else {}
        pairs: list[tuple[str, Array, Callable[[Array, Array], Array] | None]] = [
            ("energy", data["energy_vi"][k], getattr(stepper, "energy_discrete", None)),
            ("energy_paper", data["energy_paper_vi"][k], getattr(stepper, "energy_paper", None)),
        ]
        for name, mine, fn in pairs:
            if fn is None or not np.all(np.isfinite(mine)):
                continue
            theirs = np.asarray(fn(q[k], q[k + 1], **at))
            if not np.allclose(mine, theirs, rtol=1e-9, atol=1e-9 * max(1.0, float(np.max(np.abs(theirs))))):
                raise VigenError(f"internal: vectorized {name} differs from the stepper's at step {k}")
        if k >= 1:
            mom = np.asarray(stepper.momentum(q[k - 1], q[k], **at)).sum(axis=0)
            mine_m = data["momentum_vi"][k - 1]
            if not np.allclose(mine_m, mom, rtol=1e-9, atol=1e-9 * max(1.0, float(np.max(np.abs(mom))))):
                raise VigenError(f"internal: vectorized momentum differs from the stepper's at step {k}")


def _summary(data: dict[str, Any], target: Path) -> None:
    lines = [f"wrote {target / 'simulation.npz'} ({len(data['t']) - 1} steps of {data['step']!r})"]
    for m in data["methods"]:
        bits = [f"{m:6s}"]
        if f"edge_error_{m}" in data:
            bits.append(f"final edge-length error {float(np.max(data[f'edge_error_{m}'][-1])):.3g}")
        if f"position_error_{m}" in data and m != "exact":
            bits.append(f"max position error vs exact {float(np.nanmax(data[f'position_error_{m}'])):.3g}")
        e = data[f"energy_total_{m}"]
        bits.append(f"energy {float(e[0]):.6g} -> {float(e[-1]):.6g}")
        lines.append("  " + ", ".join(bits))
    print("\n".join(lines))
