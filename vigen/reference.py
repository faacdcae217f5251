"""Hand-written numpy reference integrators for the formation model (no SymPy).

Everything here is written out by hand from ``docs/math.md`` so that the
SymPy-generated steppers of vigen can be checked against an independent
implementation. Conventions:

* ``s`` agents in ``R^n``; positions and velocities are arrays of shape ``(s, n)``;
  flattened vectors are agent-major, ``q[i*n + a]``.
* ``edges`` is an int array ``(E, 2)``, 0-based, each undirected edge once;
  ``distances`` ``d`` and ``gains`` ``w`` have shape ``(E,)``; ``masses`` ``(s,)``.
* The model (docs/math.md section 1), with ``q_ij = q_i - q_j``::

      m_i qddot_i = - sum_{j in N_i} (|q_ij|^2 - d_ij^2) q_ij - sum_{j in N_i} w_ij (qdot_i - qdot_j)

  i.e. ``M qddot = -grad V(q) - Lbar qdot`` with ``V = sum_edges 1/4 (|q_ij|^2 - d_ij^2)^2``,
  ``Lbar = L_w (x) I_n`` and ``L_w`` the weighted graph Laplacian.

Contents: the :class:`Formation` model and its continuous right-hand side; the
DOP853 ground truth :func:`exact`; the explicit trapezoidal/trapezoidal VI in
position form (:func:`vi_trapezoidal`) and in position-momentum form
(:func:`vi_trapezoidal_pq`); the trapezoidal/right VI (:func:`vi_trapezoidal_right`);
a general residual-based VI for any pair of quadrature rules (:class:`ResidualVI`);
explicit Euler and RK4 (:func:`euler`, :func:`rk4`); and the paper's printed
scheme (:func:`paper_eq20`) with the modified ODE it is consistent with
(:func:`rhs_paper_modified`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, Protocol, overload

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp
from scipy.optimize import root

Array = NDArray[np.float64]
Start = Literal["legendre", "euler"]
GradV = Callable[[Array], Array]
"""``grad_V(q) -> (s, n)``: gradient of the total potential."""
HessV = Callable[[Array], Array]
"""``hess_V(q) -> (s*n, s*n)``: Hessian of the total potential (agent-major)."""
Force = Callable[[Array, Array], Array]
"""``force(q, v) -> (s, n)``: the non-conservative force ``F(q, v)``."""
ForceJac = Callable[[Array, Array], tuple[Array, Array]]
"""``force_jac(q, v) -> (dF/dq, dF/dv)``, each ``(s*n, s*n)`` (agent-major)."""
AgentPotential = Callable[[Array], Array]
"""``agent_potential(q) -> (s,)``: agent i's share ``1/2 sum_{j in N_i} V_ij(q)``."""


# --------------------------------------------------------------------------- model


@dataclass(frozen=True, eq=False)
class Formation:
    """Distance-based shape control with velocity consensus (docs/math.md section 1).

    ``V_ij = 1/4 (|q_i - q_j|^2 - d_ij^2)^2`` per edge and the consensus force
    ``F_i = - sum_{j in N_i} w_ij (qdot_i - qdot_j)``.

    Per edge end (docs/math.md section 10): agent i of edge (i, j) steers to
    ``a_ij = d_ij + mu_ij`` with gain ``w_ij``, agent j to ``a_ji = d_ji + mu_ji`` with gain
    ``w_ji`` (``distances_ji``, ``mismatch_ij``, ``mismatch_ji``, ``gains_ji``; by default
    both ends agree). The forces are then, written out directly (:meth:`direct_force`),

        on i: -(|q_ij|^2 - a_ij^2) q_ij - w_ij (v_i - v_j),
        on j:  (|q_ij|^2 - a_ji^2) q_ij - w_ji (v_j - v_i),

    and for the variational integrator they are split by hand: the potential of the mean
    squared target ``abar^2 = (a_ij^2 + a_ji^2)/2`` (:meth:`potential_edges`, :meth:`grad_potential`)
    and the remainder ``(a_ij^2 - a_ji^2)/2 q_ij``, the same vector on i and on j (:meth:`remainder`),
    a non-conservative force like the consensus one (:meth:`force`).
    """

    masses: Array
    edges: NDArray[np.int64]
    distances: Array
    gains: Array
    dim: int
    distances_ji: Array | None = None
    mismatch_ij: Array | None = None
    mismatch_ji: Array | None = None
    gains_ji: Array | None = None

    @staticmethod
    def build(
        masses: ArrayLike,
        edges: ArrayLike,
        distances: ArrayLike,
        gains: ArrayLike,
        dim: int,
        distances_ji: ArrayLike | None = None,
        mismatch_ij: ArrayLike | None = None,
        mismatch_ji: ArrayLike | None = None,
        gains_ji: ArrayLike | None = None,
    ) -> Formation:
        """Validate and convert the inputs; scalars broadcast over agents / edges."""
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        m = np.asarray(masses, dtype=np.float64).reshape(-1)

        def per_edge(x: ArrayLike | None) -> Array | None:
            return None if x is None else np.broadcast_to(np.asarray(x, dtype=np.float64), (e.shape[0],)).copy()

        d, w = per_edge(distances), per_edge(gains)
        assert d is not None and w is not None
        if np.any(e[:, 0] == e[:, 1]):
            raise ValueError("self loops are not allowed")
        if e.size and (e.min() < 0 or e.max() >= m.size):
            raise ValueError("edge index out of range")
        return Formation(m, e, d, w, int(dim), per_edge(distances_ji), per_edge(mismatch_ij),
                         per_edge(mismatch_ji), per_edge(gains_ji))

    @cached_property
    def targets(self) -> tuple[Array, Array]:
        """``(a_ij, a_ji)``: the distance each end of every edge steers to, ``(E,)`` each."""
        a_i = self.distances + (0.0 if self.mismatch_ij is None else self.mismatch_ij)
        d_j = self.distances if self.distances_ji is None else self.distances_ji
        a_j = d_j + (0.0 if self.mismatch_ji is None else self.mismatch_ji)
        return a_i, a_j

    @cached_property
    def _mean_square(self) -> Array:
        """``abar^2 = (a_ij^2 + a_ji^2)/2`` per edge (``d_ij^2`` when the ends agree)."""
        a_i, a_j = self.targets
        return np.asarray(0.5 * (a_i**2 + a_j**2), dtype=np.float64)

    @cached_property
    def _gains_j(self) -> Array:
        return self.gains if self.gains_ji is None else self.gains_ji

    @property
    def directed(self) -> bool:
        """Whether some edge's two ends differ (targets or gains)."""
        a_i, a_j = self.targets
        return bool(np.any(a_i != a_j)) or self.gains_ji is not None

    def remainder(self, q: Array) -> Array:
        """The non-conservative remainder of the ends' targets, ``(s, n)``: per edge
        ``c_ij q_ij`` with ``c_ij = (a_ij^2 - a_ji^2)/2``, added to agent i and to agent j."""
        a_i, a_j = self.targets
        c = 0.5 * (a_i - a_j) * (a_i + a_j)
        g = c[:, None] * self._rel(np.asarray(q, dtype=np.float64))
        out = np.zeros((self.s, g.shape[1]))
        np.add.at(out, self._tail, g)
        np.add.at(out, self._head, g)
        return out

    def direct_force(self, q: Array, v: Array) -> Array:
        """Every force on every agent, each end with its own target and gain (no split), ``(s, n)``."""
        r = self._rel(np.asarray(q, dtype=np.float64))
        dv = self._rel(np.asarray(v, dtype=np.float64))
        sq = np.einsum("ea,ea->e", r, r)
        a_i, a_j = self.targets
        on_i = -(sq - a_i**2)[:, None] * r - self.gains[:, None] * dv
        on_j = (sq - a_j**2)[:, None] * r + self._gains_j[:, None] * dv
        out = np.zeros((self.s, r.shape[1]))
        np.add.at(out, self._tail, on_i)
        np.add.at(out, self._head, on_j)
        return out

    @property
    def s(self) -> int:
        """Number of agents."""
        return int(self.masses.shape[0])

    @property
    def n(self) -> int:
        """Dimension of each agent's configuration space."""
        return self.dim

    @cached_property
    def _tail(self) -> NDArray[np.int64]:
        return np.ascontiguousarray(self.edges[:, 0])

    @cached_property
    def _head(self) -> NDArray[np.int64]:
        return np.ascontiguousarray(self.edges[:, 1])

    def _rel(self, q: Array) -> Array:
        """``q_ij = q_i - q_j`` per edge, shape ``(E, n)``."""
        return q[self._tail] - q[self._head]

    def _scatter(self, per_edge: Array) -> Array:
        """``out_i = sum_{edges (i, j)} g_e - sum_{edges (j, i)} g_e`` for per-edge vectors."""
        out = np.zeros((self.s, per_edge.shape[1]))
        np.add.at(out, self._tail, per_edge)
        np.add.at(out, self._head, -per_edge)
        return out

    def potential_edges(self, q: Array) -> Array:
        """``V_ij(q) = 1/4 (|q_ij|^2 - abar_ij^2)^2`` for every edge (``abar = d`` when the ends
        agree), shape ``(E,)``."""
        r = self._rel(np.asarray(q, dtype=np.float64))
        sq: Array = np.einsum("ea,ea->e", r, r)
        return 0.25 * (sq - self._mean_square) ** 2

    def potential(self, q: Array) -> float:
        """Total potential ``V(q) = sum_edges V_ij(q)`` (each edge once)."""
        return float(self.potential_edges(q).sum())

    def agent_potential(self, q: Array) -> Array:
        """Agent i's share ``1/2 sum_{j in N_i} V_ij(q)``, shape ``(s,)``; sums to ``V(q)``."""
        ve = 0.5 * self.potential_edges(q)
        share = np.bincount(self.edges[:, 0], ve, self.s) + np.bincount(self.edges[:, 1], ve, self.s)
        return np.asarray(share, dtype=np.float64)

    def grad_potential(self, q: Array) -> Array:
        """``dV/dq_i = sum_{j in N_i} (|q_ij|^2 - abar_ij^2) q_ij``, shape ``(s, n)``."""
        r = self._rel(np.asarray(q, dtype=np.float64))
        g = (np.einsum("ea,ea->e", r, r) - self._mean_square)[:, None] * r
        return self._scatter(g)

    def hess_potential(self, q: Array) -> Array:
        """Hessian of ``V``, ``(s*n, s*n)`` agent-major.

        Per edge, with ``r = q_ij``: ``d^2 V_ij / dr^2 = (|r|^2 - d^2) I_n + 2 r r^T``,
        entered as ``+H`` in blocks ``(i,i)``, ``(j,j)`` and ``-H`` in ``(i,j)``, ``(j,i)``.
        """
        n, s = self.n, self.s
        r = self._rel(np.asarray(q, dtype=np.float64))
        hr = (np.einsum("ea,ea->e", r, r) - self._mean_square)[:, None, None] * np.eye(n)
        hr = hr + 2.0 * np.einsum("ea,eb->eab", r, r)
        blocks = np.zeros((s, s, n, n))
        a, b = self.edges[:, 0], self.edges[:, 1]
        np.add.at(blocks, (a, a), hr)
        np.add.at(blocks, (b, b), hr)
        np.add.at(blocks, (a, b), -hr)
        np.add.at(blocks, (b, a), -hr)
        return blocks.transpose(0, 2, 1, 3).reshape(s * n, s * n)

    def laplacian(self) -> Array:
        """Weighted Laplacian ``L_w = B W B^T`` (s x s): ``L_ii = sum_j w_ij``, ``L_ij = -w_ij``
        (with gains per edge end, row i of edge (i, j) takes w_ij and row j takes w_ji)."""
        lap = np.zeros((self.s, self.s))
        a, b, w = self.edges[:, 0], self.edges[:, 1], self.gains
        np.add.at(lap, (a, a), w)
        np.add.at(lap, (b, b), self._gains_j)
        np.add.at(lap, (a, b), -w)
        np.add.at(lap, (b, a), -self._gains_j)
        return lap

    def laplacian_bar(self) -> Array:
        """``Lbar = L_w (x) I_n``, ``(s*n, s*n)``, acting on agent-major flattened vectors."""
        return self._lbar.copy()

    @cached_property
    def _lbar(self) -> Array:
        return np.asarray(np.kron(self.laplacian(), np.eye(self.n)), dtype=np.float64)

    def mass_matrix(self) -> Array:
        """``M = diag(m) (x) I_n``, ``(s*n, s*n)``."""
        return np.asarray(np.kron(np.diag(self.masses), np.eye(self.n)), dtype=np.float64)

    def consensus_force(self, v: Array) -> Array:
        """``F_i = - sum_{j in N_i} w_ij (v_i - v_j)``, i.e. ``F = -(L_w (x) I_n) v``, ``(s, n)``."""
        dv = self._rel(np.asarray(v, dtype=np.float64))
        if self.gains_ji is None:
            return -self._scatter(self.gains[:, None] * dv)
        out = np.zeros((self.s, dv.shape[1]))
        np.add.at(out, self._tail, -self.gains[:, None] * dv)
        np.add.at(out, self._head, self.gains_ji[:, None] * dv)
        return out

    def force(self, q: Array, v: Array) -> Array:
        """The model's non-conservative force ``F(q, v) = -Lbar v`` plus the remainder of the
        ends' targets (zero when they agree)."""
        f = self.consensus_force(v)
        return f + self.remainder(q) if self.directed else f

    def force_jac(self, q: Array, v: Array) -> tuple[Array, Array]:
        """``(dF/dq, dF/dv) = (dr/dq, -Lbar)``: the remainder ``c_ij q_ij`` on i and on j gives
        ``+-c_ij I`` in the blocks (i, i), (j, i) and (i, j), (j, j)."""
        del v
        n, s = self.n, self.s
        a_i, a_j = self.targets
        c = 0.5 * (a_i - a_j) * (a_i + a_j)
        blocks = np.zeros((s, s))
        a, b = self.edges[:, 0], self.edges[:, 1]
        np.add.at(blocks, (a, a), c)
        np.add.at(blocks, (a, b), -c)
        np.add.at(blocks, (b, a), c)
        np.add.at(blocks, (b, b), -c)
        del q
        return np.asarray(np.kron(blocks, np.eye(n)), dtype=np.float64), -self._lbar

    def acceleration(self, q: Array, v: Array) -> Array:
        """``qddot_i = F_i / m_i`` with every force written out per edge end (:meth:`direct_force`;
        docs/math.md section 1, eq. (18) corrected, and section 10)."""
        if self.directed:
            return self.direct_force(q, v) / self.masses[:, None]
        return (-self.grad_potential(q) + self.consensus_force(v)) / self.masses[:, None]

    def rhs(self, t: float, y: Array) -> Array:
        """First-order form ``y = [q, v]`` (flattened): ``ydot = [v, M^{-1}(-grad V(q) - Lbar v)]``."""
        del t
        sn = self.s * self.n
        q = y[:sn].reshape(self.s, self.n)
        v = y[sn:].reshape(self.s, self.n)
        return np.concatenate([v.ravel(), self.acceleration(q, v).ravel()])


def paper_triangle() -> tuple[Formation, Array, Array]:
    """The paper's example: 3 unit-mass agents in R^2, complete graph, ``d = 10``, ``w = 1``.

    Returns ``(formation, q0, v0)``.
    """
    f = Formation.build([1.0, 1.0, 1.0], [(0, 1), (1, 2), (0, 2)], 10.0, 1.0, 2)
    q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
    v0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])
    return f, q0, v0


def rhs(
    formation: Formation,
    t: float,
    y: Array,
    *,
    acceleration: Callable[[Array, Array, float], Array] | None = None,
    leaders: Sequence[int] = (),
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = None,
) -> Array:
    """Continuous first-order model (see :meth:`Formation.rhs`), for ``solve_ivp``.

    ``acceleration(q, v, t)`` replaces ``formation.acceleration(q, v)`` for a model whose forces
    depend on time. ``leaders`` are prescribed agents and ``prescribed(t)`` their position,
    velocity and acceleration ``(P, P', P'')`` at t, each ``(len(leaders), n)`` in the order of
    ``leaders``: their rows are not integrated (``q_l' = P'(t)``, ``v_l' = P''(t)``) and the
    others feel them at ``P(t)``, ``P'(t)``. Without these arguments this is ``formation.rhs(t, y)``.
    """
    if acceleration is None and not leaders:
        return formation.rhs(t, y)
    s, n = formation.s, formation.n
    q = y[: s * n].reshape(s, n)
    v = y[s * n :].reshape(s, n)
    lead = np.asarray(leaders, dtype=np.intp)
    if lead.size:
        if prescribed is None:
            raise ValueError("leaders need prescribed(t)")
        pos, vel, acc = prescribed(t)
        q, v = q.copy(), v.copy()
        q[lead], v[lead] = pos, vel
    a = formation.acceleration(q, v) if acceleration is None else acceleration(q, v, t)
    dq = v.copy()
    if lead.size:
        a = np.array(a, dtype=np.float64)
        dq[lead], a[lead] = vel, acc
    return np.concatenate([dq.ravel(), np.asarray(a, dtype=np.float64).ravel()])


def rhs_paper_modified(formation: Formation, t: float, y: Array) -> Array:
    """The ODE the paper's printed scheme (eqqdiscrete2) is consistent with (docs/math.md 6.4).

    ``qddot = -1/2 grad V(q) - 2 Lbar qdot`` (unit masses, as in the paper).
    Derivation: divide ``(I + h Lbar) q_{k+1} - 2 q_k + (I - h Lbar) q_{k-1} = -h^2/2 grad V``
    by ``h^2``: ``(q_{k+1} - 2q_k + q_{k-1})/h^2 + 2 Lbar (q_{k+1} - q_{k-1})/(2h) = -1/2 grad V``.
    """
    del t
    s, n = formation.s, formation.n
    q = y[: s * n].reshape(s, n)
    v = y[s * n :].reshape(s, n)
    acc = -0.5 * formation.grad_potential(q) + 2.0 * formation.consensus_force(v)
    return np.concatenate([v.ravel(), acc.ravel()])


def exact_solution(
    formation: Formation,
    q0: ArrayLike,
    v0: ArrayLike,
    T: float,
    rhs_fn: Callable[[Formation, float, Array], Array] | None = None,
    *,
    acceleration: Callable[[Array, Array, float], Array] | None = None,
    leaders: Sequence[int] = (),
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = None,
) -> Callable[[ArrayLike], Array]:
    """DOP853 (``rtol = atol = 1e-12``) on ``[0, T]``; returns ``t -> q(t)``, shape ``(len(t), s, n)``.

    Integrates ``M qddot = -grad V(q) - Lbar qdot`` (:func:`rhs`), or ``rhs_fn`` if given
    (e.g. :func:`rhs_paper_modified`), and evaluates its dense output.

    ``acceleration(q, v, t)``, ``leaders`` and ``prescribed(t)`` (see :func:`rhs`) give a model
    whose forces depend on time and prescribed agents; a prescribed agent's positions are
    ``P(t)`` itself, exactly (not the integrated rows). Not with ``rhs_fn``.
    """
    s, n = formation.s, formation.n
    driven = acceleration is not None or bool(leaders)
    if driven and rhs_fn is not None:
        raise ValueError("rhs_fn cannot be combined with acceleration or leaders")
    if leaders and prescribed is None:
        raise ValueError("leaders need prescribed(t)")
    lead = np.asarray(leaders, dtype=np.intp)

    def fn(t: float, y: Array) -> Array:
        if driven:
            return rhs(formation, t, y, acceleration=acceleration, leaders=leaders, prescribed=prescribed)
        return (rhs if rhs_fn is None else rhs_fn)(formation, t, y)

    qa, va = np.array(q0, dtype=np.float64).reshape(s, n), np.array(v0, dtype=np.float64).reshape(s, n)
    if lead.size:
        assert prescribed is not None
        pos0, vel0, _ = prescribed(0.0)
        qa[lead], va[lead] = pos0, vel0
    y0 = np.concatenate([_flat(qa), _flat(va)])
    sol = solve_ivp(fn, (0.0, T), y0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    if not sol.success:
        raise RuntimeError(f"DOP853 failed: {sol.message}")
    dense = sol.sol

    def positions(t: ArrayLike) -> Array:
        ta = np.atleast_1d(np.asarray(t, dtype=np.float64))
        y = np.asarray(dense(ta)).reshape(2 * s * n, ta.size)
        out = np.ascontiguousarray(y[: s * n].T.reshape(ta.size, s, n))
        if lead.size:
            assert prescribed is not None
            for k, tk in enumerate(ta):
                out[k, lead] = prescribed(float(tk))[0]
        return out

    return positions


def exact(
    formation: Formation,
    q0: ArrayLike,
    v0: ArrayLike,
    T: float,
    steps: int,
    rhs_fn: Callable[[Formation, float, Array], Array] | None = None,
    *,
    acceleration: Callable[[Array, Array, float], Array] | None = None,
    leaders: Sequence[int] = (),
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = None,
) -> Array:
    """Ground truth: DOP853, ``rtol = atol = 1e-12``, dense output sampled at ``t_k = k h``,
    ``h = T/steps``, ``k = 0..steps``. Returns positions, shape ``(steps + 1, s, n)``.

    See :func:`exact_solution` (``rhs_fn`` selects another continuous model; ``acceleration``,
    ``leaders``, ``prescribed`` a time-dependent one and prescribed agents).
    """
    sol = exact_solution(formation, q0, v0, T, rhs_fn, acceleration=acceleration, leaders=leaders,
                         prescribed=prescribed)
    return sol((T / steps) * np.arange(steps + 1))


def _flat(x: ArrayLike) -> Array:
    return np.asarray(x, dtype=np.float64).ravel()


# ------------------------------------------------------ trapezoidal / trapezoidal VI


def vi_trapezoidal(
    formation: Formation,
    h: float,
    q0: ArrayLike,
    v0: ArrayLike,
    steps: int,
    start: Start = "legendre",
    literal: bool = False,
) -> Array:
    """Explicit trapezoidal (L) / trapezoidal (F) VI, position form (docs/math.md section 4, ex. 1).

    Derivation. With ``v = (q1 - q0)/h`` and ``L = 1/2 v^T M v - V(q)``,
    ``L_d(q0, q1) = h (1/2 v^T M v - 1/2 V(q0) - 1/2 V(q1))``, so
    ``D1 L_d = -M v - h/2 grad V(q0)`` and ``D2 L_d = M v - h/2 grad V(q1)``; the
    trapezoidal force rule gives ``F_d^- = F_d^+ = h/2 F(., v) = -h/2 Lbar v``.
    The DEL equations ``D2 L_d(q_{k-1}, q_k) + D1 L_d(q_k, q_{k+1}) + F_d^+ + F_d^- = 0`` read
    ``M (v_k - v_{k-1}) + h/2 Lbar (v_k + v_{k-1}) = -h grad V(q_k)``; times ``h``::

        (M + h/2 Lbar) q_{k+1} = 2 M q_k - (M - h/2 Lbar) q_{k-1} - h^2 grad V(q_k)

    (one constant SPD matrix, Cholesky-factored once). It is evaluated in the algebraically
    identical increment form ``(M + h/2 Lbar)(q_{k+1} - q_k) = (M - h/2 Lbar)(q_k - q_{k-1})
    - h^2 grad V(q_k)``: the literal form cancels positions of size |q| each step and
    loses about ``eps |q|`` per step (about 1e-10 relative over the paper's 2000 steps);
    ``literal=True`` evaluates the printed form instead.

    Start. ``legendre``: ``p_0 = p_0^-(q_0, q_1) = -D1 L_d - F_d^- = (M + h/2 Lbar) v + h/2 grad V(q_0)``
    with ``p_0 = M v_0``, so ``q_1 = q_0 + h (M + h/2 Lbar)^{-1} (M v_0 - h/2 grad V(q_0))``.
    ``euler``: ``q_1 = q_0 + h v_0`` (the paper's; first order).

    Returns positions ``(steps + 1, s, n)``.
    """
    s, n = formation.s, formation.n
    mm = formation.mass_matrix()
    lb = formation.laplacian_bar()
    a_plus = sla.cho_factor(mm + 0.5 * h * lb)
    b_minus = mm - 0.5 * h * lb
    out = np.empty((steps + 1, s * n))
    out[0] = _flat(q0)
    if steps == 0:
        return out.reshape(steps + 1, s, n)

    def gv(x: Array) -> Array:
        return formation.grad_potential(x.reshape(s, n)).ravel()

    vv = _flat(v0)
    if start == "legendre":
        out[1] = out[0] + h * sla.cho_solve(a_plus, mm @ vv - 0.5 * h * gv(out[0]))
    elif start == "euler":
        out[1] = out[0] + h * vv
    else:
        raise ValueError(f"unknown start {start!r}")
    # Subtracting (M + h/2 Lbar) q_k from both sides gives the same recursion on the
    # increments dq_k = q_{k+1} - q_k, which avoids cancelling the O(1) positions:
    #     (M + h/2 Lbar) dq_k = (M - h/2 Lbar) dq_{k-1} - h^2 grad V(q_k).
    if literal:
        for k in range(1, steps):
            rhs_k = 2.0 * (mm @ out[k]) - b_minus @ out[k - 1] - h * h * gv(out[k])
            out[k + 1] = sla.cho_solve(a_plus, rhs_k)
        return out.reshape(steps + 1, s, n)
    dq = out[1] - out[0]
    for k in range(1, steps):
        dq = sla.cho_solve(a_plus, b_minus @ dq - h * h * gv(out[k]))
        out[k + 1] = out[k] + dq
    return out.reshape(steps + 1, s, n)


@overload
def vi_trapezoidal_pq(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    start: Start = ..., return_momenta: Literal[False] = ...,
) -> Array: ...
@overload
def vi_trapezoidal_pq(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    start: Start, return_momenta: Literal[True],
) -> tuple[Array, Array]: ...
@overload
def vi_trapezoidal_pq(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    start: Start = ..., *, return_momenta: Literal[True],
) -> tuple[Array, Array]: ...
def vi_trapezoidal_pq(
    formation: Formation,
    h: float,
    q0: ArrayLike,
    v0: ArrayLike,
    steps: int,
    start: Start = "legendre",
    return_momenta: bool = False,
) -> Array | tuple[Array, Array]:
    """Trapezoidal/trapezoidal VI in position-momentum form (docs/math.md section 3).

    With ``v = (q_{k+1} - q_k)/h`` (the same v at both ends of the interval, so the
    trapezoidal force rule gives ``F_d^- = F_d^+ = -h/2 Lbar v``):

    * ``p_k = p_k^- = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1}) = (M + h/2 Lbar) v + h/2 grad V(q_k)``,
      solved for ``v``: ``v = (M + h/2 Lbar)^{-1} (p_k - h/2 grad V(q_k))``, ``q_{k+1} = q_k + h v``;
    * ``p_{k+1} = p_{k+1}^+ = D2 L_d(q_k, q_{k+1}) + F_d^+(q_k, q_{k+1}) = (M - h/2 Lbar) v - h/2 grad V(q_{k+1})``.

    Start ``legendre``: ``p_0 = M v_0`` and the first update above is exactly the
    Legendre start. ``euler``: ``q_1 = q_0 + h v_0`` and ``p_1 = p_1^+(q_0, q_1)``.
    Returns positions ``(steps + 1, s, n)``, and momenta of the same shape if asked.
    """
    s, n = formation.s, formation.n
    mm = formation.mass_matrix()
    lb = formation.laplacian_bar()
    a_plus = sla.cho_factor(mm + 0.5 * h * lb)
    b_minus = mm - 0.5 * h * lb

    def gv(x: Array) -> Array:
        return formation.grad_potential(x.reshape(s, n)).ravel()

    qs = np.empty((steps + 1, s * n))
    ps = np.empty((steps + 1, s * n))
    qs[0] = _flat(q0)
    ps[0] = mm @ _flat(v0)
    k0 = 0
    if start == "euler" and steps > 0:
        qs[1] = qs[0] + h * _flat(v0)
        ps[1] = b_minus @ _flat(v0) - 0.5 * h * gv(qs[1])
        k0 = 1
    elif start not in ("legendre", "euler"):
        raise ValueError(f"unknown start {start!r}")
    for k in range(k0, steps):
        v = sla.cho_solve(a_plus, ps[k] - 0.5 * h * gv(qs[k]))
        qs[k + 1] = qs[k] + h * v
        ps[k + 1] = b_minus @ v - 0.5 * h * gv(qs[k + 1])
    q_out = qs.reshape(steps + 1, s, n)
    if return_momenta:
        return q_out, ps.reshape(steps + 1, s, n)
    return q_out


def vi_trapezoidal_right(
    formation: Formation,
    h: float,
    q0: ArrayLike,
    v0: ArrayLike,
    steps: int,
    start: Start = "legendre",
) -> Array:
    """Trapezoidal (L) / right (F) VI: explicit and local (docs/math.md section 4, ex. 2).

    Derivation. The right rule (node 1, weight 1) gives ``F_d^-(q0, q1) = h (1 - 1) F = 0``
    and ``F_d^+(q0, q1) = h F(q1, v) = -h Lbar v``. With ``D1 L_d``, ``D2 L_d`` as in
    :func:`vi_trapezoidal`, the DEL equations are
    ``M v_{k-1} - h/2 grad V(q_k) - h Lbar v_{k-1} - M v_k - h/2 grad V(q_k) = 0``; times h::

        M q_{k+1} = 2 M q_k - M q_{k-1} - h^2 grad V(q_k) - h Lbar (q_k - q_{k-1})

    Start ``legendre``: ``p_0^- = -D1 L_d(q_0, q_1) - 0 = M v + h/2 grad V(q_0) = M v_0``, so
    ``q_1 = q_0 + h v_0 - h^2/2 M^{-1} grad V(q_0)`` (the force does not enter).
    ``euler``: ``q_1 = q_0 + h v_0``. Evaluated on the increments ``q_{k+1} - q_k`` (see
    :func:`vi_trapezoidal`). Returns positions ``(steps + 1, s, n)``.
    """
    s, n = formation.s, formation.n
    minv = np.repeat(1.0 / formation.masses, n)
    out = np.empty((steps + 1, s * n))
    out[0] = _flat(q0)
    if steps == 0:
        return out.reshape(steps + 1, s, n)

    def gv(x: Array) -> Array:
        return formation.grad_potential(x.reshape(s, n)).ravel()

    def lbar(x: Array) -> Array:
        return -formation.consensus_force(x.reshape(s, n)).ravel()

    if start == "legendre":
        out[1] = out[0] + h * _flat(v0) - 0.5 * h * h * minv * gv(out[0])
    elif start == "euler":
        out[1] = out[0] + h * _flat(v0)
    else:
        raise ValueError(f"unknown start {start!r}")
    # increment form: dq_k = dq_{k-1} + M^{-1} (-h^2 grad V(q_k) - h Lbar dq_{k-1})
    dq = out[1] - out[0]
    for k in range(1, steps):
        dq = dq + minv * (-h * h * gv(out[k]) - h * lbar(dq))
        out[k + 1] = out[k] + dq
    return out.reshape(steps + 1, s, n)


# ------------------------------------------------------------ general residual VI


class _HasRule(Protocol):
    @property
    def nodes(self) -> Sequence[object]: ...

    @property
    def weights(self) -> Sequence[object]: ...


RuleLike = str | tuple[Sequence[float], Sequence[float]] | _HasRule
"""A rule name (``left``, ``right``, ``midpoint``, ``trapezoidal``, ``simpson``), a pair
``(nodes, weights)`` of floats, or any object with ``nodes`` / ``weights`` (e.g.
``vigen.quadrature.QuadratureRule``; Fractions are converted to float)."""

RULES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "left": ((0.0,), (1.0,)),
    "right": ((1.0,), (1.0,)),
    "midpoint": ((0.5,), (1.0,)),
    "trapezoidal": ((0.0, 1.0), (0.5, 0.5)),
    "simpson": ((0.0, 0.5, 1.0), (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)),
}
"""The five rules of docs/math.md section 2 as floats ``(nodes, weights)``."""


def rule_arrays(rule: RuleLike) -> tuple[Array, Array]:
    """Nodes and weights of ``rule`` as float arrays."""
    if isinstance(rule, str):
        nodes, weights = RULES[rule]
        return np.array(nodes, dtype=np.float64), np.array(weights, dtype=np.float64)
    if isinstance(rule, tuple):
        nodes_t, weights_t = rule
        return np.array([float(x) for x in nodes_t]), np.array([float(x) for x in weights_t])
    return (
        np.array([float(x) for x in rule.nodes], dtype=np.float64),  # type: ignore[arg-type]
        np.array([float(x) for x in rule.weights], dtype=np.float64),  # type: ignore[arg-type]
    )


@dataclass(frozen=True, eq=False)
class ResidualVI:
    """General forced VI for any pair of quadrature rules, from its residual (docs/math.md 2-3).

    ``L(q, v) = sum_i 1/2 m_i |v_i|^2 - V(q)``, linear interpolant
    ``q(tau) = (1 - tau) q0 + tau q1``, ``v = (q1 - q0)/h``, ``q_m = q(tau_m)``:

    * ``L_d(q0, q1) = h sum_m w_m L(q_m, v)``
    * ``D1 L_d = h sum_m w_m [(1 - tau_m) dL/dq(q_m, v) - (1/h) dL/dv(q_m, v)]``
    * ``D2 L_d = h sum_m w_m [tau_m dL/dq(q_m, v) + (1/h) dL/dv(q_m, v)]``
      with ``dL/dq = -grad V(q)`` and ``dL/dv = M v``;
    * ``F_d^- = h sum_m w'_m (1 - tau'_m) F(q'_m, v)``, ``F_d^+ = h sum_m w'_m tau'_m F(q'_m, v)``
      (the force rule ``tau'``, ``w'`` is independent of the Lagrangian rule).

    DEL residual ``R(q_{k-1}, q_k, q_{k+1}) = D2 L_d(q_{k-1}, q_k) + D1 L_d(q_k, q_{k+1})
    + F_d^+(q_{k-1}, q_k) + F_d^-(q_k, q_{k+1})``, solved for ``q_{k+1}`` each step.

    Each step solves ``p_k^-(q_k, q_{k+1}) = p_k^+(q_{k-1}, q_k)`` (the same equation
    ``R = 0``): Newton with the hand-written analytic Jacobian (:meth:`jac_next`) when
    ``hess_V`` and ``force_jac`` are given, iterated to the round-off floor; otherwise
    ``scipy.optimize.root`` (``hybr``, ``xtol = 1e-14``). Initial guess ``2 q_k - q_{k-1}``
    (``q_0 + h v_0`` for the start).

    ``agent_potential`` (agent i's share ``1/2 sum_{j in N_i} V_ij``) is needed only for
    :meth:`energy`, :meth:`energy_paper` and :meth:`discrete_lagrangian`.
    """

    masses: Array
    grad_V: GradV
    force: Force
    h: float
    lagrangian_rule: RuleLike = "trapezoidal"
    force_rule: RuleLike = "trapezoidal"
    hess_V: HessV | None = None
    force_jac: ForceJac | None = None
    agent_potential: AgentPotential | None = None
    newton_tol: float = 1e-10
    """Newton stops at the round-off floor once ``max |p^- - p| <= newton_tol * max(1, max |p|)``."""
    newton_maxiter: int = 50
    time_dependent: bool = False
    """``force`` takes the time too, ``force(q, v, t)``, evaluated at each node's time."""
    leaders: tuple[int, ...] = ()
    """Agents with a prescribed motion (docs/math.md section 11): their rows are not solved."""
    prescribed: Callable[[int, float, Array], Array] | None = None
    """``prescribed(i, t, q_i) -> (n,)``: leader i's position at time t, given its position
    q_i one step earlier (a constant velocity v gives ``q_i + h v``, a path gives ``P(t)``)."""

    @staticmethod
    def from_formation(
        formation: Formation,
        h: float,
        lagrangian_rule: RuleLike = "trapezoidal",
        force_rule: RuleLike = "trapezoidal",
        analytic_jacobian: bool = True,
    ) -> ResidualVI:
        """The built-in distance / consensus model of docs/math.md section 1."""
        return ResidualVI(
            masses=np.asarray(formation.masses, dtype=np.float64),
            grad_V=formation.grad_potential,
            force=formation.force,
            h=float(h),
            lagrangian_rule=lagrangian_rule,
            force_rule=force_rule,
            hess_V=formation.hess_potential if analytic_jacobian else None,
            force_jac=formation.force_jac if analytic_jacobian else None,
            agent_potential=formation.agent_potential,
        )

    # -- quadrature data
    @cached_property
    def lag_nodes_weights(self) -> tuple[Array, Array]:
        """Lagrangian rule ``(tau_m, w_m)``."""
        return rule_arrays(self.lagrangian_rule)

    @cached_property
    def force_nodes_weights(self) -> tuple[Array, Array]:
        """Force rule ``(tau'_m, w'_m)``."""
        return rule_arrays(self.force_rule)

    def _mv(self, v: Array) -> Array:
        return self.masses[:, None] * v

    # -- discrete Lagrangian and its derivatives
    def discrete_lagrangian(self, q0: Array, q1: Array) -> float:
        """``L_d(q0, q1) = h sum_m w_m [sum_i 1/2 m_i |v_i|^2 - V(q_m)]``."""
        if self.agent_potential is None:
            raise ValueError("discrete_lagrangian needs agent_potential")
        h = self.h
        v = (q1 - q0) / h
        kin = 0.5 * float(np.sum(self.masses[:, None] * v * v))
        taus, ws = self.lag_nodes_weights
        tot = 0.0
        for tau, w in zip(taus, ws, strict=True):
            tot += w * (kin - float(np.sum(self.agent_potential((1 - tau) * q0 + tau * q1))))
        return h * tot

    def D1_Ld(self, q0: Array, q1: Array) -> Array:
        """``D1 L_d = h sum_m w_m [(1 - tau_m)(-grad V(q_m)) - (1/h) M v]``, shape ``(s, n)``."""
        h = self.h
        v = (q1 - q0) / h
        taus, ws = self.lag_nodes_weights
        out = np.zeros_like(q0, dtype=np.float64)
        for tau, w in zip(taus, ws, strict=True):
            out += w * (h * (1 - tau) * -self.grad_V((1 - tau) * q0 + tau * q1) - self._mv(v))
        return out

    def D2_Ld(self, q0: Array, q1: Array) -> Array:
        """``D2 L_d = h sum_m w_m [tau_m (-grad V(q_m)) + (1/h) M v]``, shape ``(s, n)``."""
        h = self.h
        v = (q1 - q0) / h
        taus, ws = self.lag_nodes_weights
        out = np.zeros_like(q0, dtype=np.float64)
        for tau, w in zip(taus, ws, strict=True):
            out += w * (h * tau * -self.grad_V((1 - tau) * q0 + tau * q1) + self._mv(v))
        return out

    def _force_at(self, x: Array, v: Array, t: float) -> Array:
        return self.force(x, v, t) if self.time_dependent else self.force(x, v)  # type: ignore[call-arg]

    def Fd_minus(self, q0: Array, q1: Array, t0: float = 0.0) -> Array:
        """``F_d^-(q0, q1) = h sum_m w'_m (1 - tau'_m) F(q'_m, v, t0 + tau'_m h)`` (acts on ``delta q0``;
        ``t0`` the time of q0)."""
        h = self.h
        v = (q1 - q0) / h
        taus, ws = self.force_nodes_weights
        out = np.zeros_like(q0, dtype=np.float64)
        for tau, w in zip(taus, ws, strict=True):
            if (1 - tau) != 0.0:
                out += h * w * (1 - tau) * self._force_at((1 - tau) * q0 + tau * q1, v, t0 + tau * h)
        return out

    def Fd_plus(self, q0: Array, q1: Array, t0: float = 0.0) -> Array:
        """``F_d^+(q0, q1) = h sum_m w'_m tau'_m F(q'_m, v, t0 + tau'_m h)`` (acts on ``delta q1``)."""
        h = self.h
        v = (q1 - q0) / h
        taus, ws = self.force_nodes_weights
        out = np.zeros_like(q0, dtype=np.float64)
        for tau, w in zip(taus, ws, strict=True):
            if tau != 0.0:
                out += h * w * tau * self._force_at((1 - tau) * q0 + tau * q1, v, t0 + tau * h)
        return out

    # -- Legendre transforms and residual (t: the time of q, t_k)
    def momentum_minus(self, q: Array, q_next: Array, t: float = 0.0) -> Array:
        """``p_k^- = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1})``, per agent ``(s, n)``."""
        return -self.D1_Ld(q, q_next) - self.Fd_minus(q, q_next, t)

    def momentum_plus(self, q_prev: Array, q: Array, t: float = 0.0) -> Array:
        """``p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k)``, per agent ``(s, n)``."""
        return self.D2_Ld(q_prev, q) + self.Fd_plus(q_prev, q, t - self.h)

    def residual(self, q_prev: Array, q: Array, q_next: Array, t: float = 0.0) -> Array:
        """DEL residual ``p_k^+(q_{k-1}, q_k) - p_k^-(q_k, q_{k+1})``
        ``= D2 L_d(q_{k-1},q_k) + D1 L_d(q_k,q_{k+1}) + F_d^+(q_{k-1},q_k) + F_d^-(q_k,q_{k+1})``;
        a prescribed agent's row is ``prescribed(i, t + h, q_i) - q_{k+1,i}`` instead."""
        out = self.momentum_plus(q_prev, q, t) - self.momentum_minus(q, q_next, t)
        for i in self.leaders:
            out[i] = self._lead(i, t + self.h, q[i]) - q_next[i]
        return out

    def _lead(self, i: int, t: float, q_i: Array) -> Array:
        assert self.prescribed is not None
        return np.asarray(self.prescribed(i, t, q_i), dtype=np.float64)

    def jac_next(self, q: Array, q_next: Array) -> Array:
        """``d p_k^-(q_k, q_{k+1}) / d q_{k+1}``, ``(s*n, s*n)``; ``dR/dq_{k+1}`` is its negative.

        From the formulas above, with ``dq_m/dq1 = tau_m I`` and ``dv/dq1 = I/h``::

            -D1 L_d        = h sum_m w_m (1 - tau_m) grad V(q_m) + (sum_m w_m) M v
            d(-D1 L_d)/dq1 = h sum_m w_m tau_m (1 - tau_m) hess V(q_m) + (sum_m w_m) M / h
            d(-F_d^-)/dq1  = -h sum_m w'_m (1 - tau'_m) [tau'_m dF/dq(q'_m, v) + (1/h) dF/dv(q'_m, v)]
        """
        if self.hess_V is None or self.force_jac is None:
            raise ValueError("jac_next needs hess_V and force_jac")
        h = self.h
        v = (q_next - q) / h
        taus, ws = self.lag_nodes_weights
        n = q.shape[1]
        jac = float(np.sum(ws)) * np.diag(np.repeat(self.masses, n)) / h
        for tau, w in zip(taus, ws, strict=True):
            if tau * (1 - tau) != 0.0:
                jac += h * w * tau * (1 - tau) * self.hess_V((1 - tau) * q + tau * q_next)
        ftaus, fws = self.force_nodes_weights
        for tau, w in zip(ftaus, fws, strict=True):
            if (1 - tau) != 0.0:
                fq, fv = self.force_jac((1 - tau) * q + tau * q_next, v)
                jac -= h * w * (1 - tau) * (tau * fq + fv / h)
        return jac

    def solve_next(self, q: Array, p: Array, guess: Array, t: float = 0.0) -> Array:
        """Solve ``p = p^-(q, q_next)`` for ``q_next`` (Newton, or ``hybr`` as fallback); ``t``
        is the time of q. With prescribed agents only the followers' rows are solved, for the
        followers' positions, the leaders' positions at t + h given."""
        shape = q.shape
        if self.leaders:
            return self._solve_followers(q, p, guess, t)
        if self.hess_V is not None and self.force_jac is not None and not self.time_dependent:
            x = guess.copy()
            scale = max(1.0, float(np.max(np.abs(p))))
            jac = self.jac_next(q, x)
            res_prev = np.inf
            res = np.inf
            for _ in range(self.newton_maxiter):
                g = (self.momentum_minus(q, x) - p).ravel()
                res = float(np.max(np.abs(g)))
                # the round-off of p^-'s own terms, |J| |x| eps (M x / h at a small step or far from
                # the origin: 3e-10 at h = 1e-5), may lie above the tolerance: stop there too
                floor = max(self.newton_tol * scale, 64.0 * np.finfo(np.float64).eps * float(
                    np.abs(jac).sum(axis=1).max()) * max(1.0, float(np.max(np.abs(x)))))
                # stop at the round-off floor: small and no longer decreasing
                if res == 0.0 or (res <= floor and res >= 0.5 * res_prev):
                    return x
                if res > 0.125 * res_prev:
                    jac = self.jac_next(q, x)  # refresh the Jacobian when contraction is slow
                dx = np.linalg.solve(jac, g).reshape(shape)
                x = x - dx
                if res <= floor and float(np.max(np.abs(dx))) <= 1e-14 * max(1.0, float(np.max(np.abs(x)))):
                    return x  # the last correction was at round-off level
                res_prev = res
            raise RuntimeError(f"Newton did not converge (residual {res:.3e})")

        def fun(dx: Array) -> Array:
            return (self.momentum_minus(q, guess + dx.reshape(shape), t) - p).ravel()

        sol = root(fun, np.zeros(q.size), method="hybr", options={"xtol": 1e-14})
        if not sol.success and float(np.max(np.abs(fun(sol.x)))) > 1e-9 * max(1.0, float(np.max(np.abs(p)))):
            raise RuntimeError(f"hybr failed: {sol.message}")
        return guess + np.asarray(sol.x, dtype=np.float64).reshape(shape)

    def _solve_followers(self, q: Array, p: Array, guess: Array, t: float) -> Array:
        """``p_f = p^-_f(q, x)`` over the followers' rows f, the leaders' rows of x set to their
        prescribed positions at t + h: a Newton iteration with a finite-difference Jacobian of
        the followers' block (``hybr`` from scipy), to the round-off floor."""
        follow = np.array([i for i in range(q.shape[0]) if i not in self.leaders], dtype=np.intp)
        base = guess.copy()
        for i in self.leaders:
            base[i] = self._lead(i, t + self.h, q[i])
        n = q.shape[1]

        def fun(dx: Array) -> Array:
            x = base.copy()
            x[follow] = base[follow] + dx.reshape(len(follow), n)
            return (self.momentum_minus(q, x, t) - p)[follow].ravel()

        sol = root(fun, np.zeros(len(follow) * n), method="hybr", options={"xtol": 1e-15})
        scale = max(1.0, float(np.max(np.abs(p[follow]))))
        if float(np.max(np.abs(fun(sol.x)))) > 1e-9 * scale:
            raise RuntimeError(f"hybr failed: {sol.message}")
        out = base.copy()
        out[follow] = base[follow] + np.asarray(sol.x, dtype=np.float64).reshape(len(follow), n)
        return out

    def held_force(self, u: Array) -> tuple[Array, Array]:
        """``(F_d^-, F_d^+)`` of a force ``u`` (s, n) held constant on one interval: the force
        rule's sums ``h sum_m w'_m (1 - tau'_m) u`` and ``h sum_m w'_m tau'_m u`` (a control
        input, docs/math.md section 9)."""
        taus, ws = self.force_nodes_weights
        minus = np.zeros_like(u, dtype=np.float64)
        plus = np.zeros_like(u, dtype=np.float64)
        for tau, w in zip(taus, ws, strict=True):
            minus += self.h * w * (1 - tau) * u
            plus += self.h * w * tau * u
        return minus, plus

    def start(self, q0: ArrayLike, v0: ArrayLike, start: Start = "legendre", u: Array | None = None,
              t0: float = 0.0) -> Array:
        """``q_1``: ``legendre`` solves ``M v_0 + F_d^-(u_0) = p_0^-(q_0, q_1)``; ``euler`` is ``q_0 + h v_0``."""
        q0a = np.asarray(q0, dtype=np.float64)
        v0a = np.asarray(v0, dtype=np.float64)
        guess = q0a + self.h * v0a
        if start == "euler":
            return guess
        if start != "legendre":
            raise ValueError(f"unknown start {start!r}")
        p = self._mv(v0a) if u is None else self._mv(v0a) + self.held_force(u)[0]
        return self.solve_next(q0a, p, guess, t0)

    def step(self, q_prev: Array, q: Array, u_prev: Array | None = None, u: Array | None = None,
             t: float = 0.0) -> Array:
        """``q_{k+1}`` from ``R(q_{k-1}, q_k, q_{k+1}) = 0``, initial guess ``2 q_k - q_{k-1}``;
        with held inputs the balance gains ``F_d^+(u_{k-1}) + F_d^-(u_k)``; ``t`` is the time of q."""
        p = self.momentum_plus(q_prev, q, t)
        if u_prev is not None:
            p = p + self.held_force(u_prev)[1]
        if u is not None:
            p = p + self.held_force(u)[0]
        return self.solve_next(q, p, 2.0 * q - q_prev, t)

    def run(self, q0: ArrayLike, v0: ArrayLike, steps: int, start: Start = "legendre",
            u: Array | None = None, t0: float = 0.0) -> Array:
        """Positions ``(steps + 1, s, n)``; ``u`` (steps, s, n) the held inputs, ``u[k]`` on [t_k, t_{k+1}];
        ``t0`` the time of q0 (t_k = t0 + k h)."""
        q0a = np.asarray(q0, dtype=np.float64)
        out = np.empty((steps + 1, *q0a.shape))
        out[0] = q0a
        for k, q in enumerate(self.states(q0a, v0, steps, start, u, t0), start=1):
            out[k] = q
        return out

    def states(self, q0: ArrayLike, v0: ArrayLike, steps: int, start: Start = "legendre",
               u: Array | None = None, t0: float = 0.0) -> Iterator[Array]:
        """q_1 .. q_steps one at a time (what :meth:`run` collects): a caller can stop where a
        state cannot be computed and keep the ones before it."""
        q0a = np.asarray(q0, dtype=np.float64)
        if steps == 0:
            return
        prev, cur = q0a, self.start(q0a, v0, start, None if u is None else u[0], t0)
        yield cur
        for k in range(1, steps):
            prev, cur = cur, self.step(prev, cur, None if u is None else u[k - 1], None if u is None else u[k],
                                       t0 + k * self.h)
            yield cur

    # -- energy
    def energy(self, q: Array, q_next: Array) -> Array:
        """Per-agent discrete energy (docs/math.md section 5), shape ``(s,)``::

            E_{k,i} = 1/2 m_i |v_{k,i}|^2 + 1/2 sum_{j in N_i} 1/2 (V_ij(q_k) + V_ij(q_{k+1})),

        ``v_k = (q_{k+1} - q_k)/h``; the sum over agents counts each edge once.
        """
        if self.agent_potential is None:
            raise ValueError("energy needs agent_potential")
        v = (q_next - q) / self.h
        kin: Array = 0.5 * self.masses * np.einsum("ia,ia->i", v, v)
        return kin + 0.5 * (self.agent_potential(q) + self.agent_potential(q_next))

    def energy_paper(self, q: Array, q_next: Array) -> Array:
        """The paper's printed discrete energy (section "Simulation results"), shape ``(s,)``::

            E_i^d(q_k, q_{k+1}) = 1/(2h) |q^i_{k+1} - q^i_k|^2 + h/4 sum_{j in N_i} (|q^i_k - q^j_k|^2 - d_ij^2)^2
                                = h (T_i + sum_{j in N_i} V_ij(q_k)),   T_i = 1/2 m_i |v_{k,i}|^2,

        (the paper has unit masses; ``m_i`` is kept here and is 1 there). It is scaled by h,
        evaluates the potential at ``q_k`` only, and counts every edge fully for both of
        its agents (docs/math.md 6.5). Offered only to reproduce the paper's plots.
        """
        if self.agent_potential is None:
            raise ValueError("energy_paper needs agent_potential")
        v = (q_next - q) / self.h
        kin: Array = 0.5 * self.masses * np.einsum("ia,ia->i", v, v)
        return self.h * (kin + 2.0 * self.agent_potential(q))


# ------------------------------------------------------------- classical methods


@dataclass(frozen=True)
class _Drive:
    """What :func:`euler` and :func:`rk4` share: the time of state k, ``t0 + (k0 + k) h`` (never
    accumulated), the model's acceleration at a time, and the prescribed agents put on their
    ``P``, ``P'`` at a time (their rows are not integrated)."""

    formation: Formation
    h: float
    t0: float
    k0: int
    acceleration: Callable[[Array, Array, float], Array] | None
    lead: NDArray[np.intp]
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None

    def __post_init__(self) -> None:
        if self.lead.size and self.prescribed is None:
            raise ValueError("leaders need prescribed(t)")

    def time(self, k: int) -> float:
        return self.t0 + (self.k0 + k) * self.h

    def acc(self, x: Array, y: Array, t: float) -> Array:
        return self.formation.acceleration(x, y) if self.acceleration is None else self.acceleration(x, y, t)

    def pin(self, x: Array, y: Array, t: float) -> tuple[Array, Array]:
        if not self.lead.size:
            return x, y
        assert self.prescribed is not None
        pos, vel, _ = self.prescribed(t)
        x, y = np.array(x, dtype=np.float64), np.array(y, dtype=np.float64)
        x[self.lead], y[self.lead] = pos, vel
        return x, y


@overload
def euler(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    return_velocities: Literal[False] = ..., *, t0: float = ..., k0: int = ...,
    acceleration: Callable[[Array, Array, float], Array] | None = ..., leaders: Sequence[int] = ...,
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = ...,
) -> Array: ...
@overload
def euler(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    return_velocities: Literal[True], *, t0: float = ..., k0: int = ...,
    acceleration: Callable[[Array, Array, float], Array] | None = ..., leaders: Sequence[int] = ...,
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = ...,
) -> tuple[Array, Array]: ...
def euler(
    formation: Formation,
    h: float,
    q0: ArrayLike,
    v0: ArrayLike,
    steps: int,
    return_velocities: bool = False,
    *,
    t0: float = 0.0,
    k0: int = 0,
    acceleration: Callable[[Array, Array, float], Array] | None = None,
    leaders: Sequence[int] = (),
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = None,
) -> Array | tuple[Array, Array]:
    """Explicit Euler on ``y = [q, v]``: ``q_{k+1} = q_k + h v_k``, ``v_{k+1} = v_k + h a(q_k, v_k, t_k)``,
    ``a = M^{-1}(-grad V(q) - Lbar v)``. Positions ``(steps + 1, s, n)`` (and velocities).

    Keyword arguments (without them the model is ``formation.acceleration(q, v)``, as before):
    ``t0``, ``k0``: state k of the run is at ``t_k = t0 + (k0 + k) h`` (``k0`` lets a run continued
    in chunks compute the same times, never accumulated); ``acceleration(q, v, t)``: a model whose
    forces depend on time, instead of ``formation.acceleration``; ``leaders``, ``prescribed(t)``:
    prescribed agents and their ``(P, P', P'')`` at t (see :func:`rhs`). A prescribed agent's rows
    are not integrated: the run starts it at ``P(t_0)``, ``P'(t_0)`` and every step ends with it
    at ``P(t_{k+1})``, ``P'(t_{k+1})``.
    """
    q = np.empty((steps + 1, formation.s, formation.n))
    v = np.empty_like(q)
    drive = _Drive(formation, h, t0, k0, acceleration, np.asarray(leaders, dtype=np.intp), prescribed)
    time, acc, pin, lead = drive.time, drive.acc, drive.pin, drive.lead

    q[0], v[0] = pin(np.asarray(q0, float), np.asarray(v0, float), time(0))
    for k in range(steps):
        a = acc(q[k], v[k], time(k))
        q[k + 1] = q[k] + h * v[k]
        v[k + 1] = v[k] + h * a
        if lead.size:
            q[k + 1], v[k + 1] = pin(q[k + 1], v[k + 1], time(k + 1))
    return (q, v) if return_velocities else q


@overload
def rk4(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    return_velocities: Literal[False] = ..., *, t0: float = ..., k0: int = ...,
    acceleration: Callable[[Array, Array, float], Array] | None = ..., leaders: Sequence[int] = ...,
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = ...,
) -> Array: ...
@overload
def rk4(
    formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int,
    return_velocities: Literal[True], *, t0: float = ..., k0: int = ...,
    acceleration: Callable[[Array, Array, float], Array] | None = ..., leaders: Sequence[int] = ...,
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = ...,
) -> tuple[Array, Array]: ...
def rk4(
    formation: Formation,
    h: float,
    q0: ArrayLike,
    v0: ArrayLike,
    steps: int,
    return_velocities: bool = False,
    *,
    t0: float = 0.0,
    k0: int = 0,
    acceleration: Callable[[Array, Array, float], Array] | None = None,
    leaders: Sequence[int] = (),
    prescribed: Callable[[float], tuple[Array, Array, Array]] | None = None,
) -> Array | tuple[Array, Array]:
    """Classical RK4 on ``ydot = f(t, y)``, ``f(t, [q, v]) = [v, a(q, v, t)]``::

        k1 = f(t_k, y), k2 = f(t_k + h/2, y + h/2 k1), k3 = f(t_k + h/2, y + h/2 k2),
        k4 = f(t_k + h, y + h k3),   y_{k+1} = y_k + h/6 (k1 + 2 k2 + 2 k3 + k4).

    Positions ``(steps + 1, s, n)`` (and velocities if asked).

    The keyword arguments are those of :func:`euler`. A prescribed agent's rows are not
    integrated: every stage sees it at ``P``, ``P'`` of the stage's time (RK4 on the others'
    equations, non-autonomous through it), and every step ends with it at ``P(t_{k+1})``, ``P'(t_{k+1})``.
    """
    q = np.empty((steps + 1, formation.s, formation.n))
    v = np.empty_like(q)
    drive = _Drive(formation, h, t0, k0, acceleration, np.asarray(leaders, dtype=np.intp), prescribed)
    time, acc, pin, lead = drive.time, drive.acc, drive.pin, drive.lead

    q[0], v[0] = pin(np.asarray(q0, float), np.asarray(v0, float), time(0))
    for k in range(steps):
        qk, vk = q[k], v[k]
        tk, tm, t1 = time(k), time(k) + 0.5 * h, time(k + 1)
        k1q, k1v = vk, acc(qk, vk, tk)
        x, y = pin(qk + 0.5 * h * k1q, vk + 0.5 * h * k1v, tm)
        k2q, k2v = y, acc(x, y, tm)
        x, y = pin(qk + 0.5 * h * k2q, vk + 0.5 * h * k2v, tm)
        k3q, k3v = y, acc(x, y, tm)
        x, y = pin(qk + h * k3q, vk + h * k3v, t1)
        k4q, k4v = y, acc(x, y, t1)
        q[k + 1] = qk + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        v[k + 1] = vk + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if lead.size:
            q[k + 1], v[k + 1] = pin(q[k + 1], v[k + 1], t1)
    return (q, v) if return_velocities else q


# ------------------------------------------------------------ the paper's scheme


def paper_eq20(formation: Formation, h: float, q0: ArrayLike, v0: ArrayLike, steps: int) -> Array:
    """The paper's printed scheme (eqqdiscrete2), reproduced as printed (unit masses)::

        (I + h Lbar) q_{k+1} = 2 q_k - (I - h Lbar) q_{k-1} - h^2/2 Gamma_k,    q_1 = q_0 + h v_0.

    ``Gamma_k`` is taken as ``grad V(q_k)``, i.e. ``Gamma_i = sum_{j in N_i} (|q_ij|^2 - d_ij^2) q_ij``.
    The paper defines ``Gamma_k = Bbar D_z (I_E (x) 1_s)((I_E (x) 1) D_z z - d^2)`` with
    ``z = [|q_ij|^2]`` "the vector of all relative positions" of size 2|E|: read literally it is
    dimensionally inconsistent (``D_z z = z^2`` would give ``|q_ij|^4 - d^2``, and a squared
    norm cannot multiply ``Bbar`` to give a vector in R^{sn}); the only reading matching the
    continuous model it discretizes (eq. (18), with ``Gamma_ij = |q_ij|^2 - d_ij^2``) is
    ``Bbar`` applied to the per-edge vectors ``Gamma_ij q_ij``, i.e. ``grad V``.

    The scheme is consistent with ``qddot = -1/2 grad V - 2 Lbar qdot`` (:func:`rhs_paper_modified`),
    not with eq. (18) (docs/math.md 6.4). ``formation.masses`` is ignored (the paper uses I).
    """
    s, n = formation.s, formation.n
    eye = np.eye(s * n)
    lb = formation.laplacian_bar()
    lu = sla.lu_factor(eye + h * lb)
    b_minus = eye - h * lb
    out = np.empty((steps + 1, s * n))
    out[0] = _flat(q0)
    if steps == 0:
        return out.reshape(steps + 1, s, n)
    out[1] = out[0] + h * _flat(v0)
    for k in range(1, steps):
        gam = formation.grad_potential(out[k].reshape(s, n)).ravel()
        out[k + 1] = sla.lu_solve(lu, 2.0 * out[k] - b_minus @ out[k - 1] - 0.5 * h * h * gam)
    return out.reshape(steps + 1, s, n)


def max_error(approx: Array, ref: Array) -> float:
    """``max_{k, i, a} |q_{k,i,a} - q_{i,a}(t_k)|``: largest absolute coordinate error over the run.

    This is the norm behind the figures of docs/math.md sections 5 and 6.
    """
    return float(np.max(np.abs(approx - ref)))
