"""The hand-written references of the composed and Galerkin schemes (docs/math.md sections 12-13),
on numpy and scipy.

:class:`ComposedVI` composes the reference's own base integrator (:class:`~vigen.reference.ResidualVI`,
one copy per stage fraction) in momentum form; :class:`GalerkinVI` solves the Galerkin stage
equations written out here from its own nodes and Lagrange basis (numpy's Legendre module). Both
answer what the checks ask of a reference (``states``, ``start``, ``step``, ``momentum_plus``,
``momentum_minus``, ``residual``, the energies), so that ``vigen check`` compares those steppers
with them as with any other.

The momentum between two positions is found here by scipy's ``hybr`` on the shooting equation
``x(q_prev, p_a) = q`` with its own finite-difference Jacobian: another algorithm than the
generated steppers' fixed-point iteration, so the two check each other.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import root

from .composition import Composition
from .reference import Array, ResidualVI


class _MomentumForm:
    """What both references share: the position form from a map ``advance(x, p, t)`` on (q, p)."""

    base: ResidualVI

    def advance(self, x: Array, p: Array, t: float, v: Array | None = None) -> tuple[Array, Array]:
        """(q_{k+1}, p_{k+1}) from (q_k, p_k) at time t; ``v`` a velocity estimate that seeds
        implicit solves (None: p / m)."""
        return self.advance_v(x, p, t, v)[:2]

    def advance_v(self, x: Array, p: Array, t: float, v: Array | None = None) -> tuple[Array, Array, Array]:
        """:meth:`advance` and the velocity estimate it leaves for the next step."""
        raise NotImplementedError

    @property
    def h(self) -> float:
        return self.base.h

    @property
    def agent_potential(self):  # type: ignore[no-untyped-def]  # the base's, for the energies
        return self.base.agent_potential

    def momenta(self, q_prev: Array, q: Array, t_prev: float) -> tuple[Array, Array]:
        """(p_a, p_b): the momentum at q_prev (time t_prev) whose composed step lands on q, and the
        momentum it arrives with (``hybr`` on the shooting equation, to 1e-14)."""
        scale = 1.0 + float(np.max(np.abs(q)))
        p0 = self.base.momentum_minus(q_prev, q, t_prev)
        v = (q - q_prev) / self.h  # the seed of the stages' solves, as the generated steppers seed them

        def gap(p: Array) -> Array:
            return (self.advance(q_prev, p.reshape(q.shape), t_prev, v)[0] - q).ravel() / scale

        sol = root(gap, p0.ravel(), method="hybr", options={"xtol": 1e-15})
        p_a = np.asarray(sol.x, dtype=np.float64).reshape(q.shape)
        if float(np.max(np.abs(gap(sol.x)))) > 1e-11:
            raise RuntimeError(f"the composed momentum did not converge ({sol.message})")
        return p_a, self.advance(q_prev, p_a, t_prev, v)[1]

    def momentum_plus(self, q_prev: Array, q: Array, t: float = 0.0) -> Array:
        """p_k^+ of the composed map (t the time of q)."""
        return self.momenta(q_prev, q, t - self.h)[1]

    def momentum_minus(self, q: Array, q_next: Array, t: float = 0.0) -> Array:
        """p_k^- of the composed map (t the time of q)."""
        return self.momenta(q, q_next, t)[0]

    def residual(self, q_prev: Array, q: Array, q_next: Array, t: float = 0.0) -> Array:
        return self.momentum_plus(q_prev, q, t) - self.momentum_minus(q, q_next, t)

    # The scale of a residual (verify.residual_scale): the base's terms over the whole step.
    def D1_Ld(self, q0: Array, q1: Array) -> Array:  # noqa: N802 (the reference's names)
        return self.base.D1_Ld(q0, q1)

    def D2_Ld(self, q0: Array, q1: Array) -> Array:  # noqa: N802
        return self.base.D2_Ld(q0, q1)

    def Fd_minus(self, q0: Array, q1: Array, t0: float = 0.0) -> Array:  # noqa: N802
        return self.base.Fd_minus(q0, q1, t0)

    def Fd_plus(self, q0: Array, q1: Array, t0: float = 0.0) -> Array:  # noqa: N802
        return self.base.Fd_plus(q0, q1, t0)

    def start(self, q0: ArrayLike, v0: ArrayLike, start: str = "legendre", t0: float = 0.0) -> Array:
        q0a, v0a = np.asarray(q0, dtype=np.float64), np.asarray(v0, dtype=np.float64)
        return self.advance(q0a, self.base.masses[:, None] * v0a, t0, v0a)[0]

    def step(self, q_prev: Array, q: Array, t: float = 0.0) -> Array:
        return self.advance(q, self.momentum_plus(q_prev, q, t), t, (q - q_prev) / self.h)[0]

    def states(self, q0: ArrayLike, v0: ArrayLike, steps: int, start: str = "legendre",
               u: Array | None = None, t0: float = 0.0) -> Iterator[Array]:
        """q_1 .. q_steps, carrying (q, p) from p_0 = M v_0 (and the velocity estimate that seeds
        the next step's solves, from v_0)."""
        for x, _ in self.carried(q0, v0, steps, t0):
            yield x

    def carried(self, q0: ArrayLike, v0: ArrayLike, steps: int, t0: float = 0.0) -> Iterator[tuple[Array, Array]]:
        """(q_k, p_k) for k = 1 .. steps: the states the map carries, p_k = p^+ at q_k."""
        x = np.asarray(q0, dtype=np.float64)
        v = np.asarray(v0, dtype=np.float64)
        p = self.base.masses[:, None] * v
        for k in range(steps):
            x, p, v = self.advance_v(x, p, t0 + k * self.h, v)
            yield x, p

    def run(self, q0: ArrayLike, v0: ArrayLike, steps: int, start: str = "legendre", t0: float = 0.0) -> Array:
        q0a = np.asarray(q0, dtype=np.float64)
        out = np.empty((steps + 1, *q0a.shape))
        out[0] = q0a
        for k, q in enumerate(self.states(q0a, v0, steps, start, None, t0), start=1):
            out[k] = q
        return out

    def energy(self, q: Array, q_next: Array) -> Array:
        """The base's discrete energy over the whole step (what a composed stepper reports)."""
        return self.base.energy(q, q_next)

    def energy_paper(self, q: Array, q_next: Array) -> Array:
        return self.base.energy_paper(q, q_next)


@dataclass(frozen=True)
class ComposedVI(_MomentumForm):
    """``base`` (at the whole step h) composed by ``composition``: stage i is ``base`` at gamma_i h."""

    base: ResidualVI
    composition: Composition

    @cached_property
    def _stages(self) -> tuple[ResidualVI, ...]:
        return tuple(replace(self.base, h=g * self.base.h) for g in self.composition.gammas)

    def advance_v(self, x: Array, p: Array, t: float, v: Array | None = None) -> tuple[Array, Array, Array]:
        """(q_{k+1}, p_{k+1}) from (q_k, p_k) at time t: stage i solves p^-(x, x'; gamma_i h) = p at
        t + c_i h and sets p = p^+(x, x'; gamma_i h) (the time of x' is t + c_{i+1} h).

        Each solve starts from x + gamma_i h v, v the chord velocity of the stage before (``v``
        for the first), as the generated steppers start it: with a force steep in the velocity a
        stage of negative step can have a second solution nearby, and the two must find the same
        one. (p / m is no velocity there: p carries h F / 2.)"""
        c = self.composition.offsets
        h = self.base.h
        v = p / self.base.masses[:, None] if v is None else v
        for i, stage in enumerate(self._stages):
            x_next = stage.solve_next(x, p, x + stage.h * v, t + c[i] * h)
            p = stage.momentum_plus(x, x_next, t + c[i + 1] * h)
            v = (x_next - x) / stage.h
            x = x_next
        return x, p, v


def _nodes(family: str, degree: int) -> tuple[Array, Array]:
    """Gauss (r) or Lobatto (r + 1) nodes and weights on [0, 1], from numpy's Legendre module."""
    leg = np.polynomial.legendre
    if family == "gauss":
        x, w = leg.leggauss(degree)
    else:
        p_r = leg.Legendre.basis(degree)
        inner = np.sort(p_r.deriv().roots().real) if degree > 1 else np.zeros(0)
        x = np.concatenate(([-1.0], inner, [1.0]))
        w = 2.0 / (degree * (degree + 1) * p_r(x) ** 2)
    return (x + 1.0) / 2.0, w / 2.0


def _lagrange(degree: int, tau: Array) -> tuple[Array, Array]:
    """l_nu(tau_m) and l_nu'(tau_m), shape (len(tau), r + 1), on c_nu = nu / r."""
    c = np.arange(degree + 1) / degree
    val = np.ones((len(tau), degree + 1))
    der = np.zeros((len(tau), degree + 1))
    for nu in range(degree + 1):
        others = [c[mu] for mu in range(degree + 1) if mu != nu]
        denom = np.prod([c[nu] - x for x in others])
        val[:, nu] = np.prod([tau - x for x in others], axis=0) / denom
        for skip in range(len(others)):
            der[:, nu] += np.prod([tau - x for k, x in enumerate(others) if k != skip], axis=0) / denom
    return val, der


@dataclass(frozen=True)
class GalerkinVI(_MomentumForm):
    """The Galerkin discrete Lagrangian of degree ``degree`` with ``family`` nodes (docs/math.md
    section 13) for the model of ``base`` (its masses, potential gradient and force; its own rules
    are not used), ``force_rule`` the spec's rule for the forces or None (the Galerkin nodes)."""

    base: ResidualVI
    family: str
    degree: int
    force_rule: object = None

    @cached_property
    def _tables(self) -> tuple[tuple[Array, Array, Array, Array], tuple[Array, Array, Array, Array]]:
        tau, b = _nodes(self.family, self.degree)
        if self.force_rule is None:
            ftau, fb = tau, b
        else:
            from .reference import rule_arrays

            ftau, fb = rule_arrays(self.force_rule)  # type: ignore[arg-type]
        return (tau, b, *_lagrange(self.degree, tau)), (ftau, fb, *_lagrange(self.degree, ftau))

    def stage_forces(self, points: Array, t: float) -> Array:
        """G_nu = dL_d/dQ_nu + F_nu for nu = 0..r, shape (r + 1, s, n), control points ``points``
        (r + 1, s, n) on [t, t + h]."""
        h, m = self.base.h, self.base.masses[:, None]
        (tau, b, val, der), (ftau, fb, fval, fder) = self._tables
        out = np.zeros_like(points)
        for k in range(len(tau)):
            x = np.einsum("c,csn->sn", val[k], points)
            v = np.einsum("c,csn->sn", der[k], points) / h
            out += h * b[k] * val[k][:, None, None] * (-self.base.grad_V(x))[None] + \
                b[k] * der[k][:, None, None] * (m * v)[None]
        for k in range(len(ftau)):
            x = np.einsum("c,csn->sn", fval[k], points)
            v = np.einsum("c,csn->sn", fder[k], points) / h
            out += h * fb[k] * fval[k][:, None, None] * self.base._force_at(x, v, t + ftau[k] * h)[None]
        return out

    def advance_v(self, x: Array, p: Array, t: float, v: Array | None = None) -> tuple[Array, Array, Array]:
        """(q_{k+1}, p_{k+1}): solve G_nu = 0 (nu = 1..r-1) and -G_0 = p for Q_1..Q_r (hybr, from
        the chord x + c_nu h v, v the chord velocity of the step before, as the generated steppers
        start it, or p / m), then p_{k+1} = G_r."""
        r, h = self.degree, self.base.h
        v = p / self.base.masses[:, None] if v is None else v
        c = np.arange(1, r + 1) / r
        guess = x[None] + c[:, None, None] * (h * v)[None]
        scale = 1.0 + float(np.max(np.abs(p)))

        def eqs(flat: Array) -> Array:
            pts = np.concatenate((x[None], flat.reshape(r, *x.shape)))
            g = self.stage_forces(pts, t)
            return np.concatenate(((-g[0] - p).ravel(), g[1:r].ravel())) / scale

        sol = root(eqs, guess.ravel(), method="hybr", options={"xtol": 1e-15})
        pts = np.concatenate((x[None], np.asarray(sol.x).reshape(r, *x.shape)))
        # hybr stops when its steps no longer improve, which for a high degree or a long formation
        # happens at the round-off of the equations' own terms, above 1e-12: accept that floor.
        floor = 64.0 * np.finfo(np.float64).eps * self._term_size(pts) / scale
        if float(np.max(np.abs(eqs(sol.x)))) > max(1e-12, floor):
            raise RuntimeError(f"the Galerkin stage equations did not converge ({sol.message})")
        return pts[-1], self.stage_forces(pts, t)[r], (pts[-1] - x) / h

    def _term_size(self, points: Array) -> float:
        """The size of the largest term summed in a stage equation, sum_k b_k |l_nu'(tau_k)| m |v|
        with |v| <= sum_mu |l_mu'(tau_k)| |Q_mu| / h: what round-off in G_nu is relative to."""
        (_, b, _, der), _ = self._tables
        size = float(np.max(np.abs(points))) * float(np.max(self.base.masses)) / self.base.h
        return size * float(np.max(np.abs(der).sum(axis=1) * (b[:, None] * np.abs(der)).sum(axis=0).max()))
