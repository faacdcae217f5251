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
            raise StepFailure(f"{where}: the Newton matrix is singular ({iteration} iterations, "
                              f"residual {norm:.3e})", step=step, iterations=iteration, residual=norm) from None
        x = x + dx
        if np.max(np.abs(dx)) <= tolerance * (1.0 + np.max(np.abs(x))):
            return x
    raise StepFailure(f"{where}: Newton did not converge ({iteration} iterations, residual {norm:.3e})",
                      step=step, iterations=iteration, residual=norm)
# --- end of numerics.py ---
