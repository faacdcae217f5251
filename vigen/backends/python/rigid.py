# --- vigen/backends/python/rigid.py (hand-written; pasted verbatim into rigid modules) ---
# The trapezoidal-split Lie group variational integrator (docs/math.md section 14), numpy only.
# It reads the module's constants (AGENTS, DIM, STEP, MASSES, INERTIA, EDGE_I, EDGE_J, the _P_*
# tables, the flags) and its kernels (_k_pos_agent, _k_pos_edge, _k_att_edge, _k_torque,
# _k_energy_edge; None where a kernel is zero), all printed above it by vigen.
from collections import namedtuple

import numpy as np

try:
    from vigen.errors import StepFailure
except ImportError:  # the generated module also runs where vigen is not installed

    class StepFailure(ArithmeticError):  # type: ignore[no-redef]
        """A step met a non-finite state or a Newton solve that did not converge."""

        def __init__(self, message, step, iterations=None, residual=None):
            super().__init__(message)
            self.step = step
            self.iterations = iterations
            self.residual = residual


# >>> not pasted: in a generated module, vigen prints these above the pasted part
NAME = "rigid"
AGENTS = DIM = ROT = MOM = 0
STEP = 0.0
NEWTON_TOLERANCE = 1e-12
NEWTON_MAX_ITERATIONS = 50
VELOCITY_FORCES = IMPLICIT_TORQUE = TIME_DEPENDENT = False
MASSES = INERTIA = EDGE_I = EDGE_J = np.zeros(0)
_P_POS_AGENT = _P_POS_EDGE = _P_ATT_EDGE = _P_TORQUE = _P_ENERGY_EDGE = np.zeros((0, 0))
_k_pos_agent = _k_pos_edge = _k_att_edge = _k_torque = _k_energy_edge = None
# <<< not pasted

_EPS = float(np.finfo(np.float64).eps)

State = namedtuple("State", ["t", "q", "p", "R", "Pi"])
State.__doc__ = """One state of the integrator at time ``t``: positions ``q`` and momenta ``p``
(AGENTS, DIM); attitudes ``R`` (AGENTS, 3, 3) in 3-D, angles (AGENTS,) in 2-D; body angular
momenta ``Pi = J Omega`` (AGENTS, 3) in 3-D, (AGENTS,) in 2-D."""


def hat(x):
    """``hat(x) y = x cross y``: ``(..., 3) -> (..., 3, 3)``."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros(x.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -x[..., 2], x[..., 1]
    out[..., 1, 0], out[..., 1, 2] = x[..., 2], -x[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -x[..., 1], x[..., 0]
    return out


def quat_to_matrix(quat):
    """Rotation matrices of quaternions ``[w, x, y, z]`` (normalized first; a norm off 1 by more
    than 1e-6 is a ValueError): ``R = (w^2 - |u|^2) I + 2 u u^T + 2 w hat(u)``,
    ``(..., 4) -> (..., 3, 3)``."""
    qa = np.asarray(quat, dtype=np.float64)
    if qa.shape[-1:] != (4,):
        raise ValueError(f"{NAME}: quaternions have 4 components, got shape {qa.shape}")
    norm = np.linalg.norm(qa, axis=-1, keepdims=True)
    if not np.all(np.abs(norm - 1.0) <= 1e-6):
        raise ValueError(f"{NAME}: quaternions must have unit norm (within 1e-6)")
    qa = qa / norm
    w, u = qa[..., 0], qa[..., 1:]
    uu = u[..., :, None] * u[..., None, :]
    return ((w * w - np.sum(u * u, axis=-1))[..., None, None] * np.eye(3) + 2.0 * uu
            + 2.0 * w[..., None, None] * hat(u))


def matrix_to_quat(R):
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of rotation matrices (Shepperd's pivot on
    the largest of ``1 + tr R`` and ``1 + 2 R_aa - tr R``): ``(..., 3, 3) -> (..., 4)``."""
    Ra = np.asarray(R, dtype=np.float64)
    flat = Ra.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        cand = [1.0 + tr, 1.0 + 2.0 * m[0, 0] - tr, 1.0 + 2.0 * m[1, 1] - tr,
                1.0 + 2.0 * m[2, 2] - tr]
        piv = int(np.argmax(cand))
        big = 0.5 * np.sqrt(cand[piv])
        wx, wy, wz = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
        xy, xz, yz = m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]
        rows = [[4 * big * big, wx, wy, wz], [wx, 4 * big * big, xy, xz],
                [wy, xy, 4 * big * big, yz], [wz, xz, yz, 4 * big * big]]
        qq = np.asarray(rows[piv]) / (4 * big)
        out[k] = (qq if qq[0] >= 0 else -qq) / np.linalg.norm(qq)
    return out.reshape(Ra.shape[:-2] + (4,))


def _at(k):
    """Where a failure happened: ``at step k`` of a trajectory, or ``in step()`` (k = -1)."""
    return f"at step {k}" if k >= 0 else "in step()"


def _next(k):
    """``StepFailure.step``: the index of the state that could not be computed (-1 in step())."""
    return k + 1 if k >= 0 else -1


def _flat(R):
    """Attitudes as the kernels read them: (AGENTS, 9) row-major, or (AGENTS, 1) angles in 2-D."""
    return R.reshape(AGENTS, ROT)


def _mom(x):
    """An angular quantity as (AGENTS, MOM)."""
    return np.asarray(x, dtype=np.float64).reshape(AGENTS, MOM)


def _moments_and_forces(q, R):
    """``(f, M)``: the attitude potential's forces on the positions ``-dU/dq`` (AGENTS, DIM) and
    its body moments (AGENTS, MOM), summed over the edges."""
    f = np.zeros((AGENTS, DIM))
    M = np.zeros((AGENTS, MOM))
    if _k_att_edge is not None and EDGE_I.size:
        Rf = _flat(R)
        Mi, Mj, fi, fj = _k_att_edge(Rf[EDGE_I], Rf[EDGE_J], q[EDGE_I], q[EDGE_J], _P_ATT_EDGE)
        np.add.at(M, EDGE_I, Mi)
        np.add.at(M, EDGE_J, Mj)
        np.add.at(f, EDGE_I, fi)
        np.add.at(f, EDGE_J, fj)
    return f, M


def _position_forces(q, u, t):
    """The spec's position forces at ``(q, u)``: agent and edge terms, (AGENTS, DIM)."""
    f = np.zeros((AGENTS, DIM))
    if _k_pos_agent is not None:
        f += _k_pos_agent(q, u, t, _P_POS_AGENT)[0]
    if _k_pos_edge is not None and EDGE_I.size:
        fi, fj = _k_pos_edge(q[EDGE_I], q[EDGE_J], u[EDGE_I], u[EDGE_J], t, _P_POS_EDGE)[:2]
        np.add.at(f, EDGE_I, fi)
        np.add.at(f, EDGE_J, fj)
    return f


def _position_jacobian(q, u, t):
    """``dF/du`` of :func:`_position_forces`, dense (AGENTS * DIM, AGENTS * DIM), from
    :func:`_position_blocks`."""
    n = DIM
    agent, edge = _position_blocks(q, u, t)
    J = np.zeros((AGENTS, n, AGENTS, n))
    idx = np.arange(AGENTS)
    J[idx, :, idx, :] += agent
    if edge:
        pairs = ((EDGE_I, EDGE_I), (EDGE_I, EDGE_J), (EDGE_J, EDGE_I), (EDGE_J, EDGE_J))
        for (a, b), blk in zip(pairs, edge):
            np.add.at(J, (a, slice(None), b), blk)
    return J.reshape(AGENTS * n, AGENTS * n)


DENSE_MAX = 600
"""Largest AGENTS * DIM whose position Newton matrix is formed dense and factored; above it the
matrix is applied block by block and solved by BiCGSTAB (the dense matrix of 10^4 agents in 3-D
would take 7 GB)."""


def _position_blocks(q, u, t):
    """The blocks of ``dF/du``: per agent (AGENTS, DIM, DIM), per edge the four (E, DIM, DIM)."""
    n = DIM
    agent = np.zeros((AGENTS, n, n))
    if _k_pos_agent is not None:
        agent += _k_pos_agent(q, u, t, _P_POS_AGENT)[1].reshape(AGENTS, n, n)
    edge = ()
    if _k_pos_edge is not None and EDGE_I.size:
        blocks = _k_pos_edge(q[EDGE_I], q[EDGE_J], u[EDGE_I], u[EDGE_J], t, _P_POS_EDGE)[2:]
        edge = tuple(b.reshape(-1, n, n) for b in blocks)
    return agent, edge


def _newton_solve(q, u, t, G):
    """``x`` with ``(diag(m) - h/2 dF/du) x = G``: dense LU up to :data:`DENSE_MAX` unknowns, else
    BiCGSTAB on the blocks with the block-diagonal part as preconditioner (to 1e-14 relative; the
    outer Newton checks the true residual, so an inexact solve costs iterations, not accuracy)."""
    h = STEP
    if AGENTS * DIM <= DENSE_MAX:
        jac = np.diag(np.repeat(MASSES, DIM)) - 0.5 * h * _position_jacobian(q, u, t)
        return np.linalg.solve(jac, G.reshape(-1)).reshape(AGENTS, DIM)
    agent, edge = _position_blocks(q, u, t)
    diag = np.eye(DIM) * MASSES[:, None, None] - 0.5 * h * agent
    if edge:
        np.add.at(diag, EDGE_I, -0.5 * h * edge[0])
        np.add.at(diag, EDGE_J, -0.5 * h * edge[3])
    inv = np.linalg.inv(diag)

    def apply(x):
        y = MASSES[:, None] * x - 0.5 * h * np.einsum("sab,sb->sa", agent, x)
        if edge:
            xi, xj = x[EDGE_I], x[EDGE_J]
            np.add.at(y, EDGE_I, -0.5 * h * (np.einsum("eab,eb->ea", edge[0], xi)
                                             + np.einsum("eab,eb->ea", edge[1], xj)))
            np.add.at(y, EDGE_J, -0.5 * h * (np.einsum("eab,eb->ea", edge[2], xi)
                                             + np.einsum("eab,eb->ea", edge[3], xj)))
        return y

    def precondition(x):
        return np.einsum("sab,sb->sa", inv, x)

    x = precondition(G)
    r = G - apply(x)
    r0 = r.copy()
    rho = alpha = omega = 1.0
    v = pv = np.zeros_like(G)
    target = 1e-14 * float(np.max(np.abs(G)))
    for _ in range(200):
        if float(np.max(np.abs(r))) <= target:
            break
        rho_new = float(np.sum(r0 * r))
        if rho_new == 0.0:
            break
        beta = (rho_new / rho) * (alpha / omega)
        pv = r + beta * (pv - omega * v)
        y = precondition(pv)
        v = apply(y)
        alpha = rho_new / float(np.sum(r0 * v))
        s = r - alpha * v
        z = precondition(s)
        w = apply(z)
        ww = float(np.sum(w * w))
        omega = float(np.sum(w * s)) / ww if ww > 0.0 else 0.0
        x = x + alpha * y + omega * z
        r = s - omega * w
        rho = rho_new
        if omega == 0.0:
            break
    return x


def _torque(R, W, t):
    """``(tau, dtau/dOmega)``: the body torque (AGENTS, MOM), its Jacobian (AGENTS, MOM, MOM)."""
    if _k_torque is None:
        return np.zeros((AGENTS, MOM)), np.zeros((AGENTS, MOM, MOM))
    tau, dtau = _k_torque(_flat(R), W, t, _P_TORQUE)
    return tau, dtau.reshape(AGENTS, MOM, MOM)


def _forcing(t, q, R, Pi):
    """``(f_k, M_k)`` at a state: the attitude potential's forces on the positions and the moment
    ``M_k`` = potential moment + body torque at ``(R_k, Omega_k = J^-1 Pi_k, t_k)``."""
    f, M = _moments_and_forces(q, R)
    return f, M + _torque(R, Pi / INERTIA, t)[0]


def _solve_positions(k, t, q, p, fatt):
    """Chord velocity ``u`` of ``m u = p_k + h/2 (f_att(q_k, R_k) + F(q_k, u, t_k))``: closed form
    when the forces do not depend on the velocity, else Newton with the exact Jacobian
    ``diag(m) - h/2 dF/du``, to ``max|G| <= tol (1 + max|p|)`` (and at least one update)."""
    h = STEP
    m = MASSES[:, None]
    if not VELOCITY_FORCES:
        return (p + 0.5 * h * (fatt + _position_forces(q, np.zeros_like(q), t))) / m
    u = p / m
    bound = NEWTON_TOLERANCE * (1.0 + float(np.max(np.abs(p))))
    res = np.inf
    for it in range(NEWTON_MAX_ITERATIONS + 1):
        G = m * u - p - 0.5 * h * (fatt + _position_forces(q, u, t))
        res = float(np.max(np.abs(G)))
        if not np.isfinite(res):
            break
        if it > 0 and res <= bound:
            return u
        if it == NEWTON_MAX_ITERATIONS:
            break
        try:
            u = u - _newton_solve(q, u, t, G)
        except np.linalg.LinAlgError:  # a singular Newton matrix: reported as not converged
            break
    raise StepFailure(f"{NAME}: the position step's Newton solve did not converge in "
                      f"{NEWTON_MAX_ITERATIONS} iterations {_at(k)} (residual {res:.3e}); "
                      "raise discretization.newton.max_iterations or take a smaller step",
                      step=_next(k),
                      iterations=NEWTON_MAX_ITERATIONS, residual=res)


def _cayley(k, g):
    """``f`` with ``phi(f) = g + g x f + f (g . f) - 2 J f = 0`` per agent, by Newton from
    ``J^-1 g / 2`` (Lee, Leok and McClamroch's equation in Cayley coordinates, docs/math.md 14),
    until ``|phi| <= 16 eps (|g| (1 + |f| + |f|^2) + 2 |J f|)`` or the update is below
    ``2 eps |f|``."""
    twoJ = 2.0 * INERTIA
    base = hat(g)
    idx = np.arange(3)
    base[:, idx, idx] -= twoJ
    gmax = np.max(np.abs(g), axis=1)
    f = g / twoJ
    done = np.zeros(AGENTS, dtype=bool)
    for it in range(NEWTON_MAX_ITERATIONS + 1):
        gf = np.sum(g * f, axis=1)
        r = np.einsum("sab,sb->sa", base, f) + g + f * gf[:, None]
        fmax = np.max(np.abs(f), axis=1)
        scale = gmax * (1.0 + fmax + fmax * fmax) + np.max(np.abs(twoJ * f), axis=1)
        done |= np.max(np.abs(r), axis=1) <= 16.0 * _EPS * scale
        if done.all():
            return f
        if it == NEWTON_MAX_ITERATIONS or not np.all(np.isfinite(r)):
            break
        jac = base + gf[:, None, None] * np.eye(3) + f[:, :, None] * g[:, None, :]
        try:
            step = np.linalg.solve(jac, r[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        small = np.max(np.abs(step), axis=1) <= 2.0 * _EPS * fmax
        f = np.where(done[:, None], f, f - step)
        done |= small
    bad = int(np.flatnonzero(~done)[0])
    raise StepFailure(f"{NAME}: the attitude step (Cayley Newton) of agent {bad} did not "
                      f"converge in {NEWTON_MAX_ITERATIONS} iterations {_at(k)} "
                      "(|h Pi + h^2/2 M| = "
                      f"{float(gmax[bad]):.3e}); take a smaller step", step=_next(k),
                      iterations=NEWTON_MAX_ITERATIONS)


def _cayley_matrix(f):
    """``F = I + 2/(1 + f.f) (hat(f) + hat(f)^2)``: a rotation for every ``f``."""
    fh = hat(f)
    c = 2.0 / (1.0 + np.sum(f * f, axis=1))
    return np.eye(3) + c[:, None, None] * (fh + fh @ fh)


def _end_momentum(k, b, R1, t1):
    """``Pi_{k+1} = b + h/2 tau(R_{k+1}, J^-1 Pi_{k+1}, t_{k+1})``: explicit when the torque
    does not depend on Omega, else Newton with the exact Jacobian ``I - h/2 dtau/dOmega J^-1``
    per agent."""
    h = STEP
    if not IMPLICIT_TORQUE:
        return b + 0.5 * h * _torque(R1, b / INERTIA, t1)[0]
    Pi = b.copy()
    eye = np.eye(MOM)
    res = np.inf
    for it in range(NEWTON_MAX_ITERATIONS + 1):
        tau, dtau = _torque(R1, Pi / INERTIA, t1)
        r = Pi - b - 0.5 * h * tau
        scale = np.abs(Pi) + np.abs(b) + 0.5 * h * np.abs(tau)
        res = float(np.max(np.abs(r)))
        if not np.isfinite(res):
            break
        if it > 0 and np.all(np.abs(r) <= max(NEWTON_TOLERANCE, 16.0 * _EPS) * (1.0 + scale)):
            return Pi
        if it == NEWTON_MAX_ITERATIONS:
            break
        jac = eye - 0.5 * h * dtau / INERTIA[:, None, :]
        try:
            Pi = Pi - np.linalg.solve(jac, r[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular Newton matrix: reported as not converged
            break
    raise StepFailure(f"{NAME}: the end torque's Newton solve did not converge in "
                      f"{NEWTON_MAX_ITERATIONS} iterations {_at(k)} (residual {res:.3e})",
                      step=_next(k),
                      iterations=NEWTON_MAX_ITERATIONS, residual=res)


def _advance(k, st, f0, M0):
    """One step from ``st`` with its forcing ``(f_k, M_k)``; returns the new state and its forcing.

    1. ``g = h Pi_k + h^2/2 M_k``; 3-D: ``F_k`` from the Cayley Newton, 2-D:
       ``dtheta = arcsin(g/J)``;
    2. ``R_{k+1} = R_k F_k`` (never re-projected);
    3. ``m u = p_k + h/2 (f_k + F(q_k, u))``, ``q_{k+1} = q_k + h u``,
       ``p_{k+1} = m u + h/2 (f_{k+1} + F(q_{k+1}, u))``;
    4. ``Pi_{k+1} = F_k^T (Pi_k + h/2 M_k) + h/2 M_{k+1}``, ``M_{k+1}`` at ``Omega_{k+1}``.
    """
    h = STEP
    t, q, p, R, Pi = st
    t1 = t + h
    g = h * Pi + 0.5 * h * h * M0
    if DIM == 3:
        F = _cayley_matrix(_cayley(k, g))
        R1 = R @ F
        rotated = np.einsum("sba,sb->sa", F, Pi + 0.5 * h * M0)
    else:
        x = g[:, 0] / INERTIA[:, 0]
        if not np.all(np.abs(x) < 1.0):
            bad = int(np.flatnonzero(~(np.abs(x) < 1.0))[0])
            raise StepFailure(f"{NAME}: the attitude step of agent {bad} has no solution "
                              f"{_at(k)}: |h pi + h^2/2 M| / J = {abs(float(x[bad])):.3e} >= 1; "
                              "take a smaller step", step=_next(k))
        R1 = R + np.arcsin(x).reshape(R.shape)
        rotated = Pi + 0.5 * h * M0
    u = _solve_positions(k, t, q, p, f0)
    q1 = q + h * u
    f1, Mp1 = _moments_and_forces(q1, R1)
    p1 = MASSES[:, None] * u + 0.5 * h * (f1 + _position_forces(q1, u, t1))
    Pi1 = _end_momentum(k, rotated + 0.5 * h * Mp1, R1, t1)
    M1 = Mp1 + _torque(R1, Pi1 / INERTIA, t1)[0]
    new = State(t1, q1, p1, R1, Pi1)
    if not all(np.all(np.isfinite(x)) for x in (q1, p1, R1, Pi1)):
        where = f"at step {k + 1}" if k >= 0 else "in step()"
        raise StepFailure(f"{NAME}: non-finite state {where}", step=_next(k))
    return new, f1, M1


def _array(x, shape, what):
    """``x`` as float64 of ``shape`` (2-D angles: the trailing axis of one may be left out)."""
    a = np.array(x, dtype=np.float64)
    one = shape[-1:] == (1,) and a.shape == tuple(shape[:-1])
    if a.shape != tuple(shape) and not one:
        raise ValueError(f"{NAME}: {what} has shape {a.shape}; expected {tuple(shape)}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{NAME}: {what} is not finite")
    return a


def _attitudes(attitudes):
    """Attitudes as the state keeps them: 3-D matrices (AGENTS, 3, 3) from matrices or quaternions
    (AGENTS, 4); 2-D angles (AGENTS,). None: the identity."""
    if attitudes is None:
        return np.tile(np.eye(3), (AGENTS, 1, 1)) if DIM == 3 else np.zeros((AGENTS, 1))
    a = np.asarray(attitudes, dtype=np.float64)
    if DIM == 2:
        return _array(a, (AGENTS, 1), "attitudes (one angle per agent)")
    if a.shape == (AGENTS, 4):
        return quat_to_matrix(_array(a, (AGENTS, 4), "attitudes (quaternions)"))
    return _rotations(_array(a, (AGENTS, 3, 3), "attitudes (rotation matrices or quaternions)"))


def _rotations(R):
    """``R`` itself when every agent's attitude is a rotation (``|R^T R - I| <= 1e-10``, det > 0),
    else ValueError: the scheme keeps rotations, it does not make them."""
    err = np.max(np.abs(np.einsum("sba,sbc->sac", R, R) - np.eye(3)))
    if not err <= 1e-10 or not np.all(np.linalg.det(R) > 0):
        raise ValueError(f"{NAME}: attitudes are not rotation matrices (|R^T R - I| = {err:.1e}); "
                         "expected orthogonal matrices with determinant 1, or unit quaternions "
                         "[w, x, y, z]")
    return R


def _public(st):
    """The state as the API shows it (2-D: angles and angular momenta as (AGENTS,))."""
    if DIM == 3:
        return st
    lead = np.shape(st.q)[:-2]
    return State(st.t, st.q, st.p, st.R.reshape(lead + (AGENTS,)), st.Pi.reshape(lead + (AGENTS,)))


def _inner(st):
    if not isinstance(st, State):
        st = State(*st)
    t = float(st.t)
    q = _array(st.q, (AGENTS, DIM), "q")
    p = _array(st.p, (AGENTS, DIM), "p")
    R = _array(st.R, (AGENTS, 3, 3) if DIM == 3 else (AGENTS, 1), "R")
    if DIM == 3:
        R = _rotations(R)
    Pi = _array(st.Pi, (AGENTS, MOM), "Pi")
    if not np.isfinite(t):
        raise ValueError(f"{NAME}: t = {t!r} is not finite")
    return State(t, q, p, R, Pi)


def start(q0, v0, attitudes=None, angular_velocities=None, t0=0.0):
    """The initial state: ``p_0 = m v_0``, ``Pi_0 = J Omega_0`` (body frame), ``R_0`` from matrices
    or unit quaternions ``[w, x, y, z]`` (angles in 2-D); None: the identity and zero."""
    q = _array(q0, (AGENTS, DIM), "q0")
    v = _array(v0, (AGENTS, DIM), "v0")
    W = (np.zeros((AGENTS, MOM)) if angular_velocities is None
         else _array(angular_velocities, (AGENTS, MOM), "angular_velocities"))
    t0 = float(t0)
    if not np.isfinite(t0):
        raise ValueError(f"{NAME}: t0 = {t0!r} is not finite")
    st = State(t0, q, MASSES[:, None] * v, _attitudes(attitudes), INERTIA * W)
    return _public(st)


def step(state):
    """The state one step ``STEP`` later (docs/math.md section 14): a ``State(t, q, p, R, Pi)``."""
    st = _inner(state)
    f0, M0 = _forcing(st.t, st.q, st.R, st.Pi)
    return _public(_advance(-1, st, f0, M0)[0])


def trajectory(q0, v0, steps, attitudes=None, angular_velocities=None, t0=0.0):
    """Every state ``k = 0..steps``, stacked: a ``State`` of arrays, leading axis ``steps + 1``."""
    if isinstance(steps, (bool, np.bool_)) or not isinstance(steps, (int, np.integer)):
        raise TypeError(f"{NAME}: steps must be an integer, got {steps!r}")
    steps = int(steps)
    if not 0 <= steps < 2**31:
        raise ValueError(f"{NAME}: steps must be in 0 .. 2^31 - 1, got {steps}")
    st = _inner(start(q0, v0, attitudes, angular_velocities, t0))
    out = [st]
    f, M = _forcing(st.t, st.q, st.R, st.Pi)
    for k in range(steps):
        st, f, M = _advance(k, st, f, M)
        out.append(st)
    stacked = (np.stack([s[m] for s in out]) for m in range(1, 5))
    return _public(State(np.array([s.t for s in out]), *stacked))


def simulate(q0, v0, steps, attitudes=None, angular_velocities=None, t0=0.0):
    """``(positions, attitudes)``: positions (steps + 1, AGENTS, DIM); attitudes
    (steps + 1, AGENTS, 3, 3) rotation matrices in 3-D, angles (steps + 1, AGENTS) in 2-D."""
    tr = trajectory(q0, v0, steps, attitudes, angular_velocities, t0)
    return tr.q, tr.R


def _rows(st):
    """``(q, p, R, Pi)`` with a leading batch axis, as (B, AGENTS, ...)."""
    q = np.asarray(st.q, dtype=np.float64)
    single = q.ndim == 2
    shape_R = (AGENTS, 3, 3) if DIM == 3 else (AGENTS,)
    parts = [np.asarray(x, dtype=np.float64).reshape((-1,) + s)
             for x, s in ((st.q, (AGENTS, DIM)), (st.p, (AGENTS, DIM)), (st.R, shape_R),
                          (st.Pi, (AGENTS, MOM) if DIM == 3 else (AGENTS,)))]
    return single, parts


def momentum(state):
    """Total linear momentum ``sum_i p_i`` (DIM,); with a leading time axis, one row per state."""
    single, (q, p, R, Pi) = _rows(state)
    out = p.sum(axis=1)
    return out[0] if single else out


def angular_momentum(state):
    """Total spatial angular momentum: 3-D ``sum_i (q_i x p_i + R_i Pi_i)`` (3,); 2-D the scalar
    ``sum_i (q_i x p_i) + pi_i`` as (1,); with a leading time axis, one row per state."""
    single, (q, p, R, Pi) = _rows(state)
    if DIM == 3:
        out = np.cross(q, p).sum(axis=1) + np.einsum("bsac,bsc->ba", R, Pi)
    else:
        out = (q[..., 0] * p[..., 1] - q[..., 1] * p[..., 0] + Pi).sum(axis=1)[:, None]
    return out[0] if single else out


def energy(state):
    """``sum |p_i|^2/(2 m_i) + sum 1/2 Omega_i . J_i Omega_i + sum_e (V_e + U_e)``; a float, or one
    per state with a leading time axis."""
    single, (q, p, R, Pi) = _rows(state)
    Pm = Pi.reshape(Pi.shape[0], AGENTS, MOM)
    kin = (np.sum(p * p / (2.0 * MASSES[None, :, None]), axis=(1, 2))
           + np.sum(0.5 * Pm * Pm / INERTIA[None], axis=(1, 2)))
    pot = np.zeros(q.shape[0])
    if _k_energy_edge is not None and EDGE_I.size:
        for b in range(q.shape[0]):
            Rf = R[b].reshape(AGENTS, ROT)
            V = _k_energy_edge(q[b][EDGE_I], q[b][EDGE_J], Rf[EDGE_I], Rf[EDGE_J], _P_ENERGY_EDGE)
            pot[b] = float(np.sum(V[0]))
    out = kin + pot
    return float(out[0]) if single else out


def orthogonality_error(R):
    """``max |R^T R - I|`` over the agents (and states): how far attitudes are off SO(3); 0 in
    2-D, where attitudes are angles."""
    if DIM == 2:
        return 0.0
    Ra = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    return float(np.max(np.abs(np.einsum("sba,sbc->sac", Ra, Ra) - np.eye(3))))
