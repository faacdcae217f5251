"""The build-time factor of B = dp^-/dq_{k+1} (vigen.factor, vigen.sparse) on its own: the
minimum-degree ordering and symbolic factor (the pattern holds every nonzero of the numeric LU),
the sparse LU against numpy, the same numbers from every backend's substitution (Python
module, CasADi SX), the refusals (singular, needs pivoting, over a ceiling, not finite).

Matrices are random sparse SPD (banded, ring-with-chords Laplacian plus a diagonal, agent
blocks coupled by a Laplacian as in a non-Kronecker B) and diagonally dominant non-symmetric
ones (an entry (i, j) without (j, i) included); a fixed seed from hypothesis drives numpy.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigen import factor
from vigen import sparse as lu
from vigen.backends.casadi.sx import apply_factor
from vigen.backends.python import numerics
from vigen.errors import UserError
from vigen.factor import (
    FactorTooLarge,
    SingularMatrix,
    SparseFactor,
    pattern_for,
    solve,
    sparse_factor,
)

Entries = dict[tuple[int, int], float]
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REL = 1e-12


# ------------------------------------------------------------------ matrices


def dense(size: int, entries: Entries) -> np.ndarray:
    a = np.zeros((size, size))
    for (r, c), v in entries.items():
        a[r, c] = v
    return a


def sparse(a: np.ndarray) -> Entries:
    return {(int(r), int(c)): float(a[r, c]) for r, c in zip(*np.nonzero(a))}


def banded_spd(rng: np.random.Generator, size: int, half: int) -> np.ndarray:
    """Symmetric band with random signs, made strictly diagonally dominant (SPD), then shuffled."""
    a = np.zeros((size, size))
    for i in range(size):
        for j in range(i + 1, min(size, i + half + 1)):
            if rng.random() < 0.8:
                a[i, j] = a[j, i] = rng.uniform(-2.0, 2.0)
    a += np.diag(np.abs(a).sum(axis=1) + rng.uniform(0.5, 3.0, size))
    p = rng.permutation(size)
    return a[np.ix_(p, p)]


def ring_laplacian(rng: np.random.Generator, size: int, chords: int, shift: float) -> np.ndarray:
    """Weighted Laplacian of a ring with random chords, plus ``shift`` times a random positive diagonal."""
    lap = np.zeros((size, size))
    edges = {(i, (i + 1) % size) for i in range(size)} if size > 1 else set()
    for _ in range(chords):
        i, j = (int(x) for x in rng.integers(0, size, 2))
        if i != j:
            edges.add((min(i, j), max(i, j)))
    for i, j in sorted(edges):
        w = rng.uniform(0.1, 2.0)
        lap[i, i] += w
        lap[j, j] += w
        lap[i, j] -= w
        lap[j, i] -= w
    return lap + shift * np.diag(rng.uniform(0.5, 2.0, size))


def agent_blocks(rng: np.random.Generator, agents: int, dim: int, coupled: bool) -> np.ndarray:
    """blockdiag(M_i) + (L ⊗ I_dim) with M_i dense SPD dim x dim: the shape of a non-Kronecker B.
    Without coupling the blocks are disconnected components (RCM visits each)."""
    out = np.zeros((agents * dim, agents * dim))
    for i in range(agents):
        g = rng.normal(size=(dim, dim))
        out[i * dim:(i + 1) * dim, i * dim:(i + 1) * dim] = g @ g.T + np.eye(dim)
    if coupled and agents > 1:
        out += np.kron(ring_laplacian(rng, agents, agents // 3, 0.0), np.eye(dim))
    return out


def dominant_nonsymmetric(rng: np.random.Generator, size: int, density: float) -> np.ndarray:
    """A random non-symmetric pattern (some (i, j) without (j, i)), strictly row and column
    diagonally dominant so that no pivoting is needed."""
    a = np.where(rng.random((size, size)) < density, rng.uniform(-1.0, 1.0, (size, size)), 0.0)
    np.fill_diagonal(a, 0.0)
    dom = np.maximum(np.abs(a).sum(axis=0), np.abs(a).sum(axis=1))
    return a + np.diag(dom + rng.uniform(0.5, 2.0, size))


def check_solves(a: np.ndarray, rng: np.random.Generator, width: int = 1) -> SparseFactor:
    """sparse_factor + solve against numpy.linalg.solve, relative error <= REL; and the
    pattern holds every nonzero of the dense no-pivot LU of the permuted matrix."""
    size = a.shape[0]
    f = sparse_factor(size, sparse(a))
    assert sorted(f.perm) == list(range(size))
    rhs = rng.normal(size=(size, width))
    want = np.linalg.solve(a, rhs)
    got = np.array(solve(f, rhs.tolist()))
    assert np.max(np.abs(got - want)) <= REL * max(1.0, float(np.max(np.abs(want)))) * 10
    # Symbolic closure: L and U of P A P^T (dense, no pivoting) vanish outside the pattern.
    pa = a[np.ix_(f.perm, f.perm)]
    lower, upper = dense_lu(pa)
    inside = np.zeros((size, size), dtype=bool)
    for k in range(size):
        for p in range(f.ptr[k], f.ptr[k + 1]):
            inside[k, f.cols[p]] = True
    outside = ~(inside | np.eye(size, dtype=bool))
    assert np.all(np.abs(lower[outside]) <= 1e-12 * max(1.0, np.max(np.abs(lower))))
    assert np.all(np.abs(upper.T[outside]) <= 1e-12 * max(1.0, np.max(np.abs(upper))))
    return f


def dense_lu(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Doolittle LU without pivoting (the tests' own, in numpy)."""
    n = a.shape[0]
    u = a.astype(float).copy()
    low = np.eye(n)
    for k in range(n):
        for i in range(k + 1, n):
            low[i, k] = u[i, k] / u[k, k]
            u[i, k:] -= low[i, k] * u[k, k:]
    return low, np.triu(u)


sizes = st.integers(1, 40)
seeds = st.integers(0, 2**32 - 1)


@SETTINGS
@given(size=sizes, half=st.integers(1, 6), seed=seeds, width=st.integers(1, 3))
def test_banded_spd_matches_numpy(size: int, half: int, seed: int, width: int) -> None:
    check_solves(banded_spd(np.random.default_rng(seed), size, half), np.random.default_rng(seed + 1), width)


@SETTINGS
@given(size=sizes, chords=st.integers(0, 20), seed=seeds, shift=st.floats(0.2, 5.0))
def test_ring_with_chords_laplacian_plus_diagonal_matches_numpy(size: int, chords: int, seed: int,
                                                               shift: float) -> None:
    rng = np.random.default_rng(seed)
    check_solves(ring_laplacian(rng, size, chords, shift), rng, 2)


@SETTINGS
@given(agents=st.integers(1, 20), dim=st.integers(1, 3), coupled=st.booleans(), seed=seeds)
def test_agent_blocks_match_numpy(agents: int, dim: int, coupled: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    check_solves(agent_blocks(rng, agents, dim, coupled), rng)


@SETTINGS
@given(size=sizes, density=st.floats(0.0, 0.2), seed=seeds)
def test_nonsymmetric_dominant_matches_numpy(size: int, density: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    check_solves(dominant_nonsymmetric(rng, size, density), rng)


def test_dense_spd_matches_numpy() -> None:
    rng = np.random.default_rng(7)
    g = rng.normal(size=(30, 30))
    check_solves(g @ g.T + 30 * np.eye(30), rng, 2)


def test_diagonal_has_an_empty_pattern() -> None:
    d = [2.0, 4.0, 0.5, 8.0]
    f = sparse_factor(4, {(k, k): v for k, v in enumerate(d)})
    assert f.cols == () and f.l == () and f.u == () and f.ptr == (0, 0, 0, 0, 0)
    assert f.inv_diag == tuple(1.0 / v for v in d)


def test_factor_is_deterministic() -> None:
    """The same entries in another order give the same factor, bit for bit."""
    rng = np.random.default_rng(3)
    a = sparse(ring_laplacian(rng, 30, 12, 1.0))
    items = list(a.items())
    random.Random(5).shuffle(items)
    assert sparse_factor(30, a) == sparse_factor(30, dict(items))


def test_min_degree_is_deterministic_and_minimal_on_a_path() -> None:
    """A path 0-1-...-9: eliminating from an end never fills, so L has one entry per row
    (but the first), and ties go to the smaller index."""
    size = 10
    entries = {(i, i): 2.0 for i in range(size)}
    entries |= {(i, i + 1): -1.0 for i in range(size - 1)} | {(i + 1, i): -1.0 for i in range(size - 1)}
    p = pattern_for(size, entries)
    assert p.nnz == size - 1
    assert p.perm == tuple(range(size))


def test_fill_on_a_ring_with_chords_stays_small() -> None:
    """The formation the benchmarks use: fill per row stays below 5 as it grows (it was the
    envelope's 2 x bandwidth before), and the factor work is linear in the size."""
    for s in (300, 3000):
        edges = [(i, (i + 1) % s) for i in range(s)] + [(i, (i + 7) % s) for i in range(0, s, 3)]
        entries = {(i, i): 1.0 for i in range(s)} | {e: 1.0 for e in edges}
        p = pattern_for(s, entries)
        assert p.nnz <= 5 * s
        assert lu.factor_work(p.ptr, p.cols) <= 60 * s


def test_slots_cover_the_pattern_once() -> None:
    rng = np.random.default_rng(11)
    a = sparse(ring_laplacian(rng, 25, 8, 1.0))
    p = pattern_for(25, a)
    where = p.slots()
    assert set(a) <= set(where)
    assert sorted(where.values()) == list(range(25 + 2 * p.nnz))


def test_work_count_matches_the_loop() -> None:
    """factor_work counts exactly the multiply-adds factor_numbers does."""
    rng = np.random.default_rng(12)
    a = sparse(ring_laplacian(rng, 40, 15, 1.0))
    p = pattern_for(40, a)
    count = 0
    for k in range(p.size):
        count += p.ptr[k + 1] - p.ptr[k]
        for q in range(p.ptr[k], p.ptr[k + 1]):
            j = p.cols[q]
            count += 2 * (p.ptr[j + 1] - p.ptr[j])
    assert lu.factor_work(p.ptr, p.cols) == count


# ------------------------------------------------------------------ every backend, the same numbers


def numerics_blocked(f: SparseFactor, rhs: np.ndarray, block: int) -> np.ndarray:
    ints = [np.array(v, dtype=np.intp) for v in (f.perm, f.ptr, f.cols)]
    floats = [np.array(v, dtype=np.float64) for v in (f.l, f.u, f.inv_diag)]
    blocks = numerics.factor_blocks(*ints, *floats, block=block)
    x = rhs.copy()
    out = numerics.blocked_solve(x, blocks)
    assert np.array_equal(x, rhs), "blocked_solve changed its input"
    return out


def casadi_solve(f: SparseFactor, rhs: np.ndarray) -> np.ndarray:
    size, width = rhs.shape
    x = ca.SX.sym("x", size * width)
    out = apply_factor(f, [x[k] for k in range(size * width)], width)
    fn = ca.Function("solve", [x], [ca.vertcat(*out)])
    return np.asarray(fn(rhs.reshape(-1)), dtype=np.float64).reshape(size, width)


def close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.max(np.abs(a - b)) <= REL * max(1.0, float(np.max(np.abs(b)))))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["banded", "ring", "blocks", "nonsymmetric"]), size=st.integers(1, 30),
       width=st.integers(1, 3), seed=seeds)
def test_numerics_and_casadi_give_the_numbers_of_solve(kind: str, size: int, width: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = {"banded": lambda: banded_spd(rng, size, 3), "ring": lambda: ring_laplacian(rng, size, size // 2, 1.0),
         "blocks": lambda: agent_blocks(rng, max(1, size // 3), 3, True),
         "nonsymmetric": lambda: dominant_nonsymmetric(rng, size, 0.1)}[kind]()
    f = sparse_factor(a.shape[0], sparse(a))
    rhs = rng.normal(size=(a.shape[0], width))
    want = np.array(solve(f, rhs.tolist()))
    for block in (1, 4, 64):
        assert close(numerics_blocked(f, rhs, block), want)
    assert close(casadi_solve(f, rhs), want)


# ------------------------------------------------------------------ refusals


@pytest.mark.parametrize("entries, size", [
    ({(0, 0): 0.0, (1, 1): 1.0}, 2),
    ({(0, 0): 1.0, (0, 1): 1.0, (1, 0): 1.0, (1, 1): 1.0}, 2),
    ({(0, 1): 1.0, (1, 0): 1.0, (0, 0): 1e-30, (1, 1): 1e-30}, 2),
], ids=["zero", "rank-one", "needs-pivoting"])
def test_singular_or_needs_pivoting(entries: Entries, size: int) -> None:
    with pytest.raises(SingularMatrix):
        sparse_factor(size, entries)


@SETTINGS
@given(size=st.integers(2, 40), chords=st.integers(0, 10), seed=seeds)
def test_a_connected_laplacian_is_singular(size: int, chords: int, seed: int) -> None:
    lap = ring_laplacian(np.random.default_rng(seed), size, chords, 0.0)
    with pytest.raises(SingularMatrix):
        sparse_factor(size, sparse(lap))


def test_singular_matrix_names_a_row_and_is_a_user_error() -> None:
    with pytest.raises(UserError, match="row"):
        sparse_factor(2, {(0, 0): 1.0, (0, 1): 2.0, (1, 0): 2.0, (1, 1): 4.0})


def test_entries_ceiling(monkeypatch: pytest.MonkeyPatch) -> None:
    """A pattern over FACTOR_MAX_ENTRIES is refused during the ordering; at it, accepted."""
    size = 30
    entries = {(i, j): (float(size) if i == j else -0.5) for i in range(size) for j in range(size)}
    need = pattern_for(size, entries).nnz
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", need)
    pattern_for(size, entries)
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", need - 1)
    with pytest.raises(FactorTooLarge, match="ceilings"):
        pattern_for(size, entries)


def test_work_ceiling(monkeypatch: pytest.MonkeyPatch) -> None:
    size = 30
    entries = {(i, j): (float(size) if i == j else -0.5) for i in range(size) for j in range(size)}
    monkeypatch.setattr(factor, "FACTOR_MAX_WORK", 100)
    with pytest.raises(FactorTooLarge):
        pattern_for(size, entries)


@pytest.mark.slow
def test_dense_over_the_default_ceiling_is_refused_before_the_work() -> None:
    """A complete graph of 1500 agents (1.1e6 edges): refused by the work ceiling after a
    few dozen eliminations, each charged before its clique is formed, not after all 1500."""
    size = 1500
    neighbours = [set(range(size)) - {v} for v in range(size)]
    with pytest.raises(lu.PatternTooLarge) as info:
        lu.min_degree(size, neighbours, factor.FACTOR_MAX_ENTRIES, factor.FACTOR_MAX_WORK)
    assert info.value.work <= factor.FACTOR_MAX_WORK + size * size
    assert info.value.entries < 100 * size


def test_numbers_are_refused_on_a_tiny_pivot_of_a_factor_error() -> None:
    """factor_numbers itself (what generated modules run) raises FactorError with the row."""
    with pytest.raises(lu.FactorError) as info:
        lu.factor_numbers(2, [0, 0, 1], [0], [1.0, 4.0], [2.0], [2.0])
    assert info.value.row == 1


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_a_non_finite_entry_is_refused(bad: float) -> None:
    with pytest.raises(UserError):
        sparse_factor(2, {(0, 0): 1.0, (0, 1): bad, (1, 0): bad, (1, 1): 2.0})
    with pytest.raises(UserError):
        sparse_factor(2, {(0, 0): bad, (1, 1): 2.0})


def _spec(tmp_path: Path, mass: str, gain: str, step: str, force: str = "consensus") -> Path:
    path = tmp_path / "ov.yaml"
    gain_text = f", gain: {gain}" if force == "consensus" else ""
    path.write_text(f"""name: ov
dimension: 2
agents: [{{mass: {mass}}}, {{mass: {mass}}}, {{mass: {mass}}}]
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential: {{type: none}}
force: {{type: {force}{gain_text}}}
discretization: {{step: {step}, lagrangian: trapezoidal, force: trapezoidal}}
""", encoding="utf-8")
    return path


def _constant_matrix(path: Path) -> factor.ConstantMatrix:
    from vigen.scheme import scheme_for
    from vigen.spec import load_spec

    spec = load_spec(path)
    return factor.constant_matrix(scheme_for(spec), float(spec.discretization.step))


def test_constant_matrix_of_a_spec_is_the_hand_written_b(tmp_path: Path) -> None:
    """Trapezoidal/trapezoidal consensus: B_s = M/h + (w/2) L (h B_s = M + (h/2) w L, README slip 4)."""
    cm = _constant_matrix(_spec(tmp_path, "2.0", "0.5", "0.25"))
    assert cm.kronecker and cm.size == 3
    want = 2.0 / 0.25 * np.eye(3) + 0.5 / 2 * np.array([[2, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    assert np.allclose(np.array(cm.dense()), want, rtol=1e-15, atol=0)


def test_an_entry_that_overflows_is_a_user_error(tmp_path: Path) -> None:
    """m/h = 1e310 is not a double: SingularMatrix (a UserError), from constant_matrix."""
    with pytest.raises(UserError, match="not a finite double"):
        _constant_matrix(_spec(tmp_path, "1e300", "1.0", "1e-10"))


def test_a_sum_of_entries_that_overflows_is_a_user_error(tmp_path: Path) -> None:
    """m/h = 1.7e308 and w/2 = 0.85e308, each a double, B_ii = m/h + w (~3.4e308) is not
    (was an internal OverflowError from float() of the exact sum, fixed in 46c221e)."""
    with pytest.raises(UserError):
        _constant_matrix(_spec(tmp_path, "1.7e308", "1.7e308", "1.0"))


def test_a_pivot_that_overflows_is_refused() -> None:
    """1e308 * [[1, -1], [1, 1]]: entries are doubles, U_11 = 2e308 is not (was accepted with
    inv_diag 0.0, and solve returned wrong finite numbers; fixed in 46c221e)."""
    entries = {(0, 0): 1e308, (0, 1): -1e308, (1, 0): 1e308, (1, 1): 1e308}
    with pytest.raises(UserError):
        sparse_factor(2, entries)


def test_a_pivot_whose_reciprocal_overflows_is_refused() -> None:
    """A subnormal pivot: 1/pivot is inf (was accepted: PIVOT_RATIO * rowmax underflows to 0;
    fixed in 46c221e)."""
    with pytest.raises(UserError):
        sparse_factor(1, {(0, 0): 1e-320})


@pytest.mark.parametrize("mass, gain, step, force", [
    ("1.7e308", "1.7e308", "1.0", "consensus"),    # B_ii overflows in the sum
    ("1e-320", "1e-320", "1.0", "consensus"),      # subnormal pivots, infinite reciprocals
    ("1e-320", "1.0", "1.0", "none"),              # explicit-local: the diagonal alone
    ("1e300", "1.0", "1e-10", "consensus"),        # m/h overflows
], ids=["sum", "subnormal-global", "subnormal-local", "ratio"])
def test_a_build_with_b_out_of_range_is_a_user_error(tmp_path: Path, mass: str, gain: str, step: str,
                                                     force: str) -> None:
    """Through vigen.build.build: a UserError (exit 2), never an internal error, nothing written."""
    from vigen.build import build

    with pytest.raises(UserError):
        build(_spec(tmp_path, mass, gain, step, force), tmp_path / "out")
    assert not (tmp_path / "out" / "ov").exists()


def test_slot_array_matches_slots_and_refuses_entries_outside() -> None:
    rng = np.random.default_rng(21)
    a = sparse(ring_laplacian(rng, 40, 12, 1.0))
    p = pattern_for(40, a)
    where = p.slots()
    keys = sorted(where)
    got = p.slot_array([r for r, _ in keys], [c for _, c in keys])
    assert got.tolist() == [where[k] for k in keys]
    outside = next((r, c) for r in range(40) for c in range(40) if (r, c) not in where)
    with pytest.raises(KeyError):
        p.slot_array([outside[0]], [outside[1]])


def test_constant_matrix_sums_exactly_once_rounded(tmp_path: Path) -> None:
    """B's entries are the correctly rounded exact sums of their terms (math.fsum), so an
    entry of many tiny terms and a big one does not depend on the order of the edges."""
    cm = _constant_matrix(_spec(tmp_path, "1.0", "0.1", "0.3"))
    want = 1.0 / 0.3 + 2 * (0.1 / 2)   # m/h + w/2 per incident edge, each term a double
    assert cm.entries[(0, 0)] == math.fsum([1.0 / 0.3, 0.1 / 2, 0.1 / 2]) and abs(cm.entries[(0, 0)] - want) < 1e-15
