"""The sweep's rule (docs/math.md section 8) on a whole trajectory, in numpy.

A second implementation of what ``<name>_sweep`` decides at its checks, written from the
document and not from the C: ``vigen check`` and the tests compare the kernel's
``steps_run`` and ``outcome`` with it, run by run.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

TARGET, ELSEWHERE, DIVERGED, UNSETTLED, FAILED = range(5)


def _check(cur: NDArray[np.float64], prev: NDArray[np.float64], edges: Sequence[tuple[int, int]],
           targets: Sequence[float], h: float, shape_tol: float, speed_tol: float,
           bound: float) -> tuple[int, bool]:
    """(code, moving) at one check: DIVERGED, or TARGET / ELSEWHERE by the edge lengths."""
    if not np.all(np.isfinite(cur)):
        return DIVERGED, True
    shape, moving = True, False
    for (i, j), d in zip(edges, targets):
        dx = cur[i] - cur[j]
        dp = prev[i] - prev[j]
        len2 = 0.0
        rel2 = 0.0
        for a in range(cur.shape[1]):  # the C's order of additions
            len2 += float(dx[a]) * float(dx[a])
            rel2 += float(dx[a] - dp[a]) * float(dx[a] - dp[a])
        length = float(np.sqrt(len2))
        if not length <= bound * d:
            return DIVERGED, True
        if not abs(length - d) <= shape_tol * d:
            shape = False
        if not float(np.sqrt(rel2)) <= speed_tol * d * h:
            moving = True
    return (TARGET if shape else ELSEWHERE), moving


def reference_outcome(traj: NDArray[np.float64], edges: Sequence[tuple[int, int]], targets: Sequence[float],
                      h: float, check_every: int, early_exit: bool, shape_tol: float, speed_tol: float,
                      bound: float) -> tuple[int, int]:
    """``(steps_run, outcome)`` of the run whose states are ``traj`` (steps + 1, s, n).

    Checks at k = K, 2K, ... below the horizon N = len(traj) - 1, at N - K (when N is not a
    multiple of K: the shadow check, which only the horizon is compared with) and at N;
    settled = not moving at a check and at the one K steps before it (the previous grid
    check; for N, the shadow or N - K); early exit stops at the first settled grid check;
    any check may say diverged; at the horizon a run that is not settled is unsettled. A
    non-finite q_1 is diverged at k = 1.
    """
    steps = len(traj) - 1
    if not np.all(np.isfinite(traj[1])):
        return 1, DIVERGED
    shadow = steps - check_every  # a check of its own only when it is not on the grid
    shadow = shadow if shadow >= 1 and shadow % check_every else -1
    checks = sorted({*range(check_every, steps, check_every), steps} | ({shadow} if shadow > 0 else set()))
    quiet_grid = quiet_shadow = False  # not moving at the last grid check / at the shadow N - K
    for k in checks:
        code, moving = _check(traj[k], traj[k - 1], edges, targets, h, shape_tol, speed_tol, bound)
        if code == DIVERGED:
            return k, code
        if k >= steps:
            before = quiet_grid if steps % check_every == 0 else quiet_shadow
            return k, code if (not moving and before) else UNSETTLED
        if k == shadow:
            quiet_shadow = not moving
            continue
        both = not moving and quiet_grid
        quiet_grid = not moving
        if both and early_exit:
            return k, code
    raise AssertionError("the horizon is always checked")
