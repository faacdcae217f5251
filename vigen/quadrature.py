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

    def describe(self) -> str:
        """Short text such as ``simpson (nodes 0, 1/2, 1; weights 1/6, 2/3, 1/6)``."""
        nodes = ", ".join(str(t) for t in self.nodes)
        weights = ", ".join(str(w) for w in self.weights)
        return f"{self.name} (nodes {nodes}; weights {weights})"


def _exact_degree(nodes: tuple[Fraction, ...], weights: tuple[Fraction, ...]) -> int:
    """Largest d with ``sum_m w_m tau_m^k == 1/(k+1)`` for all k <= d (capped at 64)."""
    degree = -1
    for k in range(65):
        if sum(w * t**k for t, w in zip(nodes, weights)) != Fraction(1, k + 1):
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
