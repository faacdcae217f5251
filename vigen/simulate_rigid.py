"""``vigen simulate`` on a spec of rigid agents (docs/math.md section 14).

:func:`vigen.simulate.run_simulation` hands a rigid spec to :func:`run_rigid_simulation`, which
writes ``OUT/<name>/`` as a whole and atomically, as for point masses
(:func:`vigen.fsio.staged_folder`: a reader sees the previous run's outputs or this run's, never a
mix; an interrupted run leaves the previous ones as they were). With ``h`` the spec's step and
``N = round(T / h)`` steps, the folder holds:

- ``stepper/``: the generated folder (the previous run's when its ``spec.yaml`` is this spec and
  its manifest's hashes match, else generated);
- ``simulation.npz`` with ``t`` (N+1,) ``= k h``, ``methods``, ``step``, ``horizon``, ``backend``,
  ``dimension``, ``edges``, ``masses``, ``inertias`` (``distances`` for a distance potential) and,
  for every method ``<m>``:

  - ``q_<m>`` (N+1, s, n): positions;
  - ``R_<m>`` (N+1, s, 3, 3): attitudes (2-D: the angles, (N+1, s));
  - ``energy_<m>`` (N+1,): ``sum_i |p_i|^2/(2 m_i) + 1/2 Omega_i . J_i Omega_i + sum_e V_e(q, R)``
    at each state (``p = m v``, ``Omega = J^-1 Pi``), one formula for every method: the
    stepper's own symbolic edge energy (:func:`vigen.rigid_kernels.derive_rigid`) evaluated
    with numpy; the run checks it against the stepper's ``energy`` at sample states;
  - ``momentum_<m>`` (N+1, n): ``sum_i p_i``; ``angular_momentum_<m>`` (N+1, 3): the total
    spatial angular momentum ``sum_i (q_i x p_i + R_i Pi_i)`` (2-D: (N+1, 1), ``sum_i (q_i x
    p_i)_z + pi_i``), both conserved only where the forces keep them;
  - ``orthogonality_<m>`` (N+1,): ``max_i max |R_i^T R_i - I|`` (3-D only: an angle is always a
    rotation);
  - ``alignment_<m>`` (N+1,): the largest angle between the attitudes of an edge's two agents,
    ``max_e angle(R_i^T R_j)`` (0 without edges), which goes to 0 as a formation aligns;
  - ``edge_error_<m>`` (N+1, E): ``| |q_i - q_j| - d_ij |`` (distance potentials);
  - with ``exact``: ``attitude_error_<m>`` (N+1,), the largest geodesic angle
    ``|log(R_exact,i^T R_i)|`` over the agents, and ``position_error_<m>`` (N+1,),
    ``max_{i,a} |q_{i,a} - q^exact_{i,a}|``.

  Angles of a 3x3 matrix ``Q`` are ``atan2(|vee(Q - Q^T)|/2, (tr Q - 1)/2)`` (accurate near 0; for
  a matrix off the rotation group it is the angle of its skew and trace parts).

- PNG figures (:mod:`vigen.plots_rigid`), stamped with the archive's sha256:
  ``trajectories.png``, ``attitude_error.png``, ``energy.png``, ``orthogonality.png`` (3-D),
  ``momentum.png``.

Methods. ``vi``: the generated LGVI (``trajectory`` from t = 0). The comparisons integrate the
continuous equations of the reference's model of the spec
(:func:`vigen.rigid_verify.formation_of`, :meth:`vigen.reference_rigid.RigidFormation.continuous_rhs`)
at the spec's step, forces and torques at each stage's time ``t_k + c h``:

- ``euler``: explicit Euler on ``(q, v, R, Omega)``, R as 9 numbers (2-D: the angle);
- ``rk4`` in 3-D is two methods: ``rk4_matrix``, classical RK4 on the same state with
  ``R' = R hat(Omega)``, and ``rk4_quaternion``, classical RK4 on ``(q, v, quat, Omega)`` with
  ``quat' = 1/2 quat * (0, Omega)``, whose attitude (in the forces and in ``R_rk4_quaternion``) is
  the quadratic formula ``(w^2 - |u|^2) I + 2 u u^T + 2 w hat(u)`` without normalization, so
  that the quaternion's drift off the unit sphere shows as a drift off the rotation group. In
  2-D the attitude is an angle, on SO(2) for every method: ``rk4`` is one method;
- ``exact``: DOP853 with ``rtol = atol = 1e-12`` (:func:`vigen.reference_rigid.exact_solution`).
"""

from __future__ import annotations

import sys
from collections import namedtuple
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import reference_rigid as rr
from .errors import UserError, VigenError
from .fsio import Stage, interrupts_deferred, output_folder, read_folder, staged_folder
from .plots import FIGURES
from .plots_rigid import RIGID_FIGURES, rigid_figures
from .simulate_common import (
    CHUNK,
    Progress,
    _fresh_stepper,
    edge_length_errors,
    foreign_entries,
    lambdified,
    parse_compare,
    steps_for,
)
from .spec_model import Spec

Array = NDArray[np.float64]
EXACT_TOL = 1e-12
"""DOP853's ``rtol`` and ``atol`` for ``exact``."""
CHECK_STEPS = 12
"""Steps of the VI run compared with the hand-written reference LGVI."""
RIGID_ENTRIES = frozenset({"stepper", "simulation.npz", *RIGID_FIGURES, *FIGURES})
"""What ``OUT/<name>/`` may hold to be replaced (a point-mass run of the same name included)."""

_State = namedtuple("_State", ["t", "q", "p", "R", "Pi"])


def rigid_methods(compare: str | Sequence[str], dim: int) -> tuple[str, ...]:
    """The comparisons of ``--compare`` for rigid agents: ``rk4`` is ``rk4_quaternion, rk4_matrix``
    in 3-D (module docstring); a bad name is a UserError (:func:`vigen.simulate.parse_compare`)."""
    out: list[str] = []
    for m in parse_compare(compare):
        out += ["rk4_quaternion", "rk4_matrix"] if (m == "rk4" and dim == 3) else [m]
    return tuple(out)


# ------------------------------------------------------------------ rotations


def quaternion_matrix(quat: Array) -> Array:
    """``(w^2 - |u|^2) I + 2 u u^T + 2 w hat(u)`` of ``quat = [w, u]`` (..., 4) WITHOUT normalizing:
    ``|quat|^2`` times a rotation, (..., 3, 3)."""
    w, u = quat[..., 0], quat[..., 1:]
    uu = u[..., :, None] * u[..., None, :]
    out: Array = ((w * w - np.sum(u * u, axis=-1))[..., None, None] * np.eye(3) + 2.0 * uu
                  + 2.0 * w[..., None, None] * rr.hat(u))
    return out


def rotation_angle(Q: Array) -> Array:
    """The angle ``atan2(|vee(Q - Q^T)|/2, (tr Q - 1)/2)`` of matrices (..., 3, 3): the geodesic
    distance of a rotation from I, accurate near 0 and pi."""
    c = 0.5 * (np.trace(Q, axis1=-2, axis2=-1) - 1.0)
    s = 0.5 * np.linalg.norm(rr.vee(Q - np.swapaxes(Q, -1, -2)), axis=-1)
    out: Array = np.arctan2(s, c)
    return out


def angle_gap(a: Array, b: Array) -> Array:
    """``|a - b|`` of angles, wrapped to [0, pi]."""
    d = a - b
    out: Array = np.abs(np.arctan2(np.sin(d), np.cos(d)))
    return out


def orthogonality(R: Array) -> Array:
    """``max_i max |R_i^T R_i - I|`` per state, R (K, s, 3, 3) -> (K,)."""
    out: Array = np.max(np.abs(np.einsum("ksba,ksbc->ksac", R, R) - np.eye(3)), axis=(1, 2, 3))
    return out


def alignment(R: Array, edges: NDArray[np.int64]) -> Array:
    """``max_e angle(R_i^T R_j)`` per state (0 without edges): R (K, s, 3, 3) or angles (K, s)."""
    if edges.size == 0:
        return np.zeros(R.shape[0])
    a, b = edges[:, 0], edges[:, 1]
    if R.ndim == 2:
        ang = angle_gap(R[:, b], R[:, a])
    else:
        ang = rotation_angle(np.einsum("keba,kebc->keac", R[:, a], R[:, b]))
    out: Array = np.max(ang, axis=1)
    return out


def attitude_error(R: Array, R_exact: Array) -> Array:
    """``max_i |log(R_exact,i^T R_i)|`` per state (2-D: the wrapped angle difference)."""
    if R.ndim == 2:
        return np.asarray(np.max(angle_gap(R, R_exact), axis=1), dtype=np.float64)
    out: Array = np.max(rotation_angle(np.einsum("ksba,ksbc->ksac", R_exact, R)), axis=1)
    return out


# ----------------------------------------------------------------- the methods


class _QuaternionModel:
    """The continuous equations on ``y = [q, v, quat (4 per agent), Omega]`` (3-D), with the
    attitude ``quaternion_matrix(quat)`` (unnormalized) wherever the model reads R."""

    def __init__(self, fm: rr.RigidFormation) -> None:
        self.fm = fm
        s, n = fm.s, fm.n
        self.cuts = np.cumsum([s * n, s * n, 4 * s])

    def pack(self, q: Array, v: Array, quat: Array, W: Array) -> Array:
        return np.concatenate([np.ravel(q), np.ravel(v), np.ravel(quat), np.ravel(W)])

    def unpack(self, y: Array) -> tuple[Array, Array, Array, Array]:
        fm = self.fm
        q, v, quat, W = np.split(y, self.cuts)
        return q.reshape(fm.s, fm.n), v.reshape(fm.s, fm.n), quat.reshape(fm.s, 4), W.reshape(fm.s, 3)

    def rhs(self, t: float, y: Array) -> Array:
        fm = self.fm
        q, v, quat, W = self.unpack(y)
        R = quaternion_matrix(quat)
        f, M = fm.forces_and_moments(q, R)
        acc = (f + fm.velocity_force(q, v, t)) / fm.masses[:, None]
        tau = fm.body_torque(R, W, t)
        dW = (np.cross(fm.inertias * W, W) + M + tau) / fm.inertias
        w, u = quat[:, :1], quat[:, 1:]
        # quat * (0, Omega) = (-u . Omega, w Omega + u x Omega)
        dquat = 0.5 * np.concatenate([-np.sum(u * W, axis=1, keepdims=True), w * W + np.cross(u, W)], axis=1)
        return np.concatenate([v.ravel(), acc.ravel(), dquat.ravel(), dW.ravel()])


def integrate(rhs: Callable[[float, Array], Array], y0: Array, h: float, steps: int, method: str,
              progress: Progress, label: str) -> Array:
    """``y_0 .. y_steps`` (steps + 1, len(y0)) of explicit Euler (``method = "euler"``) or classical
    RK4 from t = 0, ``t_k = k h``, RK4's stages at ``t_k``, ``t_k + h/2`` (twice) and ``t_k + h``. A
    run that leaves the finite numbers stays NaN from there (an unstable method is a result)."""
    ys = np.full((steps + 1, y0.size), np.nan)
    ys[0] = y = np.array(y0, dtype=np.float64)
    done = 0
    with np.errstate(all="ignore"):
        for k in range(steps):
            t = k * h
            if method == "euler":
                y = y + h * rhs(t, y)
            else:
                k1 = rhs(t, y)
                k2 = rhs(t + 0.5 * h, y + 0.5 * h * k1)
                k3 = rhs(t + 0.5 * h, y + 0.5 * h * k2)
                k4 = rhs(t + h, y + h * k3)
                y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if not np.all(np.isfinite(y)):
                break
            ys[k + 1] = y
            if k + 1 - done == CHUNK:
                progress.advance(CHUNK, label)
                done = k + 1
    progress.advance(steps - done, label)
    return ys


Run = tuple[Array, Array, Array, Array]
"""``(q, p, R, Pi)`` of a method over the states: (K, s, n), (K, s, n), (K, s, 3, 3) or (K, s),
(K, s, 3) or (K, s)."""


def _matrix_states(fm: rr.RigidFormation, ys: Array) -> Run:
    parts = [fm.unpack(y) for y in ys]
    q, v, R, W = (np.stack([p[i] for p in parts]) for i in range(4))
    return q, fm.masses[None, :, None] * v, R, fm.inertias[None] * W


def comparison(m: str, fm: rr.RigidFormation, data: tuple[Array, Array, Array, Array], quat0: Array | None,
               h: float, steps: int, progress: Progress) -> Run:
    """The states of comparison ``m`` (module docstring) from ``(q0, v0, R0, W0)``."""
    q0, v0, R0, W0 = data
    if m == "exact":
        T = h * steps
        try:
            with np.errstate(all="ignore"):
                q, v, R, W = rr.exact_solution(fm, q0, v0, R0, W0, T, rtol=EXACT_TOL, atol=EXACT_TOL)(
                    h * np.arange(steps + 1))
        except RuntimeError as exc:
            raise UserError(f"--compare exact: {exc} on [0, {T!r}]; expected a model DOP853 can follow "
                            "(leave exact out of --compare)") from None
        progress.advance(steps, m)
        return q, fm.masses[None, :, None] * v, R, fm.inertias[None] * W
    if m == "rk4_quaternion":
        assert quat0 is not None
        model = _QuaternionModel(fm)
        ys = integrate(model.rhs, model.pack(q0, v0, quat0, W0), h, steps, "rk4", progress, m)
        parts = [model.unpack(y) for y in ys]
        q, v, quat, W = (np.stack([p[i] for p in parts]) for i in range(4))
        return q, fm.masses[None, :, None] * v, quaternion_matrix(quat), fm.inertias[None] * W
    method = "euler" if m == "euler" else "rk4"
    ys = integrate(fm.continuous_rhs, fm.pack(q0, v0, R0, W0), h, steps, method, progress, m)
    return _matrix_states(fm, ys)


def run_vi(stepper: Any, backend: str, data: tuple[Array, Array, Array, Array], steps: int,
           progress: Progress) -> Run:
    """The stepper's states from t = 0. The Python backend runs ``trajectory`` for a first chunk and
    then ``step`` (the same arithmetic: the forcing a step reuses is the next state's own) so that
    progress can be shown; other backends run ``trajectory`` in one call."""
    q0, v0, R0, W0 = data
    if backend != "python" or steps <= CHUNK:
        tr = stepper.trajectory(q0, v0, steps, R0, W0)
        progress.advance(steps, "vi")
        return tuple(np.asarray(x, dtype=np.float64) for x in (tr.q, tr.p, tr.R, tr.Pi))  # type: ignore[return-value]
    tr = stepper.trajectory(q0, v0, CHUNK, R0, W0)
    progress.advance(CHUNK, "vi")
    cols: list[list[Array]] = [list(np.asarray(x, dtype=np.float64)) for x in (tr.q, tr.p, tr.R, tr.Pi)]
    state = getattr(stepper, "State", _State)(float(tr.t[-1]), tr.q[-1], tr.p[-1], tr.R[-1], tr.Pi[-1])
    for k in range(CHUNK, steps):
        state = stepper.step(state)
        for col, x in zip(cols, (state.q, state.p, state.R, state.Pi), strict=True):
            col.append(np.asarray(x, dtype=np.float64))
        if (k + 1 - CHUNK) % CHUNK == 0:
            progress.advance(CHUNK, "vi")
    progress.advance((steps - CHUNK) % CHUNK, "vi")
    return tuple(np.stack(c) for c in cols)  # type: ignore[return-value]


# ------------------------------------------------------------------ measures


class EnergyOf:
    """``E = sum_i |p_i|^2/(2 m_i) + 1/2 Pi_i . J_i^-1 Pi_i + sum_e V_e(q_i, q_j, R_i, R_j)`` over a run:
    the edge energy is the stepper's own symbolic kernel (``energy_edge`` of
    :func:`vigen.rigid_kernels.derive_rigid`), evaluated with numpy over all states at once."""

    def __init__(self, spec: Spec) -> None:
        from .rigid_kernels import derive_rigid

        assert spec.rigid is not None
        kern = derive_rigid(spec).energy_edge
        self.dim = spec.dimension
        self.masses = np.asarray(spec.masses, dtype=np.float64)
        J = np.asarray(spec.rigid.inertias, dtype=np.float64)
        self.inertias = J if self.dim == 3 else J[:, 0]
        self.edges = np.asarray(spec.edges, dtype=np.int64).reshape(-1, 2)
        args = [s for _, syms in kern.inputs for s in syms]
        self.zero = kern.zero or self.edges.size == 0
        self.fn = lambdified(list(kern.output("V")), args)
        self.params = [np.asarray(v, dtype=np.float64)[None, :] for v in kern.values]

    def __call__(self, q: Array, p: Array, R: Array, Pi: Array) -> Array:
        kin = (np.sum(p * p / (2.0 * self.masses[None, :, None]), axis=(1, 2))
               + np.sum((0.5 * Pi * Pi / self.inertias[None]).reshape(Pi.shape[0], -1), axis=1))
        if self.zero:
            out: Array = kin
            return out
        a, b = self.edges[:, 0], self.edges[:, 1]
        K = q.shape[0]
        Rf = R.reshape(K, R.shape[1], -1)
        cols = ([q[:, a, c] for c in range(self.dim)] + [q[:, b, c] for c in range(self.dim)]
                + [Rf[:, a, c] for c in range(Rf.shape[2])] + [Rf[:, b, c] for c in range(Rf.shape[2])])
        pot = self.fn(*cols, *self.params)[0]
        out = kin + np.sum(pot, axis=1)
        return out


def momenta(q: Array, p: Array, R: Array, Pi: Array) -> tuple[Array, Array]:
    """``(sum_i p_i, sum_i (q_i x p_i + R_i Pi_i))``; 2-D the angular one is ``sum_i (q_i x p_i)_z + pi_i``
    as (K, 1)."""
    lin: Array = p.sum(axis=1)
    if q.shape[2] == 3:
        ang: Array = np.cross(q, p).sum(axis=1) + np.einsum("ksab,ksb->ka", R, Pi)
    else:
        ang = (q[..., 0] * p[..., 1] - q[..., 1] * p[..., 0] + Pi).sum(axis=1)[:, None]
    return lin, ang


def measures(spec: Spec, runs: dict[str, Run], h: float, steps: int, backend: str) -> dict[str, Any]:
    """The arrays of ``simulation.npz`` (module docstring) of the methods' states."""
    assert spec.rigid is not None
    dim = spec.dimension
    edges = np.asarray(spec.edges, dtype=np.int64).reshape(-1, 2)
    t: Array = h * np.arange(steps + 1, dtype=np.float64)
    data: dict[str, Any] = {"t": t, "methods": np.array(list(runs)), "step": h, "horizon": float(t[-1]),
                            "backend": backend, "dimension": dim, "edges": edges,
                            "masses": np.asarray(spec.masses, dtype=np.float64),
                            "inertias": np.asarray(spec.rigid.inertias, dtype=np.float64)}
    distances = (np.asarray(spec.potential.distances, dtype=np.float64)
                 if spec.potential.kind == "distance" else None)
    if distances is not None:
        data["distances"] = distances
    energy = EnergyOf(spec)
    with np.errstate(all="ignore"):
        for m, (q, p, R, Pi) in runs.items():
            data[f"q_{m}"], data[f"R_{m}"] = q, R
            data[f"energy_{m}"] = energy(q, p, R, Pi)
            data[f"momentum_{m}"], data[f"angular_momentum_{m}"] = momenta(q, p, R, Pi)
            if dim == 3:
                data[f"orthogonality_{m}"] = orthogonality(R)
            data[f"alignment_{m}"] = alignment(R, edges)
            if distances is not None:
                data[f"edge_error_{m}"] = edge_length_errors(q, edges, distances)
            if "exact" in runs:
                qe, _, Re, _ = runs["exact"]
                data[f"attitude_error_{m}"] = attitude_error(R, Re)
                data[f"position_error_{m}"] = np.max(np.abs(q - qe), axis=(1, 2))
    return data


def check_against_stepper(stepper: Any, spec: Spec, vi: Run, data: dict[str, Any],
                          initial: tuple[Array, Array, Array, Array]) -> None:
    """The arrays of the VI run must be what the stepper's own functions give at sample states
    (``energy``, ``momentum``, ``angular_momentum``, ``orthogonality_error``: two evaluations of one
    formula, the quantities need not be conserved), and its first :data:`CHECK_STEPS` states those
    of the hand-written reference LGVI (:func:`vigen.rigid_verify.reference_of`)."""
    from .rigid_verify import TRAJECTORY_TOL, _gap, reference_of

    q, p, R, Pi = vi
    K = q.shape[0] - 1
    t = data["t"]
    make = getattr(stepper, "State", _State)

    def close(mine: Any, theirs: Any) -> bool:
        a, b = np.asarray(mine, dtype=np.float64), np.asarray(theirs, dtype=np.float64)
        return bool(np.allclose(a, b, rtol=1e-9, atol=1e-9 * max(1.0, float(np.max(np.abs(b))))))

    for k in sorted({0, K // 3, K}):
        st = make(float(t[k]), q[k], p[k], R[k], Pi[k])
        pairs = [("energy", data["energy_vi"][k], stepper.energy(st)),
                 ("momentum", data["momentum_vi"][k], stepper.momentum(st)),
                 ("angular momentum", data["angular_momentum_vi"][k], stepper.angular_momentum(st))]
        if "orthogonality_vi" in data and hasattr(stepper, "orthogonality_error"):
            pairs.append(("orthogonality", data["orthogonality_vi"][k], stepper.orthogonality_error(R[k])))
        for name, mine, theirs in pairs:
            if name == "orthogonality":
                ok = abs(float(mine) - float(theirs)) <= 4e-15
            else:
                ok = close(mine, theirs)
            if not ok:
                raise VigenError(f"internal: the {name} of the VI run differs from the stepper's at step {k}")
    n = min(CHECK_STEPS, K)
    ref = reference_of(spec).trajectory(*initial, n)
    gap = max(_gap(a[:n + 1], b) for a, b in zip((q, p, R, Pi), (ref.q, ref.p, ref.R, ref.Pi), strict=True))
    if not gap <= TRAJECTORY_TOL:
        raise VigenError(f"internal: the VI run differs from the reference LGVI by {gap:.1e} (relative) over its "
                         f"first {n} steps; this is a vigen bug")


# ------------------------------------------------------------------------ main


def stage_rigid_stepper(spec: Spec, out: Path, stage: Stage) -> None:
    """Write the rigid stepper of ``spec`` into ``stage``'s ``stepper/``: the previous run's when it is
    fresh (:func:`vigen.simulate._fresh_stepper`), else generated."""
    from .build import generate

    files = read_folder(out / spec.name / "stepper", below=out)
    if files is None or not _fresh_stepper(files, spec):
        files = dict(generate(spec).files)
    for name, data in sorted(files.items()):
        stage.write(f"stepper/{name}", data)


def load_rigid_stepper(folder: Path, backend: str) -> Any:
    """``vigen.load_rigid(folder, backend)`` without writing ``__pycache__`` into ``folder``."""
    from .runtime import load_rigid

    before = sys.dont_write_bytecode
    sys.dont_write_bytecode = True
    try:
        return load_rigid(folder, backend)
    finally:
        sys.dont_write_bytecode = before


def _replaceable(names: list[str]) -> str | None:
    return foreign_entries(names, RIGID_ENTRIES, "vigen simulate")


def run_rigid_simulation(spec: Spec, out_dir: str | Path = "simulations",
                         compare: str | Sequence[str] = "euler,rk4,exact", horizon: float | None = None,
                         backend: str = "python", quiet: bool = False) -> Path:
    """``vigen simulate`` on a loaded rigid spec with initial data (module docstring); returns ``OUT/<name>``.

    Every input is checked before any work (a bad ``--compare``, horizon, backend or ``-o`` is a
    UserError and writes nothing); ``OUT/<name>/`` is then replaced as a whole, as for point masses
    (:func:`vigen.simulate.run_simulation`).
    """
    from .rigid_verify import formation_of, initial_data

    assert spec.rigid is not None and spec.initial is not None
    methods = rigid_methods(compare, spec.dimension)
    steps, _ = steps_for(spec, horizon)
    if backend not in ("python", "c"):
        raise UserError(f"--backend: got {backend!r}; expected python or c")
    h = float(spec.discretization.step)
    out = output_folder(out_dir, create=False)
    target = out / spec.name
    initial = initial_data(spec)
    quat0 = None
    if spec.dimension == 3:
        given = spec.initial.attitudes
        raw = (np.asarray(given, dtype=np.float64) if given is not None
               else np.tile([1.0, 0.0, 0.0, 0.0], (spec.agents, 1)))
        quat0 = raw / np.linalg.norm(raw, axis=1, keepdims=True)

    def waiting(folder: Path) -> None:
        if not quiet:
            print(f"vigen: waiting for another vigen run on {folder}", file=sys.stderr, flush=True)

    with ExitStack() as gate, staged_folder(target, replaceable=_replaceable, on_wait=waiting) as stage:
        stage_rigid_stepper(spec, out, stage)
        stepper = load_rigid_stepper(stage.path / "stepper", backend)
        progress = Progress(steps * (1 + len(methods)), quiet)
        runs: dict[str, Run] = {"vi": run_vi(stepper, backend, initial, steps, progress)}
        fm = formation_of(spec)
        for m in methods:
            runs[m] = comparison(m, fm, initial, quat0, h, steps, progress)
        progress.close()
        data = measures(spec, runs, h, steps, backend)
        check_against_stepper(stepper, spec, runs["vi"], data, initial)
        with stage.open("simulation.npz") as fh:
            np.savez(fh, **data)
        digest = stage.sha256("simulation.npz")
        for name, png in rigid_figures(data, spec, digest).items():
            stage.write(name, png)
        gate.enter_context(interrupts_deferred())
        stage.commit()
        if not quiet:
            print(summary(data, target))
    return target


def _largest(x: Array, t: Array, unit: str = "") -> str:
    """``max x`` as text, or where x stops being finite (a diverging method)."""
    bad = ~np.isfinite(x)
    if np.any(bad):
        return f"not finite from t = {float(t[int(np.argmax(bad))]):.4g}"
    return f"{float(np.max(x)):.2e}{unit}"


def summary(data: dict[str, Any], target: Path) -> str:
    """What ``vigen simulate`` prints: per method the final orthogonality (3-D), the energy and its
    drift (against exact when it ran: ``max_k |E_k - E^exact_k|``; else ``E_N - E_0``), the largest
    attitude error against exact, the final alignment angle and edge-length error."""
    t = np.asarray(data["t"])
    lines = [f"wrote {target / 'simulation.npz'} ({len(t) - 1} steps of {data['step']!r})"]
    width = max(len(str(m)) for m in data["methods"])
    with np.errstate(all="ignore"):
        for m in data["methods"]:
            bits = []
            if f"orthogonality_{m}" in data:
                bits.append(f"final |R^T R - I| {float(data[f'orthogonality_{m}'][-1]):.2e}")
            e = np.asarray(data[f"energy_{m}"])
            bits.append(f"energy {float(e[0]):.6g} -> {float(e[-1]):.6g}")
            if "energy_exact" in data and m != "exact":
                bits.append(f"energy drift vs exact {_largest(np.abs(e - data['energy_exact']), t)}")
            elif "energy_exact" not in data:
                bits.append(f"energy drift {float(e[-1] - e[0]):+.2e}")
            if f"attitude_error_{m}" in data and m != "exact":
                bits.append(f"max attitude error {_largest(data[f'attitude_error_{m}'], t, ' rad')}")
            bits.append(f"final alignment {float(data[f'alignment_{m}'][-1]):.2e} rad")
            if f"edge_error_{m}" in data:
                bits.append(f"final edge error {float(np.max(data[f'edge_error_{m}'][-1])):.2e}")
            lines.append(f"  {str(m):{width}s}  " + ", ".join(bits))
    return "\n".join(lines)
