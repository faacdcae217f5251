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
    ``p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k)``;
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
:func:`vigen.reference.rk4`) on ``M qddot = -grad V(q) + F(q, qdot)``, and ``exact``: DOP853
with ``rtol = atol = 1e-12`` on the same continuous model (:func:`vigen.reference.exact_solution`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Container, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from . import reference as ref
from .discrete import DiscreteSystem, H, Kernel
from .errors import SpecError, UserError, VigenError
from .fsio import Stage, interrupts_deferred, output_folder, read_folder, staged_folder
from .plots import FIGURES, simulation_figures
from .spec_model import Spec

Array = NDArray[np.float64]
METHODS = ("euler", "rk4", "exact")
"""Comparisons ``--compare`` accepts (the VI always runs)."""
CHUNK = 2000
"""Steps between progress updates."""


# --------------------------------------------------------------------- progress


class Progress:
    """A one-line text progress bar on stderr, shown only for runs longer than ``delay`` s.

    ``advance(units, label)`` adds work done; the bar redraws at most ten times a second.
    Silent when ``quiet``.
    """

    def __init__(self, total: int, quiet: bool, stream: IO[str] | None = None, delay: float = 1.0,
                 width: int = 30) -> None:
        self.total = max(1, total)
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.delay = delay
        self.width = width
        self.done = 0
        self.t0 = time.perf_counter()
        self.last = -1.0
        self.shown = False

    def advance(self, units: int, label: str) -> None:
        self.done = min(self.total, self.done + units)
        if self.quiet:
            return
        now = time.perf_counter()
        if now - self.t0 < self.delay or (now - self.last < 0.1 and self.done < self.total):
            return
        self.last = now
        frac = self.done / self.total
        fill = int(round(frac * self.width))
        bar = "#" * fill + "." * (self.width - fill)
        self.stream.write(f"\r[{bar}] {100 * frac:5.1f}% {label:<8s} {now - self.t0:6.1f}s")
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown and not self.quiet:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------- vectorized kernels


def lambdified(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable[..., list[Array]]:
    """numpy function of ``args`` returning one array per expression, broadcast to the
    arguments' common shape (SymPy's printing of expressions built by vigen.expr)."""
    fn = sp.lambdify(list(args), list(exprs), modules="numpy")

    def call(*values: Any) -> list[Array]:
        shape = np.broadcast_shapes(*(np.shape(v) for v in values))
        return [np.broadcast_to(np.asarray(r, dtype=np.float64), shape) for r in fn(*values)]

    return call


@dataclass(frozen=True)
class KernelEvaluator:
    """A two-state kernel of a :class:`DiscreteSystem` (roles ``(a, b)``) over a time series.

    ``__call__(xa, xb)`` with arrays of shape (K, s, n) returns (K, s, c): the agent part
    plus the edge parts scattered to their agents, ``c`` the kernel's width.
    """

    system: DiscreteSystem
    kernel: Kernel
    step: float

    def __call__(self, xa: Array, xb: Array) -> Array:
        sy, model = self.system.symbols, self.system.model
        ra, rb = self.kernel.roles
        n = model.dim
        edges = np.asarray(model.edges, dtype=np.intp).reshape(-1, 2)
        I, J = edges[:, 0], edges[:, 1]
        agent_exprs = self.kernel.agent_out["i"]
        width = len(agent_exprs)
        a_args = [*sy.agent[ra], *sy.agent[rb], *model.agent.params, H]
        a_fn = lambdified(agent_exprs, a_args)
        a_par = [np.asarray(v, dtype=np.float64)[None, :] for v in model.agent.values]
        a_vals = a_fn(*(xa[:, :, k] for k in range(n)), *(xb[:, :, k] for k in range(n)), *a_par, self.step)
        out = np.stack(a_vals, axis=-1).astype(np.float64, copy=True)
        if len(I) and self.kernel.edge_out:
            e_args = [*sy.edge_i[ra], *sy.edge_j[ra], *sy.edge_i[rb], *sy.edge_j[rb], *model.edge.params, H]
            e_par = [np.asarray(v, dtype=np.float64)[None, :] for v in model.edge.values]
            states = [xa[:, I, k] for k in range(n)] + [xa[:, J, k] for k in range(n)]
            states += [xb[:, I, k] for k in range(n)] + [xb[:, J, k] for k in range(n)]
            s = xa.shape[1]
            scatter_i = np.zeros((len(I), s))
            scatter_i[np.arange(len(I)), I] = 1.0
            scatter_j = np.zeros((len(J), s))
            scatter_j[np.arange(len(J)), J] = 1.0
            for tag, scatter in (("i", scatter_i), ("j", scatter_j)):
                vals = lambdified(self.kernel.edge_out[tag], e_args)(*states, *e_par, self.step)
                per_edge = np.stack(vals, axis=-1)  # (K, E, c)
                out += np.einsum("kec,es->ksc", per_edge, scatter)
        assert out.shape[-1] == width
        return out


def energies(system: DiscreteSystem, step: float, traj: Array) -> tuple[Array, Array]:
    """(discrete, paper) per-agent energies, each (K-1, s), of a trajectory (K, s, n)."""
    e = KernelEvaluator(system, system.energy, step)(traj[:-1], traj[1:])[..., 0]
    p = KernelEvaluator(system, system.energy_paper, step)(traj[:-1], traj[1:])[..., 0]
    return e, p


def total_momentum(system: DiscreteSystem, step: float, traj: Array) -> Array:
    """``sum_i p_{k,i}^+`` for k = 1 .. K-1, shape (K-1, n)."""
    p = KernelEvaluator(system, system.p_plus, step)(traj[:-1], traj[1:])
    out: Array = p.sum(axis=1)
    return out


def edge_length_errors(traj: Array, edges: NDArray[np.integer[Any]], distances: Array) -> Array:
    """``| |q_i - q_j| - d_ij |`` per step and edge, shape (K, E)."""
    r = traj[:, edges[:, 0]] - traj[:, edges[:, 1]]
    out: Array = np.abs(np.linalg.norm(r, axis=-1) - distances[None, :])
    return out


# ----------------------------------------------------------------- the model


class _ExpressionModel:
    """Duck-typed stand-in for :class:`vigen.reference.Formation` (``s, n, acceleration, rhs``)
    for expression-valued potentials and forces: ``qddot = M^{-1}(-grad V(q) + F(q, v))``."""

    def __init__(self, spec: Spec) -> None:
        from .reference_expr import expression_callables

        self.s, self.n = spec.agents, spec.dimension
        self.masses = np.asarray(spec.masses, dtype=np.float64)
        self.grad_v, self.f = expression_callables(spec)

    def acceleration(self, q: Array, v: Array) -> Array:
        out: Array = (-self.grad_v(q) + self.f(q, v)) / self.masses[:, None]
        return out

    def rhs(self, t: float, y: Array) -> Array:
        del t
        sn = self.s * self.n
        q, v = y[:sn].reshape(self.s, self.n), y[sn:].reshape(self.s, self.n)
        return np.concatenate([v.ravel(), self.acceleration(q, v).ravel()])


def continuous_model(spec: Spec) -> ref.Formation:
    """The continuous model the comparisons integrate (a Formation, or a duck-typed one)."""
    from .verify import formation_of

    if spec.lagrangian is not None:
        raise UserError(f"{spec.source}: lagrangian: the comparisons (euler, rk4, exact) need the default "
                        "kinetic Lagrangian 1/2 m |v|^2; run with --compare none")
    builtin = spec.potential.kind in ("distance", "none") and spec.force.kind in ("consensus", "none")
    if builtin and spec.agent_force is None and spec.potential.kind == "distance" and spec.force.kind == "consensus":
        return formation_of(spec)
    return cast(ref.Formation, _ExpressionModel(spec))


def _chunked(method: Callable[..., tuple[Array, Array]], model: ref.Formation, h: float, q0: Array, v0: Array,
             steps: int, progress: Progress, label: str) -> Array:
    """A one-step method run in chunks (bitwise the same as one call) with progress updates."""
    out = np.empty((steps + 1, *q0.shape))
    out[0] = q0
    q, v, k = q0, v0, 0
    with np.errstate(all="ignore"):  # an unstable Euler run is a result, not an error
        while k < steps:
            c = min(CHUNK, steps - k)
            qs, vs = method(model, h, q, v, c, return_velocities=True)
            out[k + 1:k + c + 1] = qs[1:]
            q, v, k = qs[-1], vs[-1], k + c
            progress.advance(c, label)
    return out


def _run_vi(stepper: Any, q0: Array, v0: Array, steps: int, progress: Progress) -> Array:
    """The stepper's trajectory. The Python backend runs ``simulate`` for the first chunk and
    then ``step`` (the same arithmetic as ``simulate``) so that progress can be shown; other
    backends run ``simulate`` in one call."""
    if stepper.backend != "python" or steps <= CHUNK:
        traj = np.asarray(stepper.simulate(q0, v0, steps), dtype=np.float64)
        progress.advance(steps, "vi")
        return traj
    traj = np.empty((steps + 1, *q0.shape))
    traj[:CHUNK + 1] = stepper.simulate(q0, v0, CHUNK)
    progress.advance(CHUNK, "vi")
    step = stepper.step
    for k in range(CHUNK + 1, steps + 1):
        traj[k] = step(traj[k - 2], traj[k - 1])
        if (k - CHUNK) % CHUNK == 0:
            progress.advance(CHUNK, "vi")
    progress.advance((steps - CHUNK) % CHUNK, "vi")
    return traj


# --------------------------------------------------------------------- inputs


def missing_initial(spec_path: Path, command: str = "vigen simulate") -> SpecError:
    from .yamlio import line_of, load_yaml

    try:
        line = line_of(load_yaml(spec_path), ("initial",))
    except VigenError:
        line = None
    return SpecError(str(spec_path), line, "initial",
                     f"missing; `{command}` needs initial: {{positions: [[...], ...], "
                     "velocities: [[...], ...]} (one row per agent)")


def steps_for(spec: Spec, horizon: float | None) -> tuple[int, float]:
    """``(N, T)``: the number of steps ``N = round(T/h)`` for the horizon, and T itself."""
    from .limits import limits_from_env

    T = horizon if horizon is not None else spec.horizon
    if T is None:
        raise UserError(f"{spec.source}: no horizon: set `horizon:` in the spec or pass --horizon T")
    if not (math.isfinite(T) and T > 0):
        raise UserError(f"--horizon: got {T!r}; expected a positive number")
    h = float(spec.discretization.step)
    steps = max(1, int(round(T / h)))
    limit = limits_from_env().steps
    if steps > limit:
        raise UserError(f"horizon {T!r} needs {steps} steps of {h!r}, above the limit {limit} "
                        "(raise it with VIGEN_MAX_STEPS)")
    return steps, T


def parse_compare(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"euler,rk4,exact"`` -> ``("euler", "rk4", "exact")``; ``"none"`` or ``""`` -> ``()``."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for raw in items:
        m = raw.strip().lower()
        if m in ("", "none"):
            continue
        if m == "vi":
            continue
        if m not in METHODS:
            raise UserError(f"--compare: unknown method {raw.strip()!r}; expected a comma-separated "
                            f"list of {', '.join(METHODS)} (or none)")
        if m not in out:
            out.append(m)
    return tuple(out)


SIMULATION_ENTRIES = frozenset({"stepper", "simulation.npz", *FIGURES})
"""What ``OUT/<name>/`` holds after ``vigen simulate``; a folder holding anything else is
not replaced (it is not a simulation folder: e.g. a stepper folder of ``vigen build``)."""


def foreign_entries(names: list[str], known: Container[str], command: str) -> str | None:
    """Why an existing ``OUT/<name>/`` holding ``names`` must not be replaced by ``command``,
    which writes only ``known`` (None: it may). Hidden ``.stepper.*`` entries are the lock and
    leftovers of older vigen versions."""
    unknown = [n for n in names if n not in known and not n.startswith(".stepper.")]
    if not unknown:
        return None
    more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
    return (f"holds {', '.join(unknown[:3])}{more}, which {command} does not write; expected a folder "
            f"written by {command}, or nothing (give another -o)")


def _replaceable(names: list[str]) -> str | None:
    """Why an existing ``OUT/<name>/`` holding ``names`` must not be replaced (None: it may)."""
    return foreign_entries(names, SIMULATION_ENTRIES, "vigen simulate")


def _fresh_stepper(files: dict[str, bytes] | None, spec: Spec) -> bool:
    """Whether ``files`` (a stepper folder's contents) is the stepper of ``spec``: its
    ``spec.yaml`` is the normalized spec, its ``manifest.json`` was written by the same
    versions of vigen, sympy and casadi and lists exactly the other files, with their sha256."""
    import hashlib
    import json

    from ._version import tool_versions
    from .spec import normalized_yaml

    if files is None or files.get("spec.yaml") != normalized_yaml(spec).encode():
        return False
    try:
        manifest = json.loads(files["manifest.json"])
        listed = manifest["files"]
        return (manifest["tools"] == tool_versions() and set(listed) | {"manifest.json"} == set(files)
                and all(hashlib.sha256(files[n]).hexdigest() == h for n, h in listed.items()))
    except (KeyError, ValueError, TypeError, AttributeError):
        return False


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
    trajs: dict[str, Array] = {"vi": _run_vi(stepper, q0, v0, steps, progress)}
    t = h * np.arange(steps + 1)
    for m in methods:
        assert model is not None
        if m == "euler":
            trajs[m] = _chunked(ref.euler, model, h, q0, v0, steps, progress, m)
        elif m == "rk4":
            trajs[m] = _chunked(ref.rk4, model, h, q0, v0, steps, progress, m)
        else:
            trajs[m] = ref.exact_solution(model, q0, v0, float(t[-1]))(t)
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
            e, ep = energies(system, h, q)
            data[f"q_{m}"] = q
            data[f"energy_{m}"], data[f"energy_total_{m}"] = e, e.sum(axis=1)
            data[f"energy_paper_{m}"], data[f"energy_paper_total_{m}"] = ep, ep.sum(axis=1)
            data[f"momentum_{m}"] = total_momentum(system, h, q)
            if distances is not None:
                data[f"edge_error_{m}"] = edge_length_errors(q, data["edges"], distances)
            if "exact" in trajs:
                data[f"position_error_{m}"] = np.max(np.abs(q - trajs["exact"]), axis=(1, 2))
    _check_against_stepper(stepper, data)
    return data


def _check_against_stepper(stepper: Any, data: dict[str, Any]) -> None:
    """The vectorized kernels must give what the stepper's own functions give (sample steps)."""
    q = data["q_vi"]
    K = q.shape[0] - 1
    for k in sorted({0, K // 3, K - 1}):
        pairs: list[tuple[str, Array, Callable[[Array, Array], Array] | None]] = [
            ("energy", data["energy_vi"][k], getattr(stepper, "energy_discrete", None)),
            ("energy_paper", data["energy_paper_vi"][k], getattr(stepper, "energy_paper", None)),
        ]
        for name, mine, fn in pairs:
            if fn is None or not np.all(np.isfinite(mine)):
                continue
            theirs = np.asarray(fn(q[k], q[k + 1]))
            if not np.allclose(mine, theirs, rtol=1e-9, atol=1e-9 * max(1.0, float(np.max(np.abs(theirs))))):
                raise VigenError(f"internal: vectorized {name} differs from the stepper's at step {k}")
        if k >= 1:
            mom = np.asarray(stepper.momentum(q[k - 1], q[k])).sum(axis=0)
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
