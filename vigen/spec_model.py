"""The validated, normalized spec: frozen value types handed to the symbolic stages.

Produced by :func:`vigen.spec.load_spec` (which owns parsing and validation); nothing
downstream reads YAML or data files. Every per-edge quantity is expanded to one value per
edge, in the order of ``edges``; every per-agent quantity to one value per agent, whether
it was written inline or in a data file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from .composition import Composition
from .quadrature import QuadratureRule


class Start(str, Enum):
    """How q_1 is obtained from (q_0, v_0)."""

    LEGENDRE = "legendre"  # solve p_0 = p_0^-(q_0, q_1), p_0 = M v_0 (second order)
    EULER = "euler"        # q_1 = q_0 + h v_0, as in the paper (first order)


class EnergyDefinition(str, Enum):
    """Which discrete energy ``energy(q, q_next)`` reports."""

    DISCRETE = "discrete"  # docs/math.md section 5
    PAPER = "paper"        # the paper's printed definition (scaled by h, potential twice)


@dataclass(frozen=True)
class Expression:
    """An expression written by the user, kept as text with where it came from.

    It is parsed by :mod:`vigen.expr` (a whitelist parser), never evaluated.
    ``path`` is the field path (``potential.expr``) and ``line`` the 1-based spec line.
    """

    text: str
    path: str
    line: int | None = field(default=None, compare=False)  # where it was, not what it is


@dataclass(frozen=True)
class Parameter:
    """A named numeric parameter of an expression, one value per edge (or per agent).

    A per-edge parameter given per edge end (``{ij: ..., ji: ...}``) is *directed*:
    ``values`` are the values at each edge's first agent i, ``values_ji`` those at its
    second agent j (None: one value per edge, the same at both ends; the spec stage stores
    None when the two ends agree, so a directed parameter is one whose ends differ).
    """

    name: str
    values: tuple[float, ...]
    values_ji: tuple[float, ...] | None = None

    @property
    def directed(self) -> bool:
        return self.values_ji is not None


@dataclass(frozen=True)
class Potential:
    """Pairwise potential V_ij(q_i, q_j), summed once per edge.

    kind ``distance``: V_ij = 1/4 (|q_i - q_j|^2 - d_ij^2)^2 with ``distances``;
    kind ``expression``: ``expr`` in r = q_i - q_j, q_i, q_j and ``parameters``;
    kind ``none``: V = 0.

    Per edge end (docs/math.md section 10): ``distances_ji`` the distances agent j steers
    to (None: the same as agent i's), ``mismatch`` (mu_ij, mu_ji) the amounts each end adds
    to its distance (None: no mismatch).
    """

    kind: str
    distances: tuple[float, ...] = ()
    expr: Expression | None = None
    parameters: tuple[Parameter, ...] = ()
    distances_ji: tuple[float, ...] | None = None
    mismatch: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    @property
    def directed(self) -> bool:
        """Whether an edge's two ends pull to different targets (the edge is then not conservative)."""
        if self.kind == "distance":
            return self.distances_ji is not None or (self.mismatch is not None and self.mismatch[0] != self.mismatch[1])
        return any(p.directed for p in self.parameters)


@dataclass(frozen=True)
class Force:
    """Force on agent i from edge (i, j); agent j gets it with i and j swapped.

    kind ``consensus``: f_ij = -w_ij (v_i - v_j) with ``gains``;
    kind ``expression``: vector ``expr`` in q_i, q_j, v_i, v_j, r and ``parameters``;
    kind ``none``: no edge force.
    """

    kind: str
    gains: tuple[float, ...] = ()
    expr: Expression | None = None
    parameters: tuple[Parameter, ...] = ()
    gains_ji: tuple[float, ...] | None = None
    """The gains agent j of each edge uses (None: the same as agent i's ``gains``)."""

    @property
    def directed(self) -> bool:
        if self.kind == "consensus":
            return self.gains_ji is not None
        return any(p.directed for p in self.parameters)


@dataclass(frozen=True)
class AgentTerm:
    """A per-agent expression in q, v (and the agent's mass ``m``) with per-agent parameters.

    Used for ``agent_force`` (a vector) and ``lagrangian`` (a scalar replacing
    1/2 m |v|^2).
    """

    expr: Expression
    parameters: tuple[Parameter, ...] = ()


@dataclass(frozen=True)
class Newton:
    """Stopping rule of the Newton solve of implicit schemes.

    Converged when ``max|R| <= tolerance * (1 + max|p|)`` (residual scaled by the
    momentum) or the update ``max|dq| <= tolerance * (1 + max|q|)``; failure after
    ``max_iterations``.
    """

    tolerance: float = 1e-12
    max_iterations: int = 50


@dataclass(frozen=True)
class Discretization:
    """How the action and the virtual work are discretized.

    ``lagrangian`` is the quadrature rule of the discrete Lagrangian, ``potential`` an
    optional separate rule for its potential part (default: the same rule), ``force``
    the rule of the discrete forces. ``preset`` names a documented bundle of these
    (``paper-eq20``: the scheme printed in the paper).
    """

    step: float
    lagrangian: QuadratureRule
    force: QuadratureRule
    start: Start = Start.LEGENDRE
    newton: Newton = Newton()
    allow_inconsistent: bool = False
    preset: str | None = None          # e.g. "paper-eq20"
    energy: EnergyDefinition = EnergyDefinition.DISCRETE
    potential: QuadratureRule | None = None
    composition: Composition | None = None
    """A symmetric composition of the scheme (docs/math.md section 12), or None."""
    galerkin: Galerkin | None = None
    """A Galerkin discrete Lagrangian (docs/math.md section 13), or None: ``lagrangian`` and
    ``force`` then hold its quadrature (decimal nodes, for the manifest) or the spec's force rule."""

    @property
    def potential_rule(self) -> QuadratureRule:
        return self.lagrangian if self.potential is None else self.potential


GALERKIN_MAX_DEGREE = 5
"""Largest polynomial degree r of a Galerkin discrete Lagrangian (its blocks have (r n)^2 entries)."""


@dataclass(frozen=True)
class Galerkin:
    """A Galerkin discrete Lagrangian (docs/math.md section 13): ``family`` gauss or lobatto,
    polynomial ``degree`` r; ``force`` the spec's own force rule along the polynomial, or None
    (the forces at the Galerkin quadrature's nodes)."""

    family: str
    degree: int
    force: QuadratureRule | None = None

    @property
    def order(self) -> int:
        """2r; with a force rule of exact degree d and forces in the model, min(2r, d + 1)."""
        return 2 * self.degree

    def describe(self) -> str:
        nodes = self.degree if self.family == "gauss" else self.degree + 1
        return (f"galerkin {self.family} degree {self.degree} (a degree-{self.degree} polynomial through "
                f"{self.degree + 1} control points, {nodes} {self.family.capitalize()} nodes)")


@dataclass(frozen=True)
class Initial:
    """Initial positions q_0 and velocities v_0, shape (s, n) each; for rigid agents also the
    attitudes (unit quaternions ``[w, x, y, z]`` in 3-D, one angle in 2-D) and the body angular
    velocities (3 numbers in 3-D, one in 2-D), one row per agent (None: identity and zero)."""

    positions: tuple[tuple[float, ...], ...]   # shape (s, n)
    velocities: tuple[tuple[float, ...], ...]  # shape (s, n)
    attitudes: tuple[tuple[float, ...], ...] | None = None           # (s, 4) or (s, 1)
    angular_velocities: tuple[tuple[float, ...], ...] | None = None  # (s, 3) or (s, 1)


@dataclass(frozen=True)
class Attitude:
    """The attitude model of rigid agents (docs/math.md section 14), top-level key ``attitude``.

    ``potential``: ``alignment`` (per edge ``k tr(I - R_i^T R_j)`` with ``alignment_gains``),
    ``expression`` (``expr`` in ``R_i``, ``R_j`` and ``r = q_i - q_j`` with per-edge
    ``potential_parameters``) or ``none``. ``force``: ``damping`` (body torque ``-c Omega_i``
    with ``damping``, one per agent), ``expression`` (a body torque in ``R``, ``Omega`` (3-D) or
    ``omega`` (2-D), ``t`` with per-agent ``force_parameters``) or ``none``.
    """

    potential: str = "none"
    alignment_gains: tuple[float, ...] = ()
    potential_expr: Expression | None = None
    potential_parameters: tuple[Parameter, ...] = ()
    force: str = "none"
    damping: tuple[float, ...] = ()
    force_expr: Expression | None = None
    force_parameters: tuple[Parameter, ...] = ()


@dataclass(frozen=True)
class Rigid:
    """Rigid agents (docs/math.md section 14): principal moments of inertia per agent (3 in 3-D,
    1 in 2-D) and the attitude model."""

    inertias: tuple[tuple[float, ...], ...]
    attitude: Attitude = Attitude()


@dataclass(frozen=True)
class Leader:
    """An agent with a prescribed motion (docs/math.md section 11): ``velocity`` (n numbers, from
    its initial position) or ``path`` (n expressions in t). Its positions are inputs of the
    followers' equations; its own row is not solved."""

    agent: int
    velocity: tuple[float, ...] | None = None
    path: tuple[Expression, ...] | None = None


@dataclass(frozen=True)
class Spec:
    """A validated spec. ``masses`` has one entry per agent, the per-edge tuples one per edge.

    ``runtime`` names the model parameters that the generated steppers take as run-time
    inputs (the spec's values are their defaults), in the order the spec gives: ``h``
    (the step), ``m`` (the masses), ``d`` (distances), ``w`` (consensus gains) or the name
    of a user parameter. ``data_fields`` lists the fields of the normalized spec whose
    values came from data files (``graph.edges``, ``potential.distance``, ``agents.mass``,
    ``potential.parameters.k``, ...; a target shape counts as ``potential.distance``):
    where the values came from, not what they are, so it is not compared.
    """

    name: str
    dimension: int
    masses: tuple[float, ...]
    edges: tuple[tuple[int, int], ...]
    potential: Potential
    force: Force
    discretization: Discretization
    agent_force: AgentTerm | None = None
    lagrangian: AgentTerm | None = None
    initial: Initial | None = None
    horizon: float | None = None
    runtime: tuple[str, ...] = ()
    control: str | None = None
    """``"force"``: per-agent force inputs held on each interval (docs/math.md section 9)."""
    leaders: tuple[Leader, ...] = ()
    """The agents with a prescribed motion, by agent index."""
    rigid: Rigid | None = None
    """Rigid agents with attitudes (docs/math.md section 14), or None: point masses."""
    source: str = "<spec>"
    warnings: tuple[str, ...] = field(default=(), compare=False)
    data_fields: tuple[str, ...] = field(default=(), compare=False)

    @property
    def agents(self) -> int:
        return len(self.masses)
