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
    acc: dict[tuple[int, int], Fraction] = {}

    def add(bi: int, bj: int, vals: Sequence[float]) -> None:
        for idx, k in enumerate(pick):
            r, c = (bi, bj) if kron else (bi * n + k // n, bj * n + k % n)
            v = vals[idx]
            if v != 0.0:
                acc[(r, c)] = acc.get((r, c), Fraction(0)) + Fraction(v)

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
        entries = {rc: float(v) for rc, v in sorted(acc.items()) if v != 0}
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
    size, nnz = pattern.size, pattern.nnz
    a = [0.0] * (size + 2 * nnz)
    where = pattern.slots()
    for rc, v in entries.items():
        a[where[rc]] += v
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
