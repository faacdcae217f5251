"""Tests of the hand-written reference LGVI for rigid agents (vigen.reference_rigid).

The ground truth is DOP853 at rtol = atol = 1e-13 on the continuous equations; every
conservation and convergence claim of the module docstring is measured here.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from vigen.reference_rigid import (
    LGVI,
    Array,
    EdgePotential,
    RigidFormation,
    RigidState,
    cayley,
    cayley_jacobian,
    cayley_residual,
    exact_solution,
    free_body_lgvi,
    hat,
    matrix_to_quat,
    nonstandard_inertia,
    quat_to_matrix,
    rot2,
    solve_cayley,
    vee,
)

# --------------------------------------------------------------------------- helpers


def bearing(kb: float, b: Array) -> EdgePotential:
    """``U = kb/2 |R_i^T r - b|^2`` on edge (0, 1): the bearing of j seen in i's body frame.

    ``dU/dR_i = kb r e^T``, ``dU/dR_j = 0``, ``dU/dr = kb R_i e`` with ``e = R_i^T r - b``. The
    same code works in 2-D (``2 x 2`` rotations) and 3-D; invariant under ``(q, R) -> (Q q, Q R)``.
    """

    def value(Ri: Array, Rj: Array, r: Array) -> float:
        e = Ri.T @ r - b
        return 0.5 * kb * float(e @ e)

    def grad(Ri: Array, Rj: Array, r: Array) -> tuple[Array, Array, Array]:
        e = Ri.T @ r - b
        return kb * np.outer(r, e), np.zeros_like(Rj), kb * (Ri @ e)

    return EdgePotential.build([(0, 1)], value, grad)


EDGES = [(0, 1), (1, 2), (0, 2)]
INERTIAS = [[1.0, 2.0, 2.5], [1.2, 1.0, 1.5], [0.9, 1.1, 1.3]]


def formation3(consensus: bool = True, damping: bool = True) -> RigidFormation:
    """3 agents in 3-D: distance potential, alignment, a bearing potential, consensus, damping."""
    return RigidFormation.build(
        [1.0, 1.5, 0.8], INERTIAS, EDGES, [1.0, 1.2, 1.5],
        consensus_gains=[0.4, 0.2, 0.3] if consensus else 0.0,
        alignment_gains=[0.5, 0.7, 0.3],
        damping=[0.1, 0.2, 0.05] if damping else 0.0,
        edge_potentials=[bearing(0.3, np.array([1.0, 0.0, 0.0]))],
    )


def formation2(consensus: bool = True, damping: bool = True, J: Array | None = None) -> RigidFormation:
    """The 2-D analogue of :func:`formation3`."""
    return RigidFormation.build(
        [1.0, 1.5, 0.8], [2.5, 1.5, 1.3] if J is None else J, EDGES, [1.0, 1.2, 1.5],
        consensus_gains=[0.4, 0.2, 0.3] if consensus else 0.0,
        alignment_gains=[0.5, 0.7, 0.3],
        damping=[0.1, 0.2, 0.05] if damping else 0.0,
        dim=2,
        edge_potentials=[bearing(0.3, np.array([1.0, 0.0]))],
    )


def initial3(seed: int = 1) -> tuple[Array, Array, Array, Array]:
    """``(q0, v0, quaternions, Omega0)`` for 3 agents."""
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=(3, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return rng.normal(size=(3, 3)), 0.5 * rng.normal(size=(3, 3)), quat, rng.normal(size=(3, 3))


def initial2(seed: int = 2) -> tuple[Array, Array, Array, Array]:
    """``(q0, v0, theta0, omega0)`` for 3 agents in the plane."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(3, 2)), 0.5 * rng.normal(size=(3, 2)), rng.uniform(-3, 3, size=3), rng.normal(size=3)


def expm_so3(x: Array) -> Array:
    """Rodrigues' formula for ``exp(hat(x))``."""
    a = float(np.linalg.norm(x))
    K = hat(x)
    if a == 0.0:
        return np.eye(3)
    return np.eye(3) + np.sin(a) / a * K + (1.0 - np.cos(a)) / a ** 2 * K @ K


def slopes(errors: list[float]) -> Array:
    """Observed orders ``log2(e(h) / e(h/2))``."""
    e = np.asarray(errors)
    return np.asarray(np.log2(e[:-1] / e[1:]))


def states(tr_len: int, get: Callable[[int], RigidState]) -> list[RigidState]:
    return [get(k) for k in range(tr_len)]


# ------------------------------------------------------------------- SO(3) helpers


def test_hat_vee_and_quaternions() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(hat(x) @ y, np.cross(x, y), atol=1e-15)
    assert np.array_equal(vee(hat(x)), x)
    quat = rng.normal(size=(50, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat *= np.sign(quat[:, :1])
    R = quat_to_matrix(quat)
    assert np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max() < 1e-14
    assert np.all(np.abs(np.linalg.det(R) - 1.0) < 1e-14)
    assert np.abs(matrix_to_quat(R) - quat).max() < 1e-14
    # [cos a/2, 0, 0, sin a/2] is the rotation by a about z; q and -q give the same matrix.
    a = 0.7
    qz = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
    assert np.abs(quat_to_matrix(qz)[:2, :2] - rot2(a)).max() < 1e-15
    assert np.abs(quat_to_matrix(-qz) - quat_to_matrix(qz)).max() == 0.0
    assert np.abs(quat_to_matrix(qz) - expm_so3(np.array([0.0, 0.0, a]))).max() < 1e-15
    with pytest.raises(ValueError, match="unit norm"):
        quat_to_matrix([1.0, 0.1, 0.0, 0.0])


# ---------------------------------------------------------------------- Cayley solve


def test_cayley_vector_equation_is_the_matrix_equation() -> None:
    """Lee et al.'s ``g + g x f + f (g.f) - 2 J f = 0`` is equivalent to ``hat(g) = F J_d - J_d F^T``
    for ``F = cay(f)``: build g from random f through the matrix equation and check phi(f) = 0,
    then recover f from g by Newton; the Jacobian matches finite differences."""
    rng = np.random.default_rng(3)
    J = np.array([[1.0, 2.0, 2.5], [0.9, 1.1, 1.3], [3.0, 2.0, 1.5], [1.0, 1.0, 1.0]])
    f = 0.1 * rng.normal(size=(4, 3))  # rotations of 10-30 degrees: one step of a moderate h
    F = cayley(f)
    assert np.abs(np.swapaxes(F, 1, 2) @ F - np.eye(3)).max() < 1e-15
    assert np.abs(np.linalg.det(F) - 1.0).max() < 1e-15
    # cay(f) = (I + hat f)(I - hat f)^-1, a rotation by 2 arctan|f| about f.
    Fi = (np.eye(3) + hat(f)) @ np.linalg.inv(np.eye(3) - hat(f))
    assert np.abs(F - Fi).max() < 1e-15
    assert np.abs(F[0] - expm_so3(2.0 * np.arctan(np.linalg.norm(f[0])) * f[0] / np.linalg.norm(f[0]))).max() < 1e-15
    Jd = np.stack([np.diag(d) for d in nonstandard_inertia(J)])
    S = F @ Jd - Jd @ np.swapaxes(F, 1, 2)
    assert np.abs(S + np.swapaxes(S, 1, 2)).max() < 1e-15
    g = vee(S)
    phi = cayley_residual(f, g, J)
    assert np.abs(phi).max() < 1e-14
    # A wrong sign of the cross term would not vanish.
    assert np.abs(g - np.cross(g, f) + f * np.sum(g * f, axis=1, keepdims=True) - 2 * J * f).max() > 1e-2
    f_solved, iterations = solve_cayley(g, J)
    assert np.abs(f_solved - f).max() < 1e-14
    assert 1 <= iterations <= 8
    d = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = d
        col = (cayley_residual(f + e, g, J) - cayley_residual(f - e, g, J)) / (2 * d)
        assert np.abs(col - cayley_jacobian(f, g, J)[:, :, a]).max() < 1e-8


def test_cayley_solve_in_a_step() -> None:
    """The F_k of a forced step solves h hat(Pi) + h^2/2 hat(M) = F J_d - J_d F^T to 1e-13."""
    fm = formation3()
    q0, v0, quat, W0 = initial3()
    for h in (0.1, 0.05, 0.01):
        lg = LGVI(fm, h)
        st = lg.initial_state(q0, 3.0 * v0, quat, 2.0 * W0)
        _, M = lg.forcing(st)
        assert np.abs(M).max() > 0.1  # a real forcing, potential plus damping
        F = lg.attitude_increment(st.Pi, M)
        assert lg.J_d is not None
        Jd = np.stack([np.diag(d) for d in lg.J_d])
        lhs = h * hat(st.Pi) + 0.5 * h * h * hat(M)
        assert np.abs(lhs - (F @ Jd - Jd @ np.swapaxes(F, 1, 2))).max() < 1e-13
        assert np.abs(np.swapaxes(F, 1, 2) @ F - np.eye(3)).max() < 1e-15
        assert np.abs(np.linalg.det(F) - 1.0).max() < 1e-15
        nxt = lg.step(st)
        assert np.abs(nxt.R - st.R @ F).max() == 0.0


def test_unsolved_attitude_steps_raise() -> None:
    fm = formation3()
    q0, v0, quat, W0 = initial3()
    lg = LGVI(fm, 0.1, max_iter=1)
    with pytest.raises(RuntimeError, match=r"Cayley solve for agent \d did not converge in 1 Newton iterations"):
        lg.step(lg.initial_state(q0, v0, quat, 5.0 * W0))
    fm2 = formation2()
    q, v, th, w = initial2()
    lg2 = LGVI(fm2, 1.0)
    with pytest.raises(RuntimeError, match="agent 0 has no solution"):
        lg2.step(lg2.initial_state(q, v, th, [10.0, 0.0, 0.0]))


# ------------------------------------------------------------------ moment convention


def test_moments_and_forces_are_derivatives_of_the_potential() -> None:
    """``M_i . e_a = -d/de V(R_i exp(e hat(e_a)))`` and ``f = -dV/dq`` (central differences);
    in 2-D ``M_i = -dV/dtheta_i``."""
    fm = formation3()
    q, _, quat, _ = initial3()
    R = quat_to_matrix(quat)
    f, M = fm.forces_and_moments(q, R)
    d = 1e-5
    for i in range(fm.s):
        for a in range(3):
            e = np.zeros(3)
            e[a] = d
            Rp, Rm = R.copy(), R.copy()
            Rp[i] = R[i] @ expm_so3(e)
            Rm[i] = R[i] @ expm_so3(-e)
            dV = (fm.potential(q, Rp) - fm.potential(q, Rm)) / (2 * d)
            assert abs(M[i, a] + dV) < 1e-8
            qp, qm = q.copy(), q.copy()
            qp[i, a] += d
            qm[i, a] -= d
            assert abs(f[i, a] + (fm.potential(qp, R) - fm.potential(qm, R)) / (2 * d)) < 1e-8
    assert np.abs(M).max() > 0.1
    fm2 = formation2()
    q2, _, th, _ = initial2()
    f2, M2 = fm2.forces_and_moments(q2, th)
    for i in range(fm2.s):
        e = np.zeros(3)
        e[i] = d
        assert abs(M2[i] + (fm2.potential(q2, th + e) - fm2.potential(q2, th - e)) / (2 * d)) < 1e-8
    # 2-D alignment is ka tr(I_2 - R_i^T R_j) = 2 ka (1 - cos(theta_j - theta_i)).
    pure = RigidFormation.build([1.0, 1.0], [1.0, 1.0], [(0, 1)], alignment_gains=0.7, distance_gains=0.0, dim=2)
    assert abs(pure.potential(np.zeros((2, 2)), np.array([0.3, 1.1])) - 1.4 * (1 - np.cos(0.8))) < 1e-15


def test_sign_convention_conserves_energy_in_the_continuous_flow() -> None:
    """Without consensus and damping, E = sum |p|^2/2m + 1/2 Omega.J Omega + V is a first integral of
    continuous_rhs: pointwise dE/dt = 0 (while Omega.M alone is O(1): the opposite sign of M would
    give dE/dt = 2 Omega.M), and along DOP853 to 1e-10 relative."""
    fm = formation3(consensus=False, damping=False)
    q0, v0, quat, W0 = initial3()

    def energy(y: Array) -> float:
        q, v, R, W = fm.unpack(y)
        return float(0.5 * np.sum(fm.masses[:, None] * v * v) + 0.5 * np.sum(fm.inertias * W * W)
                     + fm.potential(q, R))

    y = fm.pack(q0, v0, quat, W0)
    dy = fm.continuous_rhs(0.0, y)
    d = 1e-6
    dEdt = (energy(y + d * dy) - energy(y - d * dy)) / (2 * d)
    _, M = fm.forces_and_moments(fm.unpack(y)[0], fm.unpack(y)[2])
    power = float(np.sum(fm.unpack(y)[3] * M))
    assert abs(power) > 0.1
    assert abs(dEdt) < 1e-7
    sol = exact_solution(fm, q0, v0, quat, W0, 5.0)
    t = np.linspace(0.0, 5.0, 11)
    q, v, R, W = sol(t)
    E = np.array([energy(fm.pack(q[k], v[k], R[k], W[k])) for k in range(t.size)])
    assert np.abs(E - E[0]).max() < 1e-10 * abs(E[0])
    assert np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() < 1e-11


# ------------------------------------------------------------------------- order 2


def test_order_two_3d() -> None:
    """Against DOP853 (rtol = atol = 1e-13), T = 2, h = 0.05, 0.025, 0.0125: slope 2 +- 0.15 for the
    positions (max |q - q_exact|) and the attitudes (max ||R - R_exact||_F) over the run."""
    fm = formation3()
    q0, v0, quat, W0 = initial3()
    T = 2.0
    sol = exact_solution(fm, q0, v0, quat, W0, T)
    eq, eR = [], []
    for N in (40, 80, 160):
        h = T / N
        q, R = LGVI(fm, h).run(q0, v0, quat, W0, N)
        qe, _, Re, _ = sol(h * np.arange(N + 1))
        eq.append(float(np.abs(q - qe).max()))
        eR.append(float(np.linalg.norm(R - Re, axis=(2, 3)).max()))
    print("3-D errors q", eq, "R", eR, "slopes", slopes(eq), slopes(eR))
    assert np.all(np.abs(slopes(eq) - 2.0) < 0.15)
    assert np.all(np.abs(slopes(eR) - 2.0) < 0.15)


def test_order_two_2d() -> None:
    fm = formation2()
    q0, v0, th0, w0 = initial2()
    T = 2.0
    sol = exact_solution(fm, q0, v0, th0, w0, T)
    eq, eth = [], []
    for N in (80, 160, 320):  # (40 steps is not yet asymptotic for the positions here: slope 2.11)
        h = T / N
        q, th = LGVI(fm, h).run(q0, v0, th0, w0, N)
        qe, _, the, _ = sol(h * np.arange(N + 1))
        eq.append(float(np.abs(q - qe).max()))
        eth.append(float(np.abs(th - the).max()))
    print("2-D errors q", eq, "theta", eth, "slopes", slopes(eq), slopes(eth))
    assert np.all(np.abs(slopes(eq) - 2.0) < 0.15)
    assert np.all(np.abs(slopes(eth) - 2.0) < 0.15)


def test_user_torque_is_solved_implicitly_to_round_off() -> None:
    """A user torque -c Omega gives the built-in damping's steps; a nonlinear one satisfies step 4
    (torque at Omega_{k+1} = J^-1 Pi_{k+1}) to round-off and converges at order 2."""
    base = formation3(damping=False)
    c = np.array([0.1, 0.2, 0.05])

    def linear(R: Array, W: Array, t: float) -> Array:
        return -c[:, None] * W

    def nonlinear(R: Array, W: Array, t: float) -> Array:
        return -0.4 * np.linalg.norm(W, axis=1, keepdims=True) * W + 0.2 * np.sin(t) * R[:, 2, :]

    q0, v0, quat, W0 = initial3()
    h, N = 0.05, 20
    builtin = LGVI(formation3(), h).run(q0, v0, quat, W0, N)
    user_damped = RigidFormation.build(base.masses, base.inertias, base.edges, base.distances,
                                       consensus_gains=base.consensus_gains, alignment_gains=base.alignment_gains,
                                       edge_potentials=base.edge_potentials, torque=linear)
    as_user = LGVI(user_damped, h).run(q0, v0, quat, W0, N)
    assert np.abs(builtin[0] - as_user[0]).max() < 1e-13
    assert np.abs(builtin[1] - as_user[1]).max() < 1e-13
    fm = RigidFormation.build(base.masses, base.inertias, base.edges, base.distances,
                              consensus_gains=base.consensus_gains, alignment_gains=base.alignment_gains,
                              edge_potentials=base.edge_potentials, torque=nonlinear)
    lg = LGVI(fm, h)
    st = lg.initial_state(q0, v0, quat, 2.0 * W0)
    _, M0 = lg.forcing(st)
    nxt = lg.step(st)
    F = st.R.transpose(0, 2, 1) @ nxt.R
    _, M1 = lg.forcing(nxt)
    expected = np.einsum("sba,sb->sa", F, st.Pi + 0.5 * h * M0) + 0.5 * h * M1
    assert np.abs(nxt.Pi - expected).max() < 1e-14 * max(1.0, float(np.abs(nxt.Pi).max()))
    T = 1.0
    sol = exact_solution(fm, q0, v0, quat, W0, T)
    eR = []
    for n in (20, 40, 80):
        _, R = LGVI(fm, T / n).run(q0, v0, quat, W0, n)
        eR.append(float(np.linalg.norm(R[-1] - sol(T)[2][0], axis=(1, 2)).max()))
    assert np.all(np.abs(slopes(eR) - 2.0) < 0.15)


# -------------------------------------------------------------------- free rigid bodies


def test_scalar_free_body_matches_the_lgvi() -> None:
    fm = RigidFormation.build([1.0], [[1.0, 2.0, 2.5]])
    quat = np.array([[0.9, 0.1, -0.3, 0.2]])
    R0 = quat_to_matrix(quat / np.linalg.norm(quat))
    W0 = np.array([[0.3, 1.0, -0.5]])
    tr = LGVI(fm, 0.01).trajectory(np.zeros((1, 3)), np.zeros((1, 3)), R0, W0, 1000)
    R, Pi = free_body_lgvi(fm.inertias[0], R0[0], fm.inertias[0] * W0[0], 0.01, 1000)
    assert np.abs(R - tr.R[-1, 0]).max() < 1e-13
    assert np.abs(Pi - tr.Pi[-1, 0]).max() < 1e-13


@pytest.mark.slow
def test_orthogonality_after_1e5_steps() -> None:
    """R_{k+1} = R_k F_k, never re-projected: ||R^T R - I|| < 1e-12 after 10^5 steps of a free body
    (the scalar transcription :func:`free_body_lgvi`, checked against the LGVI above)."""
    J = np.array([1.0, 2.0, 2.5])
    R0 = quat_to_matrix(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    Pi0 = J * np.array([0.3, 1.0, -0.5])
    R, Pi = free_body_lgvi(J, R0, Pi0, 0.01, 100_000)
    err = float(np.linalg.norm(R.T @ R - np.eye(3)))
    print("orthogonality error after 1e5 steps", err)
    assert err < 1e-12
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    assert abs(np.linalg.norm(Pi) - np.linalg.norm(Pi0)) < 1e-12 * np.linalg.norm(Pi0)


@pytest.mark.slow
def test_free_rigid_bodies_conserve_momentum_casimir_and_energy() -> None:
    """Three free bodies (no potential, damping or forces), 10^4 steps of h = 0.01: spatial angular
    momentum R Pi and |Pi| constant to a few 1e-13 relative (round-off of 10^4 products); the energy
    has no drift."""
    fm = RigidFormation.build([1.0, 1.0, 1.0], [[1.0, 2.0, 2.5], [1.0, 2.0, 3.0], [2.0, 2.0, 1.0]])
    rng = np.random.default_rng(5)
    quat = rng.normal(size=(3, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    W0 = rng.normal(size=(3, 3))
    tr = LGVI(fm, 0.01).trajectory(np.zeros((3, 3)), np.zeros((3, 3)), quat, W0, 10_000)
    L = np.einsum("ksab,ksb->ksa", tr.R, tr.Pi)
    Lrel = float((np.linalg.norm(L - L[0], axis=2) / np.linalg.norm(L[0], axis=1)).max())
    cas = np.linalg.norm(tr.Pi, axis=2)
    crel = float((np.abs(cas - cas[0]) / cas[0]).max())
    E = 0.5 * np.sum(tr.Pi ** 2 / fm.inertias, axis=2)
    Erel = float((np.abs(E - E[0]) / E[0]).max())
    orth = float(np.abs(np.swapaxes(tr.R[-1], 1, 2) @ tr.R[-1] - np.eye(3)).max())
    print(f"free bodies: R Pi drift {Lrel:.2e}, |Pi| drift {crel:.2e}, energy {Erel:.2e}, orthogonality {orth:.2e}")
    assert Lrel < 5e-13
    assert crel < 5e-13
    # Energy: bounded, no drift (here, as for the Moser-Veselov system, even constant to round-off).
    assert Erel < 1e-12
    assert orth < 1e-12


def first_flips(t: Array, w: Array) -> Array:
    """Times where w changes sign (linear interpolation)."""
    k = np.flatnonzero(np.sign(w[1:]) != np.sign(w[:-1]))
    return np.asarray(t[k] - w[k] * (t[k + 1] - t[k]) / (w[k + 1] - w[k]))


def test_dzhanibekov_flip() -> None:
    """J = (1, 2, 3), Omega_0 = (1e-3, 1, 1e-3): the spin about the intermediate axis is unstable and
    Omega_2 flips sign (first at t ~ 14.9, then every ~27.5), as DOP853 shows; flip times agree to 0.05."""
    fm = RigidFormation.build([1.0], [[1.0, 2.0, 3.0]])
    W0 = np.array([[1e-3, 1.0, 1e-3]])
    h, T = 0.02, 45.0
    N = int(round(T / h))
    tr = LGVI(fm, h).trajectory(np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], W0, N)
    w2 = tr.Pi[:, 0, 1] / 2.0
    flips = first_flips(tr.t, w2)
    t = np.linspace(0.0, T, 45_001)
    We = exact_solution(fm, np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], W0, T)(t)[3]
    flips_exact = first_flips(t, We[:, 0, 1])
    print("Dzhanibekov flips LGVI", flips, "DOP853", flips_exact)
    assert flips.size == 2 and flips_exact.size == 2
    assert 10.0 < flips[0] < 20.0
    assert np.abs(flips - flips_exact).max() < 0.05
    assert w2.min() < -0.99  # a full flip to -Omega_2, not a wobble
    assert w2[np.searchsorted(tr.t, 0.5 * (flips[0] + flips[1]))] < -0.99


# ----------------------------------------------------------------- forces and momenta


def test_damping_decreases_the_rotational_energy_monotonically() -> None:
    """Alignment + damping (no translation): E_rot = sum 1/2 Omega.J Omega + sum ka tr(I - R_i^T R_j)
    decreases at every step; without damping it does not (it oscillates at O(h^2))."""
    q0, _, quat, W0 = initial3()
    for c, h in (([0.1, 0.2, 0.05], 0.02), (0.0, 0.02)):
        fm = RigidFormation.build([1.0, 1.5, 0.8], INERTIAS, EDGES, 0.0, distance_gains=0.0,
                                  alignment_gains=[0.5, 0.7, 0.3], damping=c)
        tr = LGVI(fm, h).trajectory(q0, np.zeros((3, 3)), quat, W0, 1000)
        E = np.array([fm.kinetic_energy(st)[1] + fm.potential(st.q, st.R) for st in states(len(tr), tr.state)])
        if np.any(fm.damping > 0):
            print("damped rotational energy: largest step change", np.diff(E).max(), "E0", E[0], "E_end", E[-1])
            assert np.all(np.diff(E) < 0.0)
            assert E[-1] < 0.5 * E[0]
        else:
            assert np.diff(E).max() > 0.0
            assert np.abs(E - E[0]).max() < 1e-2 * E[0]


def test_linear_momentum_conserved_with_consensus() -> None:
    fm = formation3()
    q0, v0, quat, W0 = initial3()
    tr = LGVI(fm, 0.02).trajectory(q0, v0, quat, W0, 500)
    P = np.array([fm.linear_momentum(st) for st in states(len(tr), tr.state)])
    drift = float(np.abs(P - P[0]).max())
    scale = float(np.abs(tr.p).sum(axis=(1, 2)).max())  # the size of the terms summed
    print("linear momentum drift with consensus", drift, "sum |p_i|", scale)
    assert drift < 1e-13 * scale
    # the consensus force is acting: the agents' momenta change by O(1)
    assert np.abs(tr.p[-1] - tr.p[0]).max() > 0.1
    fm2 = formation2()
    q, v, th, w = initial2()
    tr2 = LGVI(fm2, 0.02).trajectory(q, v, th, w, 500)
    P2 = np.array([fm2.linear_momentum(st) for st in states(len(tr2), tr2.state)])
    assert np.abs(P2 - P2[0]).max() < 1e-13 * float(np.abs(tr2.p).sum(axis=(1, 2)).max())


def test_total_angular_momentum_conserved_without_dissipation() -> None:
    """The discrete Lagrangian is invariant under (q, R) -> (Q q, Q R) (distance, alignment and
    bearing potentials alike): sum (q x p + R Pi) is conserved to round-off; consensus breaks it."""
    q0, v0, quat, W0 = initial3()
    fm = formation3(consensus=False, damping=False)
    tr = LGVI(fm, 0.02).trajectory(q0, v0, quat, W0, 500)
    L = np.array([fm.angular_momentum(st) for st in states(len(tr), tr.state)])
    drift = float(np.abs(L - L[0]).max() / np.abs(L[0]).max())
    print("total angular momentum drift (3-D)", drift)
    assert drift < 1e-13
    orbital = np.cross(tr.q, tr.p).sum(axis=1)
    assert np.abs(orbital - orbital[0]).max() > 1e-2  # exchanged between orbit and spin
    fmc = formation3(consensus=True, damping=False)
    trc = LGVI(fmc, 0.02).trajectory(q0, v0, quat, W0, 100)
    assert np.abs(fmc.angular_momentum(trc.state(100)) - fmc.angular_momentum(trc.state(0))).max() > 1e-3
    fm2 = formation2(consensus=False, damping=False)
    q, v, th, w = initial2()
    tr2 = LGVI(fm2, 0.02).trajectory(q, v, th, w, 500)
    L2 = np.array([fm2.angular_momentum(st) for st in states(len(tr2), tr2.state)])
    # relative to the size of its terms |q_i x p_i| and |pi_i| (their sum nearly cancels here)
    q_, p_ = tr2.q[0], tr2.p[0]
    terms = float(np.sum(np.abs(q_[:, 0] * p_[:, 1] - q_[:, 1] * p_[:, 0])) + np.sum(np.abs(tr2.Pi[0])))
    print("total angular momentum drift (2-D)", np.abs(L2 - L2[0]).max() / terms)
    assert np.abs(L2 - L2[0]).max() < 1e-13 * terms


# ------------------------------------------------------------------------ 2-D vs 3-D


def test_2d_run_is_the_3d_run_about_z() -> None:
    """A 3-D formation with every rotation about z (only J_3 matters) and positions in the plane
    reproduces the 2-D angle form with the same gains and J = J_3 to 1e-12."""
    J2 = np.array([2.5, 1.5, 1.3])
    fm2 = formation2(J=J2)
    fm3 = RigidFormation.build(
        fm2.masses, np.column_stack([0.8 * J2, 0.9 * J2, J2]), EDGES, fm2.distances,
        consensus_gains=fm2.consensus_gains, alignment_gains=fm2.alignment_gains, damping=fm2.damping,
        edge_potentials=[bearing(0.3, np.array([1.0, 0.0, 0.0]))],
    )
    q, v, th, w = initial2()
    pad = np.zeros((3, 1))
    quat = np.column_stack([np.cos(th / 2), pad, pad, np.sin(th / 2)])
    h, N = 0.02, 300
    tr2 = LGVI(fm2, h).trajectory(q, v, th, w, N)
    tr3 = LGVI(fm3, h).trajectory(np.hstack([q, pad]), np.hstack([v, pad]), quat,
                                  np.column_stack([pad, pad, w]), N)
    Rz = np.zeros((N + 1, 3, 3, 3))
    Rz[..., :2, :2] = rot2(tr2.R)
    Rz[..., 2, 2] = 1.0
    err_q = float(np.abs(tr3.q[..., :2] - tr2.q).max())
    err_R = float(np.abs(tr3.R - Rz).max())
    err_P = float(np.abs(tr3.Pi[..., 2] - tr2.Pi).max())
    print("2-D vs 3-D about z: q", err_q, "R", err_R, "Pi", err_P)
    assert err_q < 1e-12 and err_R < 1e-12 and err_P < 1e-12
    assert np.abs(tr3.q[..., 2]).max() < 1e-15 and np.abs(tr3.Pi[..., :2]).max() < 1e-15
    assert np.abs(tr2.R[-1] - tr2.R[0]).max() > 0.1  # the angles did move
    E2 = fm2.energy(tr2.state(N))
    E3 = fm3.energy(tr3.state(N))
    assert abs(E2 - E3) < 1e-12 * max(1.0, abs(E2))
