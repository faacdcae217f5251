"""Extended Kalman filters on the variational integrator, and the same filter with RK4.

``vigen estimate SPEC -o OUT`` and :func:`estimate` (docs/estimation.md). Notation:
``s`` agents in ``R^n``, ``N = s n``, arrays agent-major, ``h`` the spec's step,
``t_k = k h``.

**The VI filter** (:class:`VIFilter`). The integrator is a two-step map, so its state is
``x_k = (q_{k-1}, q_k)`` (``2N``). Prediction: ``q_{k+1} = Phi(q_{k-1}, q_k)`` (the
stepper's step) with

    F_k = [[0, I], [J_prev, J_cur]],    J = stepper.jacobian(q_{k-1}, q_k),

exact by the implicit function theorem. Process noise: a random impulse
``xi_k ~ N(0, Sigma_xi)`` added to the momentum balance at ``t_k``,
``p^-(q_k, q_{k+1}) = p^+(q_{k-1}, q_k) + xi_k``; it enters ``q_{k+1}`` through
``dq_{k+1}/dxi = B^{-1}`` (``J.impulse``), so ``G = [0; B^{-1}]`` and
``Q_k = G Sigma_xi G^T``. ``Sigma_xi = diag(m_i^2 sigma_a^2 h)``: the impulse of a white
acceleration noise of intensity ``sigma_a^2`` over the dual cell ``[t_k - h/2, t_k + h/2]``,
the same disturbance the RK4 filter models. Each impulse enters one step only, so the
noise is white in the filter's state. Start: ``x_1 = (q0_hat, start(q0_hat, v0_hat))``,
``P_1 = T P_0 T^T``, ``T = [[I, 0], [dq_1/dq_0, dq_1/dv_0]]`` (``stepper.start_jacobian``).

**The RK4 filter** (:class:`RK4Filter`). State ``y_k = (q_k, v_k)``, prediction one
classical RK4 step of the continuous model, ``F_k`` its exact tangent map
(:func:`vigen.estimation_models.rk4_tangent`), and the standard discretization of a white
acceleration noise, ``Q = sigma_a^2 [[h^3/3, h^2/2], [h^2/2, h]] (x) I_N``.

**Updates** (the same code for both, :func:`ekf_update`): measurements at every
``t_k``, ``k = 1..K`` (:class:`MeasurementModel`: positions, relative positions or
distances per edge, plus the positions of anchor agents), noise ``N(0, sigma^2 I)``.

**The decentralized filter** (:class:`DecentralizedVIFilter`, explicit-local schemes):
one small VI filter per agent over itself and its neighbours, predicted with
``stepper.agent_step``, updated with the measurements that agent takes.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from .errors import StepFailure, UserError, VigenError
from .estimation_models import Dynamics, dynamics_for, rk4_tangent
from .spec_model import Spec

Array = NDArray[np.float64]
Index = NDArray[np.intp]

from .estimation_options import (  # noqa: E402  (the command line reads them without this module)
    DEFAULT_NOISE,
    DEFAULT_PROCESS_NOISE,
    DEFAULT_Q0_SIGMA,
    DEFAULT_UNSEEN_NOISE,
    DEFAULT_V0_SIGMA,
    FILTERS,
    MEASURES,
    OUTPUT_FILES,
)

# ------------------------------------------------------------------ measurements


@dataclass(frozen=True, eq=False)
class MeasurementModel:
    """``y_k = g(q_k) + eta_k``, ``eta_k ~ N(0, sigma^2 I)``, with the Jacobian ``dg/dq``.

    The vector ``g(q)`` is the measurement of ``kind`` followed by the anchors' positions:

    - ``positions``: ``q_i`` of every agent (``N`` values, agent-major);
    - ``relative``: ``q_a - q_b`` per edge ``e = (a, b)`` (``E n`` values, edge-major);
      ``dg_e/dq_a = I``, ``dg_e/dq_b = -I``;
    - ``distances``: ``|q_a - q_b|`` per edge (``E`` values);
      ``dg_e/dq_a = u_e^T``, ``dg_e/dq_b = -u_e^T``, ``u_e = (q_a - q_b)/|q_a - q_b|``;
    - then ``q_i`` of each anchor ``i`` in ``anchors`` (``n`` values each).
    """

    kind: str
    agents: int
    dim: int
    edges: Index
    anchors: tuple[int, ...]
    sigma: float
    _H: Array = field(init=False, repr=False)
    _rows: Index = field(init=False, repr=False)
    _cols_a: Index = field(init=False, repr=False)
    _cols_b: Index = field(init=False, repr=False)
    _anchor_index: Index = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in MEASURES:
            raise ValueError(f"measure: {self.kind!r}; expected one of {', '.join(MEASURES)}")
        n, N = self.dim, self.agents * self.dim
        E = self.edges.shape[0]
        anchor = np.zeros((len(self.anchors) * n, N))
        for k, i in enumerate(self.anchors):
            anchor[k * n:(k + 1) * n, i * n:(i + 1) * n] = np.eye(n)
        if self.kind == "positions":
            main = np.eye(N)
        elif self.kind == "relative":
            main = np.zeros((E * n, N))
            for e, (a, b) in enumerate(self.edges):
                main[e * n:(e + 1) * n, a * n:(a + 1) * n] = np.eye(n)
                main[e * n:(e + 1) * n, b * n:(b + 1) * n] = -np.eye(n)
        else:
            main = np.zeros((E, N))
        object.__setattr__(self, "_H", np.vstack([main, anchor]))
        # distances: the places of u_e and -u_e in H (rows e, columns of a and of b)
        ar = np.arange(n)
        object.__setattr__(self, "_rows", np.repeat(np.arange(E, dtype=np.intp), n))
        object.__setattr__(self, "_cols_a", (self.edges[:, :1] * n + ar).ravel())
        object.__setattr__(self, "_cols_b", (self.edges[:, 1:] * n + ar).ravel())
        object.__setattr__(self, "_anchor_index", np.array(self.anchors, dtype=np.intp))

    @property
    def size(self) -> int:
        """The number of measured values per time step."""
        return int(self._H.shape[0])

    @property
    def main_size(self) -> int:
        """The number of values of ``kind`` (before the anchors')."""
        return self.size - len(self.anchors) * self.dim

    def __call__(self, q: Array) -> Array:
        """``g(q)`` for positions ``q`` of shape ``(s, n)``."""
        if self.kind != "distances":
            return np.asarray(self._H @ q.ravel())
        r = q[self.edges[:, 0]] - q[self.edges[:, 1]]
        return np.concatenate([np.sqrt((r * r).sum(axis=1)), q[self._anchor_index].ravel()])

    def jacobian(self, q: Array) -> Array:
        """``dg/dq``, shape ``(size, N)`` (constant unless ``kind`` is ``distances``)."""
        return self.linearize(q)[1]

    def linearize(self, q: Array) -> tuple[Array, Array]:
        """``(g(q), dg/dq)`` at once (the edge vectors are computed once)."""
        if self.kind != "distances":
            return np.asarray(self._H @ q.ravel()), self._H
        r = q[self.edges[:, 0]] - q[self.edges[:, 1]]
        d = np.sqrt((r * r).sum(axis=1))
        u = (r / d[:, None]).ravel()
        H = self._H.copy()
        H[self._rows, self._cols_a] = u
        H[self._rows, self._cols_b] = -u
        return np.concatenate([d, q[self._anchor_index].ravel()]), H

    def rows_of(self, agent: int) -> Index:
        """The rows of ``g`` agent ``agent`` measures itself: its edges' values (or, for
        ``positions``, its own position) and its own position if it is an anchor."""
        n = self.dim
        rows: list[int] = []
        if self.kind == "positions":
            rows += range(agent * n, (agent + 1) * n)
        else:
            per = n if self.kind == "relative" else 1
            for e, (a, b) in enumerate(self.edges):
                if agent in (a, b):
                    rows += range(e * per, (e + 1) * per)
        if agent in self.anchors:
            k = self.anchors.index(agent)
            rows += range(self.main_size + k * n, self.main_size + (k + 1) * n)
        return np.array(rows, dtype=np.intp)

    def observability_rank(self, q: Array) -> int:
        """The rank of ``dg/dq`` at ``q``: ``N`` when one set of measurements fixes every
        position to first order (directions outside its row space are seen only through the
        dynamics, if at all); 0 where the Jacobian is not finite (coinciding agents)."""
        with np.errstate(all="ignore"):
            jac = self.jacobian(q)
        return int(np.linalg.matrix_rank(jac)) if np.isfinite(jac).all() else 0


def default_anchors(kind: str, dim: int) -> tuple[int, ...]:
    """No anchor for ``positions``, agent 0 for ``relative`` (a common translation is not
    seen), agents ``0 .. n-1`` for ``distances`` (translations, rotations and reflections
    are not seen)."""
    return {"positions": (), "relative": (0,), "distances": tuple(range(dim))}[kind]


def unobservable(kind: str, anchors: Sequence[int], q: Array) -> str | None:
    """What the measurements of ``kind`` with these anchors cannot see, for positions ``q``
    (``(s, n)``; the anchors' placement decides): None when they see everything."""
    n = q.shape[1]
    if kind == "positions" or (kind == "relative" and anchors):
        return None
    if kind == "relative":
        return "a common translation of all agents (relative positions do not change under it)"
    if not anchors:
        return "translations, rotations and reflections of the whole formation (distances do not change)"
    spread = q[list(anchors)] - q[anchors[0]]
    rank = int(np.linalg.matrix_rank(spread, tol=1e-9 * max(1.0, float(np.max(np.abs(q))))))
    if rank >= n - 1:
        return None
    if rank == 0:
        return "rotations about the anchor agent (and reflections through it)"
    span = "line" if rank == 1 else f"{rank}-dimensional plane"
    why = f", which span only a {span}" if len(anchors) > rank + 1 else ""
    return (f"rotations about the {span} through the anchor agents{why} (in {n}-D the anchors must span "
            f"{n - 1} dimensions)")


# ------------------------------------------------------------------- the update


def ekf_update(x: Array, P: Array, lo: int, y: Array, g: Array, H: Array, var: float) -> tuple[Array, Array]:
    """The EKF update of ``(x, P)`` by ``y = g(q) + eta``, ``eta ~ N(0, var I)``, where the
    positions ``q`` are ``x[lo:lo + N]``, ``g`` is ``g(q)`` and ``H = dg/dq`` there (``(m, N)``):

        S = H P_qq H^T + var I,   K = P H_q^T S^{-1},   x += K (y - g(q)),
        P = (I - K H) P (I - K H)^T + var K K^T   (Joseph form)

    (``P`` symmetrized). Returns the new ``(x, P)``.
    """
    N = H.shape[1]
    pht = P[:, lo:lo + N] @ H.T  # (D, m)
    S = H @ pht[lo:lo + N]
    S.flat[::S.shape[0] + 1] += var
    from scipy.linalg.lapack import dposv  # S is symmetric positive definite: Cholesky (numpy's solve
    # costs five times as much at these sizes)

    _, kt, info = dposv(S, pht.T)
    if info != 0:
        raise np.linalg.LinAlgError(f"the innovation matrix is not positive definite (LAPACK dposv info {info})")
    K = kt.T
    x = x + K @ (y - g)
    # Joseph form, P = (I - K H) P (I - K H)^T + var K K^T: symmetric positive semidefinite
    # whatever the round-off, where P - K S K^T can lose definiteness when S is nearly singular
    # (distances: more values than directions they see).
    A = -K @ np.concatenate((np.zeros((H.shape[0], lo)), H, np.zeros((H.shape[0], P.shape[0] - lo - N))), axis=1)
    A.flat[::A.shape[0] + 1] += 1.0
    P = A @ P @ A.T + var * (K @ K.T)
    P = 0.5 * (P + P.T)
    return x, P


# -------------------------------------------------------------------- the filters


class JacobianStepper(Protocol):
    """What the VI filter needs of a loaded stepper: `jacobian` and `start_jacobian` (docs/math.md section 9)."""

    AGENTS: int
    DIM: int

    def jacobian(self, q_prev: Array, q: Array) -> Any: ...

    def start_jacobian(self, q0: Array, v0: Array) -> Any: ...


@dataclass
class FilterRun:
    """One filter's run: ``estimate`` (K+1, s, n) with ``estimate[0] = q0_hat``; ``spread``
    (K+1,): ``sqrt(trace P_qq / s)``, the filter's own predicted RMS position error; the
    wall time of the loop (predictions and updates) in ``seconds``; ``failed_step``: the
    step at which the filter stopped (a non-finite state or a step failure), or None;
    ``relative`` (K+1, E, n): the filter's own estimate of ``q_a - q_b`` per edge when it is
    not the difference of ``estimate``'s rows (the decentralized filter), else None."""

    estimate: Array
    spread: Array
    seconds: float
    failed_step: int | None = None
    failure: str | None = None
    relative: Array | None = None


class VIFilter:
    """The EKF on the stepper, state ``x = (q_{k-1}, q_k)`` (see the module docstring)."""

    def __init__(self, stepper: JacobianStepper, masses: Array, h: float, sigma_a: float,
                 meas: MeasurementModel) -> None:
        self.stepper = stepper
        self.s, self.n = int(stepper.AGENTS), int(stepper.DIM)
        self.N = self.s * self.n
        self.meas = meas
        self.var = meas.sigma ** 2
        # Sigma_xi = diag(m_i^2 sigma_a^2 h), per coordinate
        self.sigma_xi = np.repeat(np.asarray(masses, dtype=np.float64) ** 2 * sigma_a ** 2 * h, self.n)
        self.x = np.zeros(2 * self.N)
        self.P = np.zeros((2 * self.N, 2 * self.N))

    def initialize(self, q0: Array, v0: Array, P0: Array) -> None:
        """``x_1 = (q0, start(q0, v0))``, ``P_1 = T P0 T^T``; ``P0`` is the covariance of ``(q0, v0)``."""
        N = self.N
        S = self.stepper.start_jacobian(q0, v0)
        T = np.zeros((2 * N, 2 * N))
        T[:N, :N] = np.eye(N)
        T[N:, :N] = S[0]
        T[N:, N:] = S[1]
        self.x = np.concatenate([np.asarray(q0, dtype=np.float64).ravel(), np.asarray(S.q_next).ravel()])
        self.P = T @ P0 @ T.T

    def predict(self) -> None:
        """``x <- (q_k, Phi(q_{k-1}, q_k))``, ``P <- F P F^T + G Sigma_xi G^T``."""
        N, shape = self.N, (self.s, self.n)
        J = self.stepper.jacobian(self.x[:N].reshape(shape), self.x[N:].reshape(shape))
        R = np.hstack([J[0], J[1]])  # (N, 2N): the bottom rows of F
        P = self.P
        RP = R @ P
        new = np.empty_like(P)
        new[:N, :N] = P[N:, N:]
        new[N:, :N] = RP[:, N:]
        new[:N, N:] = RP[:, N:].T
        bi = np.asarray(J.impulse)
        new[N:, N:] = RP @ R.T + (bi * self.sigma_xi) @ bi.T
        self.P = new
        self.x = np.concatenate([self.x[N:], np.asarray(J.q_next).ravel()])

    def update(self, y: Array) -> None:
        N = self.N
        q = self.x[N:].reshape(self.s, self.n)
        g, H = self.meas.linearize(q)
        self.x, self.P = ekf_update(self.x, self.P, N, y, g, H, self.var)

    @property
    def position(self) -> Array:
        return self.x[self.N:].reshape(self.s, self.n)

    @property
    def position_covariance(self) -> Array:
        return self.P[self.N:, self.N:]


class RK4Filter:
    """The EKF with one RK4 step of the continuous model as prediction, state ``(q_k, v_k)``."""

    def __init__(self, dyn: Dynamics, h: float, sigma_a: float, meas: MeasurementModel) -> None:
        self.dyn = dyn
        self.s, self.n = dyn.s, dyn.n
        self.N = self.s * self.n
        self.h = h
        self.meas = meas
        self.var = meas.sigma ** 2
        N = self.N
        q = sigma_a ** 2 * np.array([[h ** 3 / 3, h ** 2 / 2], [h ** 2 / 2, h]])
        self.Q = np.kron(q, np.eye(N))
        self.x = np.zeros(2 * N)
        self.P = np.zeros((2 * N, 2 * N))

    def initialize(self, q0: Array, v0: Array, P0: Array) -> None:
        """``(q_0, v_0) = (q0, v0)`` with covariance ``P0``, then one prediction: the filter is at ``t_1``."""
        self.x = np.concatenate([np.asarray(q0, dtype=np.float64).ravel(), np.asarray(v0, dtype=np.float64).ravel()])
        self.P = np.array(P0, dtype=np.float64)
        self.predict()

    def predict(self) -> None:
        N, shape = self.N, (self.s, self.n)
        st = rk4_tangent(self.dyn, self.h, self.x[:N].reshape(shape), self.x[N:].reshape(shape))
        self.x = np.concatenate([st.q.ravel(), st.v.ravel()])
        self.P = st.phi @ self.P @ st.phi.T + self.Q
        if not np.all(np.isfinite(self.x)):
            raise StepFailure("RK4 prediction: non-finite state", step=-1)

    def update(self, y: Array) -> None:
        q = self.x[:self.N].reshape(self.s, self.n)
        g, H = self.meas.linearize(q)
        self.x, self.P = ekf_update(self.x, self.P, 0, y, g, H, self.var)

    @property
    def position(self) -> Array:
        return self.x[:self.N].reshape(self.s, self.n)

    @property
    def position_covariance(self) -> Array:
        return self.P[:self.N, :self.N]


class _Filter(Protocol):
    def initialize(self, q0: Array, v0: Array, P0: Array) -> None:
        """Start from ``(q0, v0)`` at ``t_0`` with covariance ``P0`` and predict to ``t_1``."""

    def predict(self) -> None: ...

    def update(self, y: Array) -> None: ...

    @property
    def position(self) -> Array: ...

    @property
    def position_covariance(self) -> Array: ...


def run_filter(filt: _Filter, q0_hat: Array, v0_hat: Array, P0: Array, ys: Array) -> FilterRun:
    """Run ``filt`` on the measurements ``ys`` (K, m) of ``t_1 .. t_K``.

    Step 1 is the start (the VI's start map, RK4's first step) and the update with ``ys[0]``;
    step k >= 2 a prediction and the update with ``ys[k-1]``. ``seconds`` is the wall time
    of the loop (initialization, predictions and updates), nothing else. A filter that
    fails (a step failure, a singular innovation matrix, a non-finite estimate) stops; the
    estimate is NaN from that step on and ``failed_step`` says where.
    """
    K = ys.shape[0]
    s, n = q0_hat.shape
    est = np.full((K + 1, s, n), np.nan)
    spread = np.full(K + 1, np.nan)
    est[0] = q0_hat
    spread[0] = math.sqrt(float(np.trace(P0[:s * n, :s * n])) / s)
    rel: Array | None = None
    own: Any = filt  # the decentralized filter has its own edge estimates
    if isinstance(filt, DecentralizedVIFilter):
        edges = np.asarray(own.edges)
        rel = np.full((K + 1, edges.shape[0], n), np.nan)
        rel[0] = q0_hat[edges[:, 0]] - q0_hat[edges[:, 1]]
    failed: int | None = None
    failure: str | None = None
    k = 1
    t0 = time.perf_counter()
    try:
        for k in range(1, K + 1):
            if k == 1:
                filt.initialize(q0_hat, v0_hat, P0)
            else:
                filt.predict()
            filt.update(ys[k - 1])
            pos = filt.position
            if not np.all(np.isfinite(pos)):
                raise StepFailure("non-finite estimate", step=k)
            est[k] = pos
            spread[k] = math.sqrt(max(0.0, float(np.trace(filt.position_covariance))) / s)
            if rel is not None:
                rel[k] = own.relative_estimate
    except (StepFailure, np.linalg.LinAlgError, FloatingPointError) as exc:
        failed, failure = k, f"{type(exc).__name__}: {exc}"
        est[k:] = np.nan
        if rel is not None:
            rel[k:] = np.nan
    seconds = time.perf_counter() - t0
    return FilterRun(est, spread, seconds, failed, failure, rel)


# --------------------------------------------------------- the decentralized filter


class AgentStepper(Protocol):
    """What the decentralized filter needs: ``NEIGHBOURS`` and ``agent_step`` (explicit-local)."""

    AGENTS: int
    DIM: int
    NEIGHBOURS: tuple[tuple[int, ...], ...]

    def agent_step(self, i: int, q_prev_i: Array, q_i: Array, q_prev_nb: Array, q_nb: Array) -> Any: ...

    def jacobian(self, q_prev: Array, q: Array) -> Any: ...

    def start_jacobian(self, q0: Array, v0: Array) -> Any: ...


class _LocalFilter:
    """Agent ``i``'s filter over ``L = {i} ∪ N_i`` (sorted): state ``(q_{k-1}, q_k)`` of ``L``."""

    def __init__(self, i: int, members: tuple[int, ...], neighbours: tuple[tuple[int, ...], ...], n: int,
                 rows: Index) -> None:
        self.i, self.members, self.n = i, members, n
        self.L = len(members)
        self.M = self.L * n
        self.pos = {a: k for k, a in enumerate(members)}
        self.me = self.pos[i]
        # per member j: the places in L of j's neighbours (-1: a neighbour i does not know)
        self.nb = [np.array([self.pos.get(b, -1) for b in neighbours[j]], dtype=np.intp) for j in members]
        self.seen = [nb >= 0 for nb in self.nb]
        self.unseen = np.array([int(np.sum(nb < 0)) for nb in self.nb])
        self.cols = np.concatenate([np.arange(a * n, (a + 1) * n) for a in members]).astype(np.intp)
        self.rows = rows
        self.Q = np.zeros((self.M, self.M))
        self.x = np.zeros(2 * self.M)
        self.P = np.zeros((2 * self.M, 2 * self.M))


class DecentralizedVIFilter:
    """One VI filter per agent ``i`` over its own and its neighbours' positions.

    Agent ``i`` keeps ``x^i = (q_{k-1}, q_k)`` of ``L_i = {i} ∪ N_i`` with its own
    covariance. Each member ``j`` is predicted by ``stepper.agent_step(j, ...)`` with the
    neighbours of ``j`` that ``i`` knows (those in ``L_i``). A neighbour of ``j`` outside
    ``L_i`` is put on top of ``j`` (the same positions at both times: zero relative position
    and velocity), where the edge terms of the model vanish (checked for the spec by
    :func:`contact_force_vanishes`): that interaction is dropped from the prediction and
    becomes process noise, one more white impulse on ``j`` per unseen interaction, of
    variance ``m_j^2 sigma_u^2 h`` per coordinate. ``B`` of an explicit-local scheme is
    block diagonal and constant, so the impulses enter through the blocks of ``B^{-1}``
    (read once from ``stepper.jacobian``). The update uses only the measurements agent
    ``i`` takes (:meth:`MeasurementModel.rows_of`): its own edges', and its own position
    if it is an anchor. The estimate of agent ``i`` is ``i``'s own estimate of itself;
    nothing is communicated between agents.
    """

    def __init__(self, stepper: AgentStepper, masses: Array, h: float, sigma_a: float, sigma_unseen: float,
                 meas: MeasurementModel) -> None:
        self.stepper = stepper
        self.s, self.n = int(stepper.AGENTS), int(stepper.DIM)
        self.meas = meas
        self.var = meas.sigma ** 2
        self.masses = np.asarray(masses, dtype=np.float64)
        self.h, self.sigma_a, self.sigma_unseen = h, sigma_a, sigma_unseen
        nbrs = tuple(tuple(int(b) for b in nb) for nb in stepper.NEIGHBOURS)
        self.neighbours = nbrs
        self.locals = [_LocalFilter(i, tuple(sorted({i, *nbrs[i]})), nbrs, self.n, meas.rows_of(i))
                       for i in range(self.s)]
        self.edges = meas.edges
        # edge (a, b) as agent a sees it: the places of a and b in a's local state
        self._edge_places = [(lf_a.M + lf_a.me * self.n, lf_a.M + lf_a.pos[int(b)] * self.n)
                             for lf_a, b in ((self.locals[int(a)], b) for a, b in self.edges)]

    @property
    def unseen_interactions(self) -> int:
        """How many (agent, member, neighbour) interactions the local filters cannot see."""
        return int(sum(int(lf.unseen.sum()) for lf in self.locals))

    def initialize(self, q0: Array, v0: Array, P0: Array) -> None:
        """Every local filter starts from the rows of the centralized ``x_1, P_1`` for its agents."""
        N, n = self.s * self.n, self.n
        S = self.stepper.start_jacobian(q0, v0)
        q1 = np.asarray(S.q_next, dtype=np.float64)
        T = np.zeros((2 * N, 2 * N))
        T[:N, :N] = np.eye(N)
        T[N:, :N] = S[0]
        T[N:, N:] = S[1]
        P1 = T @ P0 @ T.T
        q0f = np.asarray(q0, dtype=np.float64)
        # B^{-1} is constant and block diagonal for explicit-local schemes
        binv = np.asarray(self.stepper.jacobian(q0f, q1).impulse, dtype=np.float64)
        for lf in self.locals:
            idx = np.concatenate([lf.cols, N + lf.cols])
            lf.x = np.concatenate([q0f.ravel()[lf.cols], q1.ravel()[lf.cols]])
            lf.P = P1[np.ix_(idx, idx)]
            for k, j in enumerate(lf.members):
                b = binv[j * n:(j + 1) * n, j * n:(j + 1) * n]
                var = self.masses[j] ** 2 * self.h * (self.sigma_a ** 2 + lf.unseen[k] * self.sigma_unseen ** 2)
                lf.Q[k * n:(k + 1) * n, k * n:(k + 1) * n] = var * (b @ b.T)

    def predict(self) -> None:
        n = self.n
        for lf in self.locals:
            M = lf.M
            qp = lf.x[:M].reshape(lf.L, n)
            qc = lf.x[M:].reshape(lf.L, n)
            R = np.zeros((M, 2 * M))  # d q_{k+1} / d (q_{k-1}, q_k) of the local state
            q_next = np.empty((lf.L, n))
            for k, j in enumerate(lf.members):
                at = np.where(lf.seen[k], lf.nb[k], k)  # an unseen neighbour sits on top of j
                r = self.stepper.agent_step(j, qp[k], qc[k], qp[at], qc[at])
                q_next[k] = r.q_next
                rs = slice(k * n, (k + 1) * n)
                # a neighbour's blocks go to its place in L; an unseen one is j itself (it sits on
                # top of j), so its blocks go to j's: for an edge term of q_j - q_l (and v_j - v_l)
                # they cancel the edge's own, and the dropped interaction leaves no derivative
                R[rs, k * n:(k + 1) * n] += r.d_q_prev
                R[rs, M + k * n:M + (k + 1) * n] += r.d_q
                for t, p in enumerate(at):
                    R[rs, p * n:(p + 1) * n] += r.d_q_prev_nb[t]
                    R[rs, M + p * n:M + (p + 1) * n] += r.d_q_nb[t]
            P = lf.P
            RP = R @ P
            new = np.empty_like(P)
            new[:M, :M] = P[M:, M:]
            new[M:, :M] = RP[:, M:]
            new[:M, M:] = RP[:, M:].T
            new[M:, M:] = RP @ R.T + lf.Q
            lf.P = new
            lf.x = np.concatenate([lf.x[M:], q_next.ravel()])
            if not np.all(np.isfinite(lf.x)):
                raise StepFailure(f"decentralized filter of agent {lf.i}: non-finite state", step=-1)

    def update(self, y: Array) -> None:
        s, n = self.s, self.n
        for lf in self.locals:
            if lf.rows.size == 0:
                continue
            qf = np.zeros((s, n))  # the agents i does not know at 0: their values are not used
            qf[list(lf.members)] = lf.x[lf.M:].reshape(lf.L, n)
            with np.errstate(invalid="ignore", divide="ignore"):
                g, H = self.meas.linearize(qf)
            lf.x, lf.P = ekf_update(lf.x, lf.P, lf.M, y[lf.rows], g[lf.rows], H[np.ix_(lf.rows, lf.cols)], self.var)

    @property
    def position(self) -> Array:
        n = self.n
        out = np.empty((self.s, n))
        for lf in self.locals:
            a = lf.M + lf.me * n
            out[lf.i] = lf.x[a:a + n]
        return out

    @property
    def relative_estimate(self) -> Array:
        """``q_a - q_b`` per edge ``(a, b)`` as agent ``a`` estimates it, shape (E, n)."""
        n = self.n
        out = np.empty((self.edges.shape[0], n))
        for e, (a, (pa, pb)) in enumerate(zip(self.edges[:, 0], self._edge_places)):
            x = self.locals[int(a)].x
            out[e] = x[pa:pa + n] - x[pb:pb + n]
        return out

    @property
    def position_covariance(self) -> Array:
        """Block diagonal: each agent's own covariance of itself."""
        n = self.n
        out = np.zeros((self.s * n, self.s * n))
        for lf in self.locals:
            a = lf.M + lf.me * n
            out[lf.i * n:(lf.i + 1) * n, lf.i * n:(lf.i + 1) * n] = lf.P[a:a + n, a:a + n]
        return out


def contact_force_vanishes(spec: Spec, trials: int = 3) -> bool:
    """Whether every edge term of ``spec``'s model vanishes when its two agents coincide with
    equal velocities (``q_i = q_j``, ``v_i = v_j``): then a neighbour put on top of an agent
    drops that interaction exactly (:class:`DecentralizedVIFilter`). True for the built-in
    model and for any potential ``U(|r|^2)`` with finite ``U'(0)`` and forces of ``v_i - v_j``;
    false (or not finite) for, e.g., a collision barrier ``k / |r|^2``."""
    from .estimation_models import ExpressionDynamics

    if spec.potential.kind in ("distance", "none") and spec.force.kind in ("consensus", "none"):
        return True
    dyn = ExpressionDynamics(spec)
    rng = np.random.default_rng(12345)
    E = len(spec.edges)
    n = spec.dimension
    with np.errstate(all="ignore"):
        for _ in range(trials):
            q = rng.standard_normal(n)
            v = rng.standard_normal(n)
            cols = [np.full(E, x) for x in q] * 2 + [np.full(E, x) for x in v] * 2
            vals = np.stack(dyn._edge_force(*cols, *dyn._e_par))
            scale = 1.0 + float(np.max(np.abs(q))) + float(np.max(np.abs(v)))
            if not np.all(np.isfinite(vals)) or float(np.max(np.abs(vals), initial=0.0)) > 1e-12 * scale:
                return False
    return True


# ------------------------------------------------------------------------ the run


@dataclass(frozen=True)
class EstimateSettings:
    """Every choice of one ``vigen estimate`` run (``estimate.json``'s ``settings``)."""

    measure: str
    noise: float
    seed: int
    steps: int
    anchors: tuple[int, ...]
    process_noise: float
    q0_sigma: float
    v0_sigma: float
    backend: str
    filter: str
    unseen_noise: float

    def to_json(self) -> dict[str, Any]:
        return {"measure": self.measure, "noise": self.noise, "seed": self.seed, "steps": self.steps,
                "anchors": list(self.anchors), "process_noise": self.process_noise, "q0_sigma": self.q0_sigma,
                "v0_sigma": self.v0_sigma, "backend": self.backend, "filter": self.filter,
                "unseen_noise": self.unseen_noise}


@dataclass(frozen=True)
class EstimateResult:
    """What :func:`estimate` returns: the arrays of ``estimate.npz``, the ``estimate.json``
    summary, and the folder written (None without ``out``)."""

    arrays: dict[str, Any]
    summary: dict[str, Any]
    folder: Path | None

    def __getitem__(self, key: str) -> Any:
        return self.arrays[key]


NUMBER_MAX = 1e100
"""Largest noise level or spread accepted: its square (a variance) must stay a double."""

ESTIMATE_MAX_UNKNOWNS = 512
"""Largest s n: the filters' covariance is dense, (2 s n)^2, and each step costs (2 s n)^3."""

ESTIMATE_MAX_VALUES = 50_000_000
"""Largest (K + 1) s n: each trajectory array of estimate.npz holds that many doubles."""


def _number(value: Any, what: str, low: float, strict: bool) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    x = float(value) if ok else math.nan
    if not ok or not math.isfinite(x) or x < low or (strict and x == low) or x > NUMBER_MAX:
        bound = f"{'>' if strict else '>='} {low:g}"
        raise UserError(f"--{what}: got {value!r}; expected a finite number {bound} and at most {NUMBER_MAX:g}")
    return x


def _integer(value: Any, what: str, low: int, high: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise UserError(f"--{what}: got {value!r}; expected an integer in {low}..{high}")
    return int(value)


def parse_anchors(text: str | Sequence[int] | None, kind: str, agents: int, dim: int) -> tuple[int, ...]:
    """``--anchors``: ``None`` -> :func:`default_anchors`; ``"none"`` or ``""`` -> no anchor;
    ``"0,2"`` (or a sequence of ints) -> those agents, distinct, in range."""
    if text is None:
        out = default_anchors(kind, dim)
        if len(out) > agents:
            out = tuple(range(agents))
        return out
    if isinstance(text, str):
        items = [t.strip() for t in text.split(",")]
        if text.strip().lower() == "none":
            return ()
        if not text.strip():
            raise UserError(f"--anchors: empty; expected a comma-separated list of agents 0..{agents - 1}, or none")
        vals: list[int] = []
        for t in items:
            if not t.isdigit():
                raise UserError(f"--anchors: {t!r} in {text!r} is not an agent index; expected a comma-separated "
                                f"list of agents 0..{agents - 1}, or none")
            vals.append(int(t))
    else:
        vals = []
        for a in text:
            if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)):
                raise UserError(f"--anchors: {a!r} is not an agent index; expected agents 0..{agents - 1}")
            vals.append(int(a))
    for v in vals:
        if not 0 <= v < agents:
            raise UserError(f"--anchors: agent {v} does not exist; expected indices in 0..{agents - 1}")
    if len(set(vals)) != len(vals):
        raise UserError(f"--anchors: {vals} names an agent twice; expected distinct agents")
    return tuple(vals)


def settings_for(spec: Spec, *, measure: str = "distances", noise: float = DEFAULT_NOISE, seed: int = 0,
                 steps: int | None = None, anchors: str | Sequence[int] | None = None,
                 process_noise: float = DEFAULT_PROCESS_NOISE, q0_sigma: float = DEFAULT_Q0_SIGMA,
                 v0_sigma: float = DEFAULT_V0_SIGMA, backend: str = "python", filter: str = "centralized",
                 unseen_noise: float | None = None) -> EstimateSettings:
    """Check every option against ``spec`` (:class:`UserError` on a bad one) and settle the defaults."""
    from .limits import limits_from_env
    from .simulate import steps_for

    if measure not in MEASURES:
        raise UserError(f"--measure: got {measure!r}; expected one of {', '.join(MEASURES)}")
    if backend not in ("python", "c", "casadi"):
        raise UserError(f"--backend: got {backend!r}; expected python, c or casadi")
    if filter not in FILTERS:
        raise UserError(f"--filter: got {filter!r}; expected one of {', '.join(FILTERS)}")
    noise = _number(noise, "noise", 0.0, strict=True)
    seed = _integer(seed, "seed", 0, 2**63 - 1)
    if steps is None:
        if spec.horizon is None:
            raise UserError(f"{spec.source}: no horizon: set `horizon:` in the spec or pass --steps K")
        steps, _ = steps_for(spec, None)
    steps = _integer(steps, "steps", 1, limits_from_env().steps)
    process_noise = _number(process_noise, "process-noise", 0.0, strict=False)
    q0_sigma = _number(q0_sigma, "q0-sigma", 0.0, strict=False)
    v0_sigma = _number(v0_sigma, "v0-sigma", 0.0, strict=False)
    unseen = _number(DEFAULT_UNSEEN_NOISE if unseen_noise is None else unseen_noise, "unseen-noise", 0.0,
                     strict=False)
    if measure != "positions" and not spec.edges:
        raise UserError(f"--measure {measure}: the spec has no edges to measure; expected --measure positions")
    return EstimateSettings(measure, noise, seed, steps, parse_anchors(anchors, measure, spec.agents, spec.dimension),
                            process_noise, q0_sigma, v0_sigma, backend, filter, unseen)


def _replaceable(names: list[str]) -> str | None:
    from .simulate import foreign_entries

    return foreign_entries(names, OUTPUT_FILES, "vigen estimate")


def truth_for(spec: Spec, steps: int) -> tuple[Array, Array]:
    """``(t, q)``: the continuous model (DOP853, ``rtol = atol = 1e-12``) from the spec's
    initial data, sampled at ``t_k = k h``, ``k = 0..steps`` (:func:`vigen.reference.exact_solution`)."""
    from . import reference as ref
    from .simulate import continuous_model

    assert spec.initial is not None
    h = float(spec.discretization.step)
    t: Array = h * np.arange(steps + 1, dtype=np.float64)
    q0 = np.array(spec.initial.positions, dtype=np.float64)
    v0 = np.array(spec.initial.velocities, dtype=np.float64)
    try:
        with np.errstate(all="ignore"):
            q = ref.exact_solution(continuous_model(spec), q0, v0, float(t[-1]))(t)
    except RuntimeError as exc:
        raise VigenError(f"{spec.name}: the truth could not be computed: {exc}") from None
    if not np.all(np.isfinite(q)):
        raise VigenError(f"{spec.name}: the truth (DOP853) is not finite over {steps} steps of {h!r}")
    return t, q


@dataclass
class _Drawn:
    q0_hat: Array
    v0_hat: Array
    P0: Array
    ys: Array


def _draw(spec: Spec, settings: EstimateSettings, meas: MeasurementModel, truth: Array) -> _Drawn:
    """The initial estimate and the measurements, from ``default_rng(seed)`` in this order:
    ``(s, n)`` normals for ``q_0``, ``(s, n)`` for ``v_0``, then ``(K, m)`` for the measurement noise."""
    assert spec.initial is not None
    rng = np.random.default_rng(settings.seed)
    q0 = np.array(spec.initial.positions, dtype=np.float64)
    v0 = np.array(spec.initial.velocities, dtype=np.float64)
    q0_hat = q0 + settings.q0_sigma * rng.standard_normal(q0.shape)
    v0_hat = v0 + settings.v0_sigma * rng.standard_normal(v0.shape)
    K = truth.shape[0] - 1
    clean = np.array([meas(truth[k]) for k in range(1, K + 1)]).reshape(K, meas.size)
    ys = clean + settings.noise * rng.standard_normal((K, meas.size))
    N = q0.size
    P0 = np.diag(np.concatenate([np.full(N, settings.q0_sigma ** 2), np.full(N, settings.v0_sigma ** 2)]))
    return _Drawn(q0_hat, v0_hat, P0, ys)


def relative_errors_of(relative: Array, truth: Array, edges: Index) -> tuple[Array, float]:
    """``(e, rmse)`` of the edge vectors: ``e_k = sqrt(mean_e |r_hat_{k,e} - (q_a - q_b)_k|^2)``
    (K+1,) and ``rmse = sqrt(mean_{k=1..K} e_k^2)``; ``relative`` (K+1, E, n). The error in
    the formation's shape and orientation, blind to a common translation."""
    true = truth[:, edges[:, 0]] - truth[:, edges[:, 1]]
    e = np.sqrt(np.mean(np.sum((relative - true) ** 2, axis=2), axis=1))
    rmse = float(np.sqrt(np.mean(e[1:] ** 2))) if e.shape[0] > 1 else float(e[0])
    return e, rmse


def errors_of(estimate: Array, truth: Array) -> tuple[Array, float]:
    """``(e, rmse)``: ``e_k = sqrt(mean_i |q_hat_{k,i} - q_{k,i}|^2)`` (K+1,), the RMS over agents
    of the position error, and ``rmse = sqrt(mean_{k=1..K} e_k^2)`` (NaN if the filter failed)."""
    e = np.sqrt(np.mean(np.sum((estimate - truth) ** 2, axis=2), axis=1))
    rmse = float(np.sqrt(np.mean(e[1:] ** 2))) if e.shape[0] > 1 else float(e[0])
    return e, rmse


def estimate(spec: str | Path | Spec, out: str | Path | None = "estimates", *, measure: str = "distances",
             noise: float = DEFAULT_NOISE, seed: int = 0, steps: int | None = None,
             anchors: str | Sequence[int] | None = None, process_noise: float = DEFAULT_PROCESS_NOISE,
             q0_sigma: float = DEFAULT_Q0_SIGMA, v0_sigma: float = DEFAULT_V0_SIGMA, backend: str = "python",
             filter: str = "centralized", unseen_noise: float | None = None, pictures: bool = True,
             warn: Callable[[str], None] | None = None) -> EstimateResult:
    """``vigen estimate``: the truth, noisy measurements, the VI and RK4 filters (and the
    decentralized one with ``filter="decentralized"``) on the same measurements.

    Writes ``out/<name>/`` (``stepper/``, ``estimate.npz``, ``estimate.json``, ``errors.png``)
    atomically when ``out`` is given (:func:`vigen.fsio.staged_folder`); with ``out=None``
    the stepper is built in a private temporary folder and nothing is written. Every option
    is checked before any work (:class:`UserError`, nothing written). See docs/estimation.md.
    """
    from .fsio import output_folder
    from .spec import load_spec

    if not isinstance(spec, (str, Path, Spec)):
        raise UserError(f"spec: expected a path (str or Path) or a loaded Spec, got {type(spec).__name__}")
    if out is not None and not isinstance(out, (str, Path)):
        raise UserError(f"out: expected a folder path (str or Path) or None, got {type(out).__name__}")
    spec_obj = load_spec(spec) if isinstance(spec, (str, Path)) else spec
    if spec_obj.rigid is not None:
        raise UserError(f"{spec_obj.source}: agents: vigen estimate does not run rigid agents (docs/math.md "
                        "section 14); expected agents without inertia")
    if spec_obj.initial is None:
        from .simulate import missing_initial

        raise missing_initial(Path(spec_obj.source), "vigen estimate") if isinstance(spec, (str, Path)) else UserError(
            f"{spec_obj.source}: initial: missing; vigen estimate needs the initial positions and velocities")
    from .reference_expr import time_dependent

    if spec_obj.leaders or time_dependent(spec_obj):
        what = "prescribed agents (leaders)" if spec_obj.leaders else "forces that depend on time"
        raise UserError(f"{spec_obj.source}: vigen estimate does not support {what} yet (docs/math.md section 11); "
                        "expected a spec without them")
    if spec_obj.discretization.composition is not None or spec_obj.discretization.galerkin is not None:
        key = "composition" if spec_obj.discretization.composition is not None else "lagrangian"
        raise UserError(f"{spec_obj.source}: discretization.{key}: vigen estimate predicts with the step's "
                        "Jacobian, which a composed or Galerkin stepper does not have (docs/math.md sections 12-13); "
                        "expected a spec without them")
    dyn = dynamics_for(spec_obj)  # refuses a custom lagrangian before any work
    settings = settings_for(spec_obj, measure=measure, noise=noise, seed=seed, steps=steps, anchors=anchors,
                            process_noise=process_noise, q0_sigma=q0_sigma, v0_sigma=v0_sigma, backend=backend,
                            filter=filter, unseen_noise=unseen_noise)
    if settings.filter == "decentralized":
        _check_decentralized(spec_obj)
    out_dir = output_folder(out, create=False) if out is not None else None
    target = out_dir / spec_obj.name if out_dir is not None else None
    if target is not None and target.is_dir() and not target.is_symlink():
        import os

        problem = _replaceable(sorted(os.listdir(target)))
        if problem:
            raise UserError(f"{target}: {problem}")
    say = warn if warn is not None else (lambda text: print(f"warning: {text}", file=sys.stderr))

    size = spec_obj.agents * spec_obj.dimension
    if size > ESTIMATE_MAX_UNKNOWNS:
        raise UserError(f"{spec_obj.source}: {spec_obj.agents} agents in {spec_obj.dimension}-D: the filters keep a "
                        f"dense covariance of 2 s n = {2 * size} states (each step costs its cube); vigen estimate "
                        f"takes s n <= {ESTIMATE_MAX_UNKNOWNS}")
    if (settings.steps + 1) * size > ESTIMATE_MAX_VALUES:
        raise UserError(f"--steps: {settings.steps} steps of {size} positions make arrays of "
                        f"{(settings.steps + 1) * size} values; expected (K + 1) s n <= {ESTIMATE_MAX_VALUES}")
    edges = np.asarray(spec_obj.edges, dtype=np.intp).reshape(-1, 2)
    q_first = np.asarray(spec_obj.initial.positions, dtype=np.float64)
    if settings.measure == "distances" and edges.size:
        lengths = np.linalg.norm(q_first[edges[:, 0]] - q_first[edges[:, 1]], axis=1)
        tiny = 1e-12 * max(1.0, float(np.max(np.abs(q_first))))
        if np.any(lengths <= tiny):
            e = int(np.argmax(lengths <= tiny))
            a, b = (int(x) for x in edges[e])
            raise UserError(f"{spec_obj.source}: initial.positions: agents {a} and {b} of edge {e} coincide at t_0; "
                            "a distance has no derivative there (the filters cannot linearize it); expected "
                            "distinct positions, or --measure relative")
    t, truth = truth_for(spec_obj, settings.steps)
    meas = MeasurementModel(settings.measure, spec_obj.agents, spec_obj.dimension, edges, settings.anchors,
                            settings.noise)
    blind = unobservable(settings.measure, settings.anchors, truth[0])
    rank = meas.observability_rank(truth[0])
    if blind is None and rank < size:
        blind = (f"{size - rank} direction(s) at t_0: the measurements' Jacobian has rank {rank} of {size} there "
                 "(agents in a degenerate placement, e.g. collinear with the anchors)")
    if blind:
        say(f"{spec_obj.name}: --measure {settings.measure} with anchors {list(settings.anchors) or 'none'} cannot "
            f"see {blind}: the filters' error in those directions is not corrected by the measurements")
    drawn = _draw(spec_obj, settings, meas, truth)

    if target is None:
        return _run_private(spec_obj, settings, dyn, meas, t, truth, drawn, blind, say)
    with ExitStack() as gate:
        from .fsio import interrupts_deferred, staged_folder
        from .simulate import load_stepper, stage_stepper

        stage = gate.enter_context(staged_folder(target, replaceable=_replaceable))
        stage_stepper(spec_obj, target.parent, stage)
        stepper = load_stepper(stage.path / "stepper", settings.backend)
        arrays, summary = _run(spec_obj, settings, stepper, dyn, meas, t, truth, drawn, blind, say)
        with stage.open("estimate.npz") as fh:
            np.savez(fh, **arrays)
        digest = stage.sha256("estimate.npz")
        stage.write("estimate.json", (json.dumps(summary, indent=2, sort_keys=False) + "\n").encode())
        if pictures:
            stage.write("errors.png", error_figure(arrays, summary, digest))
        gate.enter_context(interrupts_deferred())
        stage.commit()
    return EstimateResult(arrays, summary, target)


def _run_private(spec: Spec, settings: EstimateSettings, dyn: Dynamics, meas: MeasurementModel, t: Array,
                 truth: Array, drawn: _Drawn, blind: str | None, say: Callable[[str], None]) -> EstimateResult:
    """:func:`estimate` without an output folder: the stepper in a private temporary folder."""
    import secrets

    from .build import generate
    from .fsio import private_temp_folder, write_folder
    from .simulate import load_stepper

    art = generate(spec)
    folder = private_temp_folder("estimate") / f"{spec.name}-{secrets.token_hex(4)}"
    write_folder(folder, dict(art.files))
    stepper = load_stepper(folder, settings.backend)
    arrays, summary = _run(spec, settings, stepper, dyn, meas, t, truth, drawn, blind, say)
    return EstimateResult(arrays, summary, None)


def _check_decentralized(spec: Spec) -> None:
    from .scheme import scheme_for

    sch = scheme_for(spec)
    if sch.scheme_class.value != "explicit-local":
        raise UserError(f"{spec.source}: --filter decentralized needs an explicit-local scheme (each agent's step "
                        f"from its neighbours only: e.g. discretization.force: right); this one is "
                        f"{sch.scheme_class.value}")
    if not contact_force_vanishes(spec):
        raise UserError(f"{spec.source}: --filter decentralized drops the interactions an agent cannot see by "
                        "putting the unseen neighbour on top of the agent it acts on, and this model's edge "
                        "force does not vanish there (e.g. a collision barrier); expected a potential of |r|^2 "
                        "with a finite derivative at 0 and forces of v_i - v_j")


def _run(spec: Spec, settings: EstimateSettings, stepper: Any, dyn: Dynamics, meas: MeasurementModel,
         t: Array, truth: Array, drawn: _Drawn, blind: str | None,
         say: Callable[[str], None]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the filters on the drawn measurements; the arrays of ``estimate.npz`` and the summary."""
    from ._version import tool_versions

    h = float(stepper.STEP)
    K = settings.steps
    masses = np.asarray(spec.masses, dtype=np.float64)
    filters: dict[str, _Filter] = {
        "vi": VIFilter(stepper, masses, h, settings.process_noise, meas),
        "rk4": RK4Filter(dyn, h, settings.process_noise, meas),
    }
    if settings.filter == "decentralized":
        filters["dec"] = DecentralizedVIFilter(stepper, masses, h, settings.process_noise, settings.unseen_noise,
                                               meas)
    with np.errstate(all="ignore"):  # a filter that blows up is reported (failed_step), not warned about
        runs = {name: run_filter(f, drawn.q0_hat, drawn.v0_hat, drawn.P0, drawn.ys) for name, f in filters.items()}
    arrays: dict[str, Any] = {"t": t, "truth": truth}
    info: dict[str, Any] = {}
    edges = meas.edges
    for name, r in runs.items():
        e, rmse = errors_of(r.estimate, truth)
        rel = r.relative if r.relative is not None else r.estimate[:, edges[:, 0]] - r.estimate[:, edges[:, 1]]
        e_rel, rmse_rel = relative_errors_of(rel, truth, edges) if edges.size else (np.zeros(K + 1), 0.0)
        arrays[f"estimate_{name}"] = r.estimate
        arrays[f"error_{name}"] = e
        arrays[f"error_relative_{name}"] = e_rel
        arrays[f"rmse_relative_{name}"] = np.float64(rmse_rel)
        arrays[f"spread_{name}"] = r.spread
        arrays[f"rmse_{name}"] = np.float64(rmse)
        arrays[f"seconds_{name}"] = np.float64(r.seconds)
        arrays[f"us_per_step_{name}"] = np.float64(r.seconds / K * 1e6)
        info[name] = {"rmse": _json_float(rmse), "rmse_relative": _json_float(rmse_rel),
                      "seconds": round(r.seconds, 6),
                      "us_per_step": round(r.seconds / K * 1e6, 3), "final_error": _json_float(float(e[-1])),
                      "failed_step": r.failed_step, "failure": r.failure}
        if r.failed_step is not None:
            say(f"{spec.name}: the {name} filter failed at step {r.failed_step} ({r.failure})")
    arrays.update({
        "measurements": drawn.ys, "q0_hat": drawn.q0_hat, "v0_hat": drawn.v0_hat,
        "edges": np.asarray(spec.edges, dtype=np.int64).reshape(-1, 2),
        "anchors": np.asarray(settings.anchors, dtype=np.int64), "measure": settings.measure,
        "noise": np.float64(settings.noise), "process_noise": np.float64(settings.process_noise),
        "step": np.float64(h), "filters": np.array(list(runs)),
    })
    info["vi"]["state"] = "(q_{k-1}, q_k)"
    info["rk4"]["state"] = "(q_k, v_k)"
    if "dec" in filters:
        dec = filters["dec"]
        assert isinstance(dec, DecentralizedVIFilter)
        info["dec"]["state"] = "per agent i: (q_{k-1}, q_k) of i and its neighbours"
        info["dec"]["unseen_interactions"] = dec.unseen_interactions
        info["dec"]["local_sizes"] = [2 * lf.M for lf in dec.locals]
    def ratio(a: float, b: float) -> float | None:
        return _json_float(a / b) if b and math.isfinite(a) and math.isfinite(b) else None

    summary: dict[str, Any] = {
        "kind": "vigen-estimate",
        "name": spec.name,
        "scheme": stepper.SCHEME,
        "step": h,
        "steps": K,
        "horizon": float(t[-1]),
        "settings": settings.to_json(),
        "measurement": {
            "kind": settings.measure, "size": meas.size, "anchors": list(settings.anchors),
            "unobservable": blind, "rank_at_t0": meas.observability_rank(truth[0]),
            "positions": meas.agents * meas.dim,
            "noise": "N(0, noise^2 I) on every value, at t_1 .. t_K",
        },
        "process_noise": {
            "sigma_a": settings.process_noise,
            "vi": "impulse xi_k ~ N(0, m_i^2 sigma_a^2 h I) in the momentum balance at t_k, Q = B^-1 Sigma B^-T",
            "rk4": "white acceleration: Q = sigma_a^2 [[h^3/3, h^2/2], [h^2/2, h]] (x) I",
        },
        "initial_estimate": {"q0_sigma": settings.q0_sigma, "v0_sigma": settings.v0_sigma,
                             "P0": "diag(q0_sigma^2 I, v0_sigma^2 I)"},
        "truth": "continuous model, DOP853 rtol = atol = 1e-12, from the spec's initial data",
        "rmse": "sqrt(mean over k = 1..K and agents of |q_hat - q|^2)",
        "rmse_relative": "sqrt(mean over k = 1..K and edges (a, b) of |(q_a - q_b)_hat - (q_a - q_b)|^2)",
        "filters": info,
        "ratios": {"rmse_vi_over_rk4": ratio(runs_rmse(arrays, "vi"), runs_rmse(arrays, "rk4")),
                   "us_per_step_vi_over_rk4": ratio(runs[("vi")].seconds, runs["rk4"].seconds)},
        "versions": tool_versions() | {"numpy": np.__version__},
    }
    return arrays, summary


def runs_rmse(arrays: dict[str, Any], name: str) -> float:
    return float(arrays[f"rmse_{name}"])


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


LABELS = {"vi": "EKF, VI prediction", "rk4": "EKF, RK4 prediction", "dec": "decentralized EKF, VI prediction"}


def error_figure(arrays: dict[str, Any], summary: dict[str, Any], source_sha256: str | None = None) -> bytes:
    """PNG, two panels over time (log scale): each filter's RMS position error over agents, with
    the filter's own predicted spread ``sqrt(trace P_qq / s)`` dashed; and its RMS error of the
    edge vectors ``q_a - q_b`` (shape and orientation, blind to a common translation)."""
    from .plots import _figure, _png

    fig = _figure((7.5, 6.4))
    top, bottom = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2, sharex=None)
    t = arrays["t"]
    thin = slice(None, None, max(1, len(t) // 4000))
    for k, name in enumerate(str(x) for x in arrays["filters"]):
        rmse = summary["filters"][name]["rmse"]
        what = f"RMSE {rmse:.3g}" if rmse is not None else "failed"
        top.semilogy(t[thin], arrays[f"error_{name}"][thin], color=f"C{k}", lw=1.0,
                     label=f"{LABELS.get(name, name)} ({what})")
        top.semilogy(t[thin], arrays[f"spread_{name}"][thin], color=f"C{k}", lw=0.8, ls="--")
        rel = summary["filters"][name]["rmse_relative"]
        what = f"RMSE {rel:.3g}" if rel is not None else "failed"
        bottom.semilogy(t[thin], arrays[f"error_relative_{name}"][thin], color=f"C{k}", lw=1.0,
                        label=f"{LABELS.get(name, name)} ({what})")
    st = summary["settings"]
    top.set_title(f"{summary['name']}: {st['measure']} (noise {st['noise']:g}, anchors "
                  f"{st['anchors'] or 'none'}), h = {summary['step']:g}", fontsize=9)
    top.set_ylabel("position error (RMS over agents)", fontsize=9)
    bottom.set_ylabel("edge-vector error (RMS over edges)", fontsize=9)
    bottom.set_xlabel("t")
    top.text(0.99, 0.97, "dashed: the filter's own sqrt(tr P / s)", transform=top.transAxes, ha="right",
             va="top", fontsize=7)
    for ax in (top, bottom):
        ax.legend(fontsize=7, loc="lower left")
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    meta = {"vigen estimate.npz sha256": source_sha256} if source_sha256 else None
    return _png(fig, meta)
