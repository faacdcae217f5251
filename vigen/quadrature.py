"""Quadrature rules on [0, 1] in exact rationals.

A rule approximates ``int_0^1 f(tau) dtau ~= sum_m w_m f(tau_m)``. vigen uses the
same rules for the discrete Lagrangian and for the discrete forces (docs/math.md section 2):

    L_d(q0, q1)   = h sum_m w_m L(q(tau_m), v)
    F_d^-(q0, q1) = h sum_m w_m (1 - tau_m) F(q(tau_m), v)
    F_d^+(q0, q1) = h sum_m w_m tau_m F(q(tau_m), v)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction
from functools import cache

import mpmath


@dataclass(frozen=True)
class QuadratureRule:
    """Nodes ``tau_m`` in [0, 1] and weights ``w_m``, exact rationals.

    ``degree`` (derived) is the largest d such that the rule integrates every
    polynomial of degree <= d exactly on [0, 1]; -1 when it does not even
    integrate constants (weights not summing to one).
    """

    name: str
    nodes: tuple[Fraction, ...]
    weights: tuple[Fraction, ...]
    degree: int = field(init=False)

    def __post_init__(self) -> None:
        if len(self.nodes) != len(self.weights) or not self.nodes:
            raise ValueError("a rule needs as many weights as nodes, and at least one node")
        object.__setattr__(self, "degree", _exact_degree(self.nodes, self.weights))

    @property
    def consistent(self) -> bool:
        """True when the weights sum to 1 and every node lies in [0, 1]."""
        return sum(self.weights) == 1 and all(0 <= t <= 1 for t in self.nodes)

    @property
    def symmetric(self) -> bool:
        """True when the rule is invariant under ``tau -> 1 - tau``.

        A symmetric rule gives a time-symmetric discrete Lagrangian (or discrete
        force pair), which is what makes a variational integrator second order.
        """
        pairs = sorted(zip(self.nodes, self.weights))
        mirrored = sorted((1 - t, w) for t, w in zip(self.nodes, self.weights))
        return pairs == mirrored

    @property
    def is_builtin(self) -> bool:
        return BUILTIN.get(self.name) == self

    @property
    def numeric_degree(self) -> int:
        """The largest d such that the rule integrates every monomial of degree <= d on [0, 1] to
        within :data:`NUMERIC_EXACTNESS` (relative): the degree a rule given in decimals (Gauss
        nodes to 16 digits) has in binary64, where its exact ``degree`` may be 1."""
        return _exact_degree(self.nodes, self.weights, NUMERIC_EXACTNESS)

    def describe(self) -> str:
        """Short text such as ``simpson (nodes 0, 1/2, 1; weights 1/6, 2/3, 1/6)``."""
        nodes = ", ".join(str(t) for t in self.nodes)
        weights = ", ".join(str(w) for w in self.weights)
        return f"{self.name} (nodes {nodes}; weights {weights})"


NUMERIC_EXACTNESS = 1e-12
"""Relative error of a monomial's integral below which :attr:`QuadratureRule.numeric_degree`
counts it as integrated exactly (round-off, not a lower degree)."""


def _exact_degree(nodes: tuple[Fraction, ...], weights: tuple[Fraction, ...], tolerance: float = 0.0) -> int:
    """Largest d with ``sum_m w_m tau_m^k == 1/(k+1)`` for all k <= d (capped at 64): exactly, or
    to ``tolerance`` relative when it is not 0."""
    degree = -1
    for k in range(65):
        moment = sum(w * t**k for t, w in zip(nodes, weights))
        if (abs(float(moment * (k + 1)) - 1.0) > tolerance) if tolerance else moment != Fraction(1, k + 1):
            break
        degree = k
    return degree


def _rule(name: str, nodes: list[str], weights: list[str]) -> QuadratureRule:
    return QuadratureRule(name, tuple(Fraction(t) for t in nodes), tuple(Fraction(w) for w in weights))


BUILTIN: dict[str, QuadratureRule] = {
    r.name: r
    for r in (
        _rule("left", ["0"], ["1"]),
        _rule("right", ["1"], ["1"]),
        _rule("midpoint", ["1/2"], ["1"]),
        _rule("trapezoidal", ["0", "1"], ["1/2", "1/2"]),
        _rule("simpson", ["0", "1/2", "1"], ["1/6", "4/6", "1/6"]),
    )
}
"""The five rules of docs/math.md section 2, by name."""


def builtin(name: str) -> QuadratureRule:
    """The built-in rule called ``name``; ``KeyError`` if there is none."""
    return BUILTIN[name]


def custom(nodes: list[Fraction], weights: list[Fraction], name: str = "custom") -> QuadratureRule:
    """A user-given rule; consistency is the caller's to check (see ``consistent``)."""
    return QuadratureRule(name, tuple(nodes), tuple(weights))


GALERKIN_DIGITS = 17
"""Digits of the Galerkin nodes and weights in kernels and in the manifest's record of the rule."""


@cache
def galerkin_nodes(family: str, degree: int) -> tuple[tuple[mpmath.mpf, ...], tuple[mpmath.mpf, ...]]:
    """Gauss (``degree`` nodes) or Lobatto (``degree + 1`` nodes) on [0, 1], in 40 digits: the roots
    of the Legendre polynomial P_r, or 0, 1 and the roots of P_r'; weights from the moment equations
    ``sum_m b_m tau_m^j = 1/(j + 1)``, so both integrate every degree <= 2r - 1 exactly."""
    with mpmath.workdps(40):
        if family == "gauss":
            roots = [mpmath.findroot(lambda x: mpmath.legendre(degree, x),
                                     mpmath.cos(mpmath.pi * (k + mpmath.mpf(3) / 4) / (degree + mpmath.mpf(1) / 2)))
                     for k in range(degree)]
            nodes = sorted((1 + x) / 2 for x in roots)
        elif family == "lobatto":
            def slope(x: mpmath.mpf) -> mpmath.mpf:
                return mpmath.diff(lambda y: mpmath.legendre(degree, y), x)

            quarter = mpmath.mpf(1) / 4
            inner = [mpmath.findroot(slope, -mpmath.cos(mpmath.pi * (k + quarter) / (degree - quarter)))
                     for k in range(degree - 1)]
            nodes = [mpmath.mpf(0), *sorted((1 + x) / 2 for x in inner), mpmath.mpf(1)]
        else:
            raise ValueError(f"unknown Galerkin family {family!r}")
        size = len(nodes)
        vander = mpmath.matrix([[t ** j for t in nodes] for j in range(size)])
        moments = mpmath.matrix([mpmath.mpf(1) / (j + 1) for j in range(size)])
        weights = mpmath.lu_solve(vander, moments)
        return tuple(nodes), tuple(weights[m] for m in range(size))


def galerkin_rule(family: str, degree: int) -> QuadratureRule:
    """The Galerkin quadrature as a rule of decimal fractions of :data:`GALERKIN_DIGITS` digits
    (what the manifest and equations.md record; its weights need not sum to exactly 1)."""
    nodes, weights = galerkin_nodes(family, degree)
    return custom([Fraction(mpmath.nstr(t, GALERKIN_DIGITS)) for t in nodes],
                  [Fraction(mpmath.nstr(w, GALERKIN_DIGITS)) for w in weights],
                  name=f"{family}{len(nodes)}")
