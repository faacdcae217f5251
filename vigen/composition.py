"""Symmetric composition of a symmetric second-order scheme (docs/math.md section 12).

A composition with coefficients gamma_1 .. gamma_s (palindromic, summing to 1) is the
one-step map on (q, p)

    Psi_h = Phi_{gamma_s h} o ... o Phi_{gamma_1 h},

each Phi_{gamma h} the base forced variational integrator in momentum form: from (x, pi)
solve ``p^-(x, x'; gamma h) = pi`` for x', then ``pi' = p^+(x, x'; gamma h)``. Over a
symmetric base (Phi_{-h} = Phi_h^{-1}) a palindromic composition is symmetric, so its order
is even; the named methods reach 4, 6 and 8 (Yoshida 1990, Suzuki 1990, Kahan and Li 1997).

This module holds the coefficients (exact closed forms, or the published 26-digit
decimals, rounded once to binary64) and :func:`composition_order`, which measures the
order of any coefficient list on a test where every order condition is active.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import mpmath

SUM_TOLERANCE = 1e-12
"""The coefficients must sum to 1 within this (relative to the largest |gamma|)."""
SYMMETRY_TOLERANCE = 1e-14
"""... and be palindromic within this (relative to the largest |gamma|)."""
MAX_STAGES = 64
"""More stages than this are refused (the named methods use at most 25)."""
MAX_FRACTION = 100.0
"""A coefficient larger than this in size is refused: a stage of 100 steps is no composition
(the named methods stay below 2), and the sum-to-1 test loses its meaning at such sizes."""
MIN_FRACTION = 1e-6
"""A coefficient smaller than this in size is refused: a stage of step gamma h divides by gamma h
(its momentum is M (x' - x) / (gamma h)), so at gamma = 0 it is undefined and below 1e-6 it
multiplies the positions' round-off by more than 10^6 (the named methods stay above 0.15)."""

_KAHAN_LI_8 = ("0.74167036435061295344822780", "-0.40910082580003159399730010", "0.19075471029623837995387626",
               "-0.57386247111608226665638773", "0.29906418130365592384446354", "0.33462491824529818378495798",
               "0.31529309239676659663205666", "-0.79688793935291635401978884")
"""Kahan and Li (1997), s15odr8: the first eight of 15 palindromic coefficients."""
_YOSHIDA_6 = ("0.78451361047755726381949763", "0.23557321335935813368479318", "-1.17767998417887100694641568",
              "1.31518632068391121888424973")
"""Yoshida (1990), solution A of order 6: the first four of 7 palindromic coefficients."""


def _palindrome(half: tuple[str, ...]) -> tuple[mpmath.mpf, ...]:
    first = tuple(mpmath.mpf(x) for x in half)
    return first + first[-2::-1]


def _triple_jump(p: int) -> tuple[mpmath.mpf, mpmath.mpf, mpmath.mpf]:
    """Yoshida's triple jump raising a symmetric order ``p`` to ``p + 2``."""
    root = mpmath.root(2, p + 1)
    outer = 1 / (2 - root)
    return outer, -root * outer, outer


def _suzuki(p: int) -> tuple[mpmath.mpf, ...]:
    """Suzuki's five-fold fractal raising order ``p`` to ``p + 2``: (a, a, 1 - 4a, a, a)."""
    a = 1 / (4 - mpmath.root(4, p + 1))
    return a, a, 1 - 4 * a, a, a


def _nest(outer: tuple[mpmath.mpf, ...], inner: tuple[mpmath.mpf, ...]) -> tuple[mpmath.mpf, ...]:
    return tuple(o * i for o in outer for i in inner)


@cache
def _named() -> dict[str, tuple[tuple[mpmath.mpf, ...], int, str]]:
    with mpmath.workdps(40):
        return {
            "yoshida4": (_triple_jump(2), 4, "Yoshida's triple jump (3 stages)"),
            "suzuki4": (_suzuki(2), 4, "Suzuki's fractal (5 stages)"),
            "yoshida6": (_palindrome(_YOSHIDA_6), 6, "Yoshida's solution A (7 stages)"),
            "suzuki6": (_nest(_suzuki(4), _suzuki(2)), 6, "Suzuki's fractal of his fractal (25 stages)"),
            "kahan-li8": (_palindrome(_KAHAN_LI_8), 8, "Kahan and Li's s15odr8 (15 stages)"),
        }


NAMES = ("yoshida4", "suzuki4", "yoshida6", "suzuki6", "kahan-li8")
"""The named compositions a spec may give (``discretization.composition``)."""


@dataclass(frozen=True)
class Composition:
    """A symmetric composition: its stage fractions and what the plan needs of them.

    ``gammas[i]`` is stage i's fraction of the step; ``sizes`` the distinct fractions in
    order of first use, with 1.0 (the whole step, which the momentum solve of the
    position form uses) last; ``stage_size[i]`` the index of stage i's fraction in
    ``sizes``; ``offsets[i] = gamma_1 + ... + gamma_{i-1}``, where stage i starts, and
    ``offsets[s] = 1``.
    """

    name: str
    gammas: tuple[float, ...]
    order: int
    describe: str

    @property
    def stages(self) -> int:
        return len(self.gammas)

    @property
    def sizes(self) -> tuple[float, ...]:
        out: list[float] = []
        for g in self.gammas:
            if g not in out:
                out.append(g)
        return (*[g for g in out if g != 1.0], 1.0)

    @property
    def stage_size(self) -> tuple[int, ...]:
        return tuple(self.sizes.index(g) for g in self.gammas)

    @property
    def full(self) -> int:
        """The index of the whole step in ``sizes``."""
        return len(self.sizes) - 1

    @property
    def offsets(self) -> tuple[float, ...]:
        out = [0.0]
        exact = mpmath.mpf(0)
        with mpmath.workdps(40):
            for g in self.gammas[:-1]:
                exact += mpmath.mpf(g)
                out.append(float(exact))
        return (*out, 1.0)


def named(name: str) -> Composition:
    """The named composition ``name`` (one of :data:`NAMES`)."""
    values, order, text = _named()[name]
    return Composition(name, tuple(float(v) for v in values), order, text)


def _strang_defect(gammas: tuple[mpmath.mpf, ...], h: mpmath.mpf) -> mpmath.mpf:
    """|Psi_h - exp(h (A + B))| for the composition of Strang's splitting
    ``exp(h A/2) exp(h B) exp(h A/2)`` of two fixed non-commuting 3 x 3 matrices: a
    symmetric second-order method for which no order condition is void."""
    a = mpmath.matrix([[0, 1, 0], [-1, 0, mpmath.mpf(1) / 3], [mpmath.mpf(1) / 5, 0, 0]])
    b = mpmath.matrix([[mpmath.mpf(1) / 2, 0, 0], [1, 0, -1], [0, mpmath.mpf(2) / 7, 1]])
    out = mpmath.eye(3)
    for g in gammas:
        half = mpmath.expm(a * (g * h / 2))
        out = half * mpmath.expm(b * (g * h)) * half * out
    return mpmath.mnorm(out - mpmath.expm((a + b) * h), 1)


def composition_order(gammas: tuple[float, ...]) -> int:
    """The order of the composition of a symmetric second-order method with ``gammas``
    (palindromic, summing to 1), measured: the local defect on the Strang test
    (:func:`_strang_defect`, 60 digits) at h = 1/(8 g) and 1/(16 g), g = max(1, max |gamma|) so
    that every stage step stays small, falls by 2^(p+1); p is the even order that slope rounds to,
    at least 2 (a consistent symmetric composition) and at most what the necessary conditions
    allow: sum gamma^3 = 0 for order 4, and sum gamma^5, sum gamma^7 = 0 for 6 and 8 (to 1e-10
    of sum |gamma|^k). Large steps, because binary64 coefficients meet the conditions only to
    round-off: at smaller ones the residual 1e-16 h^3 of the fourth-order condition would hide
    an h^9 defect."""
    cap = 10
    for power, below in ((3, 2), (5, 4), (7, 6)):
        if abs(math.fsum(g ** power for g in gammas)) > 1e-10 * math.fsum(abs(g) ** power for g in gammas):
            cap = below
            break
    with mpmath.workdps(60):
        g = tuple(mpmath.mpf(x) for x in gammas)
        # binary64 inputs never sum to 1 exactly: test the coefficients' own order conditions
        g = tuple(x / sum(g) for x in g)
        size = max(1, max(abs(x) for x in g))
        e1 = _strang_defect(g, mpmath.mpf(2) ** -3 / size)
        e2 = _strang_defect(g, mpmath.mpf(2) ** -4 / size)
        if e2 == 0:
            return cap
        slope = float(mpmath.log(e1 / e2, 2)) - 1
    return max(2, min(int(round(slope / 2)) * 2, cap))
