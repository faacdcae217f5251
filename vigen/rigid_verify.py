"""Rigid steppers against the hand-written reference LGVI (docs/math.md section 14).

:func:`formation_of` writes the reference's :class:`~vigen.reference_rigid.RigidFormation` from the
spec's numbers: the built-in terms (distance potential, consensus, alignment, damping) by the
reference's own hand-written formulas; user expressions as callables of the parsed continuous
model (SymPy gradients in the matrix entries, evaluated with numpy), so the discrete mechanics,
the moments and the Lie group update stay the reference's own. :func:`compare` runs a stepper
(anything with ``trajectory``) and the reference from the same data and reports the gaps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from . import reference_rigid as rr
from .expr import parse_expression
from .model import TIME
from .spec_model import Spec

Array = NDArray[np.float64]
STEPS = 12
"""Steps of the build's self check."""
TRAJECTORY_TOL = 1e-8
"""Largest relative gap to the reference of a correct stepper (both solve the same equations; the
Newton solves stop within newton.tolerance)."""
ORTHOGONALITY_TOL = 1e-11
"""Largest ``|R^T R - I|`` of a correct 3-D stepper over a check (a product of rotations: round-off)."""
DRIFT_TOL = 1e-10
"""Largest relative drift of the total linear and angular momentum where the forces keep them."""


def _builtin_positions(spec: Spec) -> bool:
    """Whether the reference's own distance potential and consensus cover the spec's positions."""
    pot, frc = spec.potential, spec.force
    plain_pot = pot.kind == "none" or (pot.kind == "distance" and not pot.directed)
    plain_frc = frc.kind == "none" or (frc.kind == "consensus" and not frc.directed)
    return plain_pot and plain_frc and spec.agent_force is None and spec.lagrangian is None


def _matrix_symbols(prefix: str, n: int) -> sp.Matrix:
    return sp.Matrix(n, n, [sp.Symbol(f"{prefix}{a}{b}", real=True) for a in range(n) for b in range(n)])


def _edge_potentials(spec: Spec) -> tuple[rr.EdgePotential, ...]:
    """The spec's attitude expression potential, one :class:`EdgePotential` per edge (its parameters bound)."""
    att = spec.rigid.attitude if spec.rigid is not None else None
    if att is None or att.potential != "expression" or att.potential_expr is None:
        return ()
    n = spec.dimension
    Ri, Rj = _matrix_symbols("A", n), _matrix_symbols("B", n)
    r = sp.Matrix([sp.Symbol(f"x{a}", real=True) for a in range(n)])
    params = {p.name: sp.Symbol(f"@{p.name}", real=True) for p in att.potential_parameters}
    U = parse_expression(att.potential_expr, {"R_i": Ri, "R_j": Rj, "r": r}, params, shape="scalar", dim=n,
                         file=spec.source)
    args = [*Ri, *Rj, *r, *params.values()]
    grads = [sp.diff(U, x) for x in [*Ri, *Rj, *r]]
    fn = sp.lambdify(args, [U, *grads], modules="numpy")
    out = [(i, j, [float(p.values[e]) for p in att.potential_parameters]) for e, (i, j) in enumerate(spec.edges)]
    nn = n * n

    def make(i: int, j: int, vals: list[float]) -> rr.EdgePotential:
        def value(A: Array, B: Array, r: Array) -> float:
            return float(fn(*A.ravel(), *B.ravel(), *r, *vals)[0])

        def grad(A: Array, B: Array, r: Array) -> tuple[Array, Array, Array]:
            res = fn(*A.ravel(), *B.ravel(), *r, *vals)
            g = np.asarray([float(x) for x in res[1:]], dtype=np.float64)
            return g[:nn].reshape(n, n), g[nn:2 * nn].reshape(n, n), g[2 * nn:]

        return rr.EdgePotential.build([(i, j)], value, grad)

    return tuple(make(i, j, vals) for i, j, vals in out)


def _torque(spec: Spec) -> rr.Torque | None:
    """The spec's expression torque as the reference's batched callable."""
    att = spec.rigid.attitude if spec.rigid is not None else None
    if att is None or att.force != "expression" or att.force_expr is None:
        return None
    n = spec.dimension
    R = _matrix_symbols("A", n)
    params = {p.name: sp.Symbol(f"@{p.name}", real=True) for p in att.force_parameters}
    if n == 3:
        W = sp.Matrix([sp.Symbol(f"w{a}", real=True) for a in range(3)])
        tau = list(parse_expression(att.force_expr, {"R": R, "Omega": W, "t": TIME}, params, shape="vector", dim=3,
                                    file=spec.source))
        wargs = list(W)
    else:
        w = sp.Symbol("w0", real=True)
        tau = [parse_expression(att.force_expr, {"R": R, "omega": w, "t": TIME}, params, shape="scalar", dim=2,
                                file=spec.source)]
        wargs = [w]
    fn = sp.lambdify([*R, *wargs, TIME, *params.values()], tau, modules="numpy")
    table = [np.asarray(p.values, dtype=np.float64) for p in att.force_parameters]
    s = spec.agents

    def torque(Rm: Array, Wv: Array, t: float) -> Array:
        Wm = np.asarray(Wv, dtype=np.float64).reshape(s, -1)
        cols = [Rm[:, a, b] for a in range(n) for b in range(n)] + [Wm[:, a] for a in range(Wm.shape[1])]
        res = fn(*cols, np.full(s, t), *table)
        out = np.column_stack([np.broadcast_to(np.asarray(x, dtype=np.float64), (s,)) for x in res])
        return out if n == 3 else out[:, 0]

    return torque


def formation_of(spec: Spec) -> rr.RigidFormation:
    """The reference's model of a rigid spec (module docstring)."""
    rigid = spec.rigid
    assert rigid is not None
    n = spec.dimension
    J = np.asarray(rigid.inertias, dtype=np.float64)
    J = J if n == 3 else J[:, 0]
    E = len(spec.edges)
    att = rigid.attitude
    kw: dict[str, Any] = {}
    if _builtin_positions(spec):
        pot, frc = spec.potential, spec.force
        kw.update(distances=pot.distances if pot.kind == "distance" else 0.0,
                  distance_gains=1.0 if pot.kind == "distance" else 0.0,
                  consensus_gains=frc.gains if frc.kind == "consensus" else 0.0)
    else:
        from .reference_expr import expression_callables

        grad_v, force = expression_callables(spec)
        kw.update(distances=0.0, distance_gains=0.0, consensus_gains=0.0, position_gradient=grad_v,
                  position_force=force)
    return rr.RigidFormation.build(
        spec.masses, J, np.asarray(spec.edges, dtype=np.int64).reshape(-1, 2),
        alignment_gains=att.alignment_gains if att.potential == "alignment" else np.zeros(E),
        damping=att.damping if att.force == "damping" else 0.0, dim=n,
        edge_potentials=_edge_potentials(spec), torque=_torque(spec), **kw)


def reference_of(spec: Spec) -> rr.LGVI:
    """The reference LGVI of ``spec`` at its step and Newton cap."""
    d = spec.discretization
    return rr.LGVI(formation_of(spec), d.step, max_iter=max(50, d.newton.max_iterations))


def initial_data(spec: Spec, seed: int = 7) -> tuple[Array, Array, Array, Array]:
    """``(q0, v0, R0, W0)``: the spec's initial data (identity and zero where attitudes are not
    given), or a fixed pseudo-random configuration of moderate size."""
    s, n = spec.agents, spec.dimension
    ini = spec.initial
    if ini is not None:
        q0 = np.asarray(ini.positions, dtype=np.float64)
        v0 = np.asarray(ini.velocities, dtype=np.float64)
    else:
        rng = np.random.default_rng(seed)
        q0 = rng.uniform(-1.0, 1.0, (s, n)) * 2.0
        v0 = rng.uniform(-0.2, 0.2, (s, n))
    if ini is not None and ini.attitudes is not None:
        R0 = (rr.quat_to_matrix(_unit(np.asarray(ini.attitudes, dtype=np.float64))) if n == 3
              else np.asarray(ini.attitudes, dtype=np.float64)[:, 0])
    elif ini is None:
        rng = np.random.default_rng(seed + 1)
        R0 = rr.quat_to_matrix(_unit(rng.normal(size=(s, 4)))) if n == 3 else rng.uniform(-1.0, 1.0, s)
    else:
        R0 = np.tile(np.eye(3), (s, 1, 1)) if n == 3 else np.zeros(s)
    if ini is not None and ini.angular_velocities is not None:
        W0 = np.asarray(ini.angular_velocities, dtype=np.float64)
        W0 = W0 if n == 3 else W0[:, 0]
    elif ini is None:
        W0 = np.random.default_rng(seed + 2).uniform(-0.3, 0.3, (s, 3) if n == 3 else s)
    else:
        W0 = np.zeros((s, 3) if n == 3 else s)
    return q0, v0, R0, W0


def _unit(x: Array) -> Array:
    return np.asarray(x / np.linalg.norm(x, axis=-1, keepdims=True), dtype=np.float64)


@dataclass(frozen=True)
class RigidReport:
    """Gaps of a stepper's trajectory against the reference's: positions and momenta relative to
    their largest entries, attitudes and body angular momenta likewise; ``orthogonality`` is the
    stepper's ``max |R^T R - I|`` (3-D), ``momentum_drift`` the change of its total linear and
    angular momentum relative to their size, each where the forces keep it (None: neither is kept,
    :func:`conserves_momentum`)."""

    positions: float
    momenta: float
    attitudes: float
    angular_momenta: float
    orthogonality: float
    momentum_drift: float | None
    steps: int
    label: str = ""
    """``[backend] name``, for ``vigen check``'s lines."""

    @property
    def worst(self) -> float:
        return max(self.positions, self.momenta, self.attitudes, self.angular_momenta)

    def ok(self) -> bool:
        """Within :data:`TRAJECTORY_TOL` of the reference, on the rotation group to
        :data:`ORTHOGONALITY_TOL`, momenta kept to :data:`DRIFT_TOL` where the forces keep them."""
        return (self.worst <= TRAJECTORY_TOL and self.orthogonality <= ORTHOGONALITY_TOL
                and (self.momentum_drift is None or self.momentum_drift <= DRIFT_TOL))

    def line(self) -> str:
        drift = "" if self.momentum_drift is None else f", momentum drift {self.momentum_drift:.1e}"
        head = f"{self.label} " if self.label else ""
        return (f"{head}{self.steps} steps against the reference LGVI: positions {self.positions:.1e}, momenta "
                f"{self.momenta:.1e}, attitudes {self.attitudes:.1e}, angular momenta {self.angular_momenta:.1e}"
                f" (relative), orthogonality {self.orthogonality:.1e}{drift}")


def _gap(a: Array, b: Array) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = max(float(np.max(np.abs(b))) if b.size else 0.0, 1e-300)
    return float(np.max(np.abs(a - b))) / max(scale, 1.0) if b.size else 0.0


def conserves_momentum(spec: Spec) -> tuple[bool, bool]:
    """Whether the forces keep the total linear momentum, and the total spatial angular momentum.

    Linear: no agent force and no directed edge (the edge forces are then pairwise opposite; body
    torques do not act on it). Angular: besides, no edge force at all (a consensus force is
    parallel to ``v_i - v_j``, not to ``q_i - q_j``) and no body torque."""
    att = spec.rigid.attitude if spec.rigid is not None else None
    linear = (spec.agent_force is None and not spec.potential.directed and not spec.force.directed
              and spec.force.kind in ("none", "consensus"))
    angular = linear and spec.force.kind == "none" and (att is None or att.force == "none")
    return linear, angular


def compare(stepper: Any, spec: Spec, steps: int = STEPS,
            data: tuple[Array, Array, Array, Array] | None = None) -> RigidReport:
    """Run ``stepper.trajectory`` and the reference from the same data and report the gaps."""
    q0, v0, R0, W0 = initial_data(spec) if data is None else data
    tr = stepper.trajectory(q0, v0, steps, R0, W0)
    ref = reference_of(spec).trajectory(q0, v0, R0, W0, steps)
    R = np.asarray(tr.R, dtype=np.float64)
    ortho = (float(np.max(np.abs(np.einsum("ksba,ksbc->ksac", R, R) - np.eye(3)))) if spec.dimension == 3 else 0.0)
    drift = None
    linear, angular = conserves_momentum(spec)
    kept = ([np.asarray(stepper.momentum(tr), dtype=np.float64)] if linear else []) + (
        [np.asarray(stepper.angular_momentum(tr), dtype=np.float64)] if angular else [])
    if kept:
        size = max(max(float(np.max(np.abs(x))) for x in kept), 1.0)
        drift = max(float(np.max(np.abs(x - x[0]))) for x in kept) / size
    return RigidReport(_gap(tr.q, ref.q), _gap(tr.p, ref.p), _gap(tr.R, ref.R), _gap(tr.Pi, ref.Pi), ortho, drift,
                       steps)
