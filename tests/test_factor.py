"""The build-time factor of B = dp^-/dq_{k+1} (vigen.factor) on its own: reverse Cuthill-McKee,
the envelope LU against numpy, the same numbers from every backend's substitution (Python
module, CasADi SX), the refusals (singular, needs pivoting, over a ceiling, not finite).

Matrices are random sparse SPD (banded, ring-with-chords Laplacian plus a diagonal, agent
blocks coupled by a Laplacian as in a non-Kronecker B) and diagonally dominant non-symmetric
ones (an entry (i, j) without (j, i) included); a fixed seed from hypothesis drives numpy.
"""

from __future__ import annotations

import math
import random
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigen import factor
from vigen.backends.casadi.sx import apply_factor
from vigen.backends.python import numerics
from vigen.errors import UserError
from vigen.factor import (
    EnvelopeFactor,
    FactorTooLarge,
    SingularMatrix,
    envelope_factor,
    rcm_order,
    solve,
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


def profile(size: int, entries: Entries, perm: list[int]) -> tuple[int, int]:
    """(stored entries of one triangle, half-bandwidth) of the symmetrized pattern under ``perm``
    (row k of the reordered matrix is row perm[k] of the original); written here, not taken
    from vigen.factor."""
    pos = [0] * size
    for k, v in enumerate(perm):
        pos[v] = k
    first = list(range(size))
    for r, c in entries:
        hi, lo = max(pos[r], pos[c]), min(pos[r], pos[c])
        first[hi] = min(first[hi], lo)
    widths = [k - f for k, f in enumerate(first)]
    return sum(widths), max(widths, default=0)


def banded_pattern(size: int, half: int, shuffle: list[int]) -> Entries:
    """The pattern of a band of half-width ``half``, its rows and columns relabelled by ``shuffle``."""
    return {(shuffle[i], shuffle[j]): 1.0
            for i in range(size) for j in range(max(0, i - half), min(size, i + half + 1))}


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


def check_solves(a: np.ndarray, rng: np.random.Generator, width: int = 1) -> EnvelopeFactor:
    """envelope_factor + solve against numpy.linalg.solve, relative error <= REL."""
    size = a.shape[0]
    f = envelope_factor(size, sparse(a))
    rhs = rng.normal(size=(size, width)) * 10.0 ** rng.integers(-3, 4)
    got = np.array(solve(f, rhs.tolist()))
    want = np.linalg.solve(a, rhs)
    assert got.shape == (size, width)
    assert np.linalg.norm(got - want) <= REL * np.linalg.norm(want)
    return f


sizes = st.integers(min_value=1, max_value=60)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


# ------------------------------------------------------------------ rcm_order


@SETTINGS
@given(size=sizes, seed=seeds, density=st.floats(0.0, 0.3))
def test_rcm_is_a_deterministic_permutation(size: int, seed: int, density: float) -> None:
    """Any pattern (several components, isolated rows, rows with no entry at all): a permutation
    of range(size), the same on every call and whatever the order the entries were given in."""
    rng = np.random.default_rng(seed)
    mask = rng.random((size, size)) < density
    entries = {(int(r), int(c)): 1.0 for r, c in zip(*np.nonzero(mask))}
    order = rcm_order(size, entries)
    assert sorted(order) == list(range(size))
    assert rcm_order(size, entries) == order
    items = list(entries.items())
    random.Random(seed).shuffle(items)
    assert rcm_order(size, dict(items)) == order
    # Only the symmetrized pattern counts: the transposed pattern gives the same order.
    assert rcm_order(size, {(c, r): v for (r, c), v in entries.items()}) == order


@SETTINGS
@given(size=st.integers(8, 80), half=st.integers(1, 4), seed=seeds)
def test_rcm_recovers_a_shuffled_band(size: int, half: int, seed: int) -> None:
    shuffle = list(range(size))
    random.Random(seed).shuffle(shuffle)
    entries = banded_pattern(size, half, shuffle)
    band_stored, _ = profile(size, banded_pattern(size, half, list(range(size))), list(range(size)))
    shuffled_stored, _ = profile(size, entries, list(range(size)))
    stored, bandwidth = profile(size, entries, rcm_order(size, entries))
    assert bandwidth <= 2 * half
    assert stored <= 2 * band_stored
    assert stored <= shuffled_stored
    # The factor keeps whichever of natural and RCM order stores less.
    f = envelope_factor(size, {(r, c): (4.0 * half + 1.0 if r == c else -1.0) for r, c in entries})
    assert f.start[-1] == min(stored, shuffled_stored)
    assert sorted(f.perm) == list(range(size))


def test_rcm_reduces_a_fixed_shuffled_band() -> None:
    """One case written out: a 60-row tridiagonal band under a fixed shuffle."""
    size = 60
    shuffle = list(range(size))
    random.Random(2024).shuffle(shuffle)
    entries = banded_pattern(size, 1, shuffle)
    natural = profile(size, entries, list(range(size)))
    reordered = profile(size, entries, rcm_order(size, entries))
    assert reordered == (size - 1, 1)
    assert natural[0] > 10 * reordered[0]
    f = envelope_factor(size, {rc: (3.0 if rc[0] == rc[1] else -1.0) for rc in entries})
    assert f.perm != list(range(size)) and len(f.l) == size - 1


# ------------------------------------------------------------------ factor and solve vs numpy


@SETTINGS
@given(size=sizes, half=st.integers(1, 6), seed=seeds, width=st.integers(1, 3))
def test_banded_spd_matches_numpy(size: int, half: int, seed: int, width: int) -> None:
    rng = np.random.default_rng(seed)
    check_solves(banded_spd(rng, size, half), rng, width)


@SETTINGS
@given(size=sizes, chords=st.integers(0, 20), seed=seeds, shift=st.floats(0.2, 5.0))
def test_ring_with_chords_laplacian_plus_diagonal_matches_numpy(size: int, chords: int, seed: int,
                                                                shift: float) -> None:
    rng = np.random.default_rng(seed)
    check_solves(ring_laplacian(rng, size, chords, shift), rng)


@SETTINGS
@given(agents=st.integers(1, 20), dim=st.integers(1, 3), coupled=st.booleans(), seed=seeds)
def test_agent_blocks_match_numpy(agents: int, dim: int, coupled: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    check_solves(agent_blocks(rng, agents, dim, coupled), rng)


@SETTINGS
@given(size=sizes, density=st.floats(0.0, 0.2), seed=seeds)
def test_nonsymmetric_dominant_matches_numpy(size: int, density: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    check_solves(dominant_nonsymmetric(rng, size, density), rng, 2)


def test_dense_spd_matches_numpy() -> None:
    rng = np.random.default_rng(3)
    g = rng.normal(size=(40, 40))
    f = check_solves(g @ g.T + 40 * np.eye(40), rng, 2)
    assert len(f.l) == 40 * 39 // 2


def test_diagonal_has_an_empty_envelope() -> None:
    """A local B: no stored entries, only reciprocal diagonals (the ``diagonal`` solve)."""
    d = [0.5, 4.0, 1e-3, 250.0]
    f = envelope_factor(4, {(k, k): v for k, v in enumerate(d)})
    assert f.l == [] and f.u == []
    assert f.perm == [0, 1, 2, 3]
    assert f.inv_diag == [1.0 / v for v in d]
    assert solve(f, [[1.0]] * 4) == [[1.0 / v] for v in d]


def test_factor_is_deterministic() -> None:
    rng = np.random.default_rng(11)
    a = sparse(ring_laplacian(rng, 30, 10, 1.0))
    items = list(a.items())
    random.Random(5).shuffle(items)
    assert envelope_factor(30, a) == envelope_factor(30, dict(items))


# ------------------------------------------------------------------ every backend's substitution


def numerics_solve(f: EnvelopeFactor, rhs: np.ndarray) -> np.ndarray:
    """numerics.envelope_solve with the arrays the generated module holds (np.intp, np.float64)."""
    ints = [np.array(v, dtype=np.intp) for v in (f.perm, f.first, f.start)]
    floats = [np.array(v, dtype=np.float64) for v in (f.l, f.u, f.inv_diag)]
    x = rhs.copy()
    out = numerics.envelope_solve(x, *ints, *floats)
    assert np.array_equal(x, rhs), "envelope_solve changed its input"
    return out


BLOCKED = hasattr(numerics, "blocked_solve") and hasattr(numerics, "envelope_blocks")
"""numerics.blocked_solve / envelope_blocks (the block form of the same substitution), where present."""


def numerics_blocked(f: EnvelopeFactor, rhs: np.ndarray, block: int) -> np.ndarray:
    ints = [np.array(v, dtype=np.intp) for v in (f.perm, f.first, f.start)]
    floats = [np.array(v, dtype=np.float64) for v in (f.l, f.u, f.inv_diag)]
    blocks = numerics.envelope_blocks(*ints, *floats, block=block)
    x = rhs.copy()
    out = numerics.blocked_solve(x, blocks)
    assert np.array_equal(x, rhs), "blocked_solve changed its input"
    return out


def casadi_solve(f: EnvelopeFactor, rhs: np.ndarray) -> np.ndarray:
    """apply_factor on SX symbols, evaluated with casadi.DM (agent-major: row-major flat)."""
    size, width = rhs.shape
    sym = ca.SX.sym("rhs", size * width)
    out = apply_factor(f, [sym[k] for k in range(size * width)], width)
    fn = ca.Function("apply_factor", [sym], [ca.vertcat(*out)])
    return np.array(fn(ca.DM(rhs.ravel()))).reshape(size, width)


def close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.linalg.norm(a - b) <= REL * max(np.linalg.norm(b), 1e-300))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["banded", "ring", "blocks", "nonsymmetric"]), size=st.integers(1, 30),
       width=st.integers(1, 3), seed=seeds)
def test_numerics_and_casadi_give_the_numbers_of_solve(kind: str, size: int, width: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = {"banded": lambda: banded_spd(rng, size, 3),
         "ring": lambda: ring_laplacian(rng, size, size // 4, 1.0),
         "blocks": lambda: agent_blocks(rng, max(1, size // 2), 2, True),
         "nonsymmetric": lambda: dominant_nonsymmetric(rng, size, 0.15)}[kind]()
    f = envelope_factor(a.shape[0], sparse(a))
    rhs = rng.normal(size=(a.shape[0], width))
    want = np.array(solve(f, rhs.tolist()))
    assert close(numerics_solve(f, rhs), want)
    assert close(casadi_solve(f, rhs), want)
    assert close(want, np.linalg.solve(a, rhs))
    if BLOCKED:
        for block in (1, 5, 64):
            assert close(numerics_blocked(f, rhs, block), want), block


def test_backends_on_a_reordered_nonkronecker_shape() -> None:
    """A 40-agent, 2-D blockdiag(M_i) + L ⊗ I_2 under a shuffle: RCM in use, 80 x 80, three columns."""
    rng = np.random.default_rng(40)
    a = agent_blocks(rng, 40, 2, True)
    p = rng.permutation(80)
    a = a[np.ix_(p, p)]
    f = envelope_factor(80, sparse(a))
    assert f.perm != list(range(80))
    rhs = rng.normal(size=(80, 3))
    want = np.array(solve(f, rhs.tolist()))
    assert close(want, np.linalg.solve(a, rhs))
    assert close(numerics_solve(f, rhs), want)
    assert close(casadi_solve(f, rhs[:, :1]), want[:, :1])
    if BLOCKED:
        for block in (1, 16, 64):
            assert close(numerics_blocked(f, rhs, block), want), block


# ------------------------------------------------------------------ refusals: singular, pivoting


@pytest.mark.parametrize("entries, size", [
    ({(0, 1): 1.0, (1, 0): 1.0}, 2),                                    # nonsingular, zero pivot
    ({(0, 0): 1e-14, (0, 1): 1.0, (1, 0): 1.0, (1, 1): 1.0}, 2),        # pivot below PIVOT_RATIO
    ({(0, 0): 1.0, (0, 1): 2.0, (1, 0): 2.0, (1, 1): 4.0}, 2),          # rank 1
    ({(0, 0): 1.0, (1, 1): 2.0}, 3),                                    # row 2 has no entry at all
    ({}, 2),                                                            # the zero matrix
    ({(0, 0): 0.0, (1, 1): 1.0}, 2),                                    # an explicit zero pivot
], ids=["swap", "tiny-pivot", "rank-one", "empty-row", "zero", "zero-entry"])
def test_singular_or_needs_pivoting(entries: Entries, size: int) -> None:
    with pytest.raises(SingularMatrix, match="singular, needs pivoting"):
        envelope_factor(size, entries)


@SETTINGS
@given(size=st.integers(2, 40), chords=st.integers(0, 10), seed=seeds)
def test_a_connected_laplacian_is_singular(size: int, chords: int, seed: int) -> None:
    """Rows summing to zero: the last pivot is round-off, refused (never a huge inverse)."""
    rng = np.random.default_rng(seed)
    lap = ring_laplacian(rng, size, chords, 0.0)
    with pytest.raises(SingularMatrix):
        envelope_factor(size, sparse(lap))


def test_singular_matrix_names_a_row_and_is_a_user_error() -> None:
    with pytest.raises(SingularMatrix, match=r"row 1\b") as exc:
        envelope_factor(2, {(0, 0): 1.0, (0, 1): 2.0, (1, 0): 2.0, (1, 1): 4.0})
    assert isinstance(exc.value, UserError)


# ------------------------------------------------------------------ ceilings


def _band(size: int) -> Entries:
    return {(r, c): (4.0 if r == c else -1.0) for r in range(size) for c in range(max(0, r - 2), min(size, r + 3))}


def _reported(entries: Entries, size: int, monkeypatch: pytest.MonkeyPatch) -> tuple[int, int]:
    """(entries, multiply-adds) as FactorTooLarge reports them, with both ceilings at 0."""
    with monkeypatch.context() as mp:
        mp.setattr(factor, "FACTOR_MAX_ENTRIES", 0)
        mp.setattr(factor, "FACTOR_MAX_WORK", 0)
        with pytest.raises(FactorTooLarge) as exc:
            envelope_factor(size, entries)
    m = re.search(r"with (\d+) entries and about (\d+) multiply-adds", str(exc.value))
    assert m, str(exc.value)
    return int(m.group(1)), int(m.group(2))


def test_entries_ceiling(monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused strictly above FACTOR_MAX_ENTRIES; the count is L and U together."""
    entries = _band(50)
    f = envelope_factor(50, entries)
    stored, _ = _reported(entries, 50, monkeypatch)
    assert stored == len(f.l) + len(f.u) == 2 * sum(k - fk for k, fk in enumerate(f.first))
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", stored)
    envelope_factor(50, entries)          # at the ceiling: accepted
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", stored - 1)
    with pytest.raises(FactorTooLarge, match=r"50 x 50.*ceilings") as exc:
        envelope_factor(50, entries)
    assert isinstance(exc.value, UserError)


def test_work_ceiling(monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused strictly above FACTOR_MAX_WORK, at the count the message reports (whatever the
    formula); at most the crude bound sum (k - first[k])^2 + stored, at least the stored entries."""
    entries = _band(50)
    f = envelope_factor(50, entries)
    widths = [k - fk for k, fk in enumerate(f.first)]
    _, work = _reported(entries, 50, monkeypatch)
    assert sum(widths) <= work <= 2 * sum(w * w for w in widths) + sum(widths)
    monkeypatch.setattr(factor, "FACTOR_MAX_WORK", work)
    envelope_factor(50, entries)
    monkeypatch.setattr(factor, "FACTOR_MAX_WORK", work - 1)
    with pytest.raises(FactorTooLarge, match="multiply-adds"):
        envelope_factor(50, entries)


def test_ceiling_is_checked_on_the_reordered_envelope(monkeypatch: pytest.MonkeyPatch) -> None:
    """A shuffled tridiagonal band: large in natural order, small after RCM; the ceiling
    applies to what is stored, so a ceiling between the two accepts it."""
    size = 200
    shuffle = list(range(size))
    random.Random(9).shuffle(shuffle)
    entries = {rc: (3.0 if rc[0] == rc[1] else -1.0) for rc in banded_pattern(size, 1, shuffle)}
    natural, _ = profile(size, entries, list(range(size)))
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", natural)
    f = envelope_factor(size, entries)
    assert len(f.l) == size - 1
    monkeypatch.setattr(factor, "FACTOR_MAX_ENTRIES", 2 * (size - 1) - 1)
    with pytest.raises(FactorTooLarge):
        envelope_factor(size, entries)


def test_dense_over_the_default_ceiling_is_refused_before_the_work() -> None:
    """A dense pattern of 2000 rows: refused (the check precedes the elimination)."""
    size = 2000
    entries = {(r, c): 1.0 for r in range(size) for c in (0, size - 1 - r) if r != c} | \
        {(k, k): float(size) for k in range(size)}
    with pytest.raises(FactorTooLarge):
        envelope_factor(size, entries)


# ------------------------------------------------------------------ not finite, overflow


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_a_non_finite_entry_is_refused(bad: float) -> None:
    with pytest.raises(UserError):
        envelope_factor(2, {(0, 0): 1.0, (0, 1): bad, (1, 0): bad, (1, 1): 2.0})
    with pytest.raises(UserError):
        envelope_factor(2, {(0, 0): bad, (1, 1): 2.0})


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
        envelope_factor(2, entries)


def test_a_pivot_whose_reciprocal_overflows_is_refused() -> None:
    """A subnormal pivot: 1/pivot is inf (was accepted: PIVOT_RATIO * rowmax underflows to 0;
    fixed in 46c221e)."""
    with pytest.raises(UserError):
        envelope_factor(1, {(0, 0): 1e-320})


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
