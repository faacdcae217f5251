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


# >>> not pasted: the row-by-row substitution, the reference blocked_solve is tested against
def envelope_solve(x, perm, first, start, lower, upper, inv_diag):
    """Solve B y = x with P B P^T = L U in envelope storage; returns y (x is not changed).

    ``x`` has shape (size, width); row k of L holds columns first[k] .. k-1 at
    lower[start[k]:start[k+1]] (unit diagonal), column k of U holds rows first[k] .. k-1
    at upper[start[k]:start[k+1]], inv_diag[k] = 1 / U[k][k]. Forward substitution
    y_k = x_{perm[k]} - sum_j L_kj y_j, then back substitution from the last row:
    y_k <- y_k / U_kk, y_j <- y_j - U_jk y_k. Work and memory are linear in the
    envelope (no s x s matrix anywhere).
    """
    y = x[perm]
    size = y.shape[0]
    for k in range(size):
        f = first[k]
        if f < k:
            y[k] -= lower[start[k]:start[k + 1]] @ y[f:k]
    for k in range(size - 1, -1, -1):
        y[k] *= inv_diag[k]
        f = first[k]
        if f < k:
            y[f:k] -= np.outer(upper[start[k]:start[k + 1]], y[k])
    out = np.empty_like(y)
    out[perm] = y
    return out
# <<< not pasted


def envelope_blocks(perm, first, start, lower, upper, inv_diag, block=64):
    """Prepare :func:`blocked_solve`: the same factor, cut into row blocks of ``block`` rows.

    A substitution row by row costs one numpy call per row; here each pass makes one call
    per block. For each block of rows [k0, k1): the entries of L (and of U) left of (right
    of) the block as coordinate lists, and the inverses of the block's own unit-lower
    (upper) triangle, at most ``block`` x ``block`` each. Those are inverses of diagonal
    blocks of the triangular factors, not of B: memory stays linear in the formation
    (``size * block`` numbers plus the envelope).
    """
    size = len(perm)
    counts = np.arange(size) - first
    rows = np.repeat(np.arange(size), counts)          # L[row, col] / U[col, row] entries
    cols = np.arange(len(lower)) - np.repeat(start[:-1], counts) + np.repeat(first, counts)
    forward, backward = [], []
    for k0 in range(0, size, block):
        k1 = min(size, k0 + block)
        n = k1 - k0
        sel = (rows >= k0) & (rows < k1)
        r, c, v = rows[sel] - k0, cols[sel], lower[sel]
        inside = c >= k0
        diag = np.eye(n)
        diag[r[inside], c[inside] - k0] = v[inside]
        forward.append((k0, k1, r[~inside], c[~inside], v[~inside], np.linalg.inv(diag)))
        sel = (cols >= k0) & (cols < k1)                # U[j, k]: row j = cols, column k = rows
        r, c, v = cols[sel] - k0, rows[sel], upper[sel]
        inside = c < k1
        diag = np.diag(1.0 / inv_diag[k0:k1])
        diag[r[inside], c[inside] - k0] = v[inside]
        backward.append((k0, k1, r[~inside], c[~inside], v[~inside], np.linalg.inv(diag)))
    return perm, forward, backward[::-1]


def _gather(n, r, c, v, y):
    """sum over the entries (r, c, v) of v * y[c], into n rows."""
    if len(v) == 0:
        return 0.0
    columns = [np.bincount(r, weights=v * y[c, a], minlength=n) for a in range(y.shape[1])]
    return np.stack(columns, axis=1)


def blocked_solve(x, blocks):
    """Solve B y = x with the factor prepared by :func:`envelope_blocks` (x: (size, width)).

    Forward, block by block: y_b = D_b^{-1} (x_b - L_{b, <b} y_{<b}); backward from the last
    block: z_b = E_b^{-1} (y_b - U_{b, >b} z_{>b}), with D_b, E_b the block's own triangles.
    """
    perm, forward, backward = blocks
    y = x[perm]
    for k0, k1, r, c, v, inv in forward:
        y[k0:k1] = inv @ (y[k0:k1] - _gather(k1 - k0, r, c, v, y))
    for k0, k1, r, c, v, inv in backward:
        y[k0:k1] = inv @ (y[k0:k1] - _gather(k1 - k0, r, c, v, y))
    out = np.empty_like(y)
    out[perm] = y
    return out


def newton(residual, jacobian, x, tolerance, max_iterations, scale, where, step):
    """Solve residual(x) = 0 from the guess ``x`` by Newton with the exact Jacobian.

    Converged when max|residual(x)| <= tolerance * scale or the update is
    max|dx| <= tolerance (1 + max|x|). Raises StepFailure (with the iteration count
    and the last residual) after ``max_iterations``, on a non-finite residual, and on a
    singular Jacobian.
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
            dx = np.linalg.solve(jacobian(x), -g.reshape(-1)).reshape(x.shape)
        except np.linalg.LinAlgError:
            raise StepFailure(
                f"{where}: the Newton matrix is singular ({iteration} iterations, "
                f"residual {norm:.3e})", step=step, iterations=iteration, residual=norm) from None
        x = x + dx
        if np.max(np.abs(dx)) <= tolerance * (1.0 + np.max(np.abs(x))):
            return x
    raise StepFailure(
        f"{where}: Newton did not converge ({iteration} iterations, residual {norm:.3e})",
        step=step, iterations=iteration, residual=norm)
# --- end of numerics.py ---
