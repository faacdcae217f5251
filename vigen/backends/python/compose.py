# --- vigen/backends/python/compose.py (hand-written; pasted verbatim into composed modules) ---
# numpy only. The composed map of docs/math.md section 12; tested on its own in
# tests/test_compose_numerics.py. Each generated module passes its own stage functions.
import numpy as np

# >>> not pasted: in a generated module the pasted numerics define StepFailure
from vigen.errors import StepFailure  # noqa: E402

# <<< not pasted


def compose_advance(
    x, p, v, t, h, stages, offsets, use, solve_p, p_jump, at, node, guess, where, step
):
    """One composed step from (x, p) at time t: for each stage i (fraction gamma_i, table
    index ``stages[i]``), with the tables of t + c_i h (``offsets[i]`` = c_i), solve
    p^-(x, x'; gamma_i h) = p, then p <- p + (p^+ - p^-)(x, x'; gamma_i h), which is
    p^+(x, x') without its (x' - x)/h: round-off in x' does not enter p amplified by 1/h.

    ``x`` is the stepper's own state (for a Galerkin stepper the augmented one, whose node is
    ``node(x)``; else ``node`` is the identity). ``v`` is a velocity estimate that only seeds
    the solves of implicit stages (``guess(x, gamma_i h v)``); returns (x, p, v) after the
    step, v the last stage's chord velocity. ``use(j)`` installs the tables of fraction j,
    ``at(t)`` writes the time, ``step`` names the state in failures (``where`` starts their
    message).
    """
    for i, j in enumerate(stages):
        use(j)
        at(t + offsets[i] * h)
        g = offsets[i + 1] - offsets[i]
        x_next = solve_p(x, p, guess(x, g * h * v), step)
        p = p + p_jump(x, x_next)
        v = (node(x_next) - node(x)) / (g * h)
        x = x_next
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
            raise StepFailure(
                f"{where}: non-finite state in stage {i + 1} of {len(stages)}", step=step
            )
    return x, p, v


def compose_momenta(
    q_prev, q, h, advance, p_minus_full, tolerance, max_iterations, where, step
):
    """(p^-, p^+) of the composed map between q_prev and q (docs/math.md section 12.3): the
    momentum p_a at q_prev whose composed step lands on q, and the momentum p_b it arrives
    with. Iterates p_a <- p_a + p^-_h(q_prev, q) - p^-_h(q_prev, x(p_a)), p^-_h the base's
    p^- over the whole step (exact for the base, so the error contracts by O(h^2) per
    iteration), from p_a = p^-_h(q_prev, q). It stops when the update is at most
    tol (1 + max|p_a|), the test Newton uses (the update is applied, once more, so the result
    is at round-off), or when the landing gap max|x(p_a) - q| is at most tol (1 + max|q|)
    and the update no longer halves: at round-off, where the update's floor m |q| eps / h
    can be above the first test. StepFailure after ``max_iterations`` updates.
    ``advance(x, p, v)`` is the composed step, v = (q - q_prev)/h seeding implicit stages.
    """
    target = p_minus_full(q_prev, q)
    p = target.copy()
    v = (q - q_prev) / h
    scale = 1.0 + float(np.max(np.abs(q)))
    size = gap = previous = float("inf")
    for _ in range(max_iterations):
        x, p_b, _ = advance(q_prev, p, v)
        dp = target - p_minus_full(q_prev, x)
        size = float(np.max(np.abs(dp)))
        gap = float(np.max(np.abs(x - q)))
        if not (np.isfinite(size) and np.isfinite(gap) and np.all(np.isfinite(p_b))):
            raise StepFailure(
                f"{where}: non-finite state in the composed step's momentum solve", step=step
            )
        if size <= tolerance * (1.0 + float(np.max(np.abs(p + dp)))):
            p = p + dp
            _, p_b, _ = advance(q_prev, p, v)
            return p, p_b
        if gap <= tolerance * scale and size >= 0.5 * previous:
            return p, p_b
        p = p + dp
        previous = size
    raise StepFailure(
        f"{where}: the composed step's momentum did not converge in {max_iterations} "
        f"iterations (last update {size:.3e}, landing gap {gap:.3e})",
        step=step,
        iterations=max_iterations,
        residual=size,
    )
