"""The continuous model with its Jacobians, for the RK4 prediction of :mod:`vigen.estimation`.

The extended Kalman filter with an RK4 prediction model (docs/estimation.md section 5)
needs the acceleration of the continuous model (docs/math.md section 1.4),

    qddot = a(q, v) = M^{-1} (-grad V(q) + F(q, v)),

and its exact Jacobians ``A_q = da/dq`` and ``A_v = da/dv`` (each ``(s n, s n)``,
agent-major), from which the RK4 stages are linearized exactly (:func:`rk4_tangent`).

- The built-in model (distance potential ``V_e = 1/4 (|r|^2 - d_e^2)^2``, consensus
  ``f = -w_e (v_i - v_j)``) is written out by hand, vectorized over edges
  (:class:`BuiltinDynamics`): per edge ``d^2 V_e/dr^2 = (|r|^2 - d^2) I + 2 r r^T``
  enters the blocks ``(a, a), (b, b)`` with ``+`` and ``(a, b), (b, a)`` with ``-``, and
  ``dF/dv = -(L_w (x) I_n)``, ``dF/dq = 0``.
- Every other model the spec can state (expression potentials, edge forces, agent
  forces; also ``none``) is differentiated by SymPy from the spec's parsed model
  (:func:`vigen.model.build_model`: the expressions are already SymPy trees, nothing is
  ``eval``-ed or ``sympify``-ed), one generic edge and one generic agent, and evaluated
  with numpy over all edges at once (:class:`ExpressionDynamics`).
- A custom agent ``lagrangian`` is refused (:class:`~vigen.errors.UserError`): the truth
  of ``vigen estimate`` and this prediction model are ``M qddot = -grad V + F`` with the
  kinetic energy ``1/2 m |v|^2`` (as for the comparisons of ``vigen simulate``).

Both classes answer ``acceleration(q, v) -> (s, n)`` and ``jacobian(q, v) -> (A_q, A_v)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from .errors import UserError
from .simulate import lambdified
from .spec_model import Spec

if TYPE_CHECKING:  # SymPy is imported only for expression models (it takes half a second)
    import sympy as sp

Array = NDArray[np.float64]
Index = NDArray[np.intp]


class Dynamics(Protocol):
    """``qddot = a(q, v)`` of a formation of ``s`` agents in ``R^n``, with its Jacobians."""

    s: int
    n: int
    masses: Array

    def acceleration(self, q: Array, v: Array) -> Array:
        """``a(q, v)``, shape ``(s, n)``."""
        ...

    def jacobian(self, q: Array, v: Array) -> tuple[Array, Array]:
        """``(da/dq, da/dv)``, each ``(s n, s n)`` agent-major."""
        ...


def _vector_index(agents: Index, n: int) -> Index:
    """Flat indices ``agent * n + a``, shape ``(len(agents), n)``."""
    out: Index = agents[:, None] * n + np.arange(n)[None, :]
    return out


def _block_index(rows: Index, cols: Index, n: int, N: int) -> Index:
    """Flat indices into an ``(N, N)`` matrix of the ``n x n`` blocks ``(rows[e], cols[e])``,
    shape ``(len(rows), n, n)``."""
    r = _vector_index(rows, n)[:, :, None]
    c = _vector_index(cols, n)[:, None, :]
    out: Index = r * N + c
    return out


class _Assembler:
    """Dense ``(N, N)`` matrices from per-edge and per-agent ``n x n`` blocks, by one bincount."""

    def __init__(self, s: int, n: int, edges: Index) -> None:
        self.N = s * n
        a, b = edges[:, 0], edges[:, 1]
        agents = np.arange(s, dtype=np.intp)
        parts = []
        for rows, cols in ((a, a), (a, b), (b, a), (b, b), (agents, agents)):
            parts.append(_block_index(rows, cols, n, self.N).ravel())
        # edge blocks ii, ij, ji, jj (each (E, n, n)), then agent blocks (s, n, n)
        self.edge_index = np.concatenate(parts[:4])
        self.full_index = np.concatenate(parts)
        self.vector_edges = np.concatenate([_vector_index(a, n).ravel(), _vector_index(b, n).ravel()])
        self.vector_agents = np.arange(self.N, dtype=np.intp)

    def matrix(self, edge_blocks: Array, agent_blocks: Array | None = None) -> Array:
        """``edge_blocks`` (4, E, n, n) in the order ii, ij, ji, jj; ``agent_blocks`` (s, n, n)."""
        if agent_blocks is None:
            flat = np.bincount(self.edge_index, edge_blocks.ravel(), minlength=self.N * self.N)
        else:
            flat = np.bincount(self.full_index, np.concatenate([edge_blocks.ravel(), agent_blocks.ravel()]),
                               minlength=self.N * self.N)
        return np.asarray(flat, dtype=np.float64).reshape(self.N, self.N)

    def vector(self, on_i: Array, on_j: Array) -> Array:
        """``out_a += on_i[e]``, ``out_b += on_j[e]`` for every edge ``e = (a, b)``; ``(N,)``."""
        w = np.concatenate([on_i.ravel(), on_j.ravel()])
        return np.asarray(np.bincount(self.vector_edges, w, minlength=self.N), dtype=np.float64)


# ------------------------------------------------------------------ built-in model


class BuiltinDynamics:
    """The built-in model, by hand: ``m_i qddot_i = -sum_j (|q_ij|^2 - d_ij^2) q_ij - sum_j w_ij (v_i - v_j)``.

    ``A_q = -M^{-1} grad^2 V(q)``, ``A_v = -M^{-1} (L_w (x) I_n)`` (constant).
    """

    def __init__(self, masses: Array, edges: Index, distances: Array, gains: Array, dim: int) -> None:
        self.masses = np.asarray(masses, dtype=np.float64)
        self.s, self.n = int(self.masses.shape[0]), int(dim)
        self.edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
        self.I, self.J = self.edges[:, 0].copy(), self.edges[:, 1].copy()
        E = self.edges.shape[0]
        self.d2 = np.asarray(distances, dtype=np.float64) ** 2
        self.w = np.asarray(gains, dtype=np.float64)
        self._asm = _Assembler(self.s, self.n, self.edges)
        self._inv_m = np.repeat(1.0 / self.masses, self.n)
        self._inv_m_col = (1.0 / self.masses)[:, None]
        self._eye = np.eye(self.n)
        # Small formations: relative vectors and the scatter back to agents as products with
        # the incidence matrix (one numpy call each); larger ones by index and bincount.
        self._dense = self.s * E <= 4096
        self._D = np.zeros((E, self.s))
        self._D[np.arange(E), self.I] = 1.0
        self._D[np.arange(E), self.J] = -1.0
        self._DT_neg = -self._D.T.copy()
        self._wcol = self.w[:, None]
        lap = np.broadcast_to(self.w[:, None, None] * self._eye, (E, self.n, self.n))
        self._a_v = -self._inv_m[:, None] * self._asm.matrix(np.stack([lap, -lap, -lap, lap]))

    def _rel(self, x: Array) -> Array:
        if self._dense:
            out: Array = self._D @ x
            return out
        return np.asarray(x.take(self.I, axis=0) - x.take(self.J, axis=0))

    def acceleration(self, q: Array, v: Array) -> Array:
        r = self._rel(q)
        c = (np.einsum("ea,ea->e", r, r) - self.d2)[:, None] * r + self._wcol * self._rel(v)
        if self._dense:
            out: Array = (self._DT_neg @ c) * self._inv_m_col
            return out
        f = self._asm.vector(-c, c)
        return np.asarray((f * self._inv_m).reshape(self.s, self.n))

    def jacobian(self, q: Array, v: Array) -> tuple[Array, Array]:
        del v
        r = self._rel(q)
        he = (np.einsum("ea,ea->e", r, r) - self.d2)[:, None, None] * self._eye + 2.0 * r[:, :, None] * r[:, None, :]
        hess = self._asm.matrix(np.concatenate([he, -he, -he, he]))
        a_q: Array = -self._inv_m[:, None] * hess
        return a_q, self._a_v


# --------------------------------------------------------------- expression models


class ExpressionDynamics:
    """Any model of the spec but a custom Lagrangian, differentiated by SymPy.

    Per edge ``(i, j)`` the force on ``i`` is ``-dV/dq_i + f(q_i, q_j, v_i, v_j)`` and on ``j``
    ``-dV/dq_j + f(q_j, q_i, v_j, v_i)``; per agent ``F^a(q, v)``. Their derivatives by
    ``q_i, q_j, v_i, v_j`` are the blocks of ``dF/dq`` and ``dF/dv``, divided by the masses.
    """

    def __init__(self, spec: Spec) -> None:
        import sympy as sp

        from .model import build_model

        if spec.lagrangian is not None:
            raise UserError(f"{spec.source}: lagrangian: vigen estimate needs the kinetic Lagrangian "
                            "1/2 m |v|^2 (its truth and its RK4 model are M qddot = -grad V + F); "
                            "remove the lagrangian key")
        model = build_model(spec)
        self.s, self.n = model.agents, model.dim
        n = self.n
        self.masses = np.asarray(spec.masses, dtype=np.float64)
        self.edges = np.asarray(model.edges, dtype=np.intp).reshape(-1, 2)
        self.I, self.J = self.edges[:, 0].copy(), self.edges[:, 1].copy()
        self._inv_m = np.repeat(1.0 / self.masses, n)
        self._asm = _Assembler(self.s, n, self.edges)
        ed, ag = model.edge, model.agent
        on_i = [-sp.diff(ed.potential, x) + ed.force_i[a] for a, x in enumerate(ed.qi)]
        fj = ed.force_j()
        on_j = [-sp.diff(ed.potential, x) + fj[a] for a, x in enumerate(ed.qj)]
        e_args = [*ed.qi, *ed.qj, *ed.vi, *ed.vj, *ed.params]
        a_args = [*ag.q, *ag.v, *ag.params]

        def blocks(rows: list[sp.Expr], wrt: sp.Matrix) -> list[sp.Expr]:
            return [sp.diff(f, x) for f in rows for x in wrt]

        # dF/dq: ii, ij, ji, jj; dF/dv: ii, ij, ji, jj  (each n*n entries, row-major)
        jac_q = blocks(on_i, ed.qi) + blocks(on_i, ed.qj) + blocks(on_j, ed.qi) + blocks(on_j, ed.qj)
        jac_v = blocks(on_i, ed.vi) + blocks(on_i, ed.vj) + blocks(on_j, ed.vi) + blocks(on_j, ed.vj)
        self._edge_force = lambdified(on_i + on_j, e_args)
        self._edge_jac = lambdified(jac_q + jac_v, e_args)
        self._agent = any(c != 0 for c in ag.force)
        self._agent_force = lambdified(list(ag.force), a_args)
        self._agent_jac = lambdified(blocks(list(ag.force), ag.q) + blocks(list(ag.force), ag.v), a_args)
        self._e_par = [np.asarray(v, dtype=np.float64) for v in ed.values]
        self._a_par = [np.asarray(v, dtype=np.float64) for v in ag.values]

    def _edge_cols(self, q: Array, v: Array) -> list[Array]:
        n, I, J = self.n, self.I, self.J
        return ([q[I, a] for a in range(n)] + [q[J, a] for a in range(n)]
                + [v[I, a] for a in range(n)] + [v[J, a] for a in range(n)] + self._e_par)

    def _agent_cols(self, q: Array, v: Array) -> list[Array]:
        return [q[:, a] for a in range(self.n)] + [v[:, a] for a in range(self.n)] + self._a_par

    def acceleration(self, q: Array, v: Array) -> Array:
        n, E = self.n, self.edges.shape[0]
        f = np.zeros(self.s * n)
        if E:
            vals = np.stack(self._edge_force(*self._edge_cols(q, v)), axis=-1)  # (E, 2n)
            f += self._asm.vector(vals[:, :n], vals[:, n:])
        if self._agent:
            f += np.stack(self._agent_force(*self._agent_cols(q, v)), axis=-1).ravel()
        out: Array = (f * self._inv_m).reshape(self.s, n)
        return out

    def jacobian(self, q: Array, v: Array) -> tuple[Array, Array]:
        n, s, E = self.n, self.s, self.edges.shape[0]
        N = s * n
        if E:
            vals = np.stack(self._edge_jac(*self._edge_cols(q, v)), axis=0)  # (8 n n, E)
            per = vals.reshape(2, 4, n, n, E).transpose(0, 1, 4, 2, 3)  # (q|v, block, E, n, n)
        if self._agent:
            av = np.stack(self._agent_jac(*self._agent_cols(q, v)), axis=0).reshape(2, n, n, s)
            agent = av.transpose(0, 3, 1, 2)  # (q|v, s, n, n)
        out = []
        for k in range(2):
            if E and self._agent:
                m = self._asm.matrix(per[k], agent[k])
            elif E:
                m = self._asm.matrix(per[k])
            elif self._agent:
                m = self._asm.matrix(np.zeros((4, 0, n, n)), agent[k])
            else:
                m = np.zeros((N, N))
            out.append(self._inv_m[:, None] * m)
        return out[0], out[1]


def dynamics_for(spec: Spec) -> Dynamics:
    """The hand-written :class:`BuiltinDynamics` for the built-in model (distance potential,
    consensus force, no agent force), else :class:`ExpressionDynamics`; the same model as
    :func:`vigen.simulate.continuous_model`. A custom ``lagrangian`` is a :class:`UserError`."""
    if spec.lagrangian is not None:
        return ExpressionDynamics(spec)  # raises the UserError
    if (spec.potential.kind == "distance" and spec.force.kind == "consensus" and spec.agent_force is None
            and not spec.potential.directed and not spec.force.directed and spec.potential.mismatch is None):
        return BuiltinDynamics(np.asarray(spec.masses, dtype=np.float64),
                               np.asarray(spec.edges, dtype=np.intp).reshape(-1, 2),
                               np.asarray(spec.potential.distances, dtype=np.float64),
                               np.asarray(spec.force.gains, dtype=np.float64), spec.dimension)
    return ExpressionDynamics(spec)


# --------------------------------------------------------------------------- RK4


@dataclass(frozen=True)
class RK4Step:
    """One RK4 step of ``y = (q, v)`` and its exact tangent map ``Phi = dy_{k+1}/dy_k`` (2N x 2N)."""

    q: Array
    v: Array
    phi: Array


def rk4_tangent(dyn: Dynamics, h: float, q: Array, v: Array) -> RK4Step:
    """Classical RK4 on ``ydot = f(y) = (v, a(q, v))`` and the derivative of the step, stage by stage.

    With ``A(y) = [[0, I], [A_q, A_v]]`` the Jacobian of ``f``, the stages
    ``k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2), k4 = f(y + h k3)`` have the tangents
    ``K1 = A(y)``, ``K2 = A(y + h/2 k1)(I + h/2 K1)``, ``K3 = A(y + h/2 k2)(I + h/2 K2)``,
    ``K4 = A(y + h k3)(I + h K3)``, and ``Phi = I + h/6 (K1 + 2 K2 + 2 K3 + K4)``:
    the exact derivative of the computed step (not a finite difference).
    """
    N = q.size
    eye = np.eye(2 * N)

    def stage(qs: Array, vs: Array, Y: Array | None) -> tuple[Array, Array, Array]:
        a = dyn.acceleration(qs, vs)
        a_q, a_v = dyn.jacobian(qs, vs)
        K = np.empty((2 * N, 2 * N))
        if Y is None:  # A(y) itself
            K[:N, :N] = 0.0
            K[:N, N:] = np.eye(N)
            K[N:, :N] = a_q
            K[N:, N:] = a_v
        else:  # A(y_s) Y
            K[:N] = Y[N:]
            K[N:] = a_q @ Y[:N] + a_v @ Y[N:]
        return vs, a, K

    k1q, k1v, K1 = stage(q, v, None)
    k2q, k2v, K2 = stage(q + 0.5 * h * k1q, v + 0.5 * h * k1v, eye + 0.5 * h * K1)
    k3q, k3v, K3 = stage(q + 0.5 * h * k2q, v + 0.5 * h * k2v, eye + 0.5 * h * K2)
    k4q, k4v, K4 = stage(q + h * k3q, v + h * k3v, eye + h * K3)
    q1 = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    v1 = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    phi = eye + h / 6.0 * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
    return RK4Step(q1, v1, phi)
