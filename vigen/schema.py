"""The structure of a spec as pydantic v2 models, and its JSON Schema.

These models say what a spec may contain: the keys of every mapping (unknown keys are
refused, required ones must be there), the type of every value (strictly: no string is
read as a number, no boolean as an integer), the choices of every enumerated value and
the ranges that do not depend on anything else (``step > 0``, ``1e-15 <= tolerance < 1``).
Validation is strict and runs on plain data (:func:`plain_data` of the YAML document).

What depends on more than one value is not here: list lengths against the number of
edges or agents, agent indices against the number of agents, the size limits of
:mod:`vigen.limits` (set at run time), reserved names, quadrature consistency, presets
against explicit rules. :mod:`vigen.spec` checks those, as small functions, on the
validated models, and turns everything into the frozen dataclasses of
:mod:`vigen.spec_model`.

:func:`check_structure` validates a document and turns each pydantic error into a
field path and words: its ``loc`` is followed through the type tree of
:class:`SpecModel` (union tags dropped, keys and indices kept), so the path names the
YAML node and :mod:`vigen.spec` finds its line; the :class:`Say` marker of the field
tells how to word the problem (``got -1.0; expected a time step > 0``).

:func:`json_schema_text` is the JSON Schema (draft 2020-12) of :class:`SpecModel`, for
editors (``vigen schema``).
"""

from __future__ import annotations

import difflib
import json
import keyword
import re
import types
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Annotated, Any, ClassVar, Literal, Union, get_args, get_origin

import annotated_types as at
from pydantic import BaseModel, ConfigDict, Discriminator, Field, StringConstraints, Tag, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

from .composition import MAX_STAGES as COMPOSITION_MAX_STAGES
from .composition import NAMES as COMPOSITION_NAMES
from .limits import Limits
from .quadrature import BUILTIN
from .spec_model import GALERKIN_MAX_DEGREE
from .yamlio import PathPart

Path_ = tuple[PathPart, ...]

__all__ = [
    "C_KEYWORDS", "IDENT_EXPECTED", "IDENT_PATTERN", "MAX_ITERATIONS", "NAME_EXPECTED", "NAME_MAX", "NAME_PATTERN",
    "PRESETS", "PRESET_KEYS", "RATIONAL_EXPECTED", "RATIONAL_MAX_CHARS", "RATIONAL_PATTERN", "RESERVED_NAMES",
    "RULE_MAX_NODES", "TOLERANCE_MAX", "TOLERANCE_MIN", "BadText", "Say", "SpecModel", "Wording",
    "check_structure", "json_schema", "json_schema_text", "plain_data",
]

# -- vocabulary shared with vigen.spec ---------------------------------------------------

NAME_PATTERN = r"^[a-z][a-z0-9_]*$"
NAME_MAX = 64
IDENT_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"
RATIONAL_PATTERN = r"^\s*[+-]?(?:[0-9]+/[0-9]+|[0-9]+(?:\.[0-9]+)?)\s*$"
RATIONAL_MAX_CHARS = 40
RULE_MAX_NODES = 64
DATA_NAME_PATTERN = r"^.+\.(csv|npy)$"
"""A data file reference: a path relative to the spec's folder, ending in .csv or .npy."""
DATA_NAME_MAX = 1024
SHA256_PATTERN = r"^[0-9a-f]{64}$"
TOLERANCE_MIN = 1e-15
"""Smallest Newton tolerance: below it the relative stopping test asks for less than a
few units in the last place of a double, and cannot be met reliably."""
TOLERANCE_MAX = 1.0
"""Newton tolerances must be below 1: at 1 or more any iterate passes the test."""
MAX_ITERATIONS = 1000
"""Largest Newton iteration cap (the C stepper counts iterations in an ``int``; Newton
with the exact Jacobian that has not converged in 1000 iterations never will)."""

C_KEYWORDS = frozenset((
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while bool true false alignas alignof constexpr nullptr "
    "static_assert thread_local typeof typeof_unqual asm"
).split())
"""C99 to C23 keywords (and ``asm``): a spec name becomes C symbols."""

RESERVED_NAMES = frozenset(
    "q_i q_j v_i v_j r q v m dot norm sqrt exp log sin cos tanh pi".split()
)
"""Names expressions use for themselves; a parameter may not take one."""

PRESETS = ("paper-eq20",)
"""Accepted values of ``discretization.preset``."""
PRESET_KEYS = ("lagrangian", "potential", "force", "start", "allow_inconsistent")
"""The ``discretization`` keys a preset sets (and that may not be given with it)."""

RuleName = Literal["left", "right", "midpoint", "trapezoidal", "simpson"]
if set(RuleName.__args__) != set(BUILTIN):  # type: ignore[attr-defined]  # keep in step with quadrature
    raise RuntimeError("schema.RuleName must list the built-in rules of vigen.quadrature")


@dataclass(frozen=True)
class Say:
    """How :func:`check_structure` words a problem with the value it annotates.

    ``kind`` picks the wording (``number``, ``integer``, ``count``, ``choice``, ``per_item``,
    ``matrix``, ``pair``, ``edges``, ``rational``, ``nodes``, ``rule``, ``expr``,
    ``name``, ``param_names``, ``bool``, ``agents``, ``typed``, ``data_file``, ``data_ref``,
    ``sha256``, ``runtime``, ``runtime_name``); ``what`` names the
    value (``a time step``); ``per`` is ``edge`` or ``agent`` for one-or-a-list values;
    ``limit`` names the :class:`~vigen.limits.Limits` field that bounds an integer at
    run time. ``{section}`` in ``what`` stands for the top-level key.
    """

    kind: str
    what: str = ""
    per: str = ""
    limit: str = ""


class _Model(BaseModel):
    """Strict, closed, frozen: the base of every spec mapping."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)
    what: ClassVar[str] = ""
    """The mapping as shown in ``expected a mapping (...)``."""
    context: ClassVar[str] = ""
    """Appended to key problems (`` for potential type none``); ``{section}`` allowed."""


def _tag_file(value: Any) -> str | None:
    """``file`` for a string, ``ref`` for a mapping (a data reference), None otherwise."""
    return "file" if isinstance(value, str) else "ref" if isinstance(value, dict) else None


def _tag_one_or_list(value: Any) -> str:
    return "list" if isinstance(value, list) else _tag_file(value) or "one"


def _tag_per_end(value: Any) -> str:
    """``ends`` for ``{ij: ..., ji: ...}`` (a value per edge end), else as :func:`_tag_one_or_list`."""
    if isinstance(value, dict) and ("ij" in value or "ji" in value):
        return "ends"
    return _tag_one_or_list(value)


def _tag_list_or_file(value: Any) -> str:
    return _tag_file(value) or "list"


def _tag_file_only(value: Any) -> str:
    return _tag_file(value) or "file"


def _tag_count_or_list(value: Any) -> str:
    return "list" if isinstance(value, list) else "file" if isinstance(value, dict) else "count"


def _tag_rational(value: Any) -> str:
    return "text" if isinstance(value, str) else "number"


def _tag_rule(value: Any) -> str:
    if isinstance(value, str):
        return "builtin"
    return "galerkin" if isinstance(value, dict) and "galerkin" in value else "custom"


def _unset(description: str) -> Any:
    """An optional field that may be left out but not given as null."""
    return Field(default=None, description=description)


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]

DataName = Annotated[str, StringConstraints(pattern=DATA_NAME_PATTERN, max_length=DATA_NAME_MAX), Field(
    description="a data file: a path relative to the spec's folder, ending in .csv or .npy")]


class DataFileModel(_Model):
    """A data file with the sha256 it must have (the normalized spec's form of a data reference)."""

    what: ClassVar[str] = "{file: PATH, sha256: HEX}"
    context: ClassVar[str] = " for a data file reference"
    file: Annotated[DataName, Say("data_file")]
    sha256: Annotated[str, StringConstraints(pattern=SHA256_PATTERN), Say("sha256"), Field(
        description="the sha256 of the file, 64 lowercase hex digits; the file must match it")] = _unset(
        "the sha256 of the file, 64 lowercase hex digits; the file must match it")


DataFile = Tag("file")
DataRef = Tag("ref")

OneOrListPositive = Annotated[
    Union[Annotated[Positive, Tag("one")], Annotated[list[Positive], Tag("list")],  # noqa: UP007
          Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef]],
    Discriminator(_tag_one_or_list)]
"""One number > 0 for every edge (agent), a list with one per edge (agent), or a data file of them."""
OneOrListFinite = Annotated[
    Union[Annotated[Finite, Tag("one")], Annotated[list[Finite], Tag("list")],  # noqa: UP007
          Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef]],
    Discriminator(_tag_one_or_list)]
"""One finite number for every edge (agent), a list with one per edge (agent), or a data file of them."""



class EndsPositive(_Model):
    """A per-edge value given per edge end: ``ij`` at the edge's first agent, ``ji`` at its second."""

    what: ClassVar[str] = "{ij: ..., ji: ...} (one value, or one per edge, for each end)"
    context: ClassVar[str] = " for a value per edge end"
    ij: Annotated[OneOrListPositive, Say("per_item", "a value", per="edge"), Field(
        description="the value at the edge's first agent i (agent i steers with it)")]
    ji: Annotated[OneOrListPositive, Say("per_item", "a value", per="edge"), Field(
        description="the value at the edge's second agent j (agent j steers with it)")]


class EndsFinite(_Model):
    """A per-edge value given per edge end: ``ij`` at the edge's first agent, ``ji`` at its second."""

    what: ClassVar[str] = "{ij: ..., ji: ...} (one value, or one per edge, for each end)"
    context: ClassVar[str] = " for a value per edge end"
    ij: Annotated[OneOrListFinite, Say("per_item", "a value", per="edge"), Field(
        description="the value at the edge's first agent i (agent i steers with it)")]
    ji: Annotated[OneOrListFinite, Say("per_item", "a value", per="edge"), Field(
        description="the value at the edge's second agent j (agent j steers with it)")]


PerEndPositive = Annotated[
    Union[Annotated[Positive, Tag("one")], Annotated[list[Positive], Tag("list")],  # noqa: UP007
          Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef], Annotated[EndsPositive, Tag("ends")]],
    Discriminator(_tag_per_end)]
"""A per-edge value > 0 (:data:`OneOrListPositive`), or ``{ij: ..., ji: ...}``: one for each edge end."""
PerEndFinite = Annotated[
    Union[Annotated[Finite, Tag("one")], Annotated[list[Finite], Tag("list")],  # noqa: UP007
          Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef], Annotated[EndsFinite, Tag("ends")]],
    Discriminator(_tag_per_end)]
"""A finite per-edge value (:data:`OneOrListFinite`), or ``{ij: ..., ji: ...}``: one for each edge end."""

Matrix = Annotated[
    Union[Annotated[list[list[Finite]], Tag("list")],  # noqa: UP007
          Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef]],
    Discriminator(_tag_list_or_file)]
"""s x n numbers, one row per agent, inline or in a data file."""

Rational = Annotated[
    Union[Annotated[Finite, Tag("number")],  # noqa: UP007
          Annotated[str, StringConstraints(pattern=RATIONAL_PATTERN, max_length=RATIONAL_MAX_CHARS), Tag("text")]],
    Discriminator(_tag_rational), Say("rational")]

Identifier = Annotated[str, StringConstraints(pattern=IDENT_PATTERN, max_length=NAME_MAX)]
EdgeParameters = Annotated[
    dict[Identifier, Annotated[PerEndFinite, Say("per_item", "a parameter value", per="edge")]],
    Say("param_names"),
    Field(description="named numeric parameters of the expression: one number, one per edge, or "
                      "{ij: ..., ji: ...} (one for each edge end)")]
AgentParameters = Annotated[
    dict[Identifier, Annotated[OneOrListFinite, Say("per_item", "a parameter value", per="agent")]],
    Say("param_names"),
    Field(description="named numeric parameters of the expression: one number, or one per agent")]
Expr = Annotated[str, Say("expr"), Field(
    description="an expression, parsed by vigen's whitelist parser (numbers, parameters, pi, + - * / **, "
                "r[0], dot, norm, sqrt, exp, log, sin, cos, tanh)")]


# -- the mappings --------------------------------------------------------------------------


class PrescribedModel(_Model):
    """A prescribed motion (a formation leader): its positions are given, not solved for."""

    what: ClassVar[str] = "prescribed: {velocity: [v_1, ..., v_n]} or {path: [\"expr in t\", ...]}"
    context: ClassVar[str] = " for a prescribed motion"
    velocity: Annotated[list[Finite], Say("number", "a velocity component"), Field(
        description="a constant velocity, n numbers: the agent moves on q_i(t) = q_i(0) + v t from its initial "
                    "position")] = _unset("a constant velocity, n numbers (or give path)")
    path: Annotated[list[Annotated[str, Say("expr")]], Say("expr"), Field(
        description="n expressions in t, one per coordinate (the whitelist parser: numbers, t, pi, + - * / **, "
                    "sqrt, exp, log, sin, cos, tanh): q_i(t)")] = _unset("n expressions in t (or give velocity)")


def _tag_number_or_list(value: Any) -> str:
    return "list" if isinstance(value, list) else "one"


Inertia = Annotated[
    Union[Annotated[Positive, Tag("one"), Say("number", "a moment of inertia")],  # noqa: UP007
          Annotated[list[Annotated[Positive, Say("number", "a moment of inertia")]], Tag("list"),
                    Field(min_length=1, max_length=3)]],
    Discriminator(_tag_number_or_list)]
"""Principal moments of inertia: 3 numbers > 0 in 3-D, one in 2-D (docs/math.md section 14)."""


class AgentModel(_Model):
    """One agent of agents: [{mass: m}, ...]; with ``inertia`` a rigid body."""

    what: ClassVar[str] = "{mass: m} with m > 0, or {mass: m, inertia: [J1, J2, J3]} (a rigid agent)"
    mass: Annotated[Positive, Say("number", "a mass"), Field(description="m_i > 0 (default 1)")] = 1.0
    prescribed: PrescribedModel = _unset("a prescribed motion instead of dynamics (a formation leader)")
    inertia: Annotated[Inertia, Field(
        description="principal moments of inertia of a rigid agent, [J1, J2, J3] > 0 in its body frame in 3-D "
                    "(J_d = tr(J)/2 - J >= 0), one number in 2-D")] = _unset(
        "principal moments of inertia: the agent is a rigid body with an attitude (docs/math.md section 14)")


class AgentsFileModel(_Model):
    """agents: {mass: FILE}: one mass per agent, from a data file (the count is its length)."""

    what: ClassVar[str] = "agents: {mass: FILE} with FILE a .csv or .npy data file of one mass > 0 per agent"
    context: ClassVar[str] = " for agents from a data file"
    mass: Annotated[
        Union[Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef]],  # noqa: UP007
        Discriminator(_tag_file_only), Say("data_ref", "the masses"),
        Field(description="a data file of one mass m_i > 0 per agent (the number of agents is its length)")]


class ControlModel(_Model):
    """Control inputs: a per-agent force held constant on each interval."""

    what: ClassVar[str] = "control: {type: force}"
    type: Annotated[Literal["force"], Say("choice", "control type"), Field(
        description="force: a per-agent force u_k in R^n held constant on [t_k, t_{k+1}] (zero-order hold), "
                    "entering the discrete forces through the force rule (docs/math.md section 9)")]


class GraphModel(_Model):
    """The interaction graph."""

    what: ClassVar[str] = "graph: {edges: [[i, j], ...]}"
    edges: Annotated[
        Union[Annotated[list[Annotated[list[int], Field(min_length=2, max_length=2), Say("pair")]],  # noqa: UP007
                        Tag("list")],
              Annotated[DataName, DataFile], Annotated[DataFileModel, DataRef]],
        Discriminator(_tag_list_or_file),
        Say("edges"),
        Field(description="undirected edges [i, j] between 0-based agent indices, no self loops or duplicates; "
                          "or a data file of them, one row i, j per edge")]


class DistancePotential(_Model):
    """V_ij = 1/4 (|q_i - q_j|^2 - d_ij^2)^2, with d_ij from distance or from a target shape."""

    model_config = ConfigDict(json_schema_extra={"oneOf": [{"required": ["distance"]},
                                                           {"required": ["target"]}]})
    context: ClassVar[str] = " for potential type distance"
    type: Annotated[Literal["distance"], Say("choice", "potential type")]
    distance: Annotated[PerEndPositive, Say("per_item", "a distance", per="edge")] = _unset(
        "d_ij > 0: one number, one per edge, or {ij: ..., ji: ...} (one for each edge end; or give target)")
    mismatch: Annotated[EndsFinite, Say("per_item", "a mismatch per edge end, {ij: ..., ji: ...} (each one number, "
                                                    "a list with one per edge, or a data file)", per="edge")] = _unset(
        "{ij: [...], ji: [...]}: the amount each end adds to d_ij (agent i steers edge (i, j) to d_ij + mu_ij, "
        "agent j to d_ij + mu_ji)")
    target: Annotated[Matrix, Say("matrix", "a target position")] = _unset(
        "the desired shape, s x n positions: d_ij is taken from it (or give distance)")


class ExpressionPotential(_Model):
    """A pairwise potential given as an expression in r = q_i - q_j, q_i, q_j."""

    context: ClassVar[str] = " for potential type expression"
    type: Annotated[Literal["expression"], Say("choice", "potential type")]
    expr: Expr
    parameters: EdgeParameters = _unset("named parameters: one number, or one per edge")


class NonePotential(_Model):
    """No potential."""

    context: ClassVar[str] = " for potential type none"
    type: Annotated[Literal["none"], Say("choice", "potential type")]


class ConsensusForce(_Model):
    """F_i = -sum_j w_ij (qdot_i - qdot_j)."""

    context: ClassVar[str] = " for force type consensus"
    type: Annotated[Literal["consensus"], Say("choice", "force type")]
    gain: Annotated[PerEndPositive, Say("per_item", "a gain", per="edge"),
                    Field(description="w_ij > 0, one number, one per edge, or {ij: ..., ji: ...} (one for each "
                                      "edge end: agent i uses w_ij, agent j w_ji)")]


class ExpressionForce(_Model):
    """Force on agent i from edge (i, j), an expression in q_i, q_j, v_i, v_j, r."""

    context: ClassVar[str] = " for force type expression"
    type: Annotated[Literal["expression"], Say("choice", "force type")]
    expr: Expr
    parameters: EdgeParameters = _unset("named parameters: one number, or one per edge")


class NoneForce(_Model):
    """No edge force."""

    context: ClassVar[str] = " for force type none"
    type: Annotated[Literal["none"], Say("choice", "force type")]


class AgentTermModel(_Model):
    """A per-agent expression in q, v and m: agent_force (a vector) or lagrangian (a scalar)."""

    what: ClassVar[str] = "{section}: {type: expression, ...}"
    context: ClassVar[str] = " for {section}"
    type: Annotated[Literal["expression"], Say("choice", "{section} type")]
    expr: Expr
    parameters: AgentParameters = _unset("named parameters: one number, or one per agent")


class RuleModel(_Model):
    """A user quadrature rule on [0, 1]; entries are numbers or exact rational strings."""

    context: ClassVar[str] = " for a quadrature rule"
    nodes: Annotated[list[Rational], Field(min_length=1, max_length=RULE_MAX_NODES), Say("nodes"),
                     Field(description='nodes in [0, 1], numbers or exact rationals such as "1/3"')]
    weights: Annotated[list[Rational], Field(min_length=1, max_length=RULE_MAX_NODES), Say("nodes"),
                       Field(description='one weight per node, summing to 1, numbers or rationals such as "1/3"')]


Rule = Annotated[
    Union[Annotated[RuleName, Tag("builtin"), Say("choice", "quadrature rule")],  # noqa: UP007
          Annotated[RuleModel, Tag("custom")]],
    Discriminator(_tag_rule), Say("rule")]


class GalerkinModel(_Model):
    """A Galerkin discrete Lagrangian: a degree-r polynomial and a Gauss or Lobatto quadrature."""

    context: ClassVar[str] = " for a Galerkin discrete Lagrangian"
    galerkin: Annotated[Literal["gauss", "lobatto"], Say("choice", "Galerkin quadrature"), Field(
        description="gauss (r nodes) or lobatto (r + 1 nodes)")]
    degree: Annotated[int, Field(ge=1, le=GALERKIN_MAX_DEGREE), Say("integer", "the polynomial degree"),
                      Field(description=f"the polynomial degree r, 1 <= r <= {GALERKIN_MAX_DEGREE}: order 2r")]


LagrangianRule = Annotated[
    Union[Annotated[RuleName, Tag("builtin"), Say("choice", "quadrature rule")],  # noqa: UP007
          Annotated[RuleModel, Tag("custom")],
          Annotated[GalerkinModel, Tag("galerkin")]],
    Discriminator(_tag_rule), Say("rule")]

CompositionName = Literal["yoshida4", "suzuki4", "yoshida6", "suzuki6", "kahan-li8"]
if set(CompositionName.__args__) != set(COMPOSITION_NAMES):  # type: ignore[attr-defined]
    raise RuntimeError("schema.CompositionName must list the named compositions of vigen.composition")


class CompositionModel(_Model):
    """User composition coefficients gamma_1 .. gamma_s (palindromic, summing to 1)."""

    context: ClassVar[str] = " for a composition"
    coefficients: Annotated[list[Rational], Field(min_length=1, max_length=COMPOSITION_MAX_STAGES),
                            Say("stages"), Field(description='the stage fractions gamma_i of the step, '
                                                             'palindromic, summing to 1: numbers or exact '
                                                             'rationals such as "1/3"')]


Composition = Annotated[
    Union[Annotated[CompositionName, Tag("builtin"), Say("choice", "composition")],  # noqa: UP007
          Annotated[CompositionModel, Tag("custom")]],
    Discriminator(_tag_rule), Say("composition")]


class NewtonModel(_Model):
    """How implicit schemes stop."""

    what: ClassVar[str] = (f"newton: {{tolerance: {TOLERANCE_MIN!r} <= t < {TOLERANCE_MAX:g}, "
                           f"max_iterations: 1 <= k <= {MAX_ITERATIONS}}}")
    tolerance: Annotated[float, Field(ge=TOLERANCE_MIN, lt=TOLERANCE_MAX, allow_inf_nan=False),
                         Say("number", "a tolerance"),
                         Field(description="relative stopping tolerance, 1e-15 <= t < 1 (default 1e-12)")] = 1e-12
    max_iterations: Annotated[int, Field(ge=1, le=MAX_ITERATIONS), Say("integer", "the iteration cap"),
                              Field(description="Newton iterations before a loud failure (default 50)")] = 50


class DiscretizationModel(_Model):
    """How the action and the virtual work are discretized."""

    model_config = ConfigDict(json_schema_extra={
        "if": {"required": ["preset"]},
        "then": {"not": {"anyOf": [{"required": [key]} for key in PRESET_KEYS]}},
        # without a preset: a lagrangian, and a force rule unless the lagrangian is a Galerkin one
        "else": {"required": ["lagrangian"],
                 "if": {"properties": {"lagrangian": {"type": "object", "required": ["galerkin"]}}},
                 "else": {"required": ["force"]}},
    })
    what: ClassVar[str] = "discretization: {step, lagrangian, force, ...}"
    step: Annotated[Positive, Say("number", "a time step"), Field(description="the time step h > 0")]
    lagrangian: Annotated[LagrangianRule, Field(description="quadrature rule of the discrete Lagrangian")] = _unset(
        "quadrature rule of the discrete Lagrangian (a built-in name, {nodes, weights}, or {galerkin: gauss|lobatto, "
        "degree: r})")
    force: Annotated[Rule, Field(description="quadrature rule of the discrete forces")] = _unset(
        "quadrature rule of the discrete forces (a built-in name or {nodes, weights})")
    start: Annotated[Literal["legendre", "euler"], Say("choice", "start"), Field(
        description="legendre (second order) or euler (the paper: q1 = q0 + h v0)")] = "legendre"
    newton: NewtonModel = _unset("Newton stopping rule of implicit schemes")
    allow_inconsistent: Annotated[bool, Say("bool"), Field(
        description="accept a rule whose weights do not sum to 1 or with a node outside [0, 1], "
                    "with a warning")] = False
    preset: Annotated[Literal["paper-eq20"], Say("choice", "preset")] = _unset(
        "a documented bundle of rules: paper-eq20 is the scheme printed in the paper")
    energy: Annotated[Literal["discrete", "paper"], Say("choice", "energy definition"), Field(
        description="what energy() reports")] = "discrete"
    potential: Annotated[Rule, Field(description="quadrature rule of the potential part")] = _unset(
        "quadrature rule of the potential part of L_d (default: the lagrangian rule)")
    composition: Annotated[Composition, Field(description="a symmetric composition of the scheme")] = _unset(
        "a symmetric composition of the (symmetric) scheme: yoshida4, suzuki4, yoshida6, suzuki6, kahan-li8 or "
        "{coefficients: [...]} (docs/math.md section 12)")


def _tag_rows(value: Any) -> str:
    return "rows" if isinstance(value, list) and value and all(isinstance(v, list) for v in value) else "flat"


AttitudeRows = Annotated[
    Union[Annotated[list[list[Finite]], Tag("rows")],  # noqa: UP007
          Annotated[list[Finite], Tag("flat")]],
    Discriminator(_tag_rows)]
"""One row per agent (a quaternion, a 3-vector) or, in 2-D, one number per agent."""


class InitialModel(_Model):
    """Initial conditions, needed by vigen simulate."""

    what: ClassVar[str] = "initial: {positions, velocities}"
    positions: Annotated[Matrix, Say("matrix", "a position"), Field(description="q_0, s x n numbers")]
    velocities: Annotated[Matrix, Say("matrix", "a velocity"), Field(description="v_0, s x n numbers")]
    attitudes: Annotated[AttitudeRows, Field(
        description="rigid agents: R_0 as unit quaternions [w, x, y, z] (3-D), angles (2-D)")] = _unset(
        "rigid agents: the initial attitudes, unit quaternions [w, x, y, z] in 3-D, angles in 2-D (default identity)")
    angular_velocities: Annotated[AttitudeRows, Field(
        description="rigid agents: Omega_0 in the body frame, 3 numbers per agent (3-D), one (2-D)")] = _unset(
        "rigid agents: the initial body angular velocities, 3 numbers per agent in 3-D, one in 2-D (default 0)")


class AlignmentPotential(_Model):
    """Attitude alignment: per edge k tr(I - R_i^T R_j)."""

    context: ClassVar[str] = " for attitude potential type alignment"
    type: Annotated[Literal["alignment"], Say("choice", "attitude potential type")]
    gain: Annotated[OneOrListPositive, Say("per_item", "a gain", per="edge"),
                    Field(description="k_ij > 0, one number or one per edge")]


class AttitudeExpressionPotential(_Model):
    """An attitude edge potential: an expression in R_i, R_j and r = q_i - q_j."""

    context: ClassVar[str] = " for attitude potential type expression"
    type: Annotated[Literal["expression"], Say("choice", "attitude potential type")]
    expr: Expr
    parameters: EdgeParameters = _unset("named parameters: one number, or one per edge")


class NoneAttitudePotential(_Model):
    """No attitude potential."""

    context: ClassVar[str] = " for attitude potential type none"
    type: Annotated[Literal["none"], Say("choice", "attitude potential type")]


class DampingTorque(_Model):
    """Body torque -c Omega_i."""

    context: ClassVar[str] = " for attitude force type damping"
    type: Annotated[Literal["damping"], Say("choice", "attitude force type")]
    gain: Annotated[OneOrListPositive, Say("per_item", "a gain", per="agent"),
                    Field(description="c_i > 0, one number or one per agent")]


class ExpressionTorque(_Model):
    """A body torque: an expression in R, Omega (3-D) or omega (2-D), t."""

    context: ClassVar[str] = " for attitude force type expression"
    type: Annotated[Literal["expression"], Say("choice", "attitude force type")]
    expr: Expr
    parameters: AgentParameters = _unset("named parameters: one number, or one per agent")


class NoneTorque(_Model):
    """No body torque."""

    context: ClassVar[str] = " for attitude force type none"
    type: Annotated[Literal["none"], Say("choice", "attitude force type")]


AttitudePotential = Annotated[Union[AlignmentPotential, AttitudeExpressionPotential,  # noqa: UP007
                                    NoneAttitudePotential],
                              Field(discriminator="type"), Say("typed", "attitude potential")]
AttitudeForce = Annotated[Union[DampingTorque, ExpressionTorque, NoneTorque],  # noqa: UP007
                          Field(discriminator="type"), Say("typed", "attitude force")]


class AttitudeModel(_Model):
    """The attitude model of rigid agents (docs/math.md section 14)."""

    what: ClassVar[str] = "attitude: {potential: {type: alignment | expression | none, ...}, force: {...}}"
    potential: Annotated[AttitudePotential, Field(
        description="the attitude edge potential, {type: alignment | expression | none, ...}")] = _unset(
        "the attitude edge potential, {type: alignment | expression | none, ...}")
    force: Annotated[AttitudeForce, Field(
        description="the body torque, {type: damping | expression | none, ...}")] = _unset(
        "the body torque on each agent, {type: damping | expression | none, ...}")


Potential = Annotated[Union[DistancePotential, ExpressionPotential, NonePotential],  # noqa: UP007
                      Field(discriminator="type"), Say("typed", "potential")]
Force = Annotated[Union[ConsensusForce, ExpressionForce, NoneForce],  # noqa: UP007
                  Field(discriminator="type"), Say("typed", "force")]
Agents = Annotated[
    Union[Annotated[int, Field(ge=1), Tag("count"), Say("count", "the number of agents", limit="agents")],  # noqa: UP007
          Annotated[list[AgentModel], Field(min_length=1), Tag("list")],
          Annotated[AgentsFileModel, Tag("file")]],
    Discriminator(_tag_count_or_list), Say("agents")]


class SpecModel(_Model):
    """A vigen spec (docs/contract.md version 1 and its documented extensions)."""

    model_config = ConfigDict(title="vigen spec")
    name: Annotated[str, StringConstraints(pattern=NAME_PATTERN, max_length=NAME_MAX), Say("name"), Field(
        description="[a-z][a-z0-9_]*, at most 64 characters, not a Python or C keyword: names the module, "
                    "the C symbols and the folder")]
    dimension: Annotated[int, Field(ge=1), Say("integer", "the dimension n", limit="dimension"), Field(
        description="n, each agent lives in R^n (at most VIGEN_MAX_DIMENSION, default 6)")]
    agents: Annotated[Agents, Field(
        description="s, the number of agents, a list of {mass: m_i}, or {mass: FILE} (one mass per agent)")]
    graph: GraphModel
    potential: Annotated[Potential, Field(
        description="the pair potential, {type: distance | expression | none, ...}")]
    force: Annotated[Force, Field(description="the edge force, {type: consensus | expression | none, ...}")]
    agent_force: AgentTermModel = _unset("a per-agent force, an expression in q, v and m")
    lagrangian: AgentTermModel = _unset("a per-agent Lagrangian replacing 1/2 m |v|^2")
    discretization: DiscretizationModel
    initial: InitialModel = _unset("initial conditions, needed by vigen simulate")
    horizon: Annotated[Positive, Say("number", "a horizon (simulated time)"), Field(
        description="simulated time for vigen simulate (> 0)")] = _unset("simulated time for vigen simulate (> 0)")
    control: ControlModel = _unset("control inputs of the steppers, {type: force} (docs/math.md section 9)")
    attitude: AttitudeModel = _unset(
        "the attitude model of rigid agents: potential (alignment | expression) and torque (damping | expression)")
    runtime: Annotated[list[Annotated[Identifier, Say("runtime_name")]], Say("runtime"), Field(
        description="model parameters that become run-time inputs of the steppers (the spec's values are the "
                    "defaults): h (the step), m (the masses), d (distances), w (consensus gains) or a parameter "
                    "name of an expression; each once")] = _unset(
        "model parameters that become run-time inputs of the steppers (the spec's values are the defaults)")


# -- plain data and the words for its values ---------------------------------------------

NAME_EXPECTED = f"expected a name matching [a-z][a-z0-9_]*, at most {NAME_MAX} characters"
IDENT_EXPECTED = f"expected an identifier [A-Za-z_][A-Za-z0-9_]*, at most {NAME_MAX} characters"
RATIONAL_EXPECTED = 'expected a number or an exact rational string such as "1/3"'
DATA_FILE_WORDS = ".csv or .npy data file (a path relative to the spec's folder)"
_RULE_CHOICES = ", ".join(BUILTIN) + " or {nodes: [...], weights: [...]}"
_MAPPING_ERRORS = frozenset(("model_type", "model_attributes_type", "dict_type"))


_SURROGATE = re.compile("[\ud800-\udfff]")


@dataclass(frozen=True)
class BadText:
    """A YAML string that is not Unicode text: it holds a lone surrogate (a ``"\\ud800"`` escape).

    :func:`plain_data` puts it in place of the string, so that validation refuses it
    wherever it stands (no spec field is of this type) instead of failing to read it.
    """

    text: str

    def describe(self) -> str:
        found = _SURROGATE.search(self.text)
        code = ord(found.group()) if found else 0
        return f"text with the lone surrogate U+{code:04X} (not Unicode text)"


def _describe(value: object) -> str:
    """Short description of a YAML value for error messages (``string 'abc'``)."""
    if isinstance(value, bool):
        return f"boolean {'true' if value else 'false'}"
    if isinstance(value, int):
        text = str(value)
        return f"integer {text if len(text) <= 20 else text[:17] + '...'}"
    if isinstance(value, float):
        return f"number {float(value)!r}"
    if isinstance(value, str):
        text = str(value)
        return f"string {text if len(text) <= 40 else text[:37] + '...'!r}"
    if value is None:
        return "an empty value (null)"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, BadText):
        return value.describe()
    return f"a {type(value).__name__}"


def _hint(value: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'euler'?)`` when a choice is close to ``value``."""
    close = difflib.get_close_matches(value, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def plain_data(node: Any) -> Any:
    """The YAML document ``node`` as plain ``dict``/``list``/``str``/``int``/``float``/``bool``.

    ruamel.yaml's round-trip types (``CommentedMap``, ``ScalarFloat``, ``OctalInt``,
    ``LiteralScalarString``...) become their built-in base types, so that strict
    validation sees exactly what YAML 1.2 says the values are. A string holding a lone
    surrogate becomes a :class:`BadText`.
    """
    if isinstance(node, dict):
        return {plain_data(k): plain_data(v) for k, v in node.items()}
    if isinstance(node, list):
        return [plain_data(v) for v in node]
    if isinstance(node, bool):
        return bool(node)
    if isinstance(node, int):
        return int(node)
    if isinstance(node, float):
        return float(node)
    if isinstance(node, str):
        return BadText(str(node)) if _SURROGATE.search(node) else str(node)
    return node


# -- problems: from pydantic's loc to the YAML field, in words ------------------------------


@dataclass
class _Node:
    """A point in the type tree of :class:`SpecModel`: a type with its Annotated metadata."""

    tp: Any
    meta: list[Any] = field(default_factory=list)
    discriminator: Any = None

    @property
    def say(self) -> Say | None:
        return next((m for m in self.meta if isinstance(m, Say)), None)

    def bound(self, kind: type[Any]) -> Any:
        """The value of the first ``annotated_types`` constraint of class ``kind`` (Gt, Ge, Lt, Le)."""
        found = next((m for m in self.meta if isinstance(m, kind)), None)
        return None if found is None else getattr(found, kind.__name__.lower())


def _node(tp: Any, meta: Iterable[Any] = (), discriminator: Any = None) -> _Node:
    """``tp`` with its Annotated layers (and FieldInfo metadata) flattened into ``meta``."""
    found = list(meta)
    while get_origin(tp) is Annotated:
        tp, *extra = get_args(tp)
        found.extend(extra)
    flat: list[Any] = []
    for m in found:
        if isinstance(m, FieldInfo):
            flat.extend(m.metadata)
            discriminator = discriminator or m.discriminator
        elif isinstance(m, Discriminator):
            discriminator = m
        else:
            flat.append(m)
    return _Node(tp, flat, discriminator)


def _field_node(model: type[BaseModel], name: str) -> _Node:
    info = model.model_fields[name]
    return _node(info.annotation, info.metadata, info.discriminator)


def _is_union(tp: Any) -> bool:
    return get_origin(tp) in (Union, types.UnionType)


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _members(node: _Node) -> dict[str, _Node]:
    """The members of a discriminated union by tag (a ``Tag``, or the ``Literal`` discriminator field)."""
    out: dict[str, _Node] = {}
    for member in get_args(node.tp):
        sub = _node(member)
        tag = next((m.tag for m in sub.meta if isinstance(m, Tag)), None)
        if tag is None and isinstance(node.discriminator, str) and _is_model(sub.tp):
            tag = get_args(sub.tp.model_fields[node.discriminator].annotation)[0]
        if tag is not None:
            out[str(tag)] = sub
    return out


@dataclass
class _Site:
    """Where a pydantic error is: the data path, the type-tree nodes along it, what it passed."""

    path: Path_
    node: _Node
    trail: list[tuple[Path_, _Node]]   # (data path, node) of every node on the way, outermost first
    owner: type[BaseModel] | None      # the model whose keys the last mapping key belongs to
    tags: list[str]                    # union members chosen on the way
    in_key: bool = False               # the error is about a mapping key itself ('[key]')

    def nearest(self) -> tuple[Path_, _Node, Say] | None:
        """The innermost node on the way that carries a :class:`Say`."""
        for path, node in reversed(self.trail):
            if node.say is not None:
                return path, node, node.say
        return None


def _key_in(data: Any, part: int | str) -> Any:
    """The key of the mapping ``data`` that pydantic shows as ``part`` (a :class:`BadText` as its repr)."""
    if isinstance(data, dict) and part not in data:
        return next((k for k in data if isinstance(k, BadText) and repr(k) == part), part)
    return part


def _resolve(loc: Sequence[int | str], data: Any) -> _Site:
    """Follow a pydantic ``loc`` through the type tree of :class:`SpecModel` and the data.

    Union tags in ``loc`` are consumed (they are not data keys), model fields, list
    indices and dict keys become the data path.
    """
    node = _node(SpecModel)
    path: Path_ = ()
    trail: list[tuple[Path_, _Node]] = [(path, node)]
    owner: type[BaseModel] | None = SpecModel
    tags: list[str] = []
    parts = list(loc)
    i = 0
    while i < len(parts):
        part = _key_in(data, parts[i])
        tp = node.tp
        if _is_union(tp):
            member = _members(node).get(str(part))
            if member is None:
                break
            tags.append(str(parts[i]))
            node = member
            trail.append((path, node))
            i += 1
            continue
        if _is_model(tp):
            owner = tp
            path = path + (part,)
            if not (isinstance(part, str) and part in tp.model_fields):
                return _Site(path, node, trail, owner, tags)  # an extra or non-string key
            node = _field_node(tp, part)
        elif get_origin(tp) is list and isinstance(part, int):
            path = path + (part,)
            node = _node(get_args(tp)[0])
        elif get_origin(tp) is dict:
            path = path + (part,)
            if i + 1 < len(parts) and parts[i + 1] == "[key]":
                return _Site(path, _node(get_args(tp)[0]), trail + [(path, node)], owner, tags, in_key=True)
            node = _node(get_args(tp)[1])
        else:
            break
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            data = None
        trail.append((path, node))
        i += 1
    return _Site(path, node, trail, owner, tags)


@dataclass(frozen=True)
class _Sizes:
    """What is known of the spec's sizes when its errors are worded."""

    agents: int | None
    dimension: int | None


def _bounds(node: _Node) -> str:
    """`` > 0``, `` >= 1e-15 and < 1``: the fixed range of a number, as text."""
    parts = [f"{op} {node.bound(kind):g}" for kind, op in ((at.Gt, ">"), (at.Ge, ">="), (at.Lt, "<"), (at.Le, "<="))
             if node.bound(kind) is not None]
    return (" " + " and ".join(parts)) if parts else ""


def _number_problem(kind: str, value: Any, expected: str) -> str:
    """A float that is not a number, too large, not finite or out of range (pydantic error ``kind``)."""
    if kind == "float_type" and isinstance(value, int) and not isinstance(value, bool):
        return f"integer too large for a float; {expected}"
    if kind == "finite_number":
        return f"got non-finite {float(value)!r}; {expected} (finite)"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        return f"got {float(value)!r}; {expected}"
    return f"got {_describe(value)}; {expected}"


def _integer_range(node: _Node, limits: Limits, say: Say) -> str:
    """``an integer >= 1 and <= 6``: the fixed lower bound, and the fixed or run-time upper one."""
    high = node.bound(at.Le)
    if say.limit:
        high = getattr(limits, say.limit)
    low = node.bound(at.Ge)
    return f"an integer >= {low}" + (f" and <= {high}" if high is not None else "")


def _choice_problem(value: Any, choices: Sequence[str], what: str) -> str:
    """A value that is not one of ``choices``: not a string, or an unknown one (with a close match)."""
    expected = f"expected {what}: one of {', '.join(choices)}"
    if not isinstance(value, str):
        return f"got {_describe(value)}; {expected}"
    if what == "quadrature rule" and value.lower() in ("gauss", "lobatto", "galerkin"):
        # a Galerkin family written as a rule name: say where the family goes
        family = "gauss" if value.lower() == "galerkin" else value.lower()
        return (f"unknown {what} {value[:40]!r}; expected {what}: one of {', '.join(choices)}, or under "
                f"lagrangian a Galerkin Lagrangian {{galerkin: {family}, degree: r}}")
    return f"unknown {what} {value[:40]!r}{_hint(value, choices)}; {expected}"


def _key_problem(err: ErrorDetails, site: _Site) -> Wording | None:
    """Unknown, missing and non-string keys of a model: (field path, problem, line path)."""
    owner = site.owner
    if owner is None or err["type"] not in ("extra_forbidden", "missing", "invalid_key"):
        return None
    section = str(site.path[0]) if site.path else ""
    allowed = list(owner.model_fields)
    context = str(getattr(owner, "context", "")).replace("{section}", section)
    key = site.path[-1]
    if err["type"] == "invalid_key" and isinstance(key, BadText):
        return site.path, (f"unknown key {key.text[:70]!r}{context}, {key.describe()}; expected one of: "
                           f"{', '.join(allowed)}"), None
    if err["type"] == "invalid_key":
        return site.path[:-1], f"key {_describe(key)} is not a string; expected one of: {', '.join(allowed)}", site.path
    if err["type"] == "extra_forbidden":
        hint = (" (a YAML merge key: merging is not supported)" if key == "<<"
                else _hint(str(key), allowed))
        return site.path, f"unknown key {str(key)!r}{context}{hint}; expected one of: {', '.join(allowed)}", None
    if get_origin(site.node.tp) is Literal:
        return site.path, f"missing required key {key!r}; expected one of {', '.join(get_args(site.node.tp))}", None
    info = owner.model_fields.get(str(key))
    if _is_model(site.node.tp) and site.node.tp.what:
        expected = site.node.tp.what.replace("{section}", section)
    else:
        expected = f"{key}: {info.description if info is not None and info.description else 'a value'}"
    return site.path, f"missing required key {key!r}{context}; expected {expected}", None


@dataclass(frozen=True)
class _Fault:
    """One pydantic error, located: what the wording functions below need to know."""

    kind: str            # pydantic's error type: float_type, greater_than, literal_error, ...
    value: Any           # the offending input
    here: Path_          # data path of the value
    node: _Node          # its node in the type tree
    say_path: Path_      # data path of the innermost node with a Say (``here`` or a parent)
    say_node: _Node
    say: Say
    what: str            # ``say.what`` with ``{section}`` filled in
    tags: list[str]      # union members chosen on the way
    in_key: bool
    data: Any            # the whole document, as plain data
    sizes: _Sizes
    limits: Limits


Wording = tuple[Path_, str, Union[Path_, None]]  # noqa: UP007
"""(field path, ``what is wrong; expected ...``, path whose line is shown, if not the field's)."""


def _typed(f: _Fault) -> Wording:
    """A ``{type: ...}`` mapping (potential, force): not a mapping, no type, unknown type."""
    tags = list(_members(f.say_node))
    if f.kind in _MAPPING_ERRORS:
        shape = f"{f.what}: {{type: {' | '.join(tags)}, ...}}"
        return f.here, f"got {_describe(f.value)}; expected a mapping ({shape})", None
    if f.kind == "union_tag_not_found" and not (isinstance(f.value, dict) and "type" in f.value):
        return f.here + ("type",), f"missing required key 'type'; expected one of {', '.join(tags)}", None
    tag = f.value.get("type") if isinstance(f.value, dict) else f.value
    return f.here + ("type",), _choice_problem(tag, tags, f"{f.what} type"), None


def _choice(f: _Fault) -> Wording:
    return f.say_path, _choice_problem(f.value, [str(c) for c in get_args(f.say_node.tp)], f.what), None


def _number(f: _Fault) -> Wording:
    return f.here, _number_problem(f.kind, f.value, f"expected {f.what}{_bounds(f.node)}"), None


def _integer(f: _Fault) -> Wording:
    """An integer in a range; for ``count`` (agents), a type error names the list form too."""
    if f.kind == "int_type" and f.say.kind == "count":
        return f.here, (f"got {_describe(f.value)}; expected the number of agents (an integer >= 1), a list of "
                        f"{{mass: m}}, or {{mass: FILE}} (a .csv or .npy data file of one mass per agent)"), None
    shown = _describe(f.value) if f.kind == "int_type" else str(f.value)
    return f.here, f"got {shown}; expected {f.what}: {_integer_range(f.say_node, f.limits, f.say)}", None


def _agents(f: _Fault) -> Wording:
    return f.here, "got an empty list; expected at least one agent", None


def _per_item_value(f: _Fault) -> Wording:
    """One number for all, one per edge (agent), or a data file: a type error of the single value names all forms."""
    one = _members(f.say_node).get("one") if f.here == f.say_path else None
    expected = f"expected {f.what}{_bounds(f.node if one is None else one)}"
    huge = isinstance(f.value, int) and not isinstance(f.value, bool)
    if f.here == f.say_path and ((f.kind == "float_type" and not huge) or f.kind.startswith("string_")):
        forms = f"one number, a list with one number per {f.say.per}, or a {DATA_FILE_WORDS}"
        return f.here, f"got {_describe(f.value)}; {expected}: {forms}", None
    return f.here, _number_problem(f.kind, f.value, expected), None


def _matrix_value(f: _Fault) -> Wording:
    """A list of rows, a row, or an entry of an s x n matrix."""
    rows = f.sizes.agents if f.sizes.agents is not None else "s"
    cols = f.sizes.dimension if f.sizes.dimension is not None else "n"
    depth = len(f.here) - len(f.say_path)
    if depth == 0:
        return f.here, (f"got {_describe(f.value)}; expected {f.what}: a list of {rows} x {cols} numbers "
                        f"(one row per agent), or a {DATA_FILE_WORDS}"), None
    if depth == 1:
        return f.here, f"got {_describe(f.value)}; expected a list of {cols} numbers", None
    return f.here, _number_problem(f.kind, f.value, f"expected {f.what}"), None


def _edges(f: _Fault) -> Wording:
    return f.here, f"got {_describe(f.value)}; expected a list of [i, j] pairs, or a {DATA_FILE_WORDS}", None


def _data_file(f: _Fault) -> Wording:
    """The ``file`` of a data reference."""
    return f.here, f"got {_describe(f.value)}; expected a {DATA_FILE_WORDS}", None


def _data_ref(f: _Fault) -> Wording:
    """A field that only a data reference may fill (``agents: {mass: FILE}``)."""
    return f.here, (f"got {_describe(f.value)}; expected {f.what}: a {DATA_FILE_WORDS}, or {{file: PATH, "
                    f"sha256: HEX}}"), None


def _sha256(f: _Fault) -> Wording:
    return f.here, f"got {_describe(f.value)}; expected the sha256 of the data file: 64 lowercase hex digits", None


def _runtime(f: _Fault) -> Wording:
    """``runtime``: a list of parameter names."""
    if f.say.kind == "runtime_name":
        if f.kind == "string_type":
            return f.here, f"got {_describe(f.value)}; expected a parameter name (an identifier)", None
        return f.here, f"invalid parameter name {str(f.value)[:70]!r}; {IDENT_EXPECTED}", None
    return f.here, (f"got {_describe(f.value)}; expected a list of parameter names (runtime: [h, m, d, w or "
                    f"parameter names])"), None


def _pair(f: _Fault) -> Wording:
    """Anything wrong inside an edge is shown as the whole pair."""
    pair = f.data
    for part in f.say_path:
        pair = pair[part]
    shown = (f"a list of {len(pair)}" if isinstance(pair, list) and len(pair) != 2
             else f"[{', '.join(_describe(x) for x in pair)}]" if isinstance(pair, list) else _describe(pair))
    return f.say_path, f"got {shown}; expected a pair [i, j] of agent indices", None


def _rational(f: _Fault) -> Wording:
    if f.kind in ("float_type", "finite_number") and "text" not in f.tags[-1:]:
        return f.here, _number_problem(f.kind, f.value, RATIONAL_EXPECTED), None
    return f.here, f"got {_describe(f.value)}; {RATIONAL_EXPECTED}", None


def _nodes(f: _Fault) -> Wording:
    if f.kind == "too_long":
        return f.here, f"got {len(f.value)} entries; expected at most {RULE_MAX_NODES}", None
    shown = "an empty list" if isinstance(f.value, list) else _describe(f.value)
    return f.here, f"got {shown}; expected a non-empty list of numbers or rational strings", None


def _rule_value(f: _Fault) -> Wording:
    return f.here, f"got {_describe(f.value)}; expected a rule: {_RULE_CHOICES}", None


def _stages(f: _Fault) -> Wording:
    if f.kind == "too_long":
        return f.here, f"got {len(f.value)} entries; expected at most {COMPOSITION_MAX_STAGES}", None
    shown = "an empty list" if isinstance(f.value, list) else _describe(f.value)
    return f.here, f"got {shown}; expected a non-empty list of finite numbers (the stage fractions)", None


def _composition_value(f: _Fault) -> Wording:
    return f.here, (f"got {_describe(f.value)}; expected a composition: one of {', '.join(COMPOSITION_NAMES)}, "
                    "or {coefficients: [...]}"), None


def _expr(f: _Fault) -> Wording:
    return f.here, f"got {_describe(f.value)}; expected an expression as a string", None


def _name(f: _Fault) -> Wording:
    if f.kind == "string_type":
        return f.here, f"got {_describe(f.value)}; {NAME_EXPECTED}", None
    return f.here, f"invalid name {str(f.value)[:70]!r}; {NAME_EXPECTED}", None


def _param_names(f: _Fault) -> Wording:
    """The parameters mapping, or one of its keys (a non-string key is shown at the mapping, on its line)."""
    if f.in_key and f.kind == "string_type" and not isinstance(f.value, BadText):
        return f.here[:-1], f"parameter name {_describe(f.value)}; expected an identifier", f.here
    if f.in_key:
        text = f.value.text if isinstance(f.value, BadText) else str(f.value)
        return f.here, f"invalid parameter name {text[:70]!r}; {IDENT_EXPECTED}", None
    return f.here, f"got {_describe(f.value)}; expected a mapping (parameters: {{name: value}})", None


def _bool(f: _Fault) -> Wording:
    return f.here, f"got {_describe(f.value)}; expected true or false", None


_WORDING: dict[str, Callable[[_Fault], Wording]] = {
    "typed": _typed, "choice": _choice, "number": _number, "integer": _integer, "count": _integer,
    "agents": _agents, "per_item": _per_item_value, "matrix": _matrix_value, "edges": _edges, "pair": _pair,
    "rational": _rational, "nodes": _nodes, "rule": _rule_value, "expr": _expr,
    "stages": _stages, "composition": _composition_value, "name": _name,
    "param_names": _param_names, "bool": _bool, "data_file": _data_file, "data_ref": _data_ref,
    "sha256": _sha256, "runtime": _runtime, "runtime_name": _runtime,
}
"""How each kind of :class:`~vigen.schema.Say` words a problem."""


def _agent_ends(site: _Site, data: Any) -> Wording | None:
    """A per-agent value written per edge end (``{ij: ..., ji: ...}``): one message at the value,
    not the data-reference keys pydantic tried it as."""
    for path, node in site.trail:
        say = node.say
        if say is None or say.kind != "per_item" or say.per != "agent":
            continue
        value: Any = data
        for part in path:
            try:
                value = value[part]
            except (KeyError, IndexError, TypeError):
                value = None
                break
        if isinstance(value, dict) and ("ij" in value or "ji" in value):
            return path, ("got values per edge end ({ij: ..., ji: ...}); expected one number, a list with one per "
                          f"agent, or a {DATA_FILE_WORDS}: a per-agent parameter has no edge ends"), None
    return None


def _word(err: ErrorDetails, data: Any, sizes: _Sizes, limits: Limits) -> Wording:
    """One pydantic error as (field path, ``what is wrong; expected ...``, path of the line)."""
    site = _resolve(err["loc"], data)
    ends = _agent_ends(site, data)
    if ends is not None:
        return ends
    keyed = _key_problem(err, site) if not site.in_key else None
    if keyed is not None:
        return keyed
    section = str(site.path[0]) if site.path else ""
    node, value = site.node, err["input"]
    if node.say is None and _is_model(node.tp) and node.tp.what and err["type"] in _MAPPING_ERRORS:
        shape = node.tp.what.replace("{section}", section)
        return site.path, f"got {_describe(value)}; expected a mapping ({shape})", None
    near = site.nearest()
    wording = None if near is None else _WORDING.get(near[2].kind)
    if near is None or wording is None:
        return site.path, f"{err['msg']}; expected a valid spec", None
    say_path, say_node, say = near
    return wording(_Fault(err["type"], value, site.path, node, say_path, say_node, say,
                          say.what.replace("{section}", section), site.tags, site.in_key, data, sizes, limits))


@cache
def _section_adapter(name: str) -> TypeAdapter[Any]:
    """A validator of the top-level field ``name`` alone (for the sections that are sound)."""
    info = SpecModel.model_fields[name]
    tp = Annotated[info.annotation, info]  # type: ignore[name-defined]
    if _is_model(info.annotation):
        return TypeAdapter(tp)
    return TypeAdapter(tp, config=ConfigDict(strict=True))


def check_structure(data: dict[Any, Any], limits: Limits) -> tuple[dict[str, Any], list[Wording]]:
    """Validate ``data`` (see :func:`plain_data`) against :class:`SpecModel`, strictly.

    Returns the top-level sections that are structurally sound, validated, by key (a
    section with any problem is left out), and every problem as (field path, ``what is
    wrong; expected ...``, path whose line is shown or None for the field's own).
    """
    try:
        model = SpecModel.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
    else:
        return {name: getattr(model, name) for name in model.model_fields_set}, []
    failed = {e["loc"][0] for e in errors if e["loc"]}
    sound: dict[str, Any] = {}
    for name in SpecModel.model_fields:
        if name in data and name not in failed:
            sound[name] = _section_adapter(name).validate_python(data[name])
    agents = sound.get("agents")
    sizes = _Sizes(agents=agents if isinstance(agents, int) else len(agents) if isinstance(agents, list) else None,
                   dimension=sound.get("dimension"))
    return sound, [_word(err, data, sizes, limits) for err in errors]


# -- JSON Schema -----------------------------------------------------------------------------

_NAME_KEYWORDS = sorted(k for k in set(keyword.kwlist) | C_KEYWORDS if k.islower() and k.isidentifier())
_PARAMETER_RESERVED = sorted(RESERVED_NAMES | set(keyword.kwlist))


def _tidy(node: Any) -> Any:
    """Drop ``title`` noise and ``default: null``; close pattern-keyed mappings."""
    if isinstance(node, list):
        return [_tidy(x) for x in node]
    if not isinstance(node, dict):
        return node
    out = {k: _tidy(v) for k, v in node.items()
           if not (k == "default" and v is None)}
    if isinstance(out.get("title"), str) and "properties" not in out:
        out.pop("title")
    if "patternProperties" in out and "additionalProperties" not in out:
        out["additionalProperties"] = False
    return out


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a spec, as a dict.

    It encodes the structure (keys, types, choices, fixed ranges). The checks that need
    more than one value (list lengths against the edge count, indices against the
    agent count, the ``VIGEN_MAX_*`` limits) are vigen's alone: a spec the schema accepts
    can still be refused by ``vigen build``, never the other way round.
    """
    schema = _tidy(SpecModel.model_json_schema(mode="validation"))
    for model in schema.get("$defs", {}).values():
        model.pop("title", None)
    schema["properties"]["name"]["not"] = {"enum": _NAME_KEYWORDS}
    schema["properties"]["runtime"]["uniqueItems"] = True
    for term in ("ExpressionPotential", "ExpressionForce", "AgentTermModel"):
        names = schema["$defs"][term]["properties"]["parameters"]
        names["propertyNames"] = {"pattern": IDENT_PATTERN, "maxLength": NAME_MAX,
                                  "not": {"anyOf": [{"enum": _PARAMETER_RESERVED}, {"pattern": "^__"}]}}
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["description"] = (
        "A vigen spec: agents, graph, potentials, forces and quadrature rules of a forced variational "
        "integrator. Written by `vigen schema`; vigen itself checks more (list lengths against the edges, "
        "agent indices, size limits, the contents of data files, runtime names against the spec's parameters).")
    return schema


def json_schema_text() -> str:
    """:func:`json_schema` as deterministic text: sorted keys, two-space indent, ASCII, final newline."""
    return json.dumps(json_schema(), indent=2, sort_keys=True, ensure_ascii=True) + "\n"
