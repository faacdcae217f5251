"""The hand-written reference of a composed scheme (docs/math.md section 12), on numpy and scipy.

:class:`ComposedVI` composes the reference's own base integrator (:class:`~vigen.reference.ResidualVI`,
one copy per stage fraction) in momentum form, and answers what the checks ask of a reference
(``states``, ``start``, ``step``, ``momentum_plus``, ``momentum_minus``, ``residual``, the
energies), so that ``vigen check`` compares a composed stepper with it as with any other.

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


@dataclass(frozen=True)
class ComposedVI:
    """``base`` (at the whole step h) composed by ``composition``: stage i is ``base`` at gamma_i h."""

    base: ResidualVI
    composition: Composition

    @property
    def h(self) -> float:
        return self.base.h

    @property
    def agent_potential(self):  # type: ignore[no-untyped-def]  # the base's, for the energies
        return self.base.agent_potential

    @cached_property
    def _stages(self) -> tuple[ResidualVI, ...]:
        return tuple(replace(self.base, h=g * self.base.h) for g in self.composition.gammas)

    def advance(self, x: Array, p: Array, t: float) -> tuple[Array, Array]:
        """(q_{k+1}, p_{k+1}) from (q_k, p_k) at time t: stage i solves p^-(x, x'; gamma_i h) = p at
        t + c_i h and sets p = p^+(x, x'; gamma_i h) (the time of x' is t + c_{i+1} h)."""
        c = self.composition.offsets
        h = self.base.h
        for i, stage in enumerate(self._stages):
            guess = x + stage.h * p / stage.masses[:, None]
            x_next = stage.solve_next(x, p, guess, t + c[i] * h)
            p = stage.momentum_plus(x, x_next, t + c[i + 1] * h)
            x = x_next
        return x, p

    def momenta(self, q_prev: Array, q: Array, t_prev: float) -> tuple[Array, Array]:
        """(p_a, p_b): the momentum at q_prev (time t_prev) whose composed step lands on q, and the
        momentum it arrives with (``hybr`` on the shooting equation, to 1e-14)."""
        scale = 1.0 + float(np.max(np.abs(q)))
        p0 = self.base.momentum_minus(q_prev, q, t_prev)

        def gap(p: Array) -> Array:
            return (self.advance(q_prev, p.reshape(q.shape), t_prev)[0] - q).ravel() / scale

        sol = root(gap, p0.ravel(), method="hybr", options={"xtol": 1e-15})
        p_a = np.asarray(sol.x, dtype=np.float64).reshape(q.shape)
        if float(np.max(np.abs(gap(sol.x)))) > 1e-12:
            raise RuntimeError(f"the composed momentum did not converge ({sol.message})")
        return p_a, self.advance(q_prev, p_a, t_prev)[1]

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
        return self.advance(q0a, self.base.masses[:, None] * v0a, t0)[0]

    def step(self, q_prev: Array, q: Array, t: float = 0.0) -> Array:
        return self.advance(q, self.momentum_plus(q_prev, q, t), t)[0]

    def states(self, q0: ArrayLike, v0: ArrayLike, steps: int, start: str = "legendre",
               u: Array | None = None, t0: float = 0.0) -> Iterator[Array]:
        """q_1 .. q_steps, carrying (q, p) from p_0 = M v_0."""
        x = np.asarray(q0, dtype=np.float64)
        p = self.base.masses[:, None] * np.asarray(v0, dtype=np.float64)
        for k in range(steps):
            x, p = self.advance(x, p, t0 + k * self.h)
            yield x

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
