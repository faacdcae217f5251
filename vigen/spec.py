"""Loading, validating and normalizing specs (docs/contract.md, version 1, plus extensions).

:func:`load_spec` reads a YAML file (through :mod:`vigen.yamlio`) and checks it in three
steps, all problems of one step reported together:

1. *sizes*: the ``VIGEN_MAX_*`` ceilings on the raw document (dimension, agents,
   edges), so that nothing large is validated item by item or expanded;
2. *structure*: the pydantic models of :mod:`vigen.schema` (keys, types, choices, fixed
   ranges), strictly, on the plain data of the document
   (:func:`~vigen.schema.check_structure`). Each pydantic error is mapped from its
   ``loc`` back to the YAML node and its line, and worded by the field's
   :class:`~vigen.schema.Say` marker;
3. *meaning*: small functions below, on the validated models of the sections that are
   structurally sound: list lengths against the edge and agent counts, agent indices,
   reserved names, quadrature consistency, presets, target shapes, the step limit.

The result is a frozen :class:`~vigen.spec_model.Spec` in which every per-edge quantity
is expanded to one value per edge and every per-agent quantity to one value per agent.
Every problem reads ``FILE:LINE: field.path: what is wrong; expected ...``; several come
together as :class:`~vigen.errors.SpecErrors`, sorted by line. Problems that do not stop
a build (a disconnected graph, a target shape that is not infinitesimally rigid, an
inconsistent quadrature rule accepted on request) become strings in ``Spec.warnings``
with the same prefix.

:func:`normalized_yaml` writes a spec back as canonical YAML: fixed key order, every
default written out, floats as ``repr``, per-edge and per-agent lists expanded,
built-in rules by name and other rules as exact rational strings, LF endings, and every
string that YAML 1.2 or 1.1 would read as something else (``null``, ``yes``, ``TRUE``)
double-quoted. Loading that text gives back an equal spec, and normalizing it again
gives the same bytes.

Expressions (``expr``) are kept as text with their location; they are parsed later by
a whitelist parser, never evaluated here.
"""

from __future__ import annotations

import keyword
import math
import os
import re
import sys
from collections.abc import Iterable
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from ruamel.yaml.comments import CommentedMap

from . import schema as sm
from .composition import MAX_FRACTION, MIN_FRACTION, SUM_TOLERANCE, SYMMETRY_TOLERANCE, Composition, composition_order
from .composition import named as named_composition
from .datafiles import (
    INLINE_MAX,
    MAX_REPORTED,
    DataArray,
    DataProblem,
    Kind,
    agent_field,
    data_file_bytes,
    data_file_name,
    edge_field,
    load_data,
    sha256_hex,
)
from .errors import SpecError, SpecErrors
from .limits import Limits, limits_from_env
from .quadrature import BUILTIN, QuadratureRule, custom, galerkin_rule
from .schema import (
    C_KEYWORDS,
    NAME_EXPECTED,
    PRESET_KEYS,
    PRESETS,
    RATIONAL_EXPECTED,
    RESERVED_NAMES,
    BadText,
    check_structure,
    plain_data,
)
from .spec_model import (
    AgentTerm,
    Attitude,
    Discretization,
    EnergyDefinition,
    Expression,
    Force,
    Galerkin,
    Initial,
    Leader,
    Newton,
    Parameter,
    Potential,
    Rigid,
    Spec,
    Start,
)
from .yamlio import PathPart, format_path, line_of, load_yaml, parse_yaml_text

__all__ = ["C_KEYWORDS", "IDENT_RE", "NAME_RE", "PRESETS", "RESERVED_NAMES", "SHADOWED_MODULES",
           "BadText", "load_spec", "normalized_spec", "normalized_yaml", "parse_spec_text", "plain_data",
           "yaml_scalar"]

Path_ = tuple[PathPart, ...]

NAME_RE = re.compile(sm.NAME_PATTERN.strip("^$"))
IDENT_RE = re.compile(sm.IDENT_PATTERN.strip("^$"))

SHADOWED_MODULES = frozenset(sys.stdlib_module_names) | {
    "numpy", "scipy", "sympy", "casadi", "jinja2", "ruamel", "pytest", "vigen",
}
"""Module names a generated ``<name>.py`` must not shadow."""

PAPER_EQ20_POTENTIAL = QuadratureRule("paper-eq20-potential", (Fraction(0), Fraction(1)),
                                      (Fraction(1, 4), Fraction(1, 4)))
PAPER_EQ20_FORCE = QuadratureRule("paper-eq20-force", (Fraction(0), Fraction(1)), (Fraction(1), Fraction(1)))
"""``preset: paper-eq20``: the scheme printed as eq. (eqqdiscrete2) of the paper,
``(I + h Lbar) q_{k+1} = 2 q_k - (I - h Lbar) q_{k-1} - h^2/2 grad V(q_k)`` with
``q_1 = q_0 + h v_0``. In vigen's terms: the kinetic term by the trapezoidal rule, the
potential with weights 1/4, 1/4 (summing to 1/2) and the force with weights 1, 1
(summing to 2), Euler start. It is consistent with ``qddot = -1/2 grad V - 2 Lbar qdot``,
not with the model (docs/math.md section 6)."""

# -- reporting ---------------------------------------------------------------------------


class _Report:
    """Errors and warnings of one pass over a document, each with its line; the data files it names.

    ``base`` is the folder data references are relative to, ``origins`` collects the
    normalized fields whose values came from data files (``Spec.data_fields``).
    """

    def __init__(self, doc: CommentedMap, filename: str, base: str = "", limits: Limits | None = None) -> None:
        self.doc = doc
        self.file = filename
        self.base = base
        self.limits = limits if limits is not None else limits_from_env()
        self.errors: list[SpecError] = []
        self.warnings: list[str] = []
        self.origins: set[str] = set()

    def load(self, ref: str | sm.DataFileModel, path: Path_, kind: Kind, cols: int | None = None,
             origin: str | None = None) -> DataArray | None:
        """The data file of the reference ``ref`` at ``path``; None (with the problems recorded) if it is bad.

        A bad reference is reported at the spec's line of ``path``, a bad content in the data
        file. ``origin`` is the normalized field the values end up in (default ``path``).
        """
        name, sha = (ref, None) if isinstance(ref, str) else (ref.file, ref.sha256)
        try:
            data = load_data(name, sha, kind, format_path(path), self.base, self.limits, cols)
        except DataProblem as exc:
            self.error(path, str(exc))
            return None
        except SpecErrors as exc:
            self.errors.extend(exc.errors)
            return None
        except SpecError as exc:
            self.errors.append(exc)
            return None
        self.origins.add(format_path(path) if origin is None else origin)
        return data

    def values_ok(self, data: DataArray, path: Path_, what: str, positive: bool) -> bool:
        """Whether every value of ``data`` is finite (and > 0 when ``positive``); else the first few are reported.

        The words are those of inline values (``got -1.0; expected a distance > 0``), at the
        data file's line of the row.
        """
        v = data.values
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(v) | ((v <= 0) if positive else False)
        rows = np.flatnonzero(bad.any(axis=1) if v.ndim == 2 else bad)
        if not len(rows):
            return True
        bounds = " > 0" if positive else ""
        for k in rows[:MAX_REPORTED].tolist():
            here = path + (k,)
            x = v[k]
            if v.ndim == 2:
                col = int(np.flatnonzero(bad[k])[0])
                here, x = here + (col,), v[k, col]
            x = float(x)
            problem = (f"got non-finite {x!r}; expected {what}{bounds} (finite)" if not math.isfinite(x)
                       else f"got {x!r}; expected {what}{bounds}")
            self.errors.append(data.error(problem, row=k, path=format_path(here)))
        if len(rows) > MAX_REPORTED:
            self.errors.append(data.error(f"{len(rows) - MAX_REPORTED} more bad values; expected {what}{bounds} "
                                          f"(finite) everywhere"))
        return False

    def error(self, path: Path_, problem: str, at: Path_ | None = None) -> None:
        """Record one problem with the field ``path``, on the line of ``at`` (default ``path``)."""
        def raw(p: Path_) -> Path_:
            return tuple(part.text if isinstance(part, BadText) else part for part in p)

        line = line_of(self.doc, raw(path if at is None else at))
        self.errors.append(SpecError(self.file, line, format_path(raw(path)), problem))

    def warn(self, path: Path_, problem: str) -> None:
        """Record one warning at ``path`` (same ``FILE:LINE: path:`` prefix as errors)."""
        self.warnings.append(str(SpecError(self.file, line_of(self.doc, path), format_path(path), problem)))

    def raise_errors(self) -> None:
        """Raise what was recorded: one :class:`SpecError`, or :class:`SpecErrors` sorted by line."""
        unique: dict[str, SpecError] = {}
        for e in self.errors:
            unique.setdefault(str(e), e)
        # The spec's problems by line, then each data file's (there, what has no line comes last)
        def order(e: SpecError) -> tuple[bool, str, float]:
            data_file = e.file != self.file
            return data_file, e.file, e.line if e.line is not None else math.inf if data_file else 0

        errors = sorted(unique.values(), key=order)
        if len(errors) == 1:
            raise errors[0]
        if errors:
            raise SpecErrors(errors)


# -- 1. sizes, on the raw document --------------------------------------------------------


def _above(value: int) -> str:
    """An integer as shown in a limit message (a huge one is not printed in full)."""
    return str(value) if len(str(value)) <= 20 else "a larger number"


def _check_sizes(data: dict[Any, Any], report: _Report, limits: Limits) -> None:
    """Refuse a dimension, an agent count or an edge list above the limits; raise if any is."""
    dim, agents, graph = data.get("dimension"), data.get("agents"), data.get("graph")
    if isinstance(dim, int) and not isinstance(dim, bool) and dim > limits.dimension:
        report.error(("dimension",), f"got {_above(dim)}, above the limit {limits.dimension}; "
                                     f"expected the dimension n: an integer >= 1 and <= {limits.dimension} "
                                     f"(raise it with VIGEN_MAX_DIMENSION)")
    cap = limits.agents
    if isinstance(agents, int) and not isinstance(agents, bool) and agents > cap:
        report.error(("agents",), f"got {_above(agents)}, above the limit {cap}; expected the number of "
                                  f"agents: an integer >= 1 and <= {cap} (raise it with VIGEN_MAX_AGENTS)")
    elif isinstance(agents, list) and len(agents) > cap:
        report.error(("agents",), f"got {len(agents)} agents, above the limit {cap}; expected at most {cap} "
                                  f"(raise it with VIGEN_MAX_AGENTS)")
    edges = graph.get("edges") if isinstance(graph, dict) else None
    if isinstance(edges, list) and len(edges) > limits.edges:
        report.error(("graph", "edges"), f"got {len(edges)} edges, above the limit {limits.edges}; expected at "
                                         f"most {limits.edges} (raise it with VIGEN_MAX_EDGES)")
    report.raise_errors()


# -- 2. structure: the pydantic models of vigen.schema -------------------------------------


def _structure(data: dict[Any, Any], report: _Report, limits: Limits) -> dict[str, Any]:
    """The structurally sound top-level sections of ``data``, by key; every structural problem into ``report``."""
    sound, problems = check_structure(data, limits)
    for path, problem, at_path in problems:
        report.error(path, problem, at_path)
    return sound


# -- 3. meaning: small checks on the validated models ---------------------------------------


def _check_name(name: str, report: _Report) -> str | None:
    """A spec name that is no Python or C keyword and shadows no module."""
    if keyword.iskeyword(name) or name in C_KEYWORDS:
        report.error(("name",), f"{name!r} is a Python or C keyword; {NAME_EXPECTED}, not a keyword")
        return None
    if name in SHADOWED_MODULES:
        report.error(("name",), f"{name!r} would shadow the Python module {name!r}; {NAME_EXPECTED}, "
                                f"not a module name")
        return None
    if name.endswith("_base"):
        # a composed or Galerkin stepper NAME ships NAME_base.c/.h, whose C symbols (NAME_base_step,
        # ...) and include guard a stepper named NAME_base would define again in the same program
        report.error(("name",), f"{name!r} ends in _base: a composed or Galerkin stepper {name[:-5]!r} ships "
                                f"{name}.c, and the two would define the same C symbols; {NAME_EXPECTED}, "
                                "not ending in _base")
        return None
    return name


def _is_ref(value: object) -> bool:
    """Whether a validated value is a data reference (a file name or ``{file, sha256}``)."""
    return isinstance(value, (str, sm.DataFileModel))


def _masses(agents: int | list[sm.AgentModel] | sm.AgentsFileModel, report: _Report) -> tuple[float, ...] | None:
    """One mass per agent (1 for a bare count); from a data file for ``{mass: FILE}``."""
    if isinstance(agents, int):
        return (1.0,) * agents
    if isinstance(agents, list):
        return tuple(float(a.mass) for a in agents)
    path: Path_ = ("agents", "mass")
    data = report.load(agents.mass, path, Kind.VECTOR)
    if data is None:
        return None
    count, cap = len(data.values), report.limits.agents
    if count == 0:
        report.errors.append(data.error("holds no masses; expected at least one agent (one mass > 0 per row)"))
        return None
    if count > cap:
        report.errors.append(data.error(f"got {count} agents, above the limit {cap}; expected at most {cap} "
                                        f"(raise it with VIGEN_MAX_AGENTS)"))
        return None
    if not report.values_ok(data, path, "a mass", positive=True):
        return None
    return tuple(data.values.tolist())


def _leaders(agents: int | list[sm.AgentModel] | sm.AgentsFileModel, dim: int | None, report: _Report,
             limits: Limits) -> tuple[Leader, ...] | None:
    """The agents with a prescribed motion (``agents: [{mass: m, prescribed: {...}}, ...]``)."""
    if not isinstance(agents, list):
        return ()
    out: list[Leader] = []
    good = True
    for i, agent in enumerate(agents):
        pres = agent.prescribed
        if pres is None:
            continue
        path: Path_ = ("agents", i, "prescribed")
        if (pres.velocity is None) == (pres.path is None):
            given = "neither" if pres.velocity is None else "both"
            report.error(path, f"{given} of velocity and path given; expected exactly one (velocity: n numbers; "
                               f"path: n expressions in t)")
            good = False
            continue
        key = "velocity" if pres.velocity is not None else "path"
        items = pres.velocity if pres.velocity is not None else pres.path
        assert items is not None
        if dim is not None and len(items) != dim:
            report.error(path + (key,), f"got {len(items)} entries; expected {dim} (one per coordinate)")
            good = False
            continue
        if pres.velocity is not None:
            out.append(Leader(i, velocity=tuple(float(x) for x in pres.velocity)))
            continue
        exprs = [_expression(text, path + ("path", a), report, limits) for a, text in enumerate(items)]
        if any(e is None for e in exprs):
            good = False
            continue
        out.append(Leader(i, path=tuple(e for e in exprs if e is not None)))
    if good and out and len(out) == len(agents):
        report.error(("agents",), "every agent has a prescribed motion; expected at least one agent with dynamics")
        return None
    return tuple(out) if good else None


def _edges_fine(pairs: np.ndarray, agents: int) -> bool:
    """Whether every edge of the int64 array ``pairs`` (E, 2) joins two existing, distinct agents, once."""
    if not len(pairs):
        return True
    lo, hi = pairs.min(axis=1), pairs.max(axis=1)
    if lo.min() < 0 or hi.max() >= agents or (lo == hi).any():
        return False
    order = np.lexsort((hi, lo))
    lo, hi = lo[order], hi[order]
    return not ((lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])).any()


def _check_edges(value: list[list[int]] | str | sm.DataFileModel, agents: int | None,
                 report: _Report) -> tuple[tuple[tuple[int, int], ...] | None, int | None]:
    """Edges between existing, distinct agents, each undirected edge once (inline or from a data file).

    Returns the edges (None if any is bad) and their number (None if it is not known).
    """
    data: DataArray | None = None
    if isinstance(value, list):
        pairs = value
    else:
        data = report.load(value, ("graph", "edges"), Kind.EDGES)
        if data is None:
            return None, None
        cap = report.limits.edges
        if len(data.values) > cap:
            report.errors.append(data.error(f"got {len(data.values)} edges, above the limit {cap}; expected at most "
                                            f"{cap} (raise it with VIGEN_MAX_EDGES)"))
            return None, None
        if agents is not None and _edges_fine(data.values, agents):
            return tuple(map(tuple, data.values.tolist())), len(data.values)  # type: ignore[arg-type]
        pairs = data.values.tolist()
    agent_range = f"agents: 0..{agents - 1}" if agents is not None else "0..s-1"
    edges: list[tuple[int, int]] = []
    seen: dict[frozenset[int], int] = {}
    bad = 0
    for k, (i, j) in enumerate(pairs):
        here: Path_ = ("graph", "edges", k)
        missing = [x for x in (i, j) if x < 0 or (agents is not None and x >= agents)]
        key = frozenset((i, j))
        if missing:
            problem = f"agent {missing[0]} does not exist; expected indices in {agent_range}"
        elif i == j:
            problem = f"self loop [{i}, {j}]; expected two different agents"
        elif key in seen:
            problem = (f"duplicate edge [{i}, {j}] (same as graph.edges[{seen[key]}]); "
                       f"expected each undirected edge once")
        else:
            seen[key] = k
            edges.append((i, j))
            continue
        bad += 1
        if data is None:
            report.error(here, problem)
        elif bad <= MAX_REPORTED:
            report.errors.append(data.error(problem, row=k, path=format_path(here)))
    if data is not None and bad > MAX_REPORTED:
        report.errors.append(data.error(f"{bad - MAX_REPORTED} more bad edges; expected edges between existing, "
                                        f"distinct agents, each once"))
    return (tuple(edges) if not bad else None), len(pairs)


def _per_item(value: float | list[float] | str | sm.DataFileModel, path: Path_, count: int | None, per: str,
              report: _Report, what: str = "a value", positive: bool = False) -> tuple[float, ...] | None:
    """One number for all, or ``count`` numbers (one per edge or agent) in a list or a data file.

    ``what`` and ``positive`` say what a value of a data file must be (an inline list was
    checked by the schema).
    """
    if _is_ref(value):
        assert isinstance(value, (str, sm.DataFileModel))
        data = report.load(value, path, Kind.VECTOR)
        if data is None:
            return None
        if count is not None and len(data.values) != count:
            report.errors.append(data.error(f"got {len(data.values)} values; expected {count} (one per {per})"))
            return None
        return tuple(data.values.tolist()) if report.values_ok(data, path, what, positive) else None
    if not isinstance(value, list):
        return None if count is None else (float(value),) * count  # type: ignore[arg-type]
    if count is not None and len(value) != count:
        report.error(path, f"got a list of {len(value)}; expected one number or a list of {count} (one per {per})")
        return None
    return tuple(float(x) for x in value)


def _per_end(value: Any, path: Path_, count: int | None, report: _Report, what: str = "a value",
             positive: bool = False) -> tuple[tuple[float, ...], tuple[float, ...] | None] | None:
    """A per-edge value (:func:`_per_item`), or ``{ij: ..., ji: ...}``: the values at each edge's
    first and second agent. The second is None when both ends agree (one value per edge)."""
    if not isinstance(value, (sm.EndsPositive, sm.EndsFinite)):
        one = _per_item(value, path, count, "edge", report, what, positive)
        return None if one is None else (one, None)
    ij = _per_item(value.ij, path + ("ij",), count, "edge", report, what, positive)
    ji = _per_item(value.ji, path + ("ji",), count, "edge", report, what, positive)
    if ij is None or ji is None:
        return None
    return ij, (None if ji == ij else ji)


def _matrix(value: list[list[float]] | str | sm.DataFileModel, path: Path_, rows: int | None, cols: int | None,
            report: _Report, what: str = "a value", origin: str | None = None) -> tuple[tuple[float, ...], ...] | None:
    """A ``rows x cols`` matrix (one row per agent, one column per dimension), inline or in a data file."""
    if not isinstance(value, list):
        data = report.load(value, path, Kind.MATRIX, cols, origin)
        if data is None:
            return None
        if rows is not None and len(data.values) != rows:
            report.errors.append(data.error(f"got {len(data.values)} rows; expected {rows} (one per agent)"))
            return None
        if not report.values_ok(data, path, what, positive=False) or rows is None or cols is None:
            return None
        return tuple(map(tuple, data.values.tolist()))  # type: ignore[arg-type]
    if rows is not None and len(value) != rows:
        report.error(path, f"got {len(value)} rows; expected {rows} (one per agent)")
        return None
    good = True
    for i, row in enumerate(value):
        if cols is not None and len(row) != cols:
            report.error(path + (i,), f"got {len(row)} numbers; expected {cols} (the dimension)")
            good = False
    if not good or rows is None or cols is None:
        return None
    return tuple(tuple(float(x) for x in row) for row in value)


def _expression(text: str, path: Path_, report: _Report, limits: Limits) -> Expression | None:
    """A non-empty expression of printable characters within the length limit, kept as text."""
    text = text.strip()
    if not text:
        report.error(path, "empty expression; expected an expression as a string")
        return None
    cap = limits.expression_length
    if len(text) > cap:
        report.error(path, f"expression of {len(text)} characters, above the limit {cap}; expected a "
                           f"shorter expression (raise it with VIGEN_MAX_EXPR_LENGTH)")
        return None
    bad = next((c for c in text if not (c.isprintable() or c in "\n\t")), None)
    if bad is not None:
        report.error(path, f"character U+{ord(bad):04X} is not printable; expected an expression of "
                           f"printable characters")
        return None
    return Expression(text, format_path(path), line_of(report.doc, path))


def _parameters(params: dict[str, Any] | None, path: Path_, count: int | None, per: str,
                report: _Report) -> tuple[Parameter, ...] | None:
    """Parameters with free names and one value per edge (agent), sorted by name; a per-edge
    parameter may be given per edge end (``{ij: ..., ji: ...}``, :func:`_per_end`)."""
    out: list[Parameter] = []
    good = True
    for name, raw in (params or {}).items():
        here = path + (name,)
        if (name in RESERVED_NAMES or keyword.iskeyword(name) or keyword.issoftkeyword(name)
                or name.startswith("__")):
            report.error(here, f"parameter name {name!r} is reserved; expected a name other than "
                               f"{', '.join(sorted(RESERVED_NAMES))}, a Python keyword or a name starting "
                               f"with '__'")
            good = False
            continue
        if name == "t" and path[:1] in (("force",), ("agent_force",)):
            report.error(here, "parameter name 't' is the time in force expressions (docs/math.md section 11); "
                               "expected another name")
            good = False
            continue
        if per == "edge":
            ends = _per_end(raw, here, count, report, "a parameter value")
            if ends is None:
                good = False
                continue
            out.append(Parameter(name, ends[0], ends[1]))
            continue
        values = _per_item(raw, here, count, per, report, "a parameter value")
        if values is None:
            good = False
            continue
        out.append(Parameter(name, values))
    return tuple(sorted(out, key=lambda p: p.name)) if good else None


def _term(model: Any, key: str, count: int | None, per: str, report: _Report,
          limits: Limits) -> tuple[Expression, tuple[Parameter, ...]] | None:
    """The expression and parameters of an expression-valued term."""
    expr = _expression(model.expr, (key, "expr"), report, limits)
    params = _parameters(model.parameters, (key, "parameters"), count, per, report)
    return None if expr is None or params is None else (expr, params)


def _potential(model: Any, agents: int | None, dim: int | None, edges: tuple[tuple[int, int], ...] | None,
               count: int | None, report: _Report, limits: Limits
               ) -> tuple[Potential | None, tuple[tuple[float, ...], ...] | None]:
    """The potential, and the target shape when one was given (its distances > 0 and finite)."""
    path: Path_ = ("potential",)
    if isinstance(model, sm.NonePotential):
        return Potential("none"), None
    if isinstance(model, sm.ExpressionPotential):
        term = _term(model, "potential", count, "edge", report, limits)
        return (None if term is None else Potential("expression", expr=term[0], parameters=term[1])), None
    if (model.distance is None) == (model.target is None):
        given = "neither" if model.distance is None else "both"
        report.error(path, f"{given} of distance and target given; expected exactly one (distance: a number > 0 "
                           f"or one per edge; target: s x n positions)")
        return None, None
    mismatch = None
    if model.mismatch is not None:
        mu = _per_end(model.mismatch, path + ("mismatch",), count, report, "a mismatch")
        if mu is None:
            return None, None
        mismatch = (mu[0], mu[0] if mu[1] is None else mu[1])
    if model.distance is not None:
        d = _per_end(model.distance, path + ("distance",), count, report, "a distance", positive=True)
        if d is None:
            return None, None
        return _distance_potential(d[0], d[1], mismatch, path, edges, report), None
    tpath = path + ("target",)
    target = _matrix(model.target, tpath, agents, dim, report, "a target position", origin="potential.distance")
    if target is None or edges is None:
        return None, None
    p = np.asarray(target, dtype=np.float64)
    pairs = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    diff = p[pairs[:, 0]] - p[pairs[:, 1]]
    # Each d_ij exactly as np.linalg.norm computes it for one vector: sqrt(x.dot(x)).
    squares = np.fromiter((row.dot(row) for row in diff), dtype=np.float64, count=len(diff))
    with np.errstate(over="ignore", invalid="ignore"):
        lengths = np.sqrt(squares).tolist()
    distances: list[float] = []
    for k, (i, j) in enumerate(edges):
        d_ij = lengths[k]
        if not d_ij > 0:
            report.error(tpath + (j,), f"agents {i} and {j} coincide in the target shape but are joined by "
                                       f"graph.edges[{k}]; expected distinct positions (d_ij > 0)")
        elif not math.isfinite(d_ij):
            report.error(tpath + (j,), f"the distance of agents {i} and {j} overflows; expected smaller "
                                       f"coordinates")
        distances.append(d_ij)
    return _distance_potential(tuple(distances), None, mismatch, path, edges, report), target


def _distance_potential(distances: tuple[float, ...], distances_ji: tuple[float, ...] | None,
                        mismatch: tuple[tuple[float, ...], tuple[float, ...]] | None, path: Path_,
                        edges: tuple[tuple[int, int], ...] | None, report: _Report) -> Potential | None:
    """The distance potential; each end's target d + mu must be a distance > 0 (finite)."""
    if mismatch is not None:
        ends = (("ij", distances, mismatch[0]), ("ji", distances if distances_ji is None else distances_ji,
                                                  mismatch[1]))
        for end, ds, mus in ends:
            for k, (d, mu) in enumerate(zip(ds, mus)):
                if not (d + mu > 0 and math.isfinite(d + mu)):
                    pair = "" if edges is None else f" (edge {list(edges[k])})"
                    report.error(path + ("mismatch", end), f"the target distance d + mu of edge {k}{pair} at "
                                                           f"end {end} is {d + mu!r}; expected d + mu > 0")
                    return None
    return Potential("distance", distances=distances, distances_ji=distances_ji, mismatch=mismatch)


def _force(model: Any, count: int | None, report: _Report, limits: Limits) -> Force | None:
    """The edge force, one gain (or parameter value) per edge."""
    if isinstance(model, sm.NoneForce):
        return Force("none")
    if isinstance(model, sm.ExpressionForce):
        term = _term(model, "force", count, "edge", report, limits)
        return None if term is None else Force("expression", expr=term[0], parameters=term[1])
    gains = _per_end(model.gain, ("force", "gain"), count, report, "a gain", positive=True)
    return None if gains is None else Force("consensus", gains=gains[0], gains_ji=gains[1])


def _fraction(value: float | str, path: Path_, report: _Report) -> Fraction | None:
    """A rule entry as an exact fraction (a string with a zero denominator refused)."""
    if isinstance(value, float):
        return Fraction(repr(value))
    text = value.strip()
    if "/" in text and int(text.partition("/")[2]) == 0:
        report.error(path, f"zero denominator in {text!r}; {RATIONAL_EXPECTED}")
        return None
    return Fraction(text)


def _rule(value: str | sm.RuleModel, path: Path_, allow_inconsistent: bool,
          report: _Report) -> QuadratureRule | None:
    """A built-in rule, or user nodes and weights: one weight per node, summing to 1, nodes in [0, 1].

    With ``allow_inconsistent`` the last two are warnings instead of errors.
    """
    if isinstance(value, str):
        return BUILTIN[value]
    columns = [[_fraction(x, path + (key, k), report) for k, x in enumerate(entries)]
               for key, entries in (("nodes", value.nodes), ("weights", value.weights))]
    if any(x is None for column in columns for x in column):
        return None
    nodes, weights = ([x for x in column if x is not None] for column in columns)
    if len(nodes) != len(weights):
        report.error(path + ("weights",), f"got {len(weights)} weights for {len(nodes)} nodes; expected one "
                                          f"weight per node")
        return None
    problems: list[tuple[Path_, str]] = []
    total = sum(weights, Fraction(0))
    if total != 1:
        problems.append((path + ("weights",), f"weights sum to {total}; expected 1"))
    for k, t in enumerate(nodes):
        if not 0 <= t <= 1:
            problems.append((path + ("nodes", k), f"node {t} lies outside [0, 1]; expected 0 <= node <= 1"))
    for where, problem in problems:
        if allow_inconsistent:
            report.warn(where, f"inconsistent quadrature rule: {problem} (accepted because "
                               f"discretization.allow_inconsistent is true)")
        else:
            report.error(where, f"{problem} (or set discretization.allow_inconsistent: true to accept an "
                                f"inconsistent rule)")
    if problems and not allow_inconsistent:
        return None
    return custom(nodes, weights)


def _discretization(model: sm.DiscretizationModel, report: _Report) -> Discretization | None:
    """Rules, start, Newton and energy; a preset replaces the rules, the start and allow_inconsistent."""
    path: Path_ = ("discretization",)
    given = model.model_fields_set
    complete = True
    if model.preset is not None:
        for key in PRESET_KEYS:
            if key in given:
                report.error(path + (key,), "is set by discretization.preset; expected either a preset or "
                                            "explicit rules, not both")
                complete = False
    else:
        galerkin_given = isinstance(model.lagrangian, sm.GalerkinModel)
        for key in ("lagrangian", "force"):
            if key not in given and not (key == "force" and galerkin_given):
                report.error(path + (key,), f"missing required key {key!r}; expected {key}: a quadrature rule "
                                            f"(or discretization.preset)")
                complete = False
    allow = model.allow_inconsistent
    galerkin = None
    if isinstance(model.lagrangian, sm.GalerkinModel):
        galerkin = _galerkin(model, path, given, allow, report)
        if galerkin is None:
            return None
    rules = {key: (_rule(getattr(model, key), path + (key,), allow, report)
                   if key in given and not (key == "lagrangian" and galerkin is not None) else None)
             for key in ("lagrangian", "force", "potential")}
    if galerkin is not None:
        rules["lagrangian"] = galerkin_rule(galerkin.family, galerkin.degree)
        if rules["force"] is None:
            rules["force"] = rules["lagrangian"]
    if "potential" in given and rules["potential"] is None:
        complete = False
    start = Start(model.start)
    if model.preset == "paper-eq20":
        rules = {"lagrangian": BUILTIN["trapezoidal"], "potential": PAPER_EQ20_POTENTIAL, "force": PAPER_EQ20_FORCE}
        start, allow = Start.EULER, True
    lag, frc = rules["lagrangian"], rules["force"]
    if not complete or lag is None or frc is None:
        return None
    newton = (Newton() if model.newton is None
              else Newton(tolerance=float(model.newton.tolerance), max_iterations=model.newton.max_iterations))
    composition = None
    if model.composition is not None:
        composition = _composition(model.composition, path + ("composition",), report)
        if composition is None:
            return None
    return Discretization(step=float(model.step), lagrangian=lag, force=frc, start=start, newton=newton,
                          allow_inconsistent=allow, preset=model.preset, energy=EnergyDefinition(model.energy),
                          potential=rules["potential"], composition=composition, galerkin=galerkin)


def _galerkin(model: sm.DiscretizationModel, path: Path_, given: set[str], allow: bool,
              report: _Report) -> Galerkin | None:
    """``lagrangian: {galerkin: gauss|lobatto, degree: r}``: no separate potential rule (the Galerkin
    quadrature integrates the potential too), the Legendre start, no composition; ``force`` optional."""
    lag = model.lagrangian
    assert isinstance(lag, sm.GalerkinModel)
    ok = True
    if "potential" in given:
        report.error(path + ("potential",), "a separate potential rule with a Galerkin discrete Lagrangian; "
                                            "expected no potential key (its quadrature integrates the potential)")
        ok = False
    if model.start != "legendre":
        report.error(path + ("start",), f"start {model.start!r} with a Galerkin discrete Lagrangian; expected "
                                        "start: legendre (the scheme runs from p_0 = dL/dv(q_0, v_0))")
        ok = False
    if model.composition is not None:
        report.error(path + ("composition",), "a composition of a Galerkin discrete Lagrangian; expected one or "
                                              "the other (the named compositions raise a second-order base)")
        ok = False
    force = None
    if "force" in given:
        force = _rule(model.force, path + ("force",), allow, report)
        ok = ok and force is not None
    return Galerkin(lag.galerkin, int(lag.degree), force) if ok else None


def _composition(value: str | sm.CompositionModel, path: Path_, report: _Report) -> Composition | None:
    """A named composition, or user coefficients: palindromic, summing to 1, of order >= 2."""
    if isinstance(value, str):
        return named_composition(value)
    where = path + ("coefficients",)
    exact = [_fraction(g, where + (k,), report) for k, g in enumerate(value.coefficients)]
    if any(g is None for g in exact):
        return None
    gammas = tuple(float(g) for g in exact if g is not None)  # a rational string: its nearest binary64
    scale = max(abs(g) for g in gammas)
    for k, g in enumerate(gammas):
        if abs(g) > MAX_FRACTION:
            report.error(where + (k,), f"coefficient {k} is {g!r}; expected fractions of the step of size at most "
                                       f"{MAX_FRACTION:g} (a stage of that many steps is no composition)")
            return None
        if abs(g) < MIN_FRACTION and abs(math.fsum(gammas) - 1.0) <= SUM_TOLERANCE:
            report.error(where + (k,), f"coefficient {k} is {g!r}; expected fractions of the step of size at least "
                                       f"{MIN_FRACTION:g} (a stage of step gamma h divides by gamma h: leave a "
                                       "zero stage out)")
            return None
    if scale == 0.0 or abs(math.fsum(gammas) - 1.0) > SUM_TOLERANCE:
        report.error(where, f"the coefficients sum to {math.fsum(gammas)!r}; expected a sum of 1 (each is a "
                            "fraction of the step)")
        return None
    for k, (a, b) in enumerate(zip(gammas, reversed(gammas))):
        if abs(a - b) > SYMMETRY_TOLERANCE * scale:
            report.error(where + (k,), f"coefficient {k} is {a!r} but coefficient {len(gammas) - 1 - k} is {b!r}; "
                                       "expected palindromic coefficients (gamma_i = gamma_(s+1-i)): only those "
                                       "compose a symmetric method")
            return None
    order = composition_order(gammas)
    return Composition("coefficients", gammas, order, f"{len(gammas)} stages of the spec's coefficients")


def _check_composition(disc: Discretization, forced: bool, leaders: bool, control: bool, report: _Report) -> None:
    """A composition needs a symmetric, second-order base (docs/math.md section 12): symmetric rules,
    the Legendre start; prescribed agents and control inputs are not composed (yet)."""
    where: Path_ = ("discretization", "composition")
    rules = [("lagrangian", disc.lagrangian)]
    if disc.potential is not None:
        rules.append(("potential", disc.potential))
    if forced:
        rules.append(("force", disc.force))
    for key, rule in rules:
        if not rule.consistent:
            report.error(where, f"discretization.{key}: {rule.describe()} is inconsistent; a composition needs "
                                "a consistent symmetric base")
        elif not rule.symmetric:
            report.error(where, f"discretization.{key}: {rule.describe()} is not symmetric under tau -> 1 - tau, "
                                "so the base scheme is not symmetric and its composition gains no order; expected "
                                "a symmetric rule (midpoint, trapezoidal, simpson)")
    if disc.start is not Start.LEGENDRE:
        report.error(where, f"start {disc.start.value!r} with a composition; expected start: legendre (the "
                            "composed map starts from p_0 = dL/dv(q_0, v_0))")
    if leaders:
        report.error(where, "a composition with prescribed agents is not supported; expected no composition, or "
                            "no prescribed agent")
    if control:
        report.error(where, "a composition with control inputs is not supported; expected no composition, or no "
                            "control key")


def _initial(model: sm.InitialModel, agents: int | None, dim: int | None, report: _Report) -> Initial | None:
    """Positions and velocities, one row per agent and one column per dimension."""
    pos = _matrix(model.positions, ("initial", "positions"), agents, dim, report, "a position")
    vel = _matrix(model.velocities, ("initial", "velocities"), agents, dim, report, "a velocity")
    return None if pos is None or vel is None else Initial(positions=pos, velocities=vel)


def _check_horizon(horizon: float, step: float, report: _Report, limits: Limits) -> None:
    """A horizon of at most ``limits.steps`` steps."""
    steps = horizon / step
    if steps > limits.steps:
        report.error(("horizon",), f"needs {steps:.3g} steps of {step!r}, above the limit {limits.steps}; "
                                   f"expected a shorter horizon (raise it with VIGEN_MAX_STEPS)")


def _check_connected(agents: int, edges: tuple[tuple[int, int], ...], report: _Report) -> None:
    """Warn when the graph has no edges or more than one connected component."""
    path: Path_ = ("graph", "edges")
    if not edges:
        report.warn(path, "the graph has no edges; the agents do not interact")
        if agents <= 1:
            return
    components = _components(agents, edges)
    if components > 1:
        report.warn(path, f"the graph is disconnected ({components} connected components); agents in "
                          f"different components do not interact")


def _components(agents: int, edges: tuple[tuple[int, int], ...]) -> int:
    """The number of connected components of the graph (scipy's for large graphs, else union-find)."""
    if agents + len(edges) > 2000:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        pairs = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(agents, agents))
        return int(connected_components(graph, directed=False)[0])
    parent = list(range(agents))

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:
        parent[root(i)] = root(j)
    return len({root(x) for x in range(agents)})


RUNTIME_BUILTINS = {"h": "discretization.step (the step)", "m": "the masses (agents)",
                    "d": "potential.distance (of a distance potential)", "w": "force.gain (of a consensus force)"}
"""The built-in parameters a ``runtime`` entry may name, and what each one is."""


def _runtime_places(potential: Potential, force: Force,
                    terms: dict[str, AgentTerm | None]) -> dict[str, dict[str, str]]:
    """Every name a ``runtime`` entry may give -> {parameter identity: where it is}; a name
    with two identities is ambiguous."""
    places: dict[str, dict[str, str]] = {}

    def add(name: str, identity: str, where: str) -> None:
        places.setdefault(name, {}).setdefault(identity, where)

    add("h", "h", RUNTIME_BUILTINS["h"])
    add("m", "m", RUNTIME_BUILTINS["m"])
    if potential.kind == "distance":
        add("d", "d", RUNTIME_BUILTINS["d"])
    if force.kind == "consensus":
        add("w", "w", RUNTIME_BUILTINS["w"])
    for key, params in (("potential", potential.parameters), ("force", force.parameters)):
        for par in params:
            add(par.name, f"edge:{par.name}", f"{key}.parameters.{par.name}")
    for key, term in terms.items():
        for par in term.parameters if term is not None else ():
            add(par.name, f"agent:{par.name}", f"{key}.parameters.{par.name}")
    return places


def runtime_places(spec: Spec) -> dict[str, tuple[str, ...]]:
    """The names ``runtime`` (or ``vigen sweep --vary``) accepts for ``spec`` -> where each
    names a parameter (two places or more: the name is ambiguous and refused)."""
    terms = {"agent_force": spec.agent_force, "lagrangian": spec.lagrangian}
    return {name: tuple(where.values()) for name, where in _runtime_places(spec.potential, spec.force, terms).items()}


def _directed_names(potential: Potential, force: Force) -> set[str]:
    """The ``runtime`` names of parameters given per edge end."""
    out = {p.name for p in (*potential.parameters, *force.parameters) if p.directed}
    if potential.kind == "distance" and potential.distances_ji is not None:
        out.add("d")
    if force.kind == "consensus" and force.gains_ji is not None:
        out.add("w")
    return out


def _check_runtime(names: list[str], potential: Potential, force: Force, terms: dict[str, AgentTerm | None],
                   report: _Report) -> tuple[str, ...] | None:
    """The ``runtime`` names: each one names exactly one parameter of this spec, once.

    A potential parameter and a force parameter of the same name are one parameter (they
    must have the same values), and so are an agent_force and a lagrangian parameter; any
    other two parameters of one name make it ambiguous.
    """
    places = _runtime_places(potential, force, terms)
    builtin = [n for n in RUNTIME_BUILTINS if n in places]
    choices = ", ".join(builtin + sorted(n for n in places if n not in RUNTIME_BUILTINS))
    first: dict[str, int] = {}
    good = True
    for k, name in enumerate(names):
        here: Path_ = ("runtime", k)
        if name in first:
            report.error(here, f"{name!r} is listed twice (also runtime[{first[name]}]); expected each name once")
        elif name not in places:
            hint = f" ({name} is {RUNTIME_BUILTINS[name]}, which this spec does not have)" \
                if name in RUNTIME_BUILTINS else ""
            report.error(here, f"{name!r} is not a parameter of this spec{hint}; expected one of: {choices}")
        elif len(places[name]) > 1:
            report.error(here, f"{name!r} is ambiguous: it names {' and '.join(places[name].values())}; expected a "
                               f"name of one parameter (rename the other)")
        elif name in _directed_names(potential, force):
            report.error(here, f"{name!r} is given per edge end ({{ij: ..., ji: ...}}); expected a run-time "
                               f"parameter with one value per edge (a directed value is fixed at build time)")
        elif name == "d" and potential.kind == "distance" and potential.mismatch is not None:
            report.error(here, "'d' with potential.mismatch: a run-time distance is checked against d > 0, not "
                               "against each end's d + mu > 0; expected the distances in the spec (no run-time d)")
        else:
            first[name] = k
            continue
        first.setdefault(name, k)
        good = False
    return tuple(names) if good else None


def _check_leader_velocities(leaders: tuple[Leader, ...], initial: Initial, report: _Report) -> None:
    """A leader with a prescribed velocity must start with it (``initial.velocities``)."""
    for lead in leaders:
        if lead.velocity is None:
            continue
        got = initial.velocities[lead.agent]
        if any(abs(a - b) > 1e-12 * (1.0 + abs(b)) for a, b in zip(got, lead.velocity)):
            report.error(("initial", "velocities", lead.agent),
                         f"agent {lead.agent} starts with velocity {list(got)} but its prescribed velocity is "
                         f"{list(lead.velocity)}; expected the prescribed velocity")


def _check_rigid(edges: tuple[tuple[int, int], ...], dim: int, agents: int,
                 target: tuple[tuple[float, ...], ...] | None, report: _Report) -> None:
    """Warn when a distance formation with a target shape is not infinitesimally rigid.

    With a target configuration p, the rigidity matrix R (one row per edge (i, j):
    ``p_i - p_j`` in the columns of agent i, ``p_j - p_i`` in those of agent j) must
    have rank ``s n - n (n + 1) / 2`` for s >= n + 1 agents, ``s (s - 1) / 2`` for
    fewer; a lower rank means the shape can flex. With distances only there is no
    configuration to test (finding one is an embedding problem), so nothing is said.
    """
    if agents < 2 or target is None or agents * dim > 3000:  # a dense SVD beyond this is not worth a warning
        return
    expected = agents * dim - dim * (dim + 1) // 2 if agents >= dim + 1 else agents * (agents - 1) // 2
    rows = np.zeros((len(edges), agents * dim))
    p = np.asarray(target, dtype=float)
    for k, (i, j) in enumerate(edges):
        rows[k, i * dim:(i + 1) * dim] = p[i] - p[j]
        rows[k, j * dim:(j + 1) * dim] = p[j] - p[i]
    rank = int(np.linalg.matrix_rank(rows)) if len(edges) else 0
    if rank < expected:
        report.warn(("potential", "target"), f"the target shape is not infinitesimally rigid with these edges "
                                             f"(rigidity matrix rank {rank}, expected {expected}); the formation "
                                             f"can flex")


# -- rigid agents (docs/math.md section 14) -------------------------------------------------

RIGID_POTENTIAL_NAMES = frozenset("R_i R_j r".split())
"""The variables of an attitude potential expression; a parameter may not take one."""
RIGID_TORQUE_NAMES = frozenset("R Omega omega t".split())
"""The variables of a body torque expression; a parameter may not take one."""
RIGID_FUNCTIONS = frozenset("dot norm sqrt exp log sin cos tanh pi mv mtv frob tr".split())
QUATERNION_TOLERANCE = 1e-6
"""How far from 1 the norm of an initial attitude quaternion may be (the steppers normalize it)."""


def _inertias(agents: Any, dim: int | None, report: _Report) -> tuple[tuple[float, ...], ...] | None:
    """The principal inertias of rigid agents (``agents: [{mass, inertia}, ...]``), or None for point
    masses. Every agent or none has an inertia; 3-D takes 3 numbers (or one: J I), 2-D one; in 3-D
    ``2 max(J) <= J1 + J2 + J3`` (``J_d = tr(J)/2 - J >= 0``, a physical body)."""
    if not isinstance(agents, list) or all(a.inertia is None for a in agents):
        return None
    good = True
    out: list[tuple[float, ...]] = []
    for k, a in enumerate(agents):
        here: Path_ = ("agents", k)
        if a.inertia is None:
            first = next(i for i, b in enumerate(agents) if b.inertia is not None)
            report.error(here, f"agent {k} has no inertia while agent {first} has one; expected every agent rigid "
                               "(an inertia each) or none")
            good = False
            continue
        if a.prescribed is not None:
            report.error(here + ("prescribed",), "a prescribed rigid agent is not supported; expected no prescribed "
                                                 "motion with rigid agents")
            good = False
        J = [float(a.inertia)] if not isinstance(a.inertia, list) else [float(x) for x in a.inertia]
        if dim == 3:
            if len(J) == 1:
                J = J * 3
            if len(J) != 3:
                report.error(here + ("inertia",), f"got {len(J)} moments of inertia; expected 3 (the principal "
                                                  "moments J1, J2, J3) or one number in 3-D")
                good = False
                continue
            if 2.0 * max(J) > sum(J) * (1.0 + 1e-14):
                report.error(here + ("inertia",), f"the moments {J} break the triangle inequality: "
                                                  f"{max(J)!r} > the sum of the other two; expected "
                                                  "J_a <= J_b + J_c (a physical rigid body, J_d >= 0)")
                good = False
                continue
        elif dim == 2:
            if len(J) != 1:
                report.error(here + ("inertia",), f"got {len(J)} moments of inertia; expected one number in 2-D "
                                                  "(the moment about the plane's normal)")
                good = False
                continue
        elif dim is not None:
            report.error(("dimension",), f"rigid agents in dimension {dim}; expected dimension 2 or 3")
            return None
        out.append(tuple(J))
    return tuple(out) if good else None


def _rigid_params(model: Any, section: str, count: int | None, per: str, reserved: frozenset[str],
                  report: _Report) -> tuple[Parameter, ...] | None:
    path: Path_ = ("attitude", section, "parameters")
    params = _parameters(model.parameters, path, count, per, report)
    if params is None:
        return None
    good = True
    for prm in params:
        if prm.name in reserved or prm.name in RIGID_FUNCTIONS:
            report.error(path + (prm.name,), f"parameter name {prm.name!r} is a variable or function of the "
                                             f"attitude {section}; expected a name other than "
                                             f"{', '.join(sorted(reserved | RIGID_FUNCTIONS))}")
            good = False
        if prm.directed:
            report.error(path + (prm.name,), "a value per edge end in an attitude potential; expected one number "
                                             "or one per edge")
            good = False
    return params if good else None


def _attitude(model: sm.AttitudeModel, agents: int | None, edges: int | None, report: _Report,
              limits: Limits) -> Attitude | None:
    """The attitude potential and torque of rigid agents (``attitude:``)."""
    out: dict[str, Any] = {}
    good = True
    pot = model.potential
    if isinstance(pot, sm.AlignmentPotential):
        gains = _per_item(pot.gain, ("attitude", "potential", "gain"), edges, "edge", report, "a gain", True)
        good &= gains is not None
        out.update(potential="alignment", alignment_gains=gains or ())
    elif isinstance(pot, sm.AttitudeExpressionPotential):
        expr = _expression(pot.expr, ("attitude", "potential", "expr"), report, limits)
        params = _rigid_params(pot, "potential", edges, "edge", RIGID_POTENTIAL_NAMES, report)
        good &= expr is not None and params is not None
        out.update(potential="expression", potential_expr=expr, potential_parameters=params or ())
    frc = model.force
    if isinstance(frc, sm.DampingTorque):
        damping = _per_item(frc.gain, ("attitude", "force", "gain"), agents, "agent", report, "a gain", True)
        good &= damping is not None
        out.update(force="damping", damping=damping or ())
    elif isinstance(frc, sm.ExpressionTorque):
        expr = _expression(frc.expr, ("attitude", "force", "expr"), report, limits)
        params = _rigid_params(frc, "force", agents, "agent", RIGID_TORQUE_NAMES, report)
        good &= expr is not None and params is not None
        out.update(force="expression", force_expr=expr, force_parameters=params or ())
    return Attitude(**out) if good else None


def _attitude_rows(value: Any, key: str, agents: int, dim: int,
                   report: _Report) -> tuple[tuple[float, ...], ...] | None:
    """``initial.attitudes`` (unit quaternions in 3-D, angles in 2-D) or ``initial.angular_velocities``
    (3 numbers in 3-D, one in 2-D), one row per agent; quaternions are kept as written (the steppers
    normalize them)."""
    path: Path_ = ("initial", key)
    width = (4 if key == "attitudes" else 3) if dim == 3 else 1
    what = ("a unit quaternion [w, x, y, z]" if width == 4 else "3 numbers (the body angular velocity)"
            if width == 3 else "one number")
    rows = [list(r) if isinstance(r, list) else [r] for r in value]
    if len(rows) != agents:
        report.error(path, f"got {len(rows)} rows; expected {agents} (one per agent)")
        return None
    out: list[tuple[float, ...]] = []
    for k, row in enumerate(rows):
        if len(row) != width:
            report.error(path + (k,), f"got {len(row)} numbers; expected {what}")
            return None
        if width == 4:
            norm = math.sqrt(sum(x * x for x in row))
            if abs(norm - 1.0) > QUATERNION_TOLERANCE:
                report.error(path + (k,), f"the quaternion {row} has norm {norm!r}; expected a unit quaternion "
                                          f"(norm 1 within {QUATERNION_TOLERANCE:g})")
                return None
        out.append(tuple(float(x) for x in row))
    return tuple(out)


def _has_rigid_keys(sound: dict[str, Any]) -> bool:
    """Whether the spec gives an attitude model or initial attitudes / angular velocities."""
    im = sound.get("initial")
    return sound.get("attitude") is not None or (im is not None and (im.attitudes is not None
                                                                     or im.angular_velocities is not None))


def _any_inertia(agents: Any) -> bool:
    return isinstance(agents, list) and any(a.inertia is not None for a in agents)


def _check_rigid_scheme(sound: dict[str, Any], disc: Discretization | None, report: _Report) -> None:
    """Rigid agents take the trapezoidal split of Lee, Leok and McClamroch (docs/math.md section 14):
    every rule trapezoidal, the Legendre start; no composition, Galerkin Lagrangian, leaders, control,
    run-time parameters or user Lagrangian."""
    if disc is None:
        return
    dm = sound["discretization"]
    if disc.preset is not None:
        report.error(("discretization", "preset"), f"preset {disc.preset!r} with rigid agents; expected the "
                     "trapezoidal split (lagrangian: trapezoidal, force: trapezoidal)")
        return
    if disc.galerkin is not None:
        report.error(("discretization", "lagrangian"), "a Galerkin discrete Lagrangian with rigid agents is not "
                     "supported; expected lagrangian: trapezoidal (the trapezoidal split)")
        return
    for key, rule in (("lagrangian", disc.lagrangian), ("potential", disc.potential), ("force", disc.force)):
        if rule is not None and rule.name != "trapezoidal":
            report.error(("discretization", key), f"{rule.describe()} with rigid agents; expected trapezoidal "
                         "(the trapezoidal split of the Lie group variational integrator, docs/math.md 14)")
    if disc.composition is not None:
        report.error(("discretization", "composition"), "a composition with rigid agents is not supported; "
                                                        "expected no composition key")
    if disc.start is not Start.LEGENDRE:
        where: Path_ = ("discretization", "start") if getattr(dm, "start", None) is not None else ("discretization",)
        report.error(where, f"start {disc.start.value!r} with rigid agents; expected start: legendre")
    if disc.energy is not EnergyDefinition.DISCRETE:
        report.error(("discretization", "energy"), f"energy {disc.energy.value!r} with rigid agents; expected no "
                     "energy key (a rigid stepper reports the energy of each state, docs/math.md section 14)")
    for key, words in (("control", "control inputs"), ("runtime", "run-time parameters"),
                       ("lagrangian", "a user Lagrangian")):
        if sound.get(key) is not None:
            report.error((key,), f"{words} with rigid agents are not supported; expected no {key} key")


# -- the whole spec ------------------------------------------------------------------------


def _spec_from_doc(doc: CommentedMap, filename: str, limits: Limits, base: str) -> Spec:
    """Validate the parsed document (sizes, structure, meaning, data files under ``base``); raise on any error."""
    report = _Report(doc, filename, base, limits)
    data = plain_data(doc)
    _check_sizes(data, report, limits)
    sound = _structure(data, report, limits)
    dim: int | None = sound.get("dimension")
    masses = _masses(sound["agents"], report) if "agents" in sound else None
    agents = None if masses is None else len(masses)
    graph: sm.GraphModel | None = sound.get("graph")
    edges, count = (None, None) if graph is None else _check_edges(graph.edges, agents, report)
    name = _check_name(sound["name"], report) if "name" in sound else None
    potential, target = (_potential(sound["potential"], agents, dim, edges, count, report, limits)
                         if "potential" in sound else (None, None))
    force = _force(sound["force"], count, report, limits) if "force" in sound else None
    terms: dict[str, AgentTerm | None] = {}
    for key in ("agent_force", "lagrangian"):
        term = _term(sound[key], key, agents, "agent", report, limits) if sound.get(key) is not None else None
        terms[key] = None if term is None else AgentTerm(*term)
    disc = _discretization(sound["discretization"], report) if "discretization" in sound else None
    leaders = _leaders(sound["agents"], dim, report, limits) if "agents" in sound else ()
    if leaders and sound.get("control") is not None:
        report.error(("control",), "control inputs with prescribed agents are not supported; expected no control "
                                   "key, or no prescribed agent (a leader's input would move it off its motion)")
    if leaders and disc is not None and disc.start is not Start.LEGENDRE:
        dm = sound["discretization"]
        where: Path_ = (("discretization", "start") if getattr(dm, "start", None) is not None else
                        ("discretization", "preset") if disc.preset is not None else ("discretization",))
        report.error(where, f"start {disc.start.value!r} with prescribed agents; expected start: "
                     "legendre (the Euler start q_1 = q_0 + h v_0 would move a leader off its prescribed motion)")
    initial = (_initial(sound["initial"], agents, dim, report) if sound.get("initial") is not None else None)
    inertias = _inertias(sound["agents"], dim, report) if "agents" in sound else None
    rigid: Rigid | None = None
    # (only when the agents were readable: a bad inertia is its own error, not "no rigid agents")
    if inertias is None and "agents" in sound and _has_rigid_keys(sound) and not _any_inertia(sound["agents"]):
        where_r: Path_ = ("attitude",) if sound.get("attitude") is not None else ("initial",)
        report.error(where_r, "an attitude model or initial attitudes without rigid agents; expected agents with "
                              "an inertia each (agents: [{mass: m, inertia: [J1, J2, J3]}, ...])")
    if inertias is not None and agents is not None and dim is not None:
        att = (_attitude(sound["attitude"], agents, count, report, limits) if sound.get("attitude") is not None
               else Attitude())
        _check_rigid_scheme(sound, disc, report)
        if leaders:
            report.error(("agents",), "prescribed agents with rigid agents are not supported")
        if att is not None:
            rigid = Rigid(inertias, att)
        im = sound.get("initial")
        if im is not None and initial is not None:
            atts = None if im.attitudes is None else _attitude_rows(im.attitudes, "attitudes", agents, dim, report)
            omg = (None if im.angular_velocities is None
                   else _attitude_rows(im.angular_velocities, "angular_velocities", agents, dim, report))
            initial = replace(initial, attitudes=atts, angular_velocities=omg)
    horizon: float | None = sound.get("horizon")
    if horizon is not None and disc is not None:
        _check_horizon(horizon, disc.step, report, limits)
    runtime: tuple[str, ...] | None = ()
    if sound.get("runtime") and potential is not None and force is not None and all(
            sound.get(key) is None or terms[key] is not None for key in terms):
        runtime = _check_runtime(sound["runtime"], potential, force, terms, report)
    if disc is not None and (disc.composition is not None or disc.galerkin is not None) and potential is not None \
            and force is not None and len(_runtime_places(potential, force, terms).get("h", {})) > 1:
        key = "composition" if disc.composition is not None else "lagrangian"
        report.error(("discretization", key), "a parameter named h with a composed or Galerkin stepper, whose step h "
                                              "is a run-time parameter; expected another name for the parameter")
    if disc is not None and disc.composition is not None and force is not None:
        forced = force.kind != "none" or terms.get("agent_force") is not None
        _check_composition(disc, forced, bool(leaders), sound.get("control") is not None, report)
        if runtime is not None and "h" not in runtime:
            # the stages run at gamma_i h: the step is a run-time input of the base (docs/math.md 12)
            runtime = (*runtime, "h")
    if disc is not None and disc.galerkin is not None:
        where_g: Path_ = ("discretization", "lagrangian")
        gal = disc.galerkin
        forced = force is not None and (force.kind != "none" or terms.get("agent_force") is not None)
        # (to round-off: a rule given in decimals, Gauss nodes to 16 digits, keeps the order)
        if gal.force is not None and forced and gal.force.numeric_degree < 2 * gal.degree - 1:
            report.error(("discretization", "force"), f"{gal.force.describe()} integrates exactly only to degree "
                         f"{gal.force.numeric_degree} (to 1e-12), below the {2 * gal.degree - 1} of the Galerkin "
                         f"quadrature of degree "
                         f"{gal.degree}: the forces along the polynomial lose the order (measured: down to 1); "
                         "expected no force key (the Galerkin nodes) or a rule exact to that degree")
        if runtime is not None and "h" not in runtime:
            # one stage at h, with the composed stepper's machinery (docs/math.md 13)
            runtime = (*runtime, "h")
        if leaders:
            report.error(where_g, "a Galerkin discrete Lagrangian with prescribed agents is not supported; expected "
                                  "a quadrature rule, or no prescribed agent")
        if sound.get("control") is not None:
            report.error(where_g, "a Galerkin discrete Lagrangian with control inputs is not supported; expected a "
                                  "quadrature rule, or no control key")
    report.raise_errors()
    assert (name is not None and dim is not None and masses is not None and agents is not None
            and edges is not None and potential is not None and force is not None and disc is not None)
    _check_connected(agents, edges, report)
    if potential.kind == "distance":
        _check_rigid(edges, dim, agents, target, report)
    assert runtime is not None and leaders is not None
    if initial is not None:
        _check_leader_velocities(leaders, initial, report)
        report.raise_errors()
    return Spec(name=name, dimension=dim, masses=masses, edges=edges, potential=potential, force=force,
                discretization=disc, agent_force=terms["agent_force"], lagrangian=terms["lagrangian"],
                initial=initial, horizon=None if horizon is None else float(horizon), runtime=runtime,
                control=None if sound.get("control") is None else sound["control"].type, leaders=leaders,
                rigid=rigid, source=filename, warnings=tuple(report.warnings),
                data_fields=tuple(sorted(report.origins)))


def parse_spec_text(text: str, filename: str, limits: Limits | None = None, base: str | Path | None = None) -> Spec:
    """Validate the spec in ``text``; ``filename`` names it in messages and ``Spec.source``.

    ``limits`` defaults to :func:`vigen.limits.limits_from_env` (the defaults with any
    ``VIGEN_MAX_*`` override), read at call time. Data files are read relative to
    ``base``, by default the folder of ``filename``.

    Raises :class:`SpecError` (one problem) or :class:`SpecErrors` (several).
    """
    lim = limits_from_env() if limits is None else limits
    folder = os.path.dirname(filename) if base is None else str(base)
    return _spec_from_doc(parse_yaml_text(text, filename, lim), filename, lim, folder)


def load_spec(path: str | Path, limits: Limits | None = None) -> Spec:
    """Read and validate the spec file at ``path`` (a regular file of at most ``limits.spec_bytes`` bytes).

    ``limits`` defaults to :func:`vigen.limits.limits_from_env`, read at call time. Data
    files are read relative to the spec's folder.

    ``Spec.source`` is ``str(path)``. Raises :class:`SpecError` or :class:`SpecErrors`.
    """
    name = str(path)
    lim = limits_from_env() if limits is None else limits
    return _spec_from_doc(load_yaml(path, lim), name, lim, os.path.dirname(name))


# -- normalized YAML ---------------------------------------------------------------------

_PLAIN = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
_YAML_WORDS = frozenset("y n yes no true false on off null".split())
"""Plain words YAML 1.1 (``y``, ``on``...) or 1.2 (``true``, ``null``) read as booleans or null, in any case."""


def yaml_scalar(text: str) -> str:
    """``text`` as a YAML scalar that every YAML 1.1 and 1.2 reader reads back as this string.

    Plain when it is a word of letters, digits, ``_`` and ``-`` that starts with a
    letter or ``_`` and is no boolean or null word (in any case); double-quoted otherwise.
    """
    if _PLAIN.fullmatch(text) and text.lower() not in _YAML_WORDS:
        return text
    return _quoted(text)


def _float(x: float) -> str:
    return repr(float(x))


def _floats(xs: Iterable[float]) -> str:
    return "[" + ", ".join(_float(x) for x in xs) + "]"


_SHORT_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\r": "\\r", "\t": "\\t", "\b": "\\b", "\f": "\\f"}


def _quoted(text: str) -> str:
    """A YAML double-quoted scalar of ``text``, in ASCII, that reads back as exactly ``text``.

    The escapes of JSON (``\\"``, ``\\n``, ``\\u00e9``...), which YAML 1.2 shares, and
    ``\\U0001f600`` for characters beyond U+FFFF (JSON's surrogate pairs would read
    back as two lone surrogates).
    """
    out = []
    for char in text:
        code = ord(char)
        if char in _SHORT_ESCAPES:
            out.append(_SHORT_ESCAPES[char])
        elif 0x20 <= code < 0x7F:
            out.append(char)
        elif code <= 0xFFFF:
            out.append(f"\\u{code:04x}")
        else:
            out.append(f"\\U{code:08x}")
    return '"' + "".join(out) + '"'


def _rule_lines(key: str, rule: QuadratureRule) -> list[str]:
    if rule.is_builtin:
        return [f"  {key}: {yaml_scalar(rule.name)}"]
    nodes = ", ".join(_quoted(str(t)) for t in rule.nodes)
    weights = ", ".join(_quoted(str(w)) for w in rule.weights)
    return [f"  {key}:", f"    nodes: [{nodes}]", f"    weights: [{weights}]"]


class _DataWriter:
    """The data files of one normalized spec: which lists go to files, their names and bytes.

    Every per-edge list goes to a data file when any per-edge value of the spec came from
    one, or when there are more than :data:`~vigen.datafiles.INLINE_MAX` edges; per-agent
    lists likewise. The reference written in the YAML carries the file's sha256, so the
    spec's own sha256 changes with its data.
    """

    def __init__(self, spec: Spec) -> None:
        self.edge = len(spec.edges) > INLINE_MAX or any(edge_field(f) for f in spec.data_fields)
        self.agent = spec.agents > INLINE_MAX or any(agent_field(f) for f in spec.data_fields)
        self.files: dict[str, bytes] = {}

    def to_file(self, path: str) -> bool:
        return (self.edge and edge_field(path)) or (self.agent and agent_field(path))

    def ref(self, path: str, values: Any, shape: tuple[int, ...] | None = None, integer: bool = False) -> str:
        """Write ``values`` as the data file of ``path``; its YAML reference ``{file: ..., sha256: ...}``."""
        array = np.asarray(values, dtype=np.int64 if integer else np.float64)
        if shape is not None:
            array = array.reshape(shape)
        name = data_file_name(path)
        data = data_file_bytes(array, integer)
        self.files[name] = data
        return f"{{file: {_quoted(name)}, sha256: {_quoted(sha256_hex(data))}}}"

    def values(self, path: str, values: tuple[float, ...]) -> str:
        """A per-edge or per-agent list: inline, or a data file reference."""
        return self.ref(path, values) if self.to_file(path) else _floats(values)


def _term_lines(kind: str | None, expr: Expression | None, params: tuple[Parameter, ...],
                key: str = "", data: _DataWriter | None = None) -> list[str]:
    out = [f"  type: {yaml_scalar(kind)}"] if kind is not None else []
    if expr is not None:
        out.append(f"  expr: {_quoted(expr.text)}")
    if params:
        out.append("  parameters:")
        for p in params:
            field = f"{key}.parameters.{p.name}"
            if p.values_ji is not None:
                out.append(f"    {yaml_scalar(p.name)}: {_ends(field, p.values, p.values_ji, data)}")
            else:
                shown = _floats(p.values) if data is None else data.values(field, p.values)
                out.append(f"    {yaml_scalar(p.name)}: {shown}")
    return out


def _ends(field: str, ij: tuple[float, ...], ji: tuple[float, ...], data: _DataWriter | None) -> str:
    """``{ij: [...], ji: [...]}``: a value per edge end, inline or as data file references."""
    def one(end: str, values: tuple[float, ...]) -> str:
        return _floats(values) if data is None else data.values(f"{field}.{end}", values)

    return f"{{ij: {one('ij', ij)}, ji: {one('ji', ji)}}}"


def _matrix_lines(key: str, rows: tuple[tuple[float, ...], ...], indent: str, data: _DataWriter | None = None,
                  path: str = "", cols: int = 0) -> list[str]:
    if data is not None and data.to_file(path):
        return [f"{indent}{key}: {data.ref(path, rows, shape=(len(rows), cols))}"]
    return [f"{indent}{key}:"] + [f"{indent}  - {_floats(r)}" for r in rows]


def normalized_yaml(spec: Spec) -> str:
    """Canonical YAML text of ``spec``: loading it gives back an equal spec.

    Keys in a fixed order, defaults written out, floats as ``repr``, one value per
    edge (or agent) for every per-edge (per-agent) quantity, built-in rules by name and
    other rules as ``{nodes: [...], weights: [...]}`` of exact rational strings,
    expressions as double-quoted strings, names and parameter names plain unless YAML
    would read them as something else (then double-quoted), LF line endings, a final
    newline. A target shape is written as the distances it implies.

    Lists that came from data files (and every list of a formation above
    :data:`~vigen.datafiles.INLINE_MAX` agents or edges) are written as references
    ``{file: data.<field>.npy, sha256: ...}`` to canonical data files: the text is read
    back only beside those files, :func:`normalized_spec` gives both.
    """
    return normalized_spec(spec)[0]


def normalized_spec(spec: Spec) -> tuple[str, dict[str, bytes]]:
    """The normalized YAML text of ``spec`` (:func:`normalized_yaml`) and the data files it names.

    The files (name -> bytes) belong in the same folder as the text; for a spec written
    inline, there are none.
    """
    data = _DataWriter(spec)
    lines = [f"name: {yaml_scalar(spec.name)}", f"dimension: {spec.dimension}"]
    if spec.rigid is not None:
        # A rigid agent is an entry of the agents list (mass and inertia), written inline.
        lines.append("agents:")
        lines.extend(f"  - {{mass: {_float(m)}, inertia: {_floats(J)}}}"
                     for m, J in zip(spec.masses, spec.rigid.inertias, strict=True))
    elif spec.leaders:
        # A leader is an entry of the agents list: written inline whatever the size.
        lead = {x.agent: x for x in spec.leaders}
        lines.append("agents:")
        for i, m in enumerate(spec.masses):
            x = lead.get(i)
            if x is None:
                lines.append(f"  - {{mass: {_float(m)}}}")
            elif x.velocity is not None:
                lines.append(f"  - {{mass: {_float(m)}, prescribed: {{velocity: {_floats(x.velocity)}}}}}")
            else:
                assert x.path is not None
                paths = ", ".join(_quoted(e.text) for e in x.path)
                lines.append(f"  - {{mass: {_float(m)}, prescribed: {{path: [{paths}]}}}}")
    elif all(m == 1.0 for m in spec.masses):
        lines.append(f"agents: {spec.agents}")
    elif data.to_file("agents.mass"):
        lines.append(f"agents: {{mass: {data.ref('agents.mass', spec.masses)}}}")
    else:
        lines.append("agents:")
        lines.extend(f"  - {{mass: {_float(m)}}}" for m in spec.masses)
    lines.append("graph:")
    if data.to_file("graph.edges"):
        lines.append(f"  edges: {data.ref('graph.edges', spec.edges, shape=(len(spec.edges), 2), integer=True)}")
    elif spec.edges:
        lines.append("  edges:")
        lines.extend(f"    - [{i}, {j}]" for i, j in spec.edges)
    else:
        lines.append("  edges: []")
    pot = spec.potential
    lines.append("potential:")
    if pot.kind == "distance":
        lines.append(f"  type: {pot.kind}")
        if pot.distances_ji is not None:
            lines.append(f"  distance: {_ends('potential.distance', pot.distances, pot.distances_ji, data)}")
        else:
            lines.append(f"  distance: {data.values('potential.distance', pot.distances)}")
        if pot.mismatch is not None:
            lines.append(f"  mismatch: {_ends('potential.mismatch', pot.mismatch[0], pot.mismatch[1], data)}")
    else:
        lines += _term_lines(pot.kind, pot.expr, pot.parameters, "potential", data)
    frc = spec.force
    lines.append("force:")
    if frc.kind == "consensus":
        lines.append(f"  type: {frc.kind}")
        if frc.gains_ji is not None:
            lines.append(f"  gain: {_ends('force.gain', frc.gains, frc.gains_ji, data)}")
        else:
            lines.append(f"  gain: {data.values('force.gain', frc.gains)}")
    else:
        lines += _term_lines(frc.kind, frc.expr, frc.parameters, "force", data)
    for key, term in (("agent_force", spec.agent_force), ("lagrangian", spec.lagrangian)):
        if term is not None:
            lines.append(f"{key}:")
            lines += _term_lines("expression", term.expr, term.parameters, key, data)
    if spec.rigid is not None and (spec.rigid.attitude.potential != "none" or spec.rigid.attitude.force != "none"):
        att = spec.rigid.attitude
        lines += ["attitude:", "  potential:"]
        if att.potential == "alignment":
            lines += ["    type: alignment", f"    gain: {_floats(att.alignment_gains)}"]
        else:
            lines += ["  " + x for x in _term_lines(att.potential, att.potential_expr, att.potential_parameters)]
        lines.append("  force:")
        if att.force == "damping":
            lines += ["    type: damping", f"    gain: {_floats(att.damping)}"]
        else:
            lines += ["  " + x for x in _term_lines(att.force, att.force_expr, att.force_parameters)]
    disc = spec.discretization
    lines += ["discretization:", f"  step: {_float(disc.step)}"]
    if disc.preset is not None:  # the preset fixes the rules, the start and allow_inconsistent
        lines.append(f"  preset: {yaml_scalar(disc.preset)}")
    else:
        gal = disc.galerkin
        if gal is not None:
            lines.append(f"  lagrangian: {{galerkin: {gal.family}, degree: {gal.degree}}}")
        else:
            lines += _rule_lines("lagrangian", disc.lagrangian)
        if disc.potential is not None:
            lines += _rule_lines("potential", disc.potential)
        if gal is None or gal.force is not None:
            lines += _rule_lines("force", disc.force)
        lines.append(f"  start: {disc.start.value}")
    if disc.composition is not None:
        comp = disc.composition
        if comp.name == "coefficients":
            lines.append(f"  composition: {{coefficients: [{', '.join(_float(g) for g in comp.gammas)}]}}")
        else:
            lines.append(f"  composition: {comp.name}")
    lines += ["  newton:",
              f"    tolerance: {_float(disc.newton.tolerance)}",
              f"    max_iterations: {disc.newton.max_iterations}"]
    if disc.preset is None:
        lines.append(f"  allow_inconsistent: {'true' if disc.allow_inconsistent else 'false'}")
    lines.append(f"  energy: {disc.energy.value}")
    if spec.initial is not None:
        lines.append("initial:")
        lines += _matrix_lines("positions", spec.initial.positions, "  ", data, "initial.positions", spec.dimension)
        lines += _matrix_lines("velocities", spec.initial.velocities, "  ", data, "initial.velocities",
                               spec.dimension)
        for key, rows in (("attitudes", spec.initial.attitudes),
                          ("angular_velocities", spec.initial.angular_velocities)):
            if rows is not None:
                lines += _matrix_lines(key, rows, "  ")
    if spec.horizon is not None:
        lines.append(f"horizon: {_float(spec.horizon)}")
    if spec.runtime:
        lines.append(f"runtime: [{', '.join(yaml_scalar(n) for n in spec.runtime)}]")
    if spec.control is not None:
        lines.append(f"control: {{type: {spec.control}}}")
    return "\n".join(lines) + "\n", data.files
