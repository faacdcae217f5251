# --- vigen/sparse.py (hand-written; the numeric part is pasted verbatim into generated modules) ---
# Pure Python, no imports: the same numbers at build time and in a generated module.
"""Sparse LU of B on a symmetric pattern: ordering, symbolic factor, numbers, substitution.

B = dp^-/dq_{k+1} (explicit schemes: constant; implicit: Newton's matrix) has the graph's
pattern: a block per agent and per edge (docs/math.md section 4). vigen factors

    P B P^T = L U,   L unit lower triangular, U upper triangular,

on the symmetrized pattern of B, with no pivoting:

- the ordering ``P`` is minimum degree on the elimination graph, ties broken by the
  smaller index (:func:`min_degree`): deterministic, fill-reducing, chosen at build time;
- the symbolic factor (which entries of L and U may be nonzero) comes out of the same
  elimination: row k of L and column k of U share one sorted column list
  ``cols[ptr[k]:ptr[k+1]]`` (all < k), so L and U^T have one pattern;
- the numbers (:func:`factor_numbers`) are computed row by row (up-looking): with A the
  permuted B scattered on that pattern,

      U[j][k] = A[j][k] - sum_{i<j} L[j][i] U[i][k],
      L[k][j] = (A[k][j] - sum_{i<j} L[k][i] U[i][j]) / U[j][j],
      U[k][k] = A[k][k] - sum_{j<k} L[k][j] U[j][k],

  in a fixed order, so the same A gives the same bits on every machine (plain floats:
  the build, the generated Python module and the C init run this same loop).

For B symmetric positive definite (the built-in model: masses over h plus a weighted
Laplacian) every pivot is positive and no pivoting is needed. For any other B (an
expression model) the same no-pivot LU runs, and a pivot that is zero, not finite or
smaller than ``PIVOT_RATIO`` times the largest entry of its row and column is refused:
that B is singular or needs pivoting, and vigen says so instead of guessing.
"""


PIVOT_RATIO = 1e-12
"""A pivot smaller than this times the largest entry of its row and column is refused."""


class FactorError(ArithmeticError):
    """The numbers of B cannot be factored without pivoting (or are not finite).

    ``row`` is the row of the permuted system (original row ``perm[row]``), ``pivot``
    the pivot found and ``scale`` the largest entry of that row and column of A.
    """

    def __init__(self, message, row, pivot, scale):
        super().__init__(message)
        self.row = row
        self.pivot = pivot
        self.scale = scale


def factor_numbers(size, ptr, cols, diag, lower, upper):
    """Factor in place: A on the pattern -> L, U (module docstring); returns 1 / U[k][k].

    ``diag[k]`` is A[k][k]; for p in ptr[k] .. ptr[k+1]-1 with j = cols[p] (ascending,
    j < k), ``lower[p]`` is A[k][j] and ``upper[p]`` is A[j][k]. On return ``lower[p]``
    is L[k][j], ``upper[p]`` is U[j][k] and ``diag[k]`` is U[k][k]. Work is
    sum over rows k, over j in row k, of the length of row j; memory two vectors of size.
    Raises :class:`FactorError` on a pivot that is zero, tiny, or not finite.
    """
    xr = [0.0] * size   # row k of L being formed, by column
    xc = [0.0] * size   # column k of U being formed, by row
    scale = [0.0] * size
    for k in range(size):
        a = abs(diag[k])
        if a > scale[k]:
            scale[k] = a
        for p in range(ptr[k], ptr[k + 1]):
            j = cols[p]
            a = max(abs(lower[p]), abs(upper[p]))
            if a > scale[k]:
                scale[k] = a
            if a > scale[j]:
                scale[j] = a
    inv = [0.0] * size
    for k in range(size):
        p0, p1 = ptr[k], ptr[k + 1]
        for p in range(p0, p1):
            j = cols[p]
            xr[j] = lower[p]
            xc[j] = upper[p]
        d = diag[k]
        for p in range(p0, p1):
            j = cols[p]
            sl = xr[j]
            su = xc[j]
            for q in range(ptr[j], ptr[j + 1]):
                i = cols[q]
                sl -= xr[i] * upper[q]
                su -= lower[q] * xc[i]
            sl *= inv[j]
            xr[j] = sl
            xc[j] = su
            d -= sl * su
        for p in range(p0, p1):
            j = cols[p]
            lower[p] = xr[j]
            upper[p] = xc[j]
            xr[j] = 0.0
            xc[j] = 0.0
        # A pivot must be large against its row and column, finite, with a finite
        # reciprocal (a subnormal pivot passes the ratio test when the ratio underflows).
        ok = d != 0.0 and abs(d) > PIVOT_RATIO * scale[k] and abs(d) < float("inf")
        if ok:
            r = 1.0 / d
            ok = abs(r) < float("inf")
        if not ok:
            raise FactorError(f"pivot {d!r} at row {k} against entries up to {scale[k]!r}",
                              k, d, scale[k])
        diag[k] = d
        inv[k] = r
    for x in lower:
        if not abs(x) < float("inf"):
            raise FactorError("an entry of L is not finite", -1, x, 0.0)
    for x in upper:
        if not abs(x) < float("inf"):
            raise FactorError("an entry of U is not finite", -1, x, 0.0)
    return inv


def substitute(size, ptr, cols, lower, upper, inv_diag, y):
    """y <- (L U)^{-1} y in place, rows of the permuted system (y[k] a list of width values).

    Forward: y_k -= sum_j L[k][j] y_j; back from the last row: y_k *= 1/U[k][k], then
    y_j -= U[j][k] y_k for j in row k.
    """
    for k in range(size):
        yk = y[k]
        for p in range(ptr[k], ptr[k + 1]):
            yj = y[cols[p]]
            lkj = lower[p]
            for c in range(len(yk)):
                yk[c] -= lkj * yj[c]
    for k in range(size - 1, -1, -1):
        yk = y[k]
        r = inv_diag[k]
        for c in range(len(yk)):
            yk[c] *= r
        for p in range(ptr[k], ptr[k + 1]):
            yj = y[cols[p]]
            ujk = upper[p]
            for c in range(len(yk)):
                yj[c] -= ujk * yk[c]
    return y
# --- end of the pasted part of sparse.py ---


# >>> build time only (not pasted)
class PatternTooLarge(Exception):
    """The factor's pattern would pass ``max_entries`` or ``max_work``; ``entries`` and
    ``work`` are what had been counted when elimination stopped."""

    def __init__(self, entries, work):
        super().__init__(f"{entries} entries, {work} operations")
        self.entries = entries
        self.work = work


def min_degree(size, neighbours, max_entries, max_work):
    """Minimum-degree order and symbolic factor of a symmetric pattern.

    ``neighbours[v]`` is the set of v's neighbours (v excluded); it is consumed. The node
    of smallest current degree is eliminated next (ties: smallest index); its neighbours
    become a clique. Returns ``(perm, ptr, cols)``: ``perm[k]`` the node eliminated k-th,
    and row k's column list ``cols[ptr[k]:ptr[k+1]]`` (ascending, < k): the rows j of the
    nodes whose elimination had node perm[k] as a neighbour. Raises
    :class:`PatternTooLarge` as soon as the stored entries pass ``max_entries`` or the
    elimination work (sum of squared degrees, the factorization's own cost) passes
    ``max_work``.
    """
    import heapq

    heap = [(len(neighbours[v]), v) for v in range(size)]
    heapq.heapify(heap)
    done = [False] * size
    pos = [0] * size
    perm = []
    columns = []
    entries = 0
    work = 0
    while heap:
        deg, v = heapq.heappop(heap)
        if done[v] or deg != len(neighbours[v]):
            continue
        done[v] = True
        pos[v] = len(perm)
        perm.append(v)
        nb = neighbours[v]
        neighbours[v] = set()
        columns.append(nb)
        entries += len(nb)
        work += len(nb) * len(nb)
        if entries > max_entries or work > max_work:
            raise PatternTooLarge(entries, work)
        for u in nb:
            au = neighbours[u]
            au.discard(v)
            au |= nb
            au.discard(u)
            heapq.heappush(heap, (len(au), u))
    rows = [[] for _ in range(size)]
    for j, nb in enumerate(columns):   # j ascending: each row's columns come out sorted
        for u in nb:
            rows[pos[u]].append(j)
    ptr = [0]
    cols = []
    for r in rows:
        cols.extend(r)
        ptr.append(len(cols))
    return perm, ptr, cols


def factor_work(ptr, cols):
    """Multiply-adds of :func:`factor_numbers` on this pattern (two per inner step)."""
    total = 0
    for k in range(len(ptr) - 1):
        total += ptr[k + 1] - ptr[k]
        for p in range(ptr[k], ptr[k + 1]):
            j = cols[p]
            total += 2 * (ptr[j + 1] - ptr[j])
    return total
# <<< build time only
