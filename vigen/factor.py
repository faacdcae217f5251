"""B = dp^-/dq_{k+1} of an explicit scheme, and its factor: computed once, for every backend.

An explicit step solves ``B (q_{k+1} - q_k) = rhs`` with a constant B (docs/math.md
section 4). vigen assembles B at build time from the ``jacobian`` kernel in exact
rationals (:func:`constant_matrix`), orders it (reverse Cuthill-McKee when that shrinks
the envelope, :func:`rcm_order`) and factors ``P B P^T = L U`` in envelope (profile)
storage in pure Python floats with a fixed elimination order (:func:`envelope_factor`):
no pivoting, no BLAS, so the numbers do not depend on the machine. The Python module,
the C file and the CasADi functions all apply this one factor (forward and back
substitution, :func:`solve`), and nothing forms a dense inverse of B.

Ceilings: the factor is refused above :data:`FACTOR_MAX_WORK` multiply-adds or
:data:`FACTOR_MAX_ENTRIES` stored entries (a dense ``s`` of about 400, a banded
``s = 10000`` with half-bandwidth up to ~50 after reordering).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction

import sympy as sp

from .discrete import H
from .errors import UserError
from .scheme import Scheme

FACTOR_MAX_ENTRIES = 2_000_000
"""Stored off-diagonal entries of the envelope factor (L and U together)."""
FACTOR_MAX_WORK = 30_000_000
"""Multiply-adds of the build-time factorization (pure Python)."""
PIVOT_RATIO = 1e-12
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
class EnvelopeFactor:
    """``P B P^T = L U`` in envelope storage (``perm[k]`` = original index of row k).

    Row k of L holds columns ``first[k] .. k-1`` at ``l[start[k] ..]`` (unit diagonal);
    column k of U holds rows ``first[k] .. k-1`` at ``u[start[k] ..]``; ``inv_diag[k]``
    is ``1 / U[k][k]``.
    """

    size: int
    perm: list[int]
    first: list[int]
    start: list[int]
    l: list[float]
    u: list[float]
    inv_diag: list[float]


def rcm_order(size: int, entries: dict[tuple[int, int], float]) -> list[int]:
    """Reverse Cuthill-McKee on the symmetrized pattern; ties broken by index."""
    adj: list[set[int]] = [set() for _ in range(size)]
    for r, c in entries:
        if r != c:
            adj[r].add(c)
            adj[c].add(r)
    deg = [len(a) for a in adj]
    seen = [False] * size
    order: list[int] = []
    for root in sorted(range(size), key=lambda v: (deg[v], v)):
        if seen[root]:
            continue
        seen[root] = True
        queue = deque([root])
        while queue:
            v = queue.popleft()
            order.append(v)
            for w in sorted(adj[v], key=lambda x: (deg[x], x)):
                if not seen[w]:
                    seen[w] = True
                    queue.append(w)
    order.reverse()
    return order


def _envelope(size: int, entries: dict[tuple[int, int], float], perm: list[int]) -> list[int]:
    pos = [0] * size
    for k, v in enumerate(perm):
        pos[v] = k
    first = list(range(size))
    for r, c in entries:
        a, b = pos[r], pos[c]
        hi, lo = max(a, b), min(a, b)
        first[hi] = min(first[hi], lo)
    return first


def factor_work(first: Sequence[int]) -> int:
    """Multiply-adds of the envelope factorization: for each stored entry (i, j), the
    inner product over k in max(first[i], first[j]) .. j-1, twice (L and U).

    Computed exactly (in O(stored) time) rather than bounded by sum (i - first[i])^2,
    which overstates a profile with a few long rows (a ring's closing edge) by orders of
    magnitude.
    """
    total = 0
    for i, fi in enumerate(first):
        for j in range(fi, i):
            total += j - max(fi, first[j])
    return 2 * total + sum(i - fi for i, fi in enumerate(first))


def envelope_factor(size: int, entries: dict[tuple[int, int], float]) -> EnvelopeFactor:
    """Factor B (given by its nonzero entries) once, in a fixed order (module docstring)."""
    natural = list(range(size))
    rcm = rcm_order(size, entries)
    f_nat, f_rcm = _envelope(size, entries, natural), _envelope(size, entries, rcm)
    stored_nat = sum(k - f for k, f in enumerate(f_nat))
    stored_rcm = sum(k - f for k, f in enumerate(f_rcm))
    perm, first = (natural, f_nat) if stored_nat <= stored_rcm else (rcm, f_rcm)
    stored = min(stored_nat, stored_rcm)
    work = factor_work(first)
    if 2 * stored > FACTOR_MAX_ENTRIES or work > FACTOR_MAX_WORK:
        raise FactorTooLarge(
            f"the constant matrix B ({size} x {size}) needs an envelope factor with {2 * stored} entries "
            f"and about {work} multiply-adds, above vigen's ceilings ({FACTOR_MAX_ENTRIES} entries, "
            f"{FACTOR_MAX_WORK} operations); expected a sparser graph or fewer agents")
    pos = [0] * size
    for k, orig in enumerate(perm):
        pos[orig] = k
    a: dict[tuple[int, int], float] = {(pos[r], pos[c]): v for (r, c), v in entries.items()}
    rowmax = [0.0] * size
    for (r, c), v in a.items():
        rowmax[r] = max(rowmax[r], abs(v))
        rowmax[c] = max(rowmax[c], abs(v))
    L: list[list[float]] = []   # L[i][j - first[i]]
    U: list[list[float]] = []   # U[i][j - first[i]] = U[j][i] (column i of U)
    diag: list[float] = []
    for i in range(size):
        fi = first[i]
        li = [0.0] * (i - fi)
        ui = [0.0] * (i - fi)
        for j in range(fi, i):
            fj = first[j]
            k0 = max(fi, fj)
            # L[i][j] = (A[i][j] - sum_k L[i][k] U[k][j]) / U[j][j]
            s_l = a.get((i, j), 0.0)
            s_u = a.get((j, i), 0.0)
            for k in range(k0, j):
                s_l -= li[k - fi] * U[j][k - fj]
                s_u -= L[j][k - fj] * ui[k - fi]
            li[j - fi] = s_l / diag[j]
            ui[j - fi] = s_u
        d = a.get((i, i), 0.0)
        for k in range(fi, i):
            d -= li[k - fi] * ui[k - fi]
        # A pivot must be large against its row and column, finite, and have a finite
        # reciprocal (a subnormal pivot passes the ratio test when the ratio underflows).
        if not (abs(d) > PIVOT_RATIO * rowmax[i] and math.isfinite(d) and math.isfinite(1.0 / d)
                if d != 0.0 else False):
            raise SingularMatrix(
                f"the constant matrix B = dp^-/dq_{{k+1}} is singular, needs pivoting or is too badly scaled "
                f"to factor (pivot {d!r} at row {perm[i]}, against entries up to {rowmax[i]!r}): the discrete "
                "Legendre transform cannot be inverted; expected an agent Lagrangian whose kinetic term is "
                "positive definite in v, and masses, gains and a step of moderate ratios (m/h against w h)")
        if not all(math.isfinite(x) for x in li) or not all(math.isfinite(x) for x in ui):
            raise SingularMatrix(
                f"the factor of B = dp^-/dq_{{k+1}} is not finite at row {perm[i]}; expected masses, gains and a "
                "step whose ratios stay within the range of doubles")
        L.append(li)
        U.append(ui)
        diag.append(d)
    start = [0]
    for i in range(size):
        start.append(start[-1] + i - first[i])
    return EnvelopeFactor(size, perm, first, start, [x for row in L for x in row],
                          [x for row in U for x in row], [1.0 / d for d in diag])


def solve(f: EnvelopeFactor, rhs: Sequence[Sequence[float]]) -> list[list[float]]:
    """``B^{-1} rhs`` for ``rhs`` of ``f.size`` rows (each of one or more columns), by the
    forward and back substitution that every backend runs (plain floats; for tests)."""
    x = [list(map(float, rhs[f.perm[k]])) for k in range(f.size)]
    for k in range(f.size):
        for j in range(f.first[k], k):
            lkj = f.l[f.start[k] + j - f.first[k]]
            x[k] = [a - lkj * b for a, b in zip(x[k], x[j], strict=True)]
    for k in range(f.size - 1, -1, -1):
        x[k] = [a * f.inv_diag[k] for a in x[k]]
        for j in range(f.first[k], k):
            ujk = f.u[f.start[k] + j - f.first[k]]
            x[j] = [a - ujk * b for a, b in zip(x[j], x[k], strict=True)]
    out: list[list[float]] = [[] for _ in range(f.size)]
    for k in range(f.size):
        out[f.perm[k]] = x[k]
    return out
