"""The Python backend's sparse numerics (vigen/backends/python/numerics.py) on their own.

The blocked solve (``factor_blocks`` + ``blocked_solve``, what a generated module runs) and
the pasted helpers (``sparse_numbers`` + ``sparse_substitute``, what Newton runs) against
numpy's dense solve, the build's own substitution (:func:`vigen.factor.solve`) and the
row-by-row reference (``sparse_solve``), on random sparse SPD and non-symmetric diagonally
dominant matrices ordered by minimum degree.
"""

from __future__ import annotations

import numpy as np
import pytest

from vigen import sparse as lu
from vigen.backends.python import numerics
from vigen.factor import SparseFactor, pattern_for, solve

REL = 1e-11


def random_sparse(rng: np.random.Generator, size: int, extra: int, symmetric: bool) -> np.ndarray:
    """A ring plus ``extra`` random chords, diagonally dominant (SPD when symmetric)."""
    a = np.zeros((size, size))
    pairs = [(i, (i + 1) % size) for i in range(size)] if size > 1 else []
    for _ in range(extra):
        i, j = (int(v) for v in rng.integers(0, size, 2))
        if i != j:
            pairs.append((i, j))
    for i, j in pairs:
        w = rng.uniform(0.1, 2.0)
        a[i, j] -= w
        a[j, i] -= w if symmetric else rng.uniform(0.1, 2.0)
    for i in range(size):
        a[i, i] = np.abs(a[i]).sum() + np.abs(a[:, i]).sum() + rng.uniform(0.5, 3.0)
    return a


def factor_of(a: np.ndarray) -> SparseFactor:
    size = a.shape[0]
    entries = {(r, c): float(a[r, c]) for r in range(size) for c in range(size) if a[r, c] != 0.0}
    from vigen.factor import factor_values

    return factor_values(pattern_for(size, entries), entries)


def arrays(f: SparseFactor) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ints = [np.array(v, dtype=np.intp) for v in (f.perm, f.ptr, f.cols)]
    floats = [np.array(v, dtype=np.float64) for v in (f.l, f.u, f.inv_diag)]
    return ints[0], ints[1], ints[2], floats[0], floats[1], floats[2]


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


CASES = [(kind, size, width, seed) for kind in ("spd", "nonsymmetric") for size, width in
         ((1, 1), (2, 3), (17, 1), (64, 2), (65, 1), (150, 3), (301, 1)) for seed in (0, 1)]


@pytest.mark.parametrize(("kind", "size", "width", "seed"), CASES)
def test_blocked_solve_matches_numpy_and_the_build(kind: str, size: int, width: int, seed: int) -> None:
    rng = np.random.default_rng(seed * 1000 + size)
    a = random_sparse(rng, size, size // 2 + 1, kind == "spd")
    f = factor_of(a)
    rhs = rng.standard_normal((size, width))
    want = np.linalg.solve(a, rhs)
    built = np.array(solve(f, rhs.tolist()))
    assert rel(built, want) < REL
    reference = numerics.sparse_solve(rhs.copy(), *arrays(f))
    assert rel(reference, built) < REL
    for block in (1, 7, 64, 1000):
        x = rhs.copy()
        got = numerics.blocked_solve(x, numerics.factor_blocks(*arrays(f), block=block))
        assert np.array_equal(x, rhs), "blocked_solve changed its input"
        assert rel(got, want) < REL, block
        assert rel(got, built) < REL, block


@pytest.mark.parametrize("kind", ["spd", "nonsymmetric"])
def test_pasted_factor_and_substitute_give_the_build_bits(kind: str) -> None:
    """sparse_numbers (factor_numbers on the [diag | lower | upper] vector) gives exactly the
    build's factor, and sparse_substitute exactly vigen.factor.solve."""
    rng = np.random.default_rng(7)
    size = 120
    a = random_sparse(rng, size, 80, kind == "spd")
    f = factor_of(a)
    p = f.pattern
    vec = np.zeros(size + 2 * p.nnz)
    for (r, c), slot in p.slots().items():
        vec[slot] += a[r, c]
    lower, upper, inv = numerics.sparse_numbers(size, list(p.ptr), list(p.cols), vec)
    assert tuple(lower) == f.l and tuple(upper) == f.u and tuple(inv) == f.inv_diag
    rhs = rng.standard_normal(size)
    got = numerics.sparse_substitute(rhs, np.array(p.perm), list(p.ptr), list(p.cols), lower, upper, inv)
    assert np.array_equal(got, np.array(solve(f, rhs[:, None].tolist()))[:, 0])
    assert rel(got, np.linalg.solve(a, rhs)) < REL


def test_a_singular_matrix_raises_factor_error() -> None:
    a = np.array([[1.0, 2.0], [2.0, 4.0]])
    p = pattern_for(2, [(0, 1), (1, 0)])
    vec = np.zeros(2 + 2 * p.nnz)
    for (r, c), slot in p.slots().items():
        vec[slot] += a[r, c]
    with pytest.raises(lu.FactorError):
        numerics.sparse_numbers(2, list(p.ptr), list(p.cols), vec)


def test_newton_reports_a_singular_matrix_as_step_failure() -> None:
    from vigen.errors import StepFailure

    def linear(x: np.ndarray, g: np.ndarray) -> np.ndarray:
        raise lu.FactorError("pivot 0.0 at row 0", 0, 0.0, 1.0)

    with pytest.raises(StepFailure, match="singular") as info:
        numerics.newton(lambda x: x - 1.0, linear, np.zeros((2, 2)), 1e-12, 10, 1.0, "here", 5)
    assert info.value.step == 5 and info.value.iterations == 1


def test_newton_with_a_sparse_linear_solve_converges() -> None:
    """x^3 + A x = b, A sparse SPD: Newton with the Jacobian factored by sparse_numbers."""
    rng = np.random.default_rng(3)
    size = 40
    a = random_sparse(rng, size, 20, True)
    b = rng.standard_normal((size, 1))
    entries = {(r, c) for r in range(size) for c in range(size) if a[r, c] != 0.0}
    p = pattern_for(size, entries)
    slots = p.slots()
    perm = np.array(p.perm)

    def linear(x: np.ndarray, g: np.ndarray) -> np.ndarray:
        vec = np.zeros(size + 2 * p.nnz)
        for (r, c), slot in slots.items():
            vec[slot] += a[r, c] + (3.0 * x[r, 0] ** 2 if r == c else 0.0)
        lower, upper, inv = numerics.sparse_numbers(size, list(p.ptr), list(p.cols), vec)
        return numerics.sparse_substitute(g, perm, list(p.ptr), list(p.cols), lower, upper, inv)

    x = numerics.newton(lambda x: x ** 3 + a @ x - b, linear, np.zeros((size, 1)), 1e-14, 50, 1.0, "here", 1)
    assert np.max(np.abs(x ** 3 + a @ x - b)) < 1e-12
