"""The step's derivatives as the runtime returns them, on every backend (docs/contract.md §3.7).

With the forced DEL residual ``R(q_{k-1}, q_k, q_{k+1}) = p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1})``
(plus the inputs' impulse ``h (c_plus u_{k-1} + c_minus u_k)``) and ``B = dp^-/dq_{k+1}``, the
implicit function theorem gives ``dq_{k+1}/dx = B^{-1} dR/dx`` (docs/math.md section 9). The
backends compute the dense matrices (:class:`StepJacobian`, :class:`StartJacobian`) and the
blocks of ``B``, ``dR/dq_{k-1}`` and ``dR/dq_k`` on the graph; this module lays the blocks out
as compressed sparse rows (:class:`Csr`) and, for explicit-local schemes (B block diagonal),
forms the sparse Jacobian itself.

The block pattern: block row i holds block columns {i} ∪ N_i, each a full n x n block, so row
``i n + a`` has the columns ``j n + b`` for j in sorted({i} ∪ N_i) and b = 0..n-1, in order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Blocks = tuple[Array, Array | None]
"""(agent blocks (s, n, n), edge blocks (E, 4, n, n) in the order ii, ij, ji, jj, or None)."""


class _Derivatives(tuple):  # type: ignore[type-arg]
    """A tuple of matrices with named extras (the facade sets them as attributes)."""

    def __new__(cls, *matrices: Array, **extra: Any) -> _Derivatives:
        obj = super().__new__(cls, matrices)
        for key, value in extra.items():
            setattr(obj, key, value)
        return obj


class StepJacobian(_Derivatives):
    """``(dq_{k+1}/dq_{k-1}, dq_{k+1}/dq_k)``, each (s n, s n), with attributes ``q_next``
    (the step's result), ``impulse`` (= B^{-1} = dq_{k+1}/dp: the response to an impulse xi
    added to the momentum balance at t_k) and, for a controlled stepper, ``u_prev`` and ``u``
    (dq_{k+1}/du_{k-1} = h c_plus B^{-1}, dq_{k+1}/du_k = h c_minus B^{-1}); None without control."""

    q_next: Array
    impulse: Array
    u_prev: Array | None
    u: Array | None


class StartJacobian(_Derivatives):
    """``(dq_1/dq_0, dq_1/dv_0)``, each (s n, s n), with ``q_next`` (q_1), ``impulse``
    (dq_1/dp_0) and, for a controlled stepper, ``u`` (dq_1/du_0; zero for the Euler start)."""

    q_next: Array
    impulse: Array
    u: Array | None


class AgentStep(NamedTuple):
    """One agent's own step (explicit-local schemes): its next position (n,) and the blocks
    of its derivatives, dq_{k+1,i}/dq_{k-1,i} and dq_{k+1,i}/dq_{k,i} (n, n), and per neighbour
    j (in ``NEIGHBOURS[i]``'s order) dq_{k+1,i}/dq_{k-1,j} and dq_{k+1,i}/dq_{k,j} (k, n, n)."""

    q_next: Array
    d_q_prev: Array
    d_q: Array
    d_q_prev_nb: Array
    d_q_nb: Array


@dataclass(frozen=True)
class Csr:
    """A sparse matrix in compressed sparse rows: row r has ``data[indptr[r]:indptr[r+1]]``
    in the columns ``indices[...]`` (sorted). ``scipy.sparse.csr_matrix((data, indices,
    indptr), shape)`` takes it as it is."""

    data: Array
    indices: NDArray[np.int64]
    indptr: NDArray[np.int64]
    shape: tuple[int, int]

    def toarray(self) -> Array:
        """The dense matrix (for checks on small formations)."""
        out = np.zeros(self.shape)
        rows = np.repeat(np.arange(self.shape[0]), np.diff(self.indptr))
        out[rows, self.indices] = self.data
        return out


@dataclass(frozen=True)
class StepTerms:
    """``B``, ``dR/dq_{k-1}`` and ``dR/dq_k`` at a step, each a :class:`Csr` on the block
    pattern, and ``q_next``: ``dq_{k+1}/dq_{k-1} = B^{-1} a_prev``, ``dq_{k+1}/dq_k = B^{-1} a_cur``."""

    b: Csr
    a_prev: Csr
    a_cur: Csr
    q_next: Array


class BlockPattern:
    """The graph's block pattern (module docstring) of one formation, ordered once: each matrix
    on it then costs one concatenation and one gather of its values."""

    def __init__(self, edges: NDArray[np.int64], agents: int, dim: int) -> None:
        self.edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        self.agents, self.dim = agents, dim
        s, n, e = agents, dim, self.edges
        # Every block (row block, column block): diagonal, then (i, j) and (j, i) of each edge.
        brow = np.concatenate((np.arange(s), e[:, 0], e[:, 1])).astype(np.int64)
        bcol = np.concatenate((np.arange(s), e[:, 1], e[:, 0])).astype(np.int64)
        shape = (len(brow), n, n)
        ar = np.arange(n)
        rows = np.broadcast_to(brow[:, None, None] * n + ar[None, :, None], shape).reshape(-1)
        cols = np.broadcast_to(bcol[:, None, None] * n + ar[None, None, :], shape).reshape(-1)
        self.order = np.lexsort((cols, rows))
        self.indices = cols[self.order].astype(np.int64)
        self.indptr = np.concatenate(([0], np.cumsum(np.bincount(rows, minlength=s * n)))).astype(np.int64)

    def arrays(self, blocks: Blocks) -> tuple[Array, Array, Array]:
        """(diagonal blocks (s, n, n), blocks (i, j) per edge (E, n, n), blocks (j, i) per edge)."""
        agent, edge = blocks
        n, e = self.dim, self.edges
        diag = np.array(agent, dtype=np.float64, copy=True)
        if edge is None:
            zero = np.zeros((len(e), n, n))
            return diag, zero, zero.copy()
        np.add.at(diag, e[:, 0], edge[:, 0])
        np.add.at(diag, e[:, 1], edge[:, 3])
        return diag, np.array(edge[:, 1]), np.array(edge[:, 2])

    def csr(self, diag: Array, ij: Array, ji: Array) -> Csr:
        """The block matrix with ``diag[i]`` at (i, i), ``ij[e]`` at (i, j), ``ji[e]`` at (j, i)."""
        vals = np.concatenate((diag, ij, ji)) if len(self.edges) else diag
        data = np.ascontiguousarray(vals.reshape(-1)[self.order], dtype=np.float64)
        size = self.agents * self.dim
        return Csr(data, self.indices.copy(), self.indptr.copy(), (size, size))

    def matrix(self, blocks: Blocks) -> Csr:
        """The matrix of a block kernel (agent blocks plus every edge's four blocks)."""
        return self.csr(*self.arrays(blocks))

    def local_jacobian(self, b: Blocks, a: Blocks) -> Csr:
        """``B^{-1} A`` for a block-diagonal B (explicit-local): block row i of A times the
        inverse of B's diagonal block i (an n x n solve per agent); the pattern stays the graph's."""
        b_diag, b_ij, b_ji = self.arrays(b)
        if np.any(b_ij) or np.any(b_ji):
            raise ValueError("B has blocks between neighbours: the step is not explicit-local")
        diag, ij, ji = self.arrays(a)
        inv = np.linalg.inv(b_diag)
        e = self.edges
        return self.csr(inv @ diag, inv[e[:, 0]] @ ij if len(e) else ij, inv[e[:, 1]] @ ji if len(e) else ji)

