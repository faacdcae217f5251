"""B = dp^-/dq_{k+1} of an explicit scheme, and its sparse factor: computed once, for every backend.

An explicit step solves ``B (q_{k+1} - q_k) = rhs`` with a constant B (docs/math.md
section 4). vigen assembles B at build time from the ``jacobian`` kernel in exact
rationals (:func:`constant_matrix`), orders its pattern by minimum degree and factors
``P B P^T = L U`` on the symmetrized pattern with no pivoting (:mod:`vigen.sparse`):
plain floats in a fixed order, no BLAS, so the numbers do not depend on the machine.
The Python module, the C file and the CasADi functions all apply this one factor
(forward and back substitution, :func:`solve`), and nothing forms a dense matrix.
Where parameters are run-time inputs, the pattern is fixed here and the generated code
computes the numbers at init with the same loop (:func:`vigen.sparse.factor_numbers`).

Ceilings: the factor is refused above :data:`FACTOR_MAX_WORK` operations or
:data:`FACTOR_MAX_ENTRIES` stored entries of L. They guard against hostile sizes (a
dense graph of thousands of agents), not against real formations: a ring with chords
of 10^5 agents needs a few hundred thousand entries.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import sympy as sp

from . import sparse
from .discrete import H
from .errors import UserError
from .scheme import Scheme

FACTOR_MAX_ENTRIES = 20_000_000
"""Stored entries of L (U has the same pattern)."""
FACTOR_MAX_WORK = 100_000_000
"""Operations of the elimination (sum of squared column counts of L)."""
PIVOT_RATIO = sparse.PIVOT_RATIO
"""A pivot smaller than this times the largest entry of its row and column is refused."""


class FactorTooLarge(UserError):
    """The constant matrix of an explicit scheme is too large for the build-time factor."""


class SingularMatrix(UserError):
    """The constant matrix of an explicit scheme is singular (or needs pivoting)."""


def _evaluator(exprs: Sequence[sp.Expr], params: Sequence[sp.Symbol], state: set[sp.Symbol],
               step: float) -> Callable[[Sequence[float]], list[float]]:
    """Pure-Python float evaluation of state-independent expressions of the parameters.

    Each expression is evaluated in exact rationals (parameters and h are converted
    exactly from their floats) and rounded once, so the numbers do not depend on the
    machine or on the evaluation order.
    """
    zero = {s: sp.Integer(0) for s in state}
    exprs = [sp.sympify(e).xreplace(zero) for e in exprs]
    exprs = [e.xreplace({H: sp.Rational(Fraction(step))}) for e in exprs]
    cache: dict[tuple[float, ...], list[float]] = {}

    def run(values: Sequence[float]) -> list[float]:
        key = tuple(float(v) for v in values)
        got = cache.get(key)
        if got is None:
            sub = {p: sp.Rational(Fraction(v)) for p, v in zip(params, key, strict=True)}
            try:
                got = [float(e.xreplace(sub)) for e in exprs]
            except (OverflowError, ZeroDivisionError, TypeError) as exc:
                raise SingularMatrix(_not_finite(key, step)) from exc
            if not all(math.isfinite(g) for g in got):
                raise SingularMatrix(_not_finite(key, step))
            cache[key] = got
        return got

    return run


def _not_finite(values: Sequence[float], step: float) -> str:
    return (f"the constant matrix B = dp^-/dq_{{k+1}} has an entry that is not a finite double (step {step!r}, "
            f"parameters {list(values)!r}); expected masses, gains and a step whose ratios stay within "
            "the range of doubles")


@dataclass(frozen=True)
class ConstantMatrix:
    """``B = dp^-/dq_{k+1}`` of an explicit scheme as sparse entries.

    ``size`` is ``s`` when ``kronecker`` (then ``B = B_s ⊗ I_n`` and the entries are
    those of ``B_s``), else ``s*n`` (agent-major). ``entries[(r, c)]`` in row order.
    """

    size: int
    kronecker: bool
    entries: dict[tuple[int, int], float]

    def dense(self) -> list[list[float]]:
        out = [[0.0] * self.size for _ in range(self.size)]
        for (r, c), v in self.entries.items():
            out[r][c] = v
        return out


def constant_matrix(scheme: Scheme, step: float) -> ConstantMatrix:
    """Assemble B from the ``jacobian`` kernel: agent blocks 'aa' and, per edge (i, j),
    'ii', 'ij', 'ji', 'jj' added at (i,i), (i,j), (j,i), (j,j); summed in a fixed order."""
    system = scheme.system
    sy = system.symbols
    model = system.model
    n = model.dim
    jac = system.jacobian
    state: set[sp.Symbol] = set()
    for t in (sy.agent, sy.edge_i, sy.edge_j):
        for syms in t.values():
            state |= set(syms)
    step = float(step)
    kron = scheme.kronecker
    # With B = B_s ⊗ I_n only the (0, 0) entry of each n x n block is needed.
    pick = [0] if kron else list(range(n * n))
    a_eval = _evaluator([jac.agent_out["aa"][k] for k in pick], sy.agent_params, state, step)
    tags = ("ii", "ij", "ji", "jj")
    e_eval = _evaluator([jac.edge_out[t][k] for t in tags for k in pick], sy.edge_params, state, step)
    # Terms per entry, summed exactly and rounded once (math.fsum is correctly rounded:
    # the float of the exact rational sum, whatever the order).
    acc: dict[tuple[int, int], list[float]] = {}

    def add(bi: int, bj: int, vals: Sequence[float]) -> None:
        for idx, k in enumerate(pick):
            r, c = (bi, bj) if kron else (bi * n + k // n, bj * n + k % n)
            v = vals[idx]
            if v != 0.0:
                got = acc.get((r, c))
                if got is None:
                    acc[(r, c)] = [v]
                else:
                    got.append(v)

    a_values = [tuple(col[i] for col in model.agent.values) for i in range(model.agents)]
    for i in range(model.agents):
        add(i, i, a_eval(a_values[i]))
    width = len(pick)
    for e, (i, j) in enumerate(model.edges):
        vals = e_eval(tuple(col[e] for col in model.edge.values))
        for blk, (bi, bj) in enumerate(((i, i), (i, j), (j, i), (j, j))):
            add(bi, bj, vals[blk * width:(blk + 1) * width])
    size = model.agents if kron else model.agents * n
    try:
        sums = {rc: math.fsum(vs) for rc, vs in sorted(acc.items())}
        entries = {rc: v for rc, v in sums.items() if v != 0}
    except OverflowError:  # a sum of agent and edge terms beyond the largest double
        raise SingularMatrix(_not_finite([], step)) from None
    return ConstantMatrix(size, kron, entries)


@dataclass(frozen=True)
class Pattern:
    """The ordering and symbolic factor of B (:func:`vigen.sparse.min_degree`).

    Row k of the permuted system is row ``perm[k]`` of B; row k of L and column k of U
    hold the columns ``cols[ptr[k]:ptr[k+1]]`` (ascending, all < k).
    """

    size: int
    perm: tuple[int, ...]
    ptr: tuple[int, ...]
    cols: tuple[int, ...]

    @property
    def nnz(self) -> int:
        """Stored entries of L (U holds as many)."""
        return len(self.cols)

    def slot_array(self, rows: Any, cols: Any) -> Any:
        """:meth:`slots` for arrays of entries (original indices), vectorized: the diagonal
        at ``pos[r]``, an entry below it at ``size + p`` (p its place in row pos[r]), one
        above at ``size + nnz + p`` (p its place in row pos[c]). Raises KeyError for an
        entry outside the pattern."""
        pos = np.empty(self.size, dtype=np.int64)
        pos[np.asarray(self.perm, dtype=np.int64)] = np.arange(self.size, dtype=np.int64)
        r = pos[np.asarray(rows, dtype=np.int64)]
        c = pos[np.asarray(cols, dtype=np.int64)]
        ptr = np.asarray(self.ptr, dtype=np.int64)
        keys = np.repeat(np.arange(self.size, dtype=np.int64), np.diff(ptr)) * self.size + np.asarray(
            self.cols, dtype=np.int64)
        hi, lo = np.maximum(r, c), np.minimum(r, c)
        want = hi * self.size + lo
        p = np.searchsorted(keys, want)
        off = r != c
        found = np.zeros(len(want), dtype=bool)
        inside = p < len(keys)
        found[inside] = keys[p[inside]] == want[inside]
        if np.any(off & ~found):
            k = int(np.argmax(off & ~found))
            raise KeyError((int(np.asarray(rows)[k]), int(np.asarray(cols)[k])))
        return np.where(~off, r, np.where(r > c, self.size + p, self.size + self.nnz + p))

    def slots(self) -> dict[tuple[int, int], int]:
        """Where entry (r, c) of B (original indices) lives in the factor's storage: the
        unified vector ``[diag (size) | lower (nnz) | upper (nnz)]`` that the generated
        init code scatters B into before :func:`vigen.sparse.factor_numbers`."""
        pos = [0] * self.size
        for k, v in enumerate(self.perm):
            pos[v] = k
        out: dict[tuple[int, int], int] = {}
        for r in range(self.size):
            out[(r, r)] = pos[r]
        nnz = self.nnz
        for k in range(self.size):
            for p in range(self.ptr[k], self.ptr[k + 1]):
                j = self.cols[p]
                out[(self.perm[k], self.perm[j])] = self.size + p          # A[k][j], lower
                out[(self.perm[j], self.perm[k])] = self.size + nnz + p    # A[j][k], upper
        return out


@dataclass(frozen=True)
class SparseFactor:
    """``P B P^T = L U`` on :class:`Pattern` (docs/math.md section 4, :mod:`vigen.sparse`).

    ``l[p]`` is L[k][cols[p]] and ``u[p]`` is U[cols[p]][k] for p in row k;
    ``inv_diag[k]`` is ``1 / U[k][k]``.
    """

    pattern: Pattern
    l: tuple[float, ...]
    u: tuple[float, ...]
    inv_diag: tuple[float, ...]

    @property
    def size(self) -> int:
        return self.pattern.size

    @property
    def perm(self) -> tuple[int, ...]:
        return self.pattern.perm

    @property
    def ptr(self) -> tuple[int, ...]:
        return self.pattern.ptr

    @property
    def cols(self) -> tuple[int, ...]:
        return self.pattern.cols


def pattern_for(size: int, pairs: Iterable[tuple[int, int]]) -> Pattern:
    """Order B's symmetrized pattern (the positions ``pairs``) by minimum degree and take
    the symbolic factor; :class:`FactorTooLarge` above the ceilings (module docstring)."""
    neighbours: list[set[int]] = [set() for _ in range(size)]
    for r, c in pairs:
        if r != c:
            neighbours[r].add(c)
            neighbours[c].add(r)
    try:
        perm, ptr, cols = sparse.min_degree(size, neighbours, FACTOR_MAX_ENTRIES, FACTOR_MAX_WORK)
    except sparse.PatternTooLarge as exc:
        raise FactorTooLarge(
            f"the matrix B = dp^-/dq_{{k+1}} ({size} x {size}) needs a sparse factor with more than "
            f"{exc.entries} entries or {exc.work} operations, above vigen's ceilings ({FACTOR_MAX_ENTRIES} "
            f"entries, {FACTOR_MAX_WORK} operations); expected a sparser graph or fewer agents") from None
    return Pattern(size, tuple(perm), tuple(ptr), tuple(cols))


def factor_values(pattern: Pattern, entries: dict[tuple[int, int], float]) -> SparseFactor:
    """The numbers of the factor of B (its nonzero ``entries``, original indices) on ``pattern``."""
    a = [0.0] * (pattern.size + 2 * pattern.nnz)
    keys = list(entries)
    where = pattern.slot_array([r for r, _ in keys], [c for _, c in keys]).tolist() if keys else []
    for slot, v in zip(where, entries.values(), strict=True):
        a[slot] += v
    return factor_storage(pattern, a)


def factor_storage(pattern: Pattern, a: list[float]) -> SparseFactor:
    """The factor from B scattered on the pattern's storage ``[diag | lower | upper]``."""
    size, nnz = pattern.size, pattern.nnz
    diag, lower, upper = a[:size], a[size:size + nnz], a[size + nnz:]
    try:
        inv = sparse.factor_numbers(size, pattern.ptr, pattern.cols, diag, lower, upper)
    except sparse.FactorError as exc:
        if exc.row < 0:
            raise SingularMatrix(
                "the factor of B = dp^-/dq_{k+1} is not finite; expected masses, gains and a step whose "
                "ratios stay within the range of doubles") from None
        raise SingularMatrix(
            f"the constant matrix B = dp^-/dq_{{k+1}} is singular, needs pivoting or is too badly scaled "
            f"to factor (pivot {exc.pivot!r} at row {pattern.perm[exc.row]}, against entries up to "
            f"{exc.scale!r}): the discrete Legendre transform cannot be inverted; expected an agent "
            "Lagrangian whose kinetic term is positive definite in v, and masses, gains and a step of "
            "moderate ratios (m/h against w h)") from None
    return SparseFactor(pattern, tuple(lower), tuple(upper), tuple(inv))


def sparse_factor(size: int, entries: dict[tuple[int, int], float]) -> SparseFactor:
    """Order, symbolically factor and factor B given by its nonzero entries."""
    return factor_values(pattern_for(size, entries), entries)


def solve(f: SparseFactor, rhs: Sequence[Sequence[float]]) -> list[list[float]]:
    """``B^{-1} rhs`` for ``rhs`` of ``f.size`` rows (each of one or more columns), by the
    substitution every backend runs (:func:`vigen.sparse.substitute`; plain floats)."""
    y = [list(map(float, rhs[f.perm[k]])) for k in range(f.size)]
    sparse.substitute(f.size, f.ptr, f.cols, f.l, f.u, f.inv_diag, y)
    out: list[list[float]] = [[] for _ in range(f.size)]
    for k in range(f.size):
        out[f.perm[k]] = y[k]
    return out
