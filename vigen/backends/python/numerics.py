# --- vigen/backends/python/numerics.py (hand-written; pasted verbatim into generated modules) ---
# numpy only. Tested on its own in tests/test_numerics.py.
import numpy as np

try:
    from vigen.errors import StepFailure
except ImportError:  # the generated module also runs where vigen is not installed

    class StepFailure(ArithmeticError):  # type: ignore[no-redef]
        """A step met a non-finite state or a Newton solve that did not converge.

        ``step`` is the index k of the state q_k that could not be computed (-1: the
        q_{k+1} of one ``step()`` call); ``iterations`` and ``residual`` (the last
        max|p^-(q, x) - p|) are set by a failed Newton solve.
        """

        def __init__(self, message, step, iterations=None, residual=None):
            super().__init__(message)
            self.step = step
            self.iterations = iterations
            self.residual = residual


# >>> not pasted: in a generated module the pasted part of vigen/sparse.py defines these
from vigen.sparse import FactorError, factor_numbers, substitute  # noqa: E402

# <<< not pasted


# >>> not pasted: the row-by-row substitution, the reference blocked_solve is tested against
def sparse_solve(x, perm, ptr, cols, lower, upper, inv_diag):
    """Solve B y = x with P B P^T = L U in the sparse storage; returns y (x is not changed).

    ``x`` has shape (size, width); row k of L holds columns cols[ptr[k]:ptr[k+1]] at
    lower[ptr[k]:ptr[k+1]] (unit diagonal), column k of U holds the same rows at
    upper[ptr[k]:ptr[k+1]], inv_diag[k] = 1 / U[k][k]. Forward substitution
    y_k = x_{perm[k]} - sum_j L_kj y_j, then back substitution from the last row:
    y_k <- y_k / U_kk, y_j <- y_j - U_jk y_k. Work and memory are linear in the
    factor (no s x s matrix anywhere).
    """
    y = x[perm]
    size = y.shape[0]
    for k in range(size):
        p0, p1 = ptr[k], ptr[k + 1]
        if p0 < p1:
            y[k] -= lower[p0:p1] @ y[cols[p0:p1]]
    for k in range(size - 1, -1, -1):
        y[k] *= inv_diag[k]
        p0, p1 = ptr[k], ptr[k + 1]
        if p0 < p1:
            y[cols[p0:p1]] -= np.outer(upper[p0:p1], y[k])
    out = np.empty_like(y)
    out[perm] = y
    return out
# <<< not pasted


def factor_blocks(perm, ptr, cols, lower, upper, inv_diag, block=64):
    """Prepare :func:`blocked_solve`: the same factor, cut into row blocks of ``block`` rows.

    A substitution row by row costs one numpy call per row; here each pass makes two per
    block. For a block of rows [k0, k1) of the forward pass, ``y_b = D_b^{-1} (y_b - L_o y_o)``
    with D_b the block's own unit-lower triangle and L_o its entries left of the block
    (columns ``o``, the distinct ones only): one matrix ``[D_b^{-1} | -D_b^{-1} L_o]`` applied
    to ``y[[k0 .. k1-1, o]]``. The backward pass likewise with the block's upper triangle
    (U's diagonal included) and U's entries right of it. Those are inverses of diagonal
    blocks of the triangular factors, never of B: memory stays linear in the formation
    (at most ``block`` x (``block`` + outside columns) numbers per block).
    """
    perm = np.asarray(perm, dtype=np.intp)
    ptr = np.asarray(ptr, dtype=np.intp)
    cols = np.asarray(cols, dtype=np.intp)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    inv_diag = np.asarray(inv_diag, dtype=np.float64)
    size = len(perm)
    rows = np.repeat(np.arange(size), np.diff(ptr))   # L[row, col] / U[col, row] entries
    # Row blocks by rows (L) and by columns (U): entries sorted once, each block a slice.
    by_col = np.argsort(cols, kind="stable")
    col_sorted = cols[by_col]
    forward, backward = [], []

    def pack(k0, k1, r, c, v, diag):
        inside = (c >= k0) & (c < k1)
        diag[r[inside], c[inside] - k0] = v[inside]
        inv = np.linalg.inv(diag)
        outside, where = np.unique(c[~inside], return_inverse=True)
        other = np.zeros((k1 - k0, len(outside)))
        np.add.at(other, (r[~inside], where), v[~inside])
        index = np.concatenate((np.arange(k0, k1), outside))
        return k0, k1, index, np.concatenate((inv, -(inv @ other)), axis=1)

    for k0 in range(0, size, block):
        k1 = min(size, k0 + block)
        a, b = ptr[k0], ptr[k1]
        forward.append(pack(k0, k1, rows[a:b] - k0, cols[a:b], lower[a:b], np.eye(k1 - k0)))
        a, b = np.searchsorted(col_sorted, (k0, k1))
        sel = by_col[a:b]                              # U[j, k]: row j = cols, column k = rows
        own = np.diag(1.0 / inv_diag[k0:k1])
        backward.append(pack(k0, k1, cols[sel] - k0, rows[sel], upper[sel], own))
    return perm, forward, backward[::-1]


def blocked_solve(x, blocks):
    """Solve B y = x with the factor prepared by :func:`factor_blocks` (x: (size, width)).

    Forward, block by block: y_b = D_b^{-1} (x_b - L_{b, <b} y_{<b}); backward from the last
    block: z_b = E_b^{-1} (y_b - U_{b, >b} z_{>b}), with D_b, E_b the block's own
    triangles, each block one product with its packed matrix.
    """
    perm, forward, backward = blocks
    y = x[perm]
    for k0, k1, index, matrix in forward:
        y[k0:k1] = matrix @ y[index]
    for k0, k1, index, matrix in backward:
        y[k0:k1] = matrix @ y[index]
    out = np.empty_like(y)
    out[perm] = y
    return out


def check_params(values, kinds, bounds, agents, edges, where):
    """Validated run-time parameter values: name -> float (the step) or float64 array.

    ``kinds[name]`` is ``"agent"`` (one value per agent), ``"edge"`` (one per edge) or
    ``"step"`` (one number); ``bounds[name]`` is ``"positive"``, ``"nonnegative"`` or
    ``"finite"``. A scalar broadcasts to every agent or edge; an array must have shape
    (AGENTS,) or (EDGES,). Raises TypeError for an unknown name and ValueError for a
    wrong shape, a value that is not a finite number, or one out of its range, naming the
    parameter and the first bad index.
    """
    out = {}
    for name, raw in values.items():
        if name not in kinds:
            known = ", ".join(sorted(kinds)) or "none"
            raise TypeError(f"{where}: {name!r} is not a run-time parameter of this stepper "
                            f"(run-time parameters: {known}; list them under `runtime:` "
                            "in the spec)")
        kind = kinds[name]
        try:
            given = np.asarray(raw)
        except (TypeError, ValueError):
            given = None
        # Real numbers only: no bool, no complex (its imaginary part would be dropped), no
        # strings or bytes that numpy would parse, no objects.
        if given is None or given.dtype.kind not in "iuf":
            shown = (f"an array of dtype {raw.dtype}" if isinstance(raw, np.ndarray)
                     else repr(raw)[:60])
            raise ValueError(f"{where}: parameter {name!r} must be a number or an array of "
                             f"real numbers, got {shown}")
        a = np.array(given, dtype=np.float64)
        if kind == "step":
            if a.ndim != 0:
                raise ValueError(f"{where}: parameter {name!r} (the step) must be one number, "
                                 f"got shape {a.shape}")
        else:
            size = agents if kind == "agent" else edges
            if a.ndim == 0:
                a = np.full(size, float(a))
            elif a.shape != (size,):
                raise ValueError(f"{where}: parameter {name!r} takes one number or one per {kind} "
                                 f"(shape ({size},)), got shape {a.shape}")
        flat = a.reshape(-1)
        bound = bounds[name]
        bad = ~np.isfinite(flat)
        if bound == "positive":
            bad |= ~(flat > 0)
        elif bound == "nonnegative":
            bad |= ~(flat >= 0)
        if np.any(bad):
            k = int(np.argmax(bad))
            what = {"positive": "a finite number > 0", "nonnegative": "a finite number >= 0",
                    "finite": "a finite number"}[bound]
            at = "" if a.ndim == 0 else f"[{k}]"
            raise ValueError(f"{where}: parameter {name}{at} = {float(flat[k])!r}; expected {what}")
        out[name] = float(a) if a.ndim == 0 else a
    return out


def batch_samples(params, count, where):
    """Per-run values of ``simulate_batch(..., params=...)``: a list of ``count`` dicts,
    or None without params. Each value has a leading batch axis of length ``count``
    (run b takes ``value[b]``: one number, or one per agent or edge)."""
    if params is None:
        return None
    if not isinstance(params, dict):
        raise TypeError(f"{where}: params must be a dict of run-time parameter values, "
                        f"got {type(params).__name__}")
    out = [{} for _ in range(count)]
    for name, raw in params.items():
        a = np.asarray(raw)
        if a.ndim == 0 or a.shape[0] != count:
            raise ValueError(f"{where}: params[{name!r}] needs a leading batch axis of length "
                             f"{count} "
                             f"(one value per run), got shape {a.shape}")
        for b in range(count):
            out[b][name] = a[b]
    return out


def newton(residual, linear, x, tolerance, max_iterations, scale, where, step):
    """Solve residual(x) = 0 from the guess ``x`` by Newton with the exact Jacobian.

    ``linear(x, g)`` returns the solution ``dx`` (shape of ``x``) of ``J(x) dx = g``, J the
    Jacobian of ``residual`` at x, and raises :class:`FactorError` where J cannot be
    factored. Converged when max|residual(x)| <= tolerance * scale or the update is
    max|dx| <= tolerance (1 + max|x|). Raises StepFailure (with the iteration count and
    the last residual) after ``max_iterations``, on a non-finite residual, and
    on a singular Jacobian.
    """
    norm = float("inf")
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        g = residual(x)
        norm = float(np.max(np.abs(g)))
        if not np.isfinite(norm):
            break
        if norm <= tolerance * scale:
            return x
        try:
            dx = linear(x, -g)
        except FactorError as exc:
            raise StepFailure(
                f"{where}: the Newton matrix is singular or needs pivoting ({exc}; "
                f"{iteration} iterations, residual {norm:.3e})", step=step, iterations=iteration,
                residual=norm) from None
        x = x + dx
        if np.max(np.abs(dx)) <= tolerance * (1.0 + np.max(np.abs(x))):
            return x
    raise StepFailure(
        f"{where}: Newton did not converge ({iteration} iterations, residual {norm:.3e})",
        step=step, iterations=iteration, residual=norm)


def sparse_numbers(size, ptr, cols, values):
    """Factor the matrix given by ``values`` = [diag (size) | lower (nnz) | upper (nnz)]
    (a float64 array: the pattern's storage, ``ptr`` and ``cols`` lists) with the pasted
    :func:`factor_numbers`; returns the lists (lower, upper, inv_diag): L, U and 1/U_kk.
    Raises :class:`FactorError`."""
    nnz = len(cols)
    diag = values[:size].tolist()
    lower = values[size:size + nnz].tolist()
    upper = values[size + nnz:size + 2 * nnz].tolist()
    inv = factor_numbers(size, ptr, cols, diag, lower, upper)
    return lower, upper, inv


def sparse_substitute(x, perm, ptr, cols, lower, upper, inv_diag):
    """B^{-1} x for x of shape (size,) or (size, width), with the pasted :func:`substitute`
    on Python lists (``ptr``, ``cols``, ``lower``, ``upper``, ``inv_diag`` lists too)."""
    flat = x.reshape(len(perm), -1)
    y = flat[perm].tolist()
    substitute(len(perm), ptr, cols, lower, upper, inv_diag, y)
    out = np.empty_like(flat)
    out[perm] = y
    return out.reshape(x.shape)


# --- end of numerics.py ---
