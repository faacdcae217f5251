r"""Hand-written reference Lie group variational integrator (LGVI) for formations of rigid agents.

Self-contained numpy/scipy code (no SymPy, nothing else from vigen), written out by hand so
that generated steppers for rigid agents can be verified against an independent
implementation. Correctness and clarity come before speed.

Model
=====

``s`` agents in ``R^n``, ``n = 3`` (attitudes in SO(3)) or ``n = 2`` (attitudes in SO(2), an
angle). Agent ``i``: mass ``m_i``, position ``q_i``, velocity ``v_i``, attitude ``R_i``, body
angular velocity ``Omega_i``, principal inertia ``J_i = diag(J_i1, J_i2, J_i3)`` (a scalar
``J_i`` in 2-D), body angular momentum ``Pi_i = J_i Omega_i``. ``hat(x) y = x cross y`` and
``vee`` is its inverse. Edges ``(i, j)`` of an undirected graph, each listed once, ``r = q_i - q_j``.

Potential, summed over the edges::

    V(q, R) = sum_e [ kd_e/4 (|r|^2 - d_e^2)^2  +  ka_e tr(I_n - R_i^T R_j)  +  sum_u U_u(R_i, R_j, r) ]

(distance potential with gain ``kd`` (default 1), attitude alignment with gain ``ka``, and user
edge potentials :class:`EdgePotential` given with their Euclidean derivatives ``dU/dR_i``,
``dU/dR_j`` (``n x n``) and ``dU/dr`` (``n``)), plus an optional position potential given by its
gradient (``RigidFormation.position_gradient``, e.g. a spec's expression potential) and an optional
non-conservative position force ``F(q, v, t)`` (``RigidFormation.position_force``), with which the
position step below is solved by scipy's hybr instead of the linear solve. Its forces on the positions are
``f_i = -dV/dq_i``; for an edge, ``-kd (|r|^2 - d^2) r - dU/dr`` on i and the opposite on j.
The consensus force is ``F_i = -sum_{j in N_i} w_ij (v_i - v_j)``, i.e. ``F = -L_w v`` with
``L_w`` the weighted graph Laplacian (applied per coordinate).

Moment of the potential on agent i (body frame), with ``G_i = dV/dR_i`` the Euclidean gradient
and ``A_i = G_i^T R_i``::

    3-D:  hat(M_i) = G_i^T R_i - R_i^T G_i,   M_i = vee(A_i - A_i^T)
    2-D:  M_i = -dV/dtheta_i = (A_i)_{10} - (A_i)_{01}

(the variation ``R -> R exp(eps hat(eta))`` changes V by ``-eps M . eta``; in 2-D this is the
``z`` component of the 3-D formula for rotations about ``z``). Body torque
``tau_i = -c_i Omega_i + tau_user(R_i, Omega_i, t)``. Continuous equations::

    q_i' = v_i,                 m_i v_i' = f_i(q, R) + F_i(v)
    R_i' = R_i hat(Omega_i),    J_i Omega_i' = (J_i Omega_i) x Omega_i + M_i(q, R) + tau_i      (3-D)
    theta_i' = omega_i,         J_i omega_i' = M_i(q, theta) + tau_i                            (2-D)

which conserve ``E = sum_i [ |p_i|^2/(2 m_i) + 1/2 Omega_i . J_i Omega_i ] + V`` without
consensus, damping and user torque (``dE/dt = Omega.M + tr(G^T R hat(Omega)) = Omega.M - M.Omega = 0``).

2-D convention. The alignment is ``ka tr(I_2 - R_i^T R_j) = 2 ka (1 - cos(theta_j - theta_i))``
with the same trace formula as in 3-D, so that a 3-D formation whose rotations are all about
``z`` (inertia ``J_3`` about ``z``) and the 2-D formation with the same gains and ``J = J_3``
have identical dynamics (``tr(I_3 - R_z(a)^T R_z(b)) = 2 (1 - cos(b - a))``). User edge
potentials receive ``2 x 2`` rotation matrices in 2-D as well.

Discrete scheme (the "trapezoidal split" of Lee, Leok and McClamroch)
=====================================================================

Discrete Lagrangian on ``[t_k, t_k + h]``, with ``F_k = R_k^T R_{k+1}``, the nonstandard inertia
``J_d = tr(J)/2 I - J`` and the chord velocity ``u = (q_{k+1} - q_k)/h``::

    L_d = sum_i [ h m_i |u_i|^2 / 2 + (1/h) tr((I - F_ik) J_di) ] - h/2 V(q_k, R_k) - h/2 V(q_{k+1}, R_{k+1})

The forces enter through the discrete Lagrange-d'Alembert principle with the trapezoidal rule:
the consensus force at the chord velocity ``u`` at both ends (``h/2 F(u)`` each), the body
torques at the ends' own angular velocities ``Omega_k = J^-1 Pi_k`` and
``Omega_{k+1} = J^-1 Pi_{k+1}``. Write ``M_k`` for the potential moment at ``(q_k, R_k)`` plus
the torque at ``(R_k, Omega_k, t_k)``, ``f_k = f(q_k, R_k)``. One step
``(t_k, q_k, p_k, R_k, Pi_k) -> (t_k + h, q_{k+1}, p_{k+1}, R_{k+1}, Pi_{k+1})`` is:

1. Attitude increment, per agent (3-D)::

       h hat(Pi_k) + h^2/2 hat(M_k) = F_k J_d - J_d F_k^T,     F_k in SO(3)

   solved in Cayley coordinates ``F = (I + hat(f))(I - hat(f))^-1 = I + 2/(1 + f.f) (hat(f) + hat(f)^2)``.
   With ``g = h Pi_k + h^2/2 M_k`` the equation is equivalent to (multiply it by ``I - hat(f)``
   on the left and ``I + hat(f)`` on the right; use ``hat(J x) = hat(x) J_d + J_d hat(x)`` and
   ``hat(f) hat(g) hat(f) = -(f.g) hat(f)``)::

       phi(f) = g + g x f + f (g . f) - 2 J f = 0,     dphi/df = hat(g) + (g . f) I + f g^T - 2 J

   solved by Newton from ``f = J^-1 g / 2`` until the residual is at the round-off of its terms
   (:func:`solve_cayley`; a RuntimeError names the agent and the iteration count otherwise).
   The tests verify this equivalence against the matrix equation.

   2-D: the same Lagrangian restricted to SO(2) (``F_k`` = rotation by ``dtheta_k``) is
   ``(J/h)(1 - cos dtheta_k)`` (the 3-D one for a rotation about ``z`` gives ``J_3``), and step 1 reads::

       (J/h) sin(dtheta_k) = pi_k + h/2 M_k,   i.e.   dtheta_k = arcsin(g/J),  g = h pi_k + h^2/2 M_k

   (the principal branch, which is what the Cayley Newton finds in 3-D: ``f = tan(dtheta/2) e_3``;
   ``|g| >= J`` has no solution and raises RuntimeError).

2. ``R_{k+1} = R_k F_k`` (``theta_{k+1} = theta_k + dtheta_k``); never re-projected.

3. Positions: ``p_k = -D_{q_k} L_d - h/2 F(u)`` solved for ``u``, a linear solve with the constant
   matrix ``diag(m) + h/2 L_w`` (per coordinate)::

       (diag(m) + h/2 L_w) u = p_k + h/2 f_k,     q_{k+1} = q_k + h u,
       p_{k+1} = D_{q_{k+1}} L_d + h/2 F(u) = m u + h/2 (f_{k+1} - L_w u),   f_{k+1} = f(q_{k+1}, R_{k+1}).

   This is ``m u = p_k + h/2 (f_k + F(u))`` and ``p_{k+1} = m u + h/2 (f_{k+1} + F(u))``
   (the potential forces see the attitudes at the same ends).

4. Angular momenta::

       3-D:  Pi_{k+1} = F_k^T Pi_k + h/2 F_k^T M_k + h/2 M_{k+1}
       2-D:  pi_{k+1} = pi_k + h/2 M_k + h/2 M_{k+1}

   with ``M_{k+1}`` = potential moment at ``(q_{k+1}, R_{k+1})`` + torque at
   ``(R_{k+1}, J^-1 Pi_{k+1}, t_{k+1})``: implicit in ``Pi_{k+1}``. For the damping ``-c Omega``
   alone it is the (diagonal) linear solve, per agent and component a,
   ``(1 + h c / (2 J_a)) Pi_{k+1,a} = [F_k^T (Pi_k + h/2 M_k)]_a + h/2 M^pot_{k+1,a}``;
   with a user torque, Newton (finite-difference Jacobian of the user torque) to round-off.

Initial data: ``p_0 = m v_0``, ``Pi_0 = J Omega_0`` (``pi_0 = J omega_0``); ``R_0`` as rotation
matrices or unit quaternions ``[w, x, y, z]`` (:func:`quat_to_matrix`), ``theta_0`` in 2-D.
Without forces the scheme is symplectic and, the Lagrangian being invariant under
``(q, R) -> (Q q + c, Q R)``, conserves the total linear momentum ``sum p_i`` and the total
spatial angular momentum ``sum_i (q_i x p_i + R_i Pi_i)`` exactly (to round-off); the consensus
force (internal, pairwise opposite) keeps ``sum p_i`` conserved.

Ground truth: :func:`exact_solution` integrates the continuous equations (``R`` as 9 numbers)
with DOP853 at ``rtol = atol = 1e-13``.

Contents: SO(3) helpers (:func:`hat`, :func:`vee`, :func:`quat_to_matrix`, :func:`matrix_to_quat`,
:func:`rot2`, :func:`cayley`), the Cayley equation (:func:`cayley_residual`,
:func:`cayley_jacobian`, :func:`solve_cayley`); the model :class:`RigidFormation` (potential,
forces, moments, torques, diagnostics :meth:`~RigidFormation.energy`,
:meth:`~RigidFormation.linear_momentum`, :meth:`~RigidFormation.angular_momentum`, and
:meth:`~RigidFormation.continuous_rhs`); the scheme :class:`LGVI` (``step``, ``trajectory``,
``run``); and :func:`free_body_lgvi`, the same scheme for one free body in plain floats (long runs).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

Array = NDArray[np.float64]
EPS = float(np.finfo(np.float64).eps)

EdgeValue = Callable[[Array, Array, Array], float]
"""``value(R_i, R_j, r) -> U``: an edge potential; ``R_i, R_j`` are ``n x n`` rotations, ``r = q_i - q_j``."""
EdgeGrad = Callable[[Array, Array, Array], tuple[Array, Array, Array]]
"""``grad(R_i, R_j, r) -> (dU/dR_i, dU/dR_j, dU/dr)``: Euclidean derivatives, ``(n, n), (n, n), (n,)``."""
Torque = Callable[[Array, Array, float], Array]
"""``torque(R, Omega, t) -> tau``, body frame, batched over the agents: 3-D ``R (s, 3, 3)``,
``Omega (s, 3)`` -> ``(s, 3)``; 2-D ``R (s, 2, 2)``, ``omega (s,)`` -> ``(s,)``. Agent i's torque
may depend only on ``R_i``, ``Omega_i`` and ``t`` (the implicit solve differentiates per agent)."""


# ------------------------------------------------------------------------ SO(3) helpers


def hat(x: ArrayLike) -> Array:
    """``hat(x)``, shape ``(..., 3) -> (..., 3, 3)``: the skew matrix with ``hat(x) y = x cross y``."""
    a = np.asarray(x, dtype=np.float64)
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def vee(X: ArrayLike) -> Array:
    """Inverse of :func:`hat` on skew matrices: ``(X_21, X_02, X_10)``, shape ``(..., 3, 3) -> (..., 3)``."""
    a = np.asarray(X, dtype=np.float64)
    return np.stack([a[..., 2, 1], a[..., 0, 2], a[..., 1, 0]], axis=-1)


def quat_to_matrix(quat: ArrayLike) -> Array:
    """Rotation matrix of a unit quaternion ``[w, x, y, z]``, shape ``(..., 4) -> (..., 3, 3)``::

        R = (w^2 - |u|^2) I + 2 u u^T + 2 w hat(u),   u = (x, y, z)

    (the quaternion is normalised first; a norm off 1 by more than 1e-8 is refused)."""
    qa = np.asarray(quat, dtype=np.float64)
    if qa.shape[-1] != 4:
        raise ValueError(f"quaternions have 4 components, got shape {qa.shape}")
    norm = np.linalg.norm(qa, axis=-1, keepdims=True)
    if np.any(np.abs(norm - 1.0) > 1e-8):
        raise ValueError("quaternions must have unit norm")
    qa = qa / norm
    w, u = qa[..., 0], qa[..., 1:]
    eye = np.broadcast_to(np.eye(3), (*qa.shape[:-1], 3, 3))
    uu = np.einsum("...a,...b->...ab", u, u)
    return np.asarray(((w * w - np.sum(u * u, axis=-1))[..., None, None] * eye + 2.0 * uu
                       + 2.0 * w[..., None, None] * hat(u)), dtype=np.float64)


def matrix_to_quat(R: ArrayLike) -> Array:
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of a rotation matrix (Shepperd's method:
    the largest of ``4w^2 = 1 + tr R`` and ``4x^2 = 1 + 2 R_00 - tr R``, ... is taken as the pivot),
    shape ``(..., 3, 3) -> (..., 4)``; inverse of :func:`quat_to_matrix` up to the sign."""
    Ra = np.asarray(R, dtype=np.float64)
    flat = Ra.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        cand = np.array([1.0 + tr, 1.0 + 2.0 * m[0, 0] - tr, 1.0 + 2.0 * m[1, 1] - tr, 1.0 + 2.0 * m[2, 2] - tr])
        piv = int(np.argmax(cand))
        big = 0.5 * np.sqrt(cand[piv])
        # 4 w x = R_21 - R_12, 4 w y = R_02 - R_20, 4 w z = R_10 - R_01,
        # 4 x y = R_01 + R_10, 4 x z = R_02 + R_20, 4 y z = R_12 + R_21.
        wx, wy, wz = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
        xy, xz, yz = m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]
        rows = [[4 * big * big, wx, wy, wz], [wx, 4 * big * big, xy, xz],
                [wy, xy, 4 * big * big, yz], [wz, xz, yz, 4 * big * big]]
        qv = [x / (4 * big) for x in rows[piv]]
        qq = np.asarray(qv)
        out[k] = (qq if qq[0] >= 0 else -qq) / np.linalg.norm(qq)
    return out.reshape(*Ra.shape[:-2], 4)


def rot2(theta: ArrayLike) -> Array:
    """Planar rotation ``[[cos, -sin], [sin, cos]]``, shape ``(...) -> (..., 2, 2)``."""
    th = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def cayley(f: ArrayLike) -> Array:
    """Cayley map ``F = (I + hat(f))(I - hat(f))^-1 = I + 2/(1 + f.f) (hat(f) + hat(f)^2)``,
    shape ``(..., 3) -> (..., 3, 3)``; a rotation by ``2 arctan|f|`` about ``f``."""
    fa = np.asarray(f, dtype=np.float64)
    fh = hat(fa)
    c = 2.0 / (1.0 + np.sum(fa * fa, axis=-1))
    return np.asarray(np.eye(3) + c[..., None, None] * (fh + fh @ fh), dtype=np.float64)


def nonstandard_inertia(J: ArrayLike) -> Array:
    """``J_d = tr(J)/2 I - J`` for principal inertias ``J (..., 3)``: the diagonal ``(..., 3)``."""
    Ja = np.asarray(J, dtype=np.float64)
    return np.asarray(0.5 * np.sum(Ja, axis=-1, keepdims=True) - Ja, dtype=np.float64)


def cayley_residual(f: Array, g: Array, J: Array) -> Array:
    """``phi(f) = g + g x f + f (g . f) - 2 J f`` (Lee et al.), batched ``(s, 3)``; ``J`` principal inertias."""
    gf = np.einsum("sa,sa->s", g, f)
    return np.asarray(g + np.einsum("sab,sb->sa", hat(g), f) + f * gf[:, None] - 2.0 * J * f, dtype=np.float64)


def cayley_jacobian(f: Array, g: Array, J: Array) -> Array:
    """``dphi/df = hat(g) + (g . f) I + f g^T - 2 diag(J)``, ``(s, 3, 3)``."""
    gf = np.einsum("sa,sa->s", g, f)
    jac = hat(g) + gf[:, None, None] * np.eye(3) + f[:, :, None] * g[:, None, :]
    idx = np.arange(3)
    jac[:, idx, idx] -= 2.0 * J
    return np.asarray(jac, dtype=np.float64)


def solve_cayley(g: ArrayLike, J: ArrayLike, max_iter: int = 50) -> tuple[Array, int]:
    """Solve ``phi(f) = g + g x f + f (g . f) - 2 J f = 0`` for every agent by Newton.

    ``g (s, 3)`` is ``h Pi_k + h^2/2 M_k``, ``J (s, 3)`` the principal inertias. Starts at
    ``f = J^-1 g / 2`` (the linearisation). An agent has converged when, in the max norm,
    ``|phi(f)| <= 16 eps (|g| (1 + |f| + |f|^2) + 2 |J f|)`` (the round-off of the terms of phi)
    or when its last Newton update was below ``2 eps |f|``. Returns ``(f, Newton updates made)``;
    raises RuntimeError naming the first agent not converged after ``max_iter`` updates.
    Then ``F = cayley(f)`` solves ``hat(g) = F J_d - J_d F^T``. That equation has other roots
    (rotations far from I: in 2-D ``pi - dtheta`` as well as ``dtheta``); from the linearisation,
    for ``|g|`` small against ``J`` (a moderate step), Newton finds the one near I, which is the
    consistent one (``f = J^-1 g / 2 + O(h^2)``).

    (Written with ``hat(g) f = g x f`` and the constant part ``hat(g) - 2 diag(J)`` of the
    Jacobian formed once: the same :func:`cayley_residual` and :func:`cayley_jacobian`, cheaper.)
    """
    ga = np.atleast_2d(np.asarray(g, dtype=np.float64))
    twoJ = 2.0 * np.broadcast_to(np.asarray(J, dtype=np.float64), ga.shape)
    gh = hat(ga)
    base = gh.copy()
    idx = np.arange(3)
    base[:, idx, idx] -= twoJ
    gmax = np.abs(ga).max(axis=1)
    f = ga / twoJ
    done = np.zeros(ga.shape[0], dtype=bool)
    for it in range(max_iter + 1):
        gf = np.einsum("sa,sa->s", ga, f)
        r = np.einsum("sab,sb->sa", base, f) + ga + f * gf[:, None]
        fmax = np.abs(f).max(axis=1)
        scale = gmax * (1.0 + fmax + fmax * fmax) + np.abs(twoJ * f).max(axis=1)
        done |= np.abs(r).max(axis=1) <= 16.0 * EPS * scale
        if done.all():
            return f, it
        if it == max_iter:
            break
        jac = base + gf[:, None, None] * np.eye(3) + f[:, :, None] * ga[:, None, :]
        step = np.linalg.solve(jac, r[..., None])[..., 0]
        small = np.abs(step).max(axis=1) <= 2.0 * EPS * fmax
        f = np.where(done[:, None], f, f - step)
        done |= small
    bad = int(np.flatnonzero(~done)[0])
    res = float(np.abs(cayley_residual(f, ga, twoJ / 2.0)[bad]).max())
    raise RuntimeError(f"Cayley solve for agent {bad} did not converge in {max_iter} Newton iterations "
                       f"(residual {res:.3e}, |g| = {float(gmax[bad]):.3e})")


# ------------------------------------------------------------------------------ model


@dataclass(frozen=True, eq=False)
class EdgePotential:
    """A user edge potential ``U(R_i, R_j, r)`` on ``edges`` (``(E, 2)``, ``r = q_i - q_j``).

    ``value(R_i, R_j, r) -> float``; ``grad(R_i, R_j, r) -> (dU/dR_i, dU/dR_j, dU/dr)``: the
    Euclidean derivatives (``n x n``, ``n x n``, ``n``), from which the moments
    ``hat(M_i) = dU/dR_i^T R_i - R_i^T dU/dR_i`` and the forces ``-dU/dr`` on i, ``+dU/dr`` on j
    follow. In 2-D ``R_i, R_j`` are ``2 x 2`` rotations.
    """

    edges: NDArray[np.int64]
    value: EdgeValue
    grad: EdgeGrad

    @staticmethod
    def build(edges: ArrayLike, value: EdgeValue, grad: EdgeGrad) -> EdgePotential:
        """Convert ``edges`` to an int array ``(E, 2)``."""
        return EdgePotential(np.asarray(edges, dtype=np.int64).reshape(-1, 2), value, grad)


@dataclass(frozen=True, eq=False)
class RigidState:
    """One state of the scheme at time ``t``: positions ``q (s, n)``, momenta ``p (s, n)``,
    attitudes ``R`` (3-D: ``(s, 3, 3)``; 2-D: angles ``(s,)``) and body angular momenta ``Pi``
    (3-D: ``(s, 3)``; 2-D: ``(s,)``)."""

    t: float
    q: Array
    p: Array
    R: Array
    Pi: Array


@dataclass(frozen=True, eq=False)
class Trajectory:
    """States ``k = 0..steps`` stacked: ``t (N,)``, ``q, p (N, s, n)``, ``R (N, s, 3, 3)`` or
    angles ``(N, s)``, ``Pi (N, s, 3)`` or ``(N, s)``."""

    t: Array
    q: Array
    p: Array
    R: Array
    Pi: Array

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def state(self, k: int) -> RigidState:
        """State ``k``."""
        return RigidState(float(self.t[k]), self.q[k], self.p[k], self.R[k], self.Pi[k])


@dataclass(frozen=True, eq=False)
class RigidFormation:
    """Formation of rigid agents (see the module docstring for every equation).

    Per agent: ``masses (s,)``, ``inertias`` (3-D: principal inertias ``(s, 3)``; 2-D: ``(s,)``),
    ``damping (s,)`` (``tau = -c Omega``). Per edge: ``distances``, ``distance_gains`` (``kd``),
    ``consensus_gains`` (``w``), ``alignment_gains`` (``ka``), each ``(E,)``. ``dim`` is 2 or 3.
    ``edge_potentials``: user potentials; ``torque``: a user torque (see :data:`Torque`).
    """

    masses: Array
    inertias: Array
    edges: NDArray[np.int64]
    distances: Array
    distance_gains: Array
    consensus_gains: Array
    alignment_gains: Array
    damping: Array
    dim: int
    edge_potentials: tuple[EdgePotential, ...] = ()
    torque: Torque | None = None
    position_gradient: Callable[[Array], Array] | None = None
    """Optional ``grad V_pos(q) -> (s, n)``: a position potential added to the distance potential
    (e.g. the spec's expression potential, :func:`vigen.reference_expr.expression_callables`)."""
    position_force: Callable[[Array, Array, float], Array] | None = None
    """Optional ``F(q, v, t) -> (s, n)``: a non-conservative position force added to the consensus
    force; the position step then solves ``m u = p_k + h/2 (f_k + F_total(q_k, u, t_k))`` with
    scipy's hybr (no Jacobian) instead of the linear solve."""

    @staticmethod
    def build(
        masses: ArrayLike,
        inertias: ArrayLike,
        edges: ArrayLike = (),
        distances: ArrayLike = 0.0,
        *,
        distance_gains: ArrayLike = 1.0,
        consensus_gains: ArrayLike = 0.0,
        alignment_gains: ArrayLike = 0.0,
        damping: ArrayLike = 0.0,
        dim: int = 3,
        edge_potentials: Sequence[EdgePotential] = (),
        torque: Torque | None = None,
        position_gradient: Callable[[Array], Array] | None = None,
        position_force: Callable[[Array, Array, float], Array] | None = None,
    ) -> RigidFormation:
        """Validate and convert; scalars broadcast over the agents / edges (inertias: a 3-vector
        broadcasts over the agents in 3-D)."""
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        m = np.asarray(masses, dtype=np.float64).reshape(-1)
        s = m.size
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        J = np.asarray(inertias, dtype=np.float64)
        J = np.broadcast_to(J, (s, 3) if dim == 3 else (s,)).copy()
        if np.any(m <= 0) or np.any(J <= 0):
            raise ValueError("masses and inertias must be positive")
        if dim == 3 and np.any(2.0 * J.max(axis=1) > J.sum(axis=1) + 1e-14 * J.sum(axis=1)):
            raise ValueError("principal inertias must satisfy the triangle inequality (J_d >= 0)")

        def per(x: ArrayLike, size: int) -> Array:
            return np.broadcast_to(np.asarray(x, dtype=np.float64), (size,)).copy()

        all_edges = [e] + [np.asarray(u.edges).reshape(-1, 2) for u in edge_potentials]
        for ee in all_edges:
            if ee.size and (ee.min() < 0 or ee.max() >= s or np.any(ee[:, 0] == ee[:, 1])):
                raise ValueError("edge index out of range or self loop")
        E = e.shape[0]
        c = per(damping, s)
        if np.any(c < 0):
            raise ValueError("damping must be >= 0")
        return RigidFormation(m, J, e, per(distances, E), per(distance_gains, E), per(consensus_gains, E),
                              per(alignment_gains, E), c, int(dim), tuple(edge_potentials), torque,
                              position_gradient, position_force)

    # ---------------------------------------------------------------- sizes and graphs

    @property
    def s(self) -> int:
        """Number of agents."""
        return int(self.masses.size)

    @property
    def n(self) -> int:
        """Dimension of the positions (and of the rotation matrices)."""
        return self.dim

    @cached_property
    def laplacian(self) -> Array:
        """Weighted graph Laplacian ``L_w`` of the consensus gains, ``(s, s)``: ``F = -L_w v``."""
        L = np.zeros((self.s, self.s))
        a, b = self.edges[:, 0], self.edges[:, 1]
        w = self.consensus_gains
        np.add.at(L, (a, a), w)
        np.add.at(L, (b, b), w)
        np.add.at(L, (a, b), -w)
        np.add.at(L, (b, a), -w)
        return L

    def rotations(self, R: Array) -> Array:
        """Attitudes as matrices: 3-D ``R`` itself, 2-D ``rot2(theta)``, ``(s, n, n)``."""
        return np.asarray(R, dtype=np.float64) if self.dim == 3 else rot2(R)

    # ------------------------------------------------------------------- potentials

    def potential(self, q: Array, R: Array) -> float:
        """``V(q, R)`` (module docstring); ``R`` matrices in 3-D, angles in 2-D."""
        Rm = self.rotations(R)
        a, b = self.edges[:, 0], self.edges[:, 1]
        r = q[a] - q[b]
        ex = np.sum(r * r, axis=1) - self.distances ** 2
        V = float(np.sum(0.25 * self.distance_gains * ex * ex))
        V += float(np.sum(self.alignment_gains * (self.n - np.einsum("eab,eab->e", Rm[a], Rm[b]))))
        for u in self.edge_potentials:
            for i, j in u.edges:
                V += float(u.value(Rm[i], Rm[j], q[i] - q[j]))
        return V

    def potential_gradients(self, q: Array, R: Array) -> tuple[Array, Array]:
        """``(f, G)``: ``f = -dV/dq (s, n)`` and the Euclidean gradients ``G_i = dV/dR_i (s, n, n)``.

        Distance: ``dV/dq_i = kd (|r|^2 - d^2) r``, ``dV/dq_j = -dV/dq_i``. Alignment:
        ``dV/dR_i = -ka R_j``, ``dV/dR_j = -ka R_i``. User: ``dU/dR_i``, ``dU/dR_j``, and
        ``dV/dq_i = dU/dr``, ``dV/dq_j = -dU/dr``.
        """
        Rm = self.rotations(R)
        a, b = self.edges[:, 0], self.edges[:, 1]
        r = q[a] - q[b]
        ex = np.sum(r * r, axis=1) - self.distances ** 2
        gq = (self.distance_gains * ex)[:, None] * r
        f = np.zeros_like(q, dtype=np.float64)
        np.add.at(f, a, -gq)
        np.add.at(f, b, gq)
        G = np.zeros_like(Rm)
        ka = self.alignment_gains[:, None, None]
        np.add.at(G, a, -ka * Rm[b])
        np.add.at(G, b, -ka * Rm[a])
        for u in self.edge_potentials:
            for i, j in u.edges:
                dRi, dRj, dr = u.grad(Rm[i], Rm[j], q[i] - q[j])
                G[i] += dRi
                G[j] += dRj
                f[i] -= dr
                f[j] += dr
        if self.position_gradient is not None:
            f -= np.asarray(self.position_gradient(q), dtype=np.float64).reshape(f.shape)
        return f, G

    def moment_from_gradient(self, R: Array, G: Array) -> Array:
        """Body moment of a potential with Euclidean gradient ``G``, ``A = G^T R``:
        3-D ``M = vee(A - A^T)`` ``(s, 3)``; 2-D ``M = A_10 - A_01 = -dV/dtheta`` ``(s,)``."""
        Rm = self.rotations(R)
        A = np.einsum("sba,sbc->sac", G, Rm)
        if self.dim == 3:
            return vee(A - np.swapaxes(A, -1, -2))
        return np.asarray(A[:, 1, 0] - A[:, 0, 1], dtype=np.float64)

    def forces_and_moments(self, q: Array, R: Array) -> tuple[Array, Array]:
        """``(f(q, R), M(q, R))``: potential forces on the positions and potential moments (body frame)."""
        f, G = self.potential_gradients(q, R)
        return f, self.moment_from_gradient(R, G)

    def consensus_force(self, v: Array) -> Array:
        """``F_i = -sum_{j in N_i} w_ij (v_i - v_j) = -(L_w v)_i``, ``(s, n)``."""
        return np.asarray(-(self.laplacian @ v), dtype=np.float64)

    def velocity_force(self, q: Array, v: Array, t: float) -> Array:
        """Every non-conservative position force: the consensus force plus :attr:`position_force`."""
        out = self.consensus_force(v)
        if self.position_force is not None:
            out = out + np.asarray(self.position_force(q, v, t), dtype=np.float64).reshape(out.shape)
        return out

    def body_torque(self, R: Array, W: Array, t: float) -> Array:
        """``tau = -c Omega + tau_user(R, Omega, t)`` (body frame; ``R`` angles in 2-D)."""
        c = self.damping[:, None] if self.dim == 3 else self.damping
        tau = -c * W
        if self.torque is not None:
            tau = tau + np.asarray(self.torque(self.rotations(R), W, t), dtype=np.float64).reshape(tau.shape)
        return np.asarray(tau, dtype=np.float64)

    # ------------------------------------------------------------------ diagnostics

    def omega(self, Pi: Array) -> Array:
        """Body angular velocity ``Omega = J^-1 Pi``."""
        return np.asarray(Pi / self.inertias, dtype=np.float64)

    def kinetic_energy(self, state: RigidState) -> tuple[float, float]:
        """``(sum |p_i|^2 / (2 m_i), sum 1/2 Omega_i . J_i Omega_i)`` with ``Omega = J^-1 Pi``."""
        trans = float(np.sum(state.p ** 2 / (2.0 * self.masses[:, None])))
        rot = float(0.5 * np.sum(state.Pi * self.omega(state.Pi)))
        return trans, rot

    def energy(self, state: RigidState) -> float:
        """Total energy ``sum |p|^2/(2m) + sum 1/2 Omega.J Omega + V(q, R)``."""
        trans, rot = self.kinetic_energy(state)
        return trans + rot + self.potential(state.q, state.R)

    def linear_momentum(self, state: RigidState) -> Array:
        """Total linear momentum ``sum_i p_i``, ``(n,)``."""
        return np.asarray(np.sum(state.p, axis=0), dtype=np.float64)

    def angular_momentum(self, state: RigidState) -> Array:
        """Total spatial angular momentum: 3-D ``sum_i (q_i x p_i + R_i Pi_i)`` ``(3,)``; 2-D the
        scalar ``sum_i (q_i x p_i)_z + pi_i`` as a ``(1,)`` array."""
        if self.dim == 3:
            return np.asarray(np.sum(np.cross(state.q, state.p) + np.einsum("sab,sb->sa", state.R, state.Pi),
                                     axis=0), dtype=np.float64)
        orb = state.q[:, 0] * state.p[:, 1] - state.q[:, 1] * state.p[:, 0]
        return np.array([float(np.sum(orb + state.Pi))])

    # --------------------------------------------------------- continuous equations

    def attitude_input(self, R0: ArrayLike) -> Array:
        """Initial attitudes: 3-D matrices ``(s, 3, 3)`` or unit quaternions ``(s, 4)``; 2-D angles ``(s,)``."""
        Ra = np.asarray(R0, dtype=np.float64)
        if self.dim == 2:
            return Ra.reshape(self.s).copy()
        if Ra.shape == (self.s, 4):
            return quat_to_matrix(Ra)
        return Ra.reshape(self.s, 3, 3).copy()

    def pack(self, q: ArrayLike, v: ArrayLike, R: ArrayLike, W: ArrayLike) -> Array:
        """The ODE state ``y = [q, v, R (9 per agent in 3-D, theta in 2-D), Omega]`` flattened, agent-major."""
        s, n = self.s, self.n
        parts = [np.asarray(q, dtype=np.float64).reshape(s * n), np.asarray(v, dtype=np.float64).reshape(s * n),
                 self.attitude_input(R).ravel(), np.asarray(W, dtype=np.float64).ravel()]
        return np.concatenate(parts)

    def unpack(self, y: Array) -> tuple[Array, Array, Array, Array]:
        """Inverse of :meth:`pack` for one state ``y``: ``(q, v, R, Omega)``."""
        s, n = self.s, self.n
        na = 9 if n == 3 else 1
        nw = 3 if n == 3 else 1
        q = y[: s * n].reshape(s, n)
        v = y[s * n: 2 * s * n].reshape(s, n)
        R = y[2 * s * n: 2 * s * n + na * s].reshape((s, 3, 3) if n == 3 else (s,))
        W = y[2 * s * n + na * s: 2 * s * n + (na + nw) * s].reshape((s, 3) if n == 3 else (s,))
        return q, v, R, W

    def continuous_rhs(self, t: float, y: Array) -> Array:
        """``dy/dt`` of the continuous equations (module docstring) on ``y = pack(q, v, R, Omega)``::

            q' = v,  v' = (f(q, R) - L_w v)/m,
            3-D: R' = R hat(Omega),  Omega' = J^-1 ((J Omega) x Omega + M(q, R) + tau(R, Omega, t))
            2-D: theta' = omega,     omega' = (M(q, theta) + tau(theta, omega, t)) / J
        """
        q, v, R, W = self.unpack(np.asarray(y, dtype=np.float64))
        f, M = self.forces_and_moments(q, R)
        acc = (f + self.velocity_force(q, v, t)) / self.masses[:, None]
        tau = self.body_torque(R, W, t)
        if self.dim == 3:
            dR = R @ hat(W)
            dW = (np.cross(self.inertias * W, W) + M + tau) / self.inertias
        else:
            dR = W
            dW = (M + tau) / self.inertias
        return np.concatenate([v.ravel(), acc.ravel(), np.ravel(dR), np.ravel(dW)])


# ------------------------------------------------------------------------ ground truth


ExactFn = Callable[[ArrayLike], tuple[Array, Array, Array, Array]]
"""``t -> (q (N, s, n), v (N, s, n), R (N, s, 3, 3) or theta (N, s), Omega (N, s, 3) or (N, s))``."""


def exact_solution(
    formation: RigidFormation,
    q0: ArrayLike,
    v0: ArrayLike,
    R0: ArrayLike,
    W0: ArrayLike,
    T: float,
    *,
    t0: float = 0.0,
    rtol: float = 1e-13,
    atol: float = 1e-13,
) -> ExactFn:
    """DOP853 (``rtol``, ``atol``) on ``[t0, t0 + T]`` of :meth:`RigidFormation.continuous_rhs`;
    returns its dense output ``t -> (q, v, R, Omega)`` (``R`` integrated as 9 numbers, not re-projected)."""
    y0 = formation.pack(q0, v0, R0, W0)
    sol = solve_ivp(formation.continuous_rhs, (t0, t0 + T), y0, method="DOP853", rtol=rtol, atol=atol,
                    dense_output=True)
    if not sol.success:
        raise RuntimeError(f"DOP853 failed: {sol.message}")
    dense = sol.sol

    def at(t: ArrayLike) -> tuple[Array, Array, Array, Array]:
        ta = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ys = np.asarray(dense(ta)).reshape(y0.size, ta.size).T
        parts = [formation.unpack(y) for y in ys]
        q, v, R, W = (np.stack([p[m] for p in parts]) for m in range(4))
        return q, v, R, W

    return at


def exact(
    formation: RigidFormation,
    q0: ArrayLike,
    v0: ArrayLike,
    R0: ArrayLike,
    W0: ArrayLike,
    h: float,
    steps: int,
    *,
    rtol: float = 1e-13,
    atol: float = 1e-13,
) -> tuple[Array, Array]:
    """Ground truth sampled at ``t_k = k h``, ``k = 0..steps``: ``(positions, attitudes)`` as :meth:`LGVI.run`."""
    q, _, R, _ = exact_solution(formation, q0, v0, R0, W0, h * steps, rtol=rtol, atol=atol)(h * np.arange(steps + 1))
    return q, R


# ------------------------------------------------------------------------------ LGVI


class LGVI:
    """The trapezoidal-split LGVI of the module docstring with step ``h``.

    ``max_iter`` caps the Newton iterations of the Cayley solve (step 1) and of the implicit
    end torque (step 4, user torque only).
    """

    def __init__(self, formation: RigidFormation, h: float, *, max_iter: int = 50) -> None:
        if not h > 0:
            raise ValueError("h must be positive")
        self.formation = formation
        self.h = float(h)
        self.max_iter = int(max_iter)
        fm = formation
        # (diag(m) + h/2 L_w) u = p_k + h/2 f_k, per coordinate: one constant s x s matrix.
        self._A = np.diag(fm.masses) + 0.5 * self.h * fm.laplacian
        # Implicit damping at the end: (1 + h c / (2 J)) Pi_{k+1} = rhs.
        c = fm.damping[:, None] if fm.dim == 3 else fm.damping
        self._damp = 1.0 + 0.5 * self.h * c / fm.inertias
        self.J_d = nonstandard_inertia(fm.inertias) if fm.dim == 3 else None

    # ------------------------------------------------------------------- pieces

    def initial_state(self, q0: ArrayLike, v0: ArrayLike, R0: ArrayLike, W0: ArrayLike, t0: float = 0.0) -> RigidState:
        """``p_0 = m v_0``, ``Pi_0 = J Omega_0``; ``R0`` as :meth:`RigidFormation.attitude_input`."""
        fm = self.formation
        s, n = fm.s, fm.n
        q = np.array(q0, dtype=np.float64).reshape(s, n)
        p = fm.masses[:, None] * np.asarray(v0, dtype=np.float64).reshape(s, n)
        W = np.asarray(W0, dtype=np.float64).reshape((s, 3) if n == 3 else (s,))
        return RigidState(float(t0), q, p, fm.attitude_input(R0), np.asarray(fm.inertias * W, dtype=np.float64))

    def forcing(self, state: RigidState) -> tuple[Array, Array]:
        """``(f_k, M_k)``: potential forces at ``(q_k, R_k)`` and the moment ``M_k`` = potential moment
        at ``(q_k, R_k)`` + torque at ``(R_k, J^-1 Pi_k, t_k)``."""
        fm = self.formation
        f, M = fm.forces_and_moments(state.q, state.R)
        return f, M + fm.body_torque(state.R, fm.omega(state.Pi), state.t)

    def attitude_increment(self, Pi: Array, M: Array) -> Array:
        """Step 1: 3-D ``F_k`` ``(s, 3, 3)`` solving ``h hat(Pi_k) + h^2/2 hat(M_k) = F J_d - J_d F^T``
        (:func:`solve_cayley`); 2-D ``dtheta_k = arcsin((h pi_k + h^2/2 M_k) / J)`` ``(s,)``."""
        h, fm = self.h, self.formation
        g = h * Pi + 0.5 * h * h * M
        if fm.dim == 3:
            f, _ = solve_cayley(g, fm.inertias, self.max_iter)
            return cayley(f)
        x = g / fm.inertias
        if np.any(np.abs(x) >= 1.0):
            bad = int(np.flatnonzero(np.abs(x) >= 1.0)[0])
            raise RuntimeError(f"attitude step for agent {bad} has no solution: |h pi + h^2/2 M| / J = "
                               f"{abs(float(x[bad])):.3e} >= 1 (step too large)")
        return np.asarray(np.arcsin(x), dtype=np.float64)

    def _end_momentum(self, b: Array, R1: Array, t1: float) -> Array:
        """Step 4's implicit solve: ``Pi = b + h/2 tau(R1, J^-1 Pi, t1)``, ``b`` = everything explicit
        (``F^T (Pi_k + h/2 M_k) + h/2 M^pot_{k+1}``). Damping ``-c Omega``: ``Pi = b / (1 + h c/(2J))``.
        A user torque: Newton on ``D Pi - b - h/2 tau_u(R1, J^-1 Pi, t1) = 0``, ``D = 1 + h c/(2J)``,
        with a central finite-difference Jacobian of ``tau_u`` per agent, until the residual is at
        the round-off of its terms (or the update below ``2 eps |Pi|``)."""
        fm, h, D = self.formation, self.h, self._damp
        Pi = b / D
        user = fm.torque
        if user is None:
            return np.asarray(Pi, dtype=np.float64)
        Rm = fm.rotations(R1)
        J = fm.inertias
        three = fm.dim == 3
        s = fm.s

        def tau_u(P: Array) -> Array:
            return np.asarray(user(Rm, P / J, t1), dtype=np.float64).reshape(P.shape)

        done = np.zeros(s, dtype=bool)
        for it in range(self.max_iter + 1):
            tu = tau_u(Pi)
            res = D * Pi - b - 0.5 * h * tu
            scale = np.abs(D * Pi) + np.abs(b) + 0.5 * h * np.abs(tu)
            ok = np.abs(res) <= 16.0 * EPS * scale
            done |= ok.all(axis=1) if three else ok
            if done.all():
                return np.asarray(Pi, dtype=np.float64)
            if it == self.max_iter:
                break
            W = Pi / J
            if three:
                jac = np.zeros((s, 3, 3))
                for a in range(3):
                    dw = np.cbrt(EPS) * np.maximum(1.0, np.abs(W[:, a]))
                    Wp, Wm = W.copy(), W.copy()
                    Wp[:, a] += dw
                    Wm[:, a] -= dw
                    col = (np.asarray(user(Rm, Wp, t1)) - np.asarray(user(Rm, Wm, t1))) / (2.0 * dw[:, None])
                    jac[:, :, a] = -0.5 * h * col / J[:, a][:, None]
                idx = np.arange(3)
                jac[:, idx, idx] += D
                step = np.linalg.solve(jac, res[..., None])[..., 0]
                small = np.linalg.norm(step, axis=1) <= 2.0 * EPS * np.linalg.norm(Pi, axis=1)
                Pi = np.where(done[:, None], Pi, Pi - step)
            else:
                dw = np.cbrt(EPS) * np.maximum(1.0, np.abs(W))
                dtau = (np.asarray(user(Rm, W + dw, t1)).reshape(s) - np.asarray(user(Rm, W - dw, t1)).reshape(s))
                jac1 = D - 0.5 * h * dtau / (2.0 * dw) / J
                step = res / jac1
                small = np.abs(step) <= 2.0 * EPS * np.abs(Pi)
                Pi = np.where(done, Pi, Pi - step)
            done |= small
        bad = int(np.flatnonzero(~done)[0])
        raise RuntimeError(f"implicit end torque for agent {bad} did not converge in {self.max_iter} Newton iterations")

    def _chord_velocity(self, st: RigidState, f0: Array, guess: Array) -> Array:
        """``u`` with ``m u = p_k + h/2 (f_k + F_total(q_k, u, t_k))`` by scipy's hybr from ``guess``
        (the consensus-only solution), to a residual at the round-off of its terms."""
        from scipy.optimize import root

        fm, h = self.formation, self.h
        m = fm.masses[:, None]

        def G(x: Array) -> Array:
            u = x.reshape(st.q.shape)
            return np.asarray(m * u - st.p - 0.5 * h * (f0 + fm.velocity_force(st.q, u, st.t)),
                              dtype=np.float64).ravel()

        sol = root(G, guess.ravel(), method="hybr", options={"xtol": 1e-15})
        u = np.asarray(sol.x, dtype=np.float64).reshape(st.q.shape)
        scale = float(np.max(np.abs(m * u)) + np.max(np.abs(st.p)) + 0.5 * h * np.max(np.abs(f0))) + 1e-300
        if not float(np.max(np.abs(G(sol.x)))) <= 1e-12 * scale:
            raise RuntimeError(f"the reference's position step did not converge ({sol.message})")
        return u

    def _advance(self, st: RigidState, f0: Array, M0: Array) -> tuple[RigidState, Array, Array]:
        """One step from ``st`` with its forcing ``(f_k, M_k)`` (:meth:`forcing`); returns the new
        state and its forcing ``(f_{k+1}, M_{k+1})`` (equal to ``forcing(new state)``)."""
        fm, h = self.formation, self.h
        three = fm.dim == 3
        # 1-2. attitude increment and update.
        inc = self.attitude_increment(st.Pi, M0)
        R1 = st.R @ inc if three else st.R + inc
        # 3. positions: (diag(m) + h/2 L_w) u = p_k + h/2 f_k; q_{k+1} = q_k + h u.
        u: Array = np.asarray(np.linalg.solve(self._A, st.p + 0.5 * h * f0), dtype=np.float64)
        t1 = st.t + h
        if fm.position_force is not None:
            u = self._chord_velocity(st, f0, u)
        q1 = st.q + h * u
        f1, Mp1 = fm.forces_and_moments(q1, R1)
        p1 = fm.masses[:, None] * u + 0.5 * h * (f1 + fm.velocity_force(q1, u, t1))
        # 4. Pi_{k+1} = F^T (Pi_k + h/2 M_k) + h/2 (M^pot_{k+1} + tau_{k+1}(Pi_{k+1})).
        kicked = st.Pi + 0.5 * h * M0
        rotated = np.einsum("sba,sb->sa", inc, kicked) if three else kicked
        Pi1 = self._end_momentum(rotated + 0.5 * h * Mp1, R1, t1)
        M1 = Mp1 + fm.body_torque(R1, fm.omega(Pi1), t1)
        return RigidState(t1, q1, p1, R1, Pi1), f1, M1

    # -------------------------------------------------------------------- public

    def step(self, state: RigidState) -> RigidState:
        """One step of the scheme (module docstring, items 1-4)."""
        f0, M0 = self.forcing(state)
        return self._advance(state, f0, M0)[0]

    def trajectory(self, q0: ArrayLike, v0: ArrayLike, R0: ArrayLike, W0: ArrayLike, steps: int,
                   t0: float = 0.0) -> Trajectory:
        """All states ``k = 0..steps`` from the initial data (:meth:`initial_state`)."""
        st = self.initial_state(q0, v0, R0, W0, t0)
        ts, qs, ps, Rs, Ps = [st.t], [st.q], [st.p], [st.R], [st.Pi]
        f, M = self.forcing(st)
        for _ in range(steps):
            st, f, M = self._advance(st, f, M)
            ts.append(st.t)
            qs.append(st.q)
            ps.append(st.p)
            Rs.append(st.R)
            Ps.append(st.Pi)
        return Trajectory(np.asarray(ts), np.stack(qs), np.stack(ps), np.stack(Rs), np.stack(Ps))

    def run(self, q0: ArrayLike, v0: ArrayLike, R0: ArrayLike, W0: ArrayLike, steps: int,
            t0: float = 0.0) -> tuple[Array, Array]:
        """``(positions (steps+1, s, n), attitudes)``: ``(steps+1, s, 3, 3)`` in 3-D, angles ``(steps+1, s)`` in 2-D."""
        tr = self.trajectory(q0, v0, R0, W0, steps, t0)
        return tr.q, tr.R


# ------------------------------------------------------- one free rigid body, scalar


def free_body_lgvi(J: ArrayLike, R0: ArrayLike, Pi0: ArrayLike, h: float, steps: int,
                   max_iter: int = 50) -> tuple[Array, Array]:
    """The same scheme for one free rigid body (no potential, no torque), in plain Python floats.

    Steps 1, 2 and 4 of the module docstring with ``M = 0``: solve
    ``phi(f) = g + g x f + f (g . f) - 2 J f = 0``, ``g = h Pi_k``, by Newton from ``f = g / (2J)``
    (same stopping rule as :func:`solve_cayley`, the 3 x 3 system by Cramer's rule), then
    ``F = I + 2/(1 + f.f) (hat(f) + hat(f)^2)``, ``R_{k+1} = R_k F``, ``Pi_{k+1} = F^T Pi_k``.
    About 20 times faster than :meth:`LGVI.step` on one agent (no numpy calls per step), for long
    runs (the tests check that it agrees with :class:`LGVI`). Returns ``(R_steps, Pi_steps)``.
    """
    J1, J2, J3 = (float(x) for x in np.asarray(J, dtype=np.float64).reshape(3))
    Ra = np.asarray(R0, dtype=np.float64).reshape(3, 3)
    R = [[float(Ra[i, j]) for j in range(3)] for i in range(3)]
    p1, p2, p3 = (float(x) for x in np.asarray(Pi0, dtype=np.float64).reshape(3))
    for k in range(steps):
        g1, g2, g3 = h * p1, h * p2, h * p3
        f1, f2, f3 = g1 / (2.0 * J1), g2 / (2.0 * J2), g3 / (2.0 * J3)
        gmax = max(abs(g1), abs(g2), abs(g3))
        for it in range(max_iter + 1):
            gf = g1 * f1 + g2 * f2 + g3 * f3
            r1 = g1 + (g2 * f3 - g3 * f2) + f1 * gf - 2.0 * J1 * f1
            r2 = g2 + (g3 * f1 - g1 * f3) + f2 * gf - 2.0 * J2 * f2
            r3 = g3 + (g1 * f2 - g2 * f1) + f3 * gf - 2.0 * J3 * f3
            fmax = max(abs(f1), abs(f2), abs(f3))
            scale = gmax * (1.0 + fmax + fmax * fmax) + 2.0 * max(abs(J1 * f1), abs(J2 * f2), abs(J3 * f3))
            if max(abs(r1), abs(r2), abs(r3)) <= 16.0 * EPS * scale:
                break
            if it == max_iter:
                raise RuntimeError(f"Cayley solve did not converge in {max_iter} Newton iterations at step {k}")
            # Jacobian hat(g) + (g.f) I + f g^T - 2 diag(J), rows a1*, a2*, a3*.
            a11, a12, a13 = gf + f1 * g1 - 2.0 * J1, -g3 + f1 * g2, g2 + f1 * g3
            a21, a22, a23 = g3 + f2 * g1, gf + f2 * g2 - 2.0 * J2, -g1 + f2 * g3
            a31, a32, a33 = -g2 + f3 * g1, g1 + f3 * g2, gf + f3 * g3 - 2.0 * J3
            c11, c12, c13 = a22 * a33 - a23 * a32, a23 * a31 - a21 * a33, a21 * a32 - a22 * a31
            det = a11 * c11 + a12 * c12 + a13 * c13
            d1 = (r1 * c11 + r2 * (a13 * a32 - a12 * a33) + r3 * (a12 * a23 - a13 * a22)) / det
            d2 = (r1 * c12 + r2 * (a11 * a33 - a13 * a31) + r3 * (a13 * a21 - a11 * a23)) / det
            d3 = (r1 * c13 + r2 * (a12 * a31 - a11 * a32) + r3 * (a11 * a22 - a12 * a21)) / det
            if max(abs(d1), abs(d2), abs(d3)) <= 2.0 * EPS * fmax:
                break
            f1, f2, f3 = f1 - d1, f2 - d2, f3 - d3
        n2 = f1 * f1 + f2 * f2 + f3 * f3
        c = 2.0 / (1.0 + n2)
        # F = I + c (hat(f) + hat(f)^2), hat(f)^2 = f f^T - |f|^2 I.
        F = [[1.0 + c * (f1 * f1 - n2), c * (-f3 + f1 * f2), c * (f2 + f1 * f3)],
             [c * (f3 + f2 * f1), 1.0 + c * (f2 * f2 - n2), c * (-f1 + f2 * f3)],
             [c * (-f2 + f3 * f1), c * (f1 + f3 * f2), 1.0 + c * (f3 * f3 - n2)]]
        R = [[R[i][0] * F[0][j] + R[i][1] * F[1][j] + R[i][2] * F[2][j] for j in range(3)] for i in range(3)]
        p1, p2, p3 = (F[0][0] * p1 + F[1][0] * p2 + F[2][0] * p3, F[0][1] * p1 + F[1][1] * p2 + F[2][1] * p3,
                      F[0][2] * p1 + F[1][2] * p2 + F[2][2] * p3)
    return np.array(R, dtype=np.float64), np.array([p1, p2, p3], dtype=np.float64)
