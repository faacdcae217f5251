"""Tests of the hand-written numpy reference (vigen.reference) on the paper's triangle.

The figures come from docs/math.md sections 5 and 6 (max absolute coordinate
error over the run against DOP853 at rtol = atol = 1e-12, T = 10).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from vigen.reference import (
    Array,
    Formation,
    ResidualVI,
    Start,
    euler,
    exact,
    exact_solution,
    max_error,
    paper_eq20,
    paper_triangle,
    rhs_paper_modified,
    rk4,
    rule_arrays,
    vi_trapezoidal,
    vi_trapezoidal_pq,
    vi_trapezoidal_right,
)

Truth = Callable[..., Array]
T = 10.0
H = 0.005
N = 2000


def rel(a: Array, b: Array) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def tri() -> tuple[Formation, Array, Array]:
    return paper_triangle()


@pytest.fixture(scope="module")
def truth(tri: tuple[Formation, Array, Array]) -> Truth:
    f, q0, v0 = tri
    return exact_solution(f, q0, v0, T)


@pytest.fixture(scope="module")
def trap(tri: tuple[Formation, Array, Array]) -> dict[str, Array]:
    f, q0, v0 = tri
    starts: tuple[Start, Start] = ("legendre", "euler")
    return {st: vi_trapezoidal(f, H, q0, v0, N, st) for st in starts}


# ----------------------------------------------------------------- the model


def test_model_pieces(tri: tuple[Formation, Array, Array]) -> None:
    f, q0, v0 = tri
    lap = f.laplacian()
    np.testing.assert_allclose(lap, [[2, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    np.testing.assert_allclose(f.consensus_force(v0).ravel(), -f.laplacian_bar() @ v0.ravel(), atol=1e-14)
    # gradient and Hessian against central differences of the potential
    eps = 1e-6
    g = np.zeros_like(q0)
    for i in range(3):
        for a in range(2):
            dq = np.zeros_like(q0)
            dq[i, a] = eps
            g[i, a] = (f.potential(q0 + dq) - f.potential(q0 - dq)) / (2 * eps)
    np.testing.assert_allclose(f.grad_potential(q0), g, rtol=1e-7)
    hfd = np.zeros((6, 6))
    for c in range(6):
        dq = np.zeros(6)
        dq[c] = eps
        dq2 = dq.reshape(3, 2)
        hfd[:, c] = (f.grad_potential(q0 + dq2) - f.grad_potential(q0 - dq2)).ravel() / (2 * eps)
    np.testing.assert_allclose(f.hess_potential(q0), hfd, rtol=1e-6, atol=1e-6)
    assert f.agent_potential(q0).sum() == pytest.approx(f.potential(q0), rel=1e-14)
    # the continuous model conserves total momentum
    y = np.concatenate([q0.ravel(), v0.ravel()])
    assert np.abs(f.rhs(0.0, y)[6:].reshape(3, 2).sum(0)).max() < 1e-11


# --------------------------------------------------------- trapezoidal schemes


@pytest.mark.parametrize("start", ["legendre", "euler"])
def test_trapezoidal_two_forms_agree(
    tri: tuple[Formation, Array, Array], trap: dict[str, Array], start: Start
) -> None:
    f, q0, v0 = tri
    qp, pp = vi_trapezoidal_pq(f, H, q0, v0, N, start, return_momenta=True)
    assert rel(qp, trap[start]) < 1e-12
    # the printed (non-increment) position form agrees only to ~1e-10: round-off of
    # cancelling O(10) positions every step, documented in vi_trapezoidal
    assert rel(vi_trapezoidal(f, H, q0, v0, N, start, literal=True), trap[start]) < 1e-9
    # the pq-form momenta are the discrete Legendre transforms p_k^+
    vi = ResidualVI.from_formation(f, H)
    for k in (1, 10, 500, N):
        np.testing.assert_allclose(vi.momentum_plus(qp[k - 1], qp[k]), pp[k], rtol=1e-9, atol=1e-9)


def test_general_trap_trap_agrees(tri: tuple[Formation, Array, Array], trap: dict[str, Array]) -> None:
    f, q0, v0 = tri
    vi = ResidualVI.from_formation(f, H, "trapezoidal", "trapezoidal")
    assert rel(vi.run(q0, v0, N, "legendre"), trap["legendre"]) < 1e-10
    assert rel(vi.run(q0, v0, 400, "euler"), trap["euler"][:401]) < 1e-10
    # the explicit trajectory satisfies the general DEL residual to round-off
    q = trap["legendre"]
    res = max(float(np.abs(vi.residual(q[k - 1], q[k], q[k + 1])).max()) for k in range(1, N, 37))
    assert res < 1e-10


def test_general_trap_right_agrees(tri: tuple[Formation, Array, Array]) -> None:
    f, q0, v0 = tri
    vi = ResidualVI.from_formation(f, H, "trapezoidal", "right")
    ref = vi_trapezoidal_right(f, H, q0, v0, N, "legendre")
    assert rel(vi.run(q0, v0, N, "legendre"), ref) < 1e-10
    ref_e = vi_trapezoidal_right(f, H, q0, v0, 400, "euler")
    assert rel(vi.run(q0, v0, 400, "euler"), ref_e) < 1e-10
    # F_d^- = 0 for the right rule, so the force does not enter the Legendre start
    np.testing.assert_array_equal(vi.Fd_minus(q0, ref[1]), 0.0)


@pytest.mark.parametrize("rule", ["left", "midpoint", "trapezoidal", "simpson"])
def test_slot_derivatives_match_discrete_lagrangian(tri: tuple[Formation, Array, Array], rule: str) -> None:
    """The hand chain rule for D1 L_d, D2 L_d against central differences of L_d."""
    f, q0, v0 = tri
    vi = ResidualVI.from_formation(f, H, rule, rule)
    q1 = q0 + H * v0 + 0.01
    eps = 1e-6
    d1, d2 = np.zeros_like(q0), np.zeros_like(q0)
    for i in range(3):
        for a in range(2):
            e = np.zeros_like(q0)
            e[i, a] = eps
            d1[i, a] = (vi.discrete_lagrangian(q0 + e, q1) - vi.discrete_lagrangian(q0 - e, q1)) / (2 * eps)
            d2[i, a] = (vi.discrete_lagrangian(q0, q1 + e) - vi.discrete_lagrangian(q0, q1 - e)) / (2 * eps)
    np.testing.assert_allclose(vi.D1_Ld(q0, q1), d1, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(vi.D2_Ld(q0, q1), d2, rtol=1e-6, atol=1e-5)


def test_rule_arrays_accepts_quadrature_rules() -> None:
    from vigen.quadrature import builtin

    for name in ("left", "right", "midpoint", "trapezoidal", "simpson"):
        a_nodes, a_weights = rule_arrays(builtin(name))
        b_nodes, b_weights = rule_arrays(name)
        np.testing.assert_allclose(a_nodes, b_nodes, rtol=1e-15)
        np.testing.assert_allclose(a_weights, b_weights, rtol=1e-15)


# ------------------------------------------------------------------- order


ORDER_H = (0.005, 0.0025, 0.00125, 0.000625)
ORDER_FIGURES = {"legendre": (2.78, 0.53, 0.125, 0.031), "euler": (3.40, 1.69, 0.74, 0.33)}
ORDER_SLOPE = {"legendre": 2.0, "euler": 1.0}


@pytest.mark.slow
@pytest.mark.parametrize("start", ["legendre", "euler"])
def test_order_figures(tri: tuple[Formation, Array, Array], truth: Truth, start: Start) -> None:
    f, q0, v0 = tri
    errs = []
    for h in ORDER_H:
        steps = round(T / h)
        q = vi_trapezoidal(f, h, q0, v0, steps, start)
        errs.append(max_error(q, truth(h * np.arange(steps + 1))))
    # measured: legendre 2.781, 0.529, 0.1248, 0.03076; euler 3.396, 1.687, 0.7406, 0.3259
    np.testing.assert_allclose(errs, ORDER_FIGURES[start], rtol=0.05)
    slopes = np.diff(np.log(errs)) / np.diff(np.log(ORDER_H))
    # legendre: 2.39, 2.08, 2.02 (pre-asymptotic at h = 0.005); euler: 1.01, 1.19, 1.18
    assert abs(slopes[-1] - ORDER_SLOPE[start]) < 0.25
    assert abs(np.mean(slopes) - ORDER_SLOPE[start]) < 0.25


def test_exact_sampling(tri: tuple[Formation, Array, Array], truth: Truth) -> None:
    f, q0, v0 = tri
    ex = exact(f, q0, v0, 1.0, 200)
    assert ex.shape == (201, 3, 2)
    np.testing.assert_allclose(ex[0], q0, atol=1e-14)
    np.testing.assert_allclose(ex, truth(0.005 * np.arange(201)), atol=1e-9)


def test_classical_methods(tri: tuple[Formation, Array, Array], truth: Truth) -> None:
    f, q0, v0 = tri
    # on t in [0, 0.2] (the transient is violent: Euler at h = 0.001 is still 0.56 off)
    errs_rk4, errs_eu = [], []
    for h in (0.002, 0.001):
        steps = round(0.2 / h)
        ref = truth(h * np.arange(steps + 1))
        q, v = rk4(f, h, q0, v0, steps, return_velocities=True)
        assert v.shape == q.shape
        errs_rk4.append(max_error(q, ref))
        errs_eu.append(max_error(euler(f, h, q0, v0, steps), ref))
    # measured: rk4 3.49e-6, 1.95e-7 (ratio 17.9); euler 1.111, 0.558 (ratio 1.99)
    assert 14 < errs_rk4[0] / errs_rk4[1] < 19  # order 4
    assert 1.8 < errs_eu[0] / errs_eu[1] < 2.2  # order 1


# ---------------------------------------------------------------- structure


def _barrier_model(f: Formation, k_bar: float) -> tuple[Callable[..., Array], ...]:
    """V_ij = 1/4 (|r|^2 - d^2)^2 + k/|r|^2 with its gradient, Hessian and agent shares."""
    a, b, d2 = f.edges[:, 0], f.edges[:, 1], f.distances**2
    s, n = f.s, f.n

    def scatter(g: Array) -> Array:
        out = np.zeros((s, n))
        np.add.at(out, a, g)
        np.add.at(out, b, -g)
        return out

    def grad(q: Array) -> Array:
        r = q[a] - q[b]
        r2 = np.einsum("ea,ea->e", r, r)
        return scatter(((r2 - d2) - 2 * k_bar / r2**2)[:, None] * r)

    def hess(q: Array) -> Array:
        r = q[a] - q[b]
        r2 = np.einsum("ea,ea->e", r, r)
        hr = ((r2 - d2) - 2 * k_bar / r2**2)[:, None, None] * np.eye(n)
        hr = hr + (2 + 8 * k_bar / r2**3)[:, None, None] * np.einsum("ea,eb->eab", r, r)
        blocks = np.zeros((s, s, n, n))
        np.add.at(blocks, (a, a), hr)
        np.add.at(blocks, (b, b), hr)
        np.add.at(blocks, (a, b), -hr)
        np.add.at(blocks, (b, a), -hr)
        return blocks.transpose(0, 2, 1, 3).reshape(s * n, s * n)

    def share(q: Array) -> Array:
        r = q[a] - q[b]
        r2 = np.einsum("ea,ea->e", r, r)
        ve = 0.5 * (0.25 * (r2 - d2) ** 2 + k_bar / r2)
        return np.asarray(np.bincount(a, ve, s) + np.bincount(b, ve, s), dtype=np.float64)

    return grad, hess, share


def _cubic_consensus(f: Formation, c: float) -> tuple[Callable[..., Array], Callable[..., tuple[Array, Array]]]:
    """F_i = -c sum_{j in N_i} (v_i - v_j) |v_i - v_j|^2 and its Jacobians."""
    a, b = f.edges[:, 0], f.edges[:, 1]
    s, n = f.s, f.n

    def force(q: Array, v: Array) -> Array:
        u = v[a] - v[b]
        g = -c * np.einsum("ea,ea->e", u, u)[:, None] * u
        out = np.zeros((s, n))
        np.add.at(out, a, g)
        np.add.at(out, b, -g)
        return out

    def jac(q: Array, v: Array) -> tuple[Array, Array]:
        u = v[a] - v[b]
        ju = -c * (np.einsum("ea,ea->e", u, u)[:, None, None] * np.eye(n) + 2 * np.einsum("ea,eb->eab", u, u))
        blocks = np.zeros((s, s, n, n))
        np.add.at(blocks, (a, a), ju)
        np.add.at(blocks, (b, b), ju)
        np.add.at(blocks, (a, b), -ju)
        np.add.at(blocks, (b, a), -ju)
        return np.zeros((s * n, s * n)), blocks.transpose(0, 2, 1, 3).reshape(s * n, s * n)

    return force, jac


def _total_momentum(vi: ResidualVI, q: Array) -> Array:
    return np.array([vi.momentum_plus(q[k - 1], q[k]).sum(0) for k in range(1, len(q))])


@pytest.mark.slow
@pytest.mark.parametrize(
    "pair", [("midpoint", "midpoint"), ("simpson", "left"), ("left", "right")]
)
def test_momentum_conserved(tri: tuple[Formation, Array, Array], pair: tuple[str, str]) -> None:
    f, q0, v0 = tri
    vi = ResidualVI.from_formation(f, H, *pair)
    q = vi.run(q0, v0, N)
    p0 = (f.masses[:, None] * v0).sum(0)
    assert rel(_total_momentum(vi, q), p0) < 1e-11  # measured 2e-12 .. 4e-12


@pytest.mark.slow
def test_momentum_conserved_barrier_cubic_consensus(tri: tuple[Formation, Array, Array]) -> None:
    f, q0, v0 = tri
    grad, hess, share = _barrier_model(f, 5.0)
    force, fjac = _cubic_consensus(f, 0.02)
    masses = np.array([1.0, 2.0, 0.5])
    vi = ResidualVI(masses, grad, force, H, "simpson", "midpoint", hess_V=hess, force_jac=fjac, agent_potential=share)
    q = vi.run(q0, v0, N)
    p0 = (vi.masses[:, None] * v0).sum(0)
    assert rel(_total_momentum(vi, q), p0) < 1e-11
    # the hand-written Jacobian: hybr without it gives the same trajectory
    vi_hybr = ResidualVI(masses, grad, force, H, "simpson", "midpoint", agent_potential=share)
    assert rel(vi_hybr.run(q0, v0, 100), q[:101]) < 1e-10
    # and jac_next matches central differences of p^-
    x = q[101]
    eps = 1e-6
    fd = np.zeros((6, 6))
    for c in range(6):
        dx = np.zeros(6)
        dx[c] = eps
        dx2 = dx.reshape(3, 2)
        fd[:, c] = (vi.momentum_minus(q[100], x + dx2) - vi.momentum_minus(q[100], x - dx2)).ravel()
    np.testing.assert_allclose(vi.jac_next(q[100], x), fd / (2 * eps), rtol=1e-6, atol=1e-6)


def test_drag_momentum_balance(tri: tuple[Formation, Array, Array]) -> None:
    """Drag -c v is external: with the trapezoidal force rule P_k + c sum_i q_{k,i} is conserved."""
    f, q0, v0 = tri
    c = 0.3

    def drag(q: Array, v: Array) -> Array:
        return -c * v

    def drag_jac(q: Array, v: Array) -> tuple[Array, Array]:
        return np.zeros((6, 6)), -c * np.eye(6)

    vi = ResidualVI(
        masses=f.masses, grad_V=f.grad_potential, force=drag, h=H,
        hess_V=f.hess_potential, force_jac=drag_jac, agent_potential=f.agent_potential,
    )
    q = vi.run(q0, v0, 1000)
    inv = _total_momentum(vi, q) + c * q[1:].sum(1)
    assert rel(inv, inv[0]) < 1e-11
    # and it decays like the continuous P(t) = P(0) exp(-c t) (unit masses)
    p0 = v0.sum(0)
    np.testing.assert_allclose(_total_momentum(vi, q)[-1], p0 * np.exp(-c * 1000 * H), rtol=1e-4)


def test_energy_decays_and_balances(tri: tuple[Formation, Array, Array], trap: dict[str, Array]) -> None:
    """E_k - E_{k-1} = W_k + C_k exactly, W_k = (F_d^+ + F_d^-).(q_{k+1} - q_{k-1})/(2h) <= 0 the
    discrete work of the forces and C_k = 1/2 [V(q_{k+1}) - V(q_{k-1}) - grad V(q_k).(q_{k+1} - q_{k-1})]
    the O(h^3) quadrature defect of the potential."""
    f, q0, v0 = tri
    out = []
    for h in (H, H / 2):
        steps = round(T / h)
        q = trap["legendre"] if h == H else vi_trapezoidal(f, h, q0, v0, steps)
        vi = ResidualVI.from_formation(f, h)
        e = np.array([vi.energy(q[k], q[k + 1]).sum() for k in range(steps)])
        assert e[-1] < 1e-4 * e[0]  # 23806 -> 1.0147
        pot = np.array([f.potential(x) for x in q])
        ks = range(1, steps)
        w = np.array([np.sum((vi.Fd_plus(q[k - 1], q[k]) + vi.Fd_minus(q[k], q[k + 1])) * (q[k + 1] - q[k - 1]))
                      for k in ks]) / (2 * h)
        cdef = np.array([0.5 * (pot[k + 1] - pot[k - 1] - np.sum(f.grad_potential(q[k]) * (q[k + 1] - q[k - 1])))
                         for k in ks])
        assert np.all(w <= 1e-9)
        assert np.abs(np.diff(e) - w - cdef).max() < 1e-11 * e[0]
        out.append(np.abs(cdef).sum())
    assert 3.5 < out[0] / out[1] < 4.5  # total defect is O(h^2)
    # the paper's energy is h (T_i + sum_j V_ij(q_k))
    q = trap["legendre"]
    vi = ResidualVI.from_formation(f, H)
    v = (q[1] - q[0]) / H
    paper = H * (0.5 * (v * v).sum(1) + np.array([f.potential_edges(q[0])[[0, 2]].sum(),
                                                   f.potential_edges(q[0])[[0, 1]].sum(),
                                                   f.potential_edges(q[0])[[1, 2]].sum()]))
    np.testing.assert_allclose(vi.energy_paper(q[0], q[1]), paper, rtol=1e-14)


@pytest.mark.parametrize("pair", [("trapezoidal", "trapezoidal"), ("midpoint", "midpoint")])
def test_reversibility(tri: tuple[Formation, Array, Array], trap: dict[str, Array], pair: tuple[str, str]) -> None:
    f, q0, v0 = tri
    vi = ResidualVI.from_formation(f, H, *pair)
    q = trap["legendre"] if pair[0] == "trapezoidal" else vi.run(q0, v0, 300)
    back = ResidualVI.from_formation(f, -H, *pair)
    for k in (1, 50, 299):
        assert np.abs(back.residual(q[k + 1], q[k], q[k - 1])).max() < 1e-10


# ------------------------------------------------------------ the paper's scheme


def test_paper_eq20_figures(tri: tuple[Formation, Array, Array], truth: Truth) -> None:
    f, q0, v0 = tri
    modified = exact_solution(f, q0, v0, T, rhs_paper_modified)
    e18, emod = [], []
    for h in (0.005, 0.0025, 0.00125):
        steps = round(T / h)
        t = h * np.arange(steps + 1)
        q = paper_eq20(f, h, q0, v0, steps)
        e18.append(max_error(q, truth(t)))
        emod.append(max_error(q, modified(t)))
    # measured: vs eq. (18) 13.359, 13.376, 13.377; vs modified ODE 0.2029, 0.1024, 0.05150
    np.testing.assert_allclose(e18, 13.4, rtol=0.01)
    np.testing.assert_allclose(emod, (0.203, 0.102, 0.052), rtol=0.02)
