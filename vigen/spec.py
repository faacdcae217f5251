"""Loading, validating and normalizing specs (CONTRACT.md, version 1, plus extensions).

:func:`load_spec` reads a YAML file (through :mod:`vigen.yamlio`), checks every field
and returns a frozen :class:`~vigen.spec_model.Spec` in which every per-edge quantity
is expanded to one value per edge and every per-agent quantity to one value per agent.
Every problem is reported as ``FILE:LINE: field.path: what is wrong; expected ...``;
several problems found in one pass come together as :class:`~vigen.errors.SpecErrors`.
Problems that do not stop a build (a disconnected graph, a target shape that is not
infinitesimally rigid, an inconsistent quadrature rule accepted on request) become
strings in ``Spec.warnings`` with the same prefix.

:func:`normalized_yaml` writes a spec back as canonical YAML: fixed key order, every
default written out, floats as ``repr``, per-edge and per-agent lists expanded,
built-in rules by name and other rules as exact rational strings, LF endings. Loading
that text gives back an equal spec, and normalizing it again gives the same bytes.

Expressions (``expr``) are kept as text with their location; they are parsed later by
a whitelist parser, never evaluated here.
"""

from __future__ import annotations

import difflib
import json
import keyword
import math
import re
import sys
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from ruamel.yaml.comments import CommentedMap, CommentedSeq
from ruamel.yaml.scalarbool import ScalarBoolean

from .errors import SpecError, SpecErrors
from .limits import Limits, limits_from_env
from .quadrature import BUILTIN, QuadratureRule, custom
from .spec_model import (
    AgentTerm,
    Discretization,
    EnergyDefinition,
    Expression,
    Force,
    Initial,
    Newton,
    Parameter,
    Potential,
    Spec,
    Start,
)
from .yamlio import PathPart, format_path, line_of, load_yaml, parse_yaml_text

__all__ = ["PRESETS", "RESERVED_NAMES", "load_spec", "normalized_yaml", "parse_spec_text"]

Path_ = tuple[PathPart, ...]

NAME_RE = re.compile(r"[a-z][a-z0-9_]*")
NAME_MAX = 64
IDENT_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
RATIONAL_RE = re.compile(r"[+-]?(?:[0-9]+/[0-9]+|[0-9]+(?:\.[0-9]+)?)")
RATIONAL_MAX_CHARS = 40
RULE_MAX_NODES = 64

C_KEYWORDS = frozenset((
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while bool true false alignas alignof constexpr nullptr "
    "static_assert thread_local typeof typeof_unqual asm"
).split())
"""C99 to C23 keywords (and ``asm``): a spec name becomes C symbols."""

SHADOWED_MODULES = frozenset(sys.stdlib_module_names) | {
    "numpy", "scipy", "sympy", "casadi", "jinja2", "ruamel", "pytest", "vigen",
}
"""Module names a generated ``<name>.py`` must not shadow."""

RESERVED_NAMES = frozenset(
    "q_i q_j v_i v_j r q v m dot norm sqrt exp log sin cos tanh pi".split()
)
"""Names expressions use for themselves; a parameter may not take one."""

PRESETS = ("paper-eq20",)
"""Accepted values of ``discretization.preset``."""

PAPER_EQ20_POTENTIAL = QuadratureRule("paper-eq20-potential", (Fraction(0), Fraction(1)),
                                      (Fraction(1, 4), Fraction(1, 4)))
PAPER_EQ20_FORCE = QuadratureRule("paper-eq20-force", (Fraction(0), Fraction(1)), (Fraction(1), Fraction(1)))
"""``preset: paper-eq20``: the scheme printed as eq. (eqqdiscrete2) of the paper,
``(I + h Lbar) q_{k+1} = 2 q_k - (I - h Lbar) q_{k-1} - h^2/2 grad V(q_k)`` with
``q_1 = q_0 + h v_0``. In vigen's terms: the kinetic term by the trapezoidal rule, the
potential with weights 1/4, 1/4 (summing to 1/2) and the force with weights 1, 1
(summing to 2), Euler start. It is consistent with ``qddot = -1/2 grad V - 2 Lbar qdot``,
not with the model (MATH.md section 6)."""
_PRESET_KEYS = ("lagrangian", "potential", "force", "start", "allow_inconsistent")

_TOP_KEYS = ("name", "dimension", "agents", "graph", "potential", "force", "agent_force",
             "lagrangian", "discretization", "initial", "horizon")
_TOP_REQUIRED = ("name", "dimension", "agents", "graph", "potential", "force", "discretization")
_DISC_KEYS = ("step", "lagrangian", "force", "start", "newton", "allow_inconsistent",
              "preset", "energy", "potential")
_RULE_CHOICES = ", ".join(BUILTIN) + " or {nodes: [...], weights: [...]}"


def _describe(value: Any) -> str:
    """Short description of a YAML value for error messages (``string 'abc'``)."""
    if isinstance(value, bool | ScalarBoolean):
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
    return f"a {type(value).__name__}"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool | ScalarBoolean)


def _is_number(value: Any) -> bool:
    return _is_int(value) or isinstance(value, float)


def _key_line(m: CommentedMap, key: Any) -> int | None:
    """1-based line of ``key`` in the round-trip mapping ``m``."""
    try:
        return int(m.lc.key(key)[0]) + 1
    except (KeyError, TypeError, AttributeError):
        return None


class _Checker:
    """One validation pass over a parsed document, collecting errors and warnings."""

    def __init__(self, doc: CommentedMap, filename: str, limits: Limits) -> None:
        self.doc = doc
        self.file = filename
        self.limits = limits
        self.errors: list[SpecError] = []
        self.warnings: list[str] = []
        self.too_big = False  # a size limit was exceeded: stop before expanding anything

    # -- reporting -------------------------------------------------------------------

    def error(self, path: Path_, problem: str) -> None:
        """Record one problem at ``path``."""
        self.errors.append(SpecError(self.file, line_of(self.doc, path), format_path(path),
                                     problem))

    def warn(self, path: Path_, problem: str) -> None:
        """Record one warning at ``path`` (same ``FILE:LINE: path:`` prefix as errors)."""
        self.warnings.append(str(SpecError(self.file, line_of(self.doc, path),
                                           format_path(path), problem)))

    def raise_errors(self) -> None:
        """Raise what was recorded: one :class:`SpecError`, or :class:`SpecErrors`."""
        if not self.errors:
            return
        errors = sorted(self.errors, key=lambda e: e.line if e.line is not None else 0)
        if len(errors) == 1:
            raise errors[0]
        raise SpecErrors(errors)

    # -- generic shapes ----------------------------------------------------------------

    def mapping(self, value: Any, path: Path_, what: str) -> CommentedMap | None:
        """``value`` if it is a mapping, else None with an error naming ``what``."""
        if isinstance(value, CommentedMap):
            return value
        self.error(path, f"got {_describe(value)}; expected a mapping ({what})")
        return None

    def keys(self, m: CommentedMap, path: Path_, allowed: Sequence[str],
             required: Sequence[str], context: str = "") -> bool:
        """Check ``m`` has only ``allowed`` keys and all ``required`` ones; True if complete."""
        for key in m:
            if not isinstance(key, str):
                self.errors.append(SpecError(
                    self.file, _key_line(m, key) or line_of(self.doc, path), format_path(path),
                    f"key {_describe(key)} is not a string; expected one of: {', '.join(allowed)}"))
            elif key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                self.error(path + (key,), f"unknown key {key!r}{context}{hint}; expected one "
                                          f"of: {', '.join(allowed)}")
        complete = True
        for key in required:
            if key not in m:
                self.error(path + (key,), f"missing required key {key!r}{context}")
                complete = False
        return complete

    def choice(self, value: Any, path: Path_, choices: Sequence[str], what: str) -> str | None:
        """``value`` if it is one of the strings ``choices``."""
        expected = f"expected {what}: one of {', '.join(choices)}"
        if not isinstance(value, str):
            self.error(path, f"got {_describe(value)}; {expected}")
            return None
        if value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.error(path, f"unknown {what} {str(value)[:40]!r}{hint}; {expected}")
            return None
        return str(value)

    def number(self, value: Any, path: Path_, what: str = "a number",
               positive: bool = False) -> float | None:
        """``value`` as a finite float (ints accepted, booleans and strings not)."""
        expected = f"expected {what}" + (" > 0" if positive else "")
        if not _is_number(value):
            self.error(path, f"got {_describe(value)}; {expected}")
            return None
        try:
            x = float(value)
        except OverflowError:
            self.error(path, f"integer too large for a float; {expected}")
            return None
        if not math.isfinite(x):
            self.error(path, f"got non-finite {x!r}; {expected} (finite)")
            return None
        if positive and not x > 0:
            self.error(path, f"got {x!r}; {expected}")
            return None
        return x

    def integer(self, value: Any, path: Path_, what: str, low: int,
                high: int | None = None, limit_var: str = "") -> int | None:
        """``value`` as an int in ``[low, high]`` (booleans and floats refused)."""
        rng = f"an integer >= {low}" + (f" and <= {high}" if high is not None else "")
        if not _is_int(value):
            self.error(path, f"got {_describe(value)}; expected {what}: {rng}")
            return None
        k = int(value)
        if k < low:
            self.error(path, f"got {k}; expected {what}: {rng}")
            return None
        if high is not None and k > high:
            self.too_big = True
            shown = str(k) if len(str(k)) <= 20 else "a larger number"
            self.error(path, f"got {shown}, above the limit {high}; expected {what}: {rng}"
                             + (f" (raise it with {limit_var})" if limit_var else ""))
            return None
        return k

    def per_item(self, value: Any, path: Path_, count: int | None, per: str,
                 what: str, positive: bool = False) -> tuple[float, ...] | None:
        """One number for all, or a list of ``count`` numbers (one per edge or agent)."""
        if not isinstance(value, CommentedSeq):
            if not _is_number(value):
                suffix = " > 0" if positive else ""
                self.error(path, f"got {_describe(value)}; expected {what}{suffix}: one number "
                                 f"or a list with one number per {per}")
                return None
            x = self.number(value, path, what, positive)
            if x is None or count is None:
                return None
            return (x,) * count
        if count is not None and len(value) != count:
            self.error(path, f"got a list of {len(value)}; expected one number or a list of "
                             f"{count} (one per {per})")
            return None
        out = [self.number(item, path + (k,), what, positive) for k, item in enumerate(value)]
        if any(x is None for x in out):
            return None
        return tuple(x for x in out if x is not None)

    def matrix(self, value: Any, path: Path_, rows: int | None, cols: int | None,
               what: str) -> tuple[tuple[float, ...], ...] | None:
        """A ``rows x cols`` list of lists of finite numbers (one row per agent)."""
        shape = f"{rows if rows is not None else 's'} x {cols if cols is not None else 'n'}"
        if not isinstance(value, CommentedSeq):
            self.error(path, f"got {_describe(value)}; expected {what}: a list of {shape} "
                             f"numbers (one row per agent)")
            return None
        if rows is not None and len(value) != rows:
            self.error(path, f"got {len(value)} rows; expected {rows} (one per agent)")
            return None
        out: list[tuple[float, ...]] = []
        good = True
        for i, row in enumerate(value):
            if not isinstance(row, CommentedSeq):
                self.error(path + (i,), f"got {_describe(row)}; expected a list of "
                                        f"{cols if cols is not None else 'n'} numbers")
                good = False
                continue
            if cols is not None and len(row) != cols:
                self.error(path + (i,), f"got {len(row)} numbers; expected {cols} "
                                        f"(the dimension)")
                good = False
                continue
            entries = [self.number(x, path + (i, a), what) for a, x in enumerate(row)]
            if any(x is None for x in entries):
                good = False
                continue
            out.append(tuple(x for x in entries if x is not None))
        return tuple(out) if good and rows is not None and cols is not None else None

    # -- fields ----------------------------------------------------------------------

    def name(self, value: Any) -> str | None:
        path: Path_ = ("name",)
        expected = "expected a name matching [a-z][a-z0-9_]*, at most 64 characters"
        if not isinstance(value, str):
            self.error(path, f"got {_describe(value)}; {expected}")
            return None
        text = str(value)
        if not NAME_RE.fullmatch(text) or len(text) > NAME_MAX:
            self.error(path, f"invalid name {text[:70]!r}; {expected}")
            return None
        if keyword.iskeyword(text) or text in C_KEYWORDS:
            self.error(path, f"{text!r} is a Python or C keyword; {expected}, not a keyword")
            return None
        if text in SHADOWED_MODULES:
            self.error(path, f"{text!r} would shadow the Python module {text!r}; {expected}, "
                             f"not a module name")
            return None
        return text

    def agents(self, value: Any) -> tuple[float, ...] | None:
        path: Path_ = ("agents",)
        cap = self.limits.agents
        if isinstance(value, CommentedSeq):
            if len(value) > cap:
                self.too_big = True
                self.error(path, f"got {len(value)} agents, above the limit {cap}; expected at "
                                 f"most {cap} (raise it with VIGEN_MAX_AGENTS)")
                return None
            if not value:
                self.error(path, "got an empty list; expected at least one agent")
                return None
            masses: list[float | None] = []
            for i, item in enumerate(value):
                m = self.mapping(item, path + (i,), "{mass: m} with m > 0")
                if m is None:
                    masses.append(None)
                    continue
                self.keys(m, path + (i,), ("mass",), ())
                if "mass" in m:
                    masses.append(self.number(m["mass"], path + (i, "mass"), "a mass", True))
                else:
                    masses.append(1.0)
            if any(x is None for x in masses):
                return None
            return tuple(x for x in masses if x is not None)
        if not _is_int(value):
            self.error(path, f"got {_describe(value)}; expected the number of agents (an "
                             f"integer >= 1) or a list of {{mass: m}}")
            return None
        count = self.integer(value, path, "the number of agents", 1, cap, "VIGEN_MAX_AGENTS")
        return None if count is None else (1.0,) * count

    def graph(self, value: Any, agents: int | None
              ) -> tuple[tuple[tuple[int, int], ...] | None, int | None]:
        """The edges (None if any is bad) and their count (None if unknown)."""
        path: Path_ = ("graph",)
        m = self.mapping(value, path, "graph: {edges: [[i, j], ...]}")
        if m is None or not self.keys(m, path, ("edges",), ("edges",)):
            return None, None
        epath: Path_ = ("graph", "edges")
        raw = m["edges"]
        if not isinstance(raw, CommentedSeq):
            self.error(epath, f"got {_describe(raw)}; expected a list of [i, j] pairs")
            return None, None
        cap = self.limits.edges
        if len(raw) > cap:
            self.too_big = True
            self.error(epath, f"got {len(raw)} edges, above the limit {cap}; expected at most "
                              f"{cap} (raise it with VIGEN_MAX_EDGES)")
            return None, None
        agent_range = f"agents: 0..{agents - 1}" if agents is not None else ""
        edges: list[tuple[int, int]] = []
        seen: dict[frozenset[int], int] = {}
        good = True
        for k, item in enumerate(raw):
            here = epath + (k,)
            if not (isinstance(item, CommentedSeq) and len(item) == 2
                    and all(_is_int(x) for x in item)):
                shown = (f"a list of {len(item)}" if isinstance(item, list) and len(item) != 2
                         else f"[{', '.join(_describe(x) for x in item)}]"
                         if isinstance(item, list) else _describe(item))
                self.error(here, f"got {shown}; expected a pair [i, j] of agent indices")
                good = False
                continue
            i, j = int(item[0]), int(item[1])
            bad = [x for x in (i, j) if x < 0 or (agents is not None and x >= agents)]
            if bad:
                self.error(here, f"agent {bad[0]} does not exist; expected indices in "
                                 f"{agent_range or '0..s-1'}")
                good = False
                continue
            if i == j:
                self.error(here, f"self loop [{i}, {j}]; expected two different agents")
                good = False
                continue
            key = frozenset((i, j))
            if key in seen:
                self.error(here, f"duplicate edge [{i}, {j}] (same as graph.edges[{seen[key]}]); "
                                 f"expected each undirected edge once")
                good = False
                continue
            seen[key] = k
            edges.append((i, j))
        return (tuple(edges) if good else None), len(raw)

    def expression(self, value: Any, path: Path_) -> Expression | None:
        """An ``expr`` field: a non-empty string, within the length limit, kept as text."""
        if not isinstance(value, str):
            self.error(path, f"got {_describe(value)}; expected an expression as a string")
            return None
        text = str(value).strip()
        if not text:
            self.error(path, "empty expression; expected an expression as a string")
            return None
        cap = self.limits.expression_length
        if len(text) > cap:
            self.error(path, f"expression of {len(text)} characters, above the limit {cap}; "
                             f"expected a shorter expression (raise it with "
                             f"VIGEN_MAX_EXPR_LENGTH)")
            return None
        bad = next((c for c in text if not (c.isprintable() or c in "\n\t")), None)
        if bad is not None:
            self.error(path, f"character U+{ord(bad):04X} is not printable; expected an "
                             f"expression of printable characters")
            return None
        return Expression(text, format_path(path), line_of(self.doc, path))

    def parameters(self, value: Any, path: Path_, count: int | None,
                   per: str) -> tuple[Parameter, ...] | None:
        """``{name: number or per-item list}``, sorted by name."""
        m = self.mapping(value, path, "parameters: {name: value}")
        if m is None:
            return None
        out: list[Parameter] = []
        good = True
        for key, raw in m.items():
            if not isinstance(key, str):
                self.errors.append(SpecError(
                    self.file, _key_line(m, key) or line_of(self.doc, path), format_path(path),
                    f"parameter name {_describe(key)}; expected an identifier"))
                good = False
                continue
            here = path + (key,)
            name = str(key)
            if not IDENT_RE.fullmatch(name) or len(name) > NAME_MAX:
                self.error(here, f"invalid parameter name {name[:70]!r}; expected an identifier "
                                 f"[A-Za-z_][A-Za-z0-9_]*, at most {NAME_MAX} characters")
                good = False
                continue
            if (name in RESERVED_NAMES or keyword.iskeyword(name) or keyword.issoftkeyword(name)
                    or name.startswith("__")):
                self.error(here, f"parameter name {name!r} is reserved; expected a name other "
                                 f"than {', '.join(sorted(RESERVED_NAMES))}, a Python keyword "
                                 f"or a name starting with '__'")
                good = False
                continue
            values = self.per_item(raw, here, count, per, "a parameter value")
            if values is None:
                good = False
                continue
            out.append(Parameter(name, values))
        return tuple(sorted(out, key=lambda p: p.name)) if good else None

    def typed(self, value: Any, path: Path_, types: Sequence[str], what: str
              ) -> tuple[CommentedMap | None, str | None]:
        """A ``{type: ...}`` mapping and its type (None when missing or unknown)."""
        m = self.mapping(value, path, f"{what}: {{type: {' | '.join(types)}, ...}}")
        if m is None:
            return None, None
        if "type" not in m:
            self.error(path + ("type",), f"missing required key 'type'; expected one of "
                                         f"{', '.join(types)}")
            return m, None
        return m, self.choice(m["type"], path + ("type",), types, f"{what} type")

    def potential(self, value: Any, agents: int | None, dim: int | None,
                  edges: tuple[tuple[int, int], ...] | None, count: int | None
                  ) -> tuple[Potential | None, tuple[tuple[float, ...], ...] | None]:
        """The potential, and the target shape when one was given."""
        path: Path_ = ("potential",)
        m, kind = self.typed(value, path, ("distance", "expression", "none"), "potential")
        if m is None or kind is None:
            return None, None
        ctx = f" for potential type {kind}"
        if kind == "none":
            self.keys(m, path, ("type",), (), ctx)
            return Potential("none"), None
        if kind == "expression":
            self.keys(m, path, ("type", "expr", "parameters"), ("expr",), ctx)
            expr = self.expression(m["expr"], path + ("expr",)) if "expr" in m else None
            params = (self.parameters(m["parameters"], path + ("parameters",), count, "edge")
                      if "parameters" in m else ())
            if expr is None or params is None:
                return None, None
            return Potential("expression", expr=expr, parameters=params), None
        self.keys(m, path, ("type", "distance", "target"), (), ctx)
        if ("distance" in m) == ("target" in m):
            given = "both" if "distance" in m else "neither"
            self.error(path, f"{given} of distance and target given; expected exactly one "
                             f"(distance: a number > 0 or one per edge; target: s x n positions)")
            return None, None
        if "distance" in m:
            d = self.per_item(m["distance"], path + ("distance",), count, "edge", "a distance",
                              positive=True)
            return (Potential("distance", distances=d) if d is not None else None), None
        tpath = path + ("target",)
        target = self.matrix(m["target"], tpath, agents, dim, "a target position")
        if target is None or edges is None:
            return None, None
        distances: list[float] = []
        for k, (i, j) in enumerate(edges):
            d_ij = float(np.linalg.norm(np.subtract(target[i], target[j])))
            if not d_ij > 0:
                self.error(tpath + (j,), f"agents {i} and {j} coincide in the target shape but "
                                         f"are joined by graph.edges[{k}]; expected distinct "
                                         f"positions (d_ij > 0)")
            elif not math.isfinite(d_ij):
                self.error(tpath + (j,), f"the distance of agents {i} and {j} overflows; "
                                         f"expected smaller coordinates")
            distances.append(d_ij)
        return Potential("distance", distances=tuple(distances)), target

    def force(self, value: Any, count: int | None) -> Force | None:
        path: Path_ = ("force",)
        m, kind = self.typed(value, path, ("consensus", "expression", "none"), "force")
        if m is None or kind is None:
            return None
        ctx = f" for force type {kind}"
        if kind == "none":
            self.keys(m, path, ("type",), (), ctx)
            return Force("none")
        if kind == "expression":
            self.keys(m, path, ("type", "expr", "parameters"), ("expr",), ctx)
            expr = self.expression(m["expr"], path + ("expr",)) if "expr" in m else None
            params = (self.parameters(m["parameters"], path + ("parameters",), count, "edge")
                      if "parameters" in m else ())
            if expr is None or params is None:
                return None
            return Force("expression", expr=expr, parameters=params)
        self.keys(m, path, ("type", "gain"), ("gain",), ctx)
        if "gain" not in m:
            return None
        gains = self.per_item(m["gain"], path + ("gain",), count, "edge", "a gain",
                              positive=True)
        return Force("consensus", gains=gains) if gains is not None else None

    def agent_term(self, value: Any, key: str, agents: int | None) -> AgentTerm | None:
        path: Path_ = (key,)
        m, kind = self.typed(value, path, ("expression",), key)
        if m is None or kind is None:
            return None
        self.keys(m, path, ("type", "expr", "parameters"), ("expr",), f" for {key}")
        expr = self.expression(m["expr"], path + ("expr",)) if "expr" in m else None
        params = (self.parameters(m["parameters"], path + ("parameters",), agents, "agent")
                  if "parameters" in m else ())
        if expr is None or params is None:
            return None
        return AgentTerm(expr, params)

    def rational(self, value: Any, path: Path_) -> Fraction | None:
        """A number or an exact rational string (``"1/3"``, ``"2"``, ``"0.25"``)."""
        expected = 'expected a number or an exact rational string such as "1/3"'
        if isinstance(value, str):
            text = str(value).strip()
            if len(text) > RATIONAL_MAX_CHARS or not RATIONAL_RE.fullmatch(text):
                self.error(path, f"got {_describe(value)}; {expected}")
                return None
            den = text.partition("/")[2]
            if den and int(den) == 0:
                self.error(path, f"zero denominator in {text!r}; {expected}")
                return None
            return Fraction(text)
        x = self.number(value, path, 'a number or an exact rational string such as "1/3"')
        if x is None:
            return None
        return Fraction(int(value)) if _is_int(value) else Fraction(repr(x))

    def rule(self, value: Any, path: Path_, allow_inconsistent: bool) -> QuadratureRule | None:
        """A built-in rule by name, or ``{nodes, weights}`` with exact rational entries."""
        if isinstance(value, str):
            choice = self.choice(value, path, tuple(BUILTIN), "quadrature rule")
            return BUILTIN[choice] if choice is not None else None
        if not isinstance(value, CommentedMap):
            self.error(path, f"got {_describe(value)}; expected a rule: {_RULE_CHOICES}")
            return None
        if not self.keys(value, path, ("nodes", "weights"), ("nodes", "weights"),
                         " for a quadrature rule"):
            return None
        columns: list[list[Fraction] | None] = []
        for key in ("nodes", "weights"):
            raw = value[key]
            here = path + (key,)
            if not isinstance(raw, CommentedSeq) or not raw:
                self.error(here, f"got {_describe(raw) if not isinstance(raw, list) else 'an empty list'}"
                                 f"; expected a non-empty list of numbers or rational strings")
                columns.append(None)
                continue
            if len(raw) > RULE_MAX_NODES:
                self.error(here, f"got {len(raw)} entries; expected at most {RULE_MAX_NODES}")
                columns.append(None)
                continue
            entries = [self.rational(x, here + (k,)) for k, x in enumerate(raw)]
            columns.append(None if any(x is None for x in entries)
                           else [x for x in entries if x is not None])
        nodes, weights = columns
        if nodes is None or weights is None:
            return None
        if len(nodes) != len(weights):
            self.error(path + ("weights",), f"got {len(weights)} weights for {len(nodes)} nodes; "
                                            f"expected one weight per node")
            return None
        problems: list[tuple[Path_, str]] = []
        total = sum(weights, Fraction(0))
        if total != 1:
            problems.append((path + ("weights",), f"weights sum to {total}; expected 1"))
        for k, t in enumerate(nodes):
            if not 0 <= t <= 1:
                problem = f"node {t} lies outside [0, 1]; expected 0 <= node <= 1"
                problems.append((path + ("nodes", k), problem))
        for where, problem in problems:
            if allow_inconsistent:
                self.warn(where, f"inconsistent quadrature rule: {problem} (accepted because "
                                 f"discretization.allow_inconsistent is true)")
            else:
                self.error(where, f"{problem} (or set discretization.allow_inconsistent: true "
                                  f"to accept an inconsistent rule)")
        if problems and not allow_inconsistent:
            return None
        return custom(nodes, weights)

    def newton(self, value: Any) -> Newton | None:
        path: Path_ = ("discretization", "newton")
        m = self.mapping(value, path, "newton: {tolerance: t > 0, max_iterations: k >= 1}")
        if m is None:
            return None
        self.keys(m, path, ("tolerance", "max_iterations"), ())
        default = Newton()
        tol: float | None = default.tolerance
        its: int | None = default.max_iterations
        if "tolerance" in m:
            tol = self.number(m["tolerance"], path + ("tolerance",), "a tolerance", True)
        if "max_iterations" in m:
            its = self.integer(m["max_iterations"], path + ("max_iterations",),
                               "the iteration cap", 1)
        if tol is None or its is None:
            return None
        return Newton(tolerance=tol, max_iterations=its)

    def discretization(self, value: Any) -> Discretization | None:
        path: Path_ = ("discretization",)
        m = self.mapping(value, path, "discretization: {step, lagrangian, force, ...}")
        if m is None:
            return None
        preset_given = "preset" in m
        complete = self.keys(m, path, _DISC_KEYS, ("step",) if preset_given else ("step", "lagrangian", "force"))
        if preset_given:
            for key in _PRESET_KEYS:
                if key in m:
                    self.error(path + (key,), "is set by discretization.preset; expected either a preset "
                               "or explicit rules, not both")
                    complete = False
        allow = False
        if "allow_inconsistent" in m:
            raw = m["allow_inconsistent"]
            if isinstance(raw, bool | ScalarBoolean):
                allow = bool(raw)
            else:
                self.error(path + ("allow_inconsistent",),
                           f"got {_describe(raw)}; expected true or false")
        step = (self.number(m["step"], path + ("step",), "a time step", True)
                if "step" in m else None)
        lag = self.rule(m["lagrangian"], path + ("lagrangian",), allow) if "lagrangian" in m else None
        frc = self.rule(m["force"], path + ("force",), allow) if "force" in m else None
        pot = self.rule(m["potential"], path + ("potential",), allow) if "potential" in m else None
        if "potential" in m and pot is None:
            complete = False
        start: str | None = Start.LEGENDRE.value
        if "start" in m:
            start = self.choice(m["start"], path + ("start",), [s.value for s in Start], "start")
        energy: str | None = EnergyDefinition.DISCRETE.value
        if "energy" in m:
            energy = self.choice(m["energy"], path + ("energy",),
                                 [e.value for e in EnergyDefinition], "energy definition")
        preset: str | None = None
        if "preset" in m:
            preset = self.choice(m["preset"], path + ("preset",), PRESETS, "preset")
        newton: Newton | None = Newton()
        if "newton" in m:
            newton = self.newton(m["newton"])
        if preset == "paper-eq20" and complete:
            lag, pot, frc = BUILTIN["trapezoidal"], PAPER_EQ20_POTENTIAL, PAPER_EQ20_FORCE
            start, allow = Start.EULER.value, True
        if (not complete or step is None or lag is None or frc is None or start is None
                or energy is None or newton is None or ("preset" in m and preset is None)):
            return None
        return Discretization(step=step, lagrangian=lag, force=frc, start=Start(start),
                              newton=newton, allow_inconsistent=allow, preset=preset,
                              energy=EnergyDefinition(energy), potential=pot)

    def initial(self, value: Any, agents: int | None, dim: int | None) -> Initial | None:
        path: Path_ = ("initial",)
        m = self.mapping(value, path, "initial: {positions, velocities}")
        if m is None:
            return None
        self.keys(m, path, ("positions", "velocities"), ("positions", "velocities"))
        pos = (self.matrix(m["positions"], path + ("positions",), agents, dim, "a position")
               if "positions" in m else None)
        vel = (self.matrix(m["velocities"], path + ("velocities",), agents, dim, "a velocity")
               if "velocities" in m else None)
        if pos is None or vel is None:
            return None
        return Initial(positions=pos, velocities=vel)

    # -- warnings ----------------------------------------------------------------------

    def check_connected(self, agents: int, edges: tuple[tuple[int, int], ...]) -> None:
        """Warn when the graph has no edges or more than one connected component."""
        path: Path_ = ("graph", "edges")
        if not edges:
            self.warn(path, "the graph has no edges; the agents do not interact")
            if agents <= 1:
                return
        parent = list(range(agents))

        def root(x: int) -> int:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for i, j in edges:
            parent[root(i)] = root(j)
        components = len({root(x) for x in range(agents)})
        if components > 1:
            self.warn(path, f"the graph is disconnected ({components} connected components); "
                            f"agents in different components do not interact")

    def check_rigid(self, edges: tuple[tuple[int, int], ...], dim: int, agents: int,
                    target: tuple[tuple[float, ...], ...] | None) -> None:
        """Warn when a distance formation cannot be infinitesimally rigid.

        With a target configuration p, the rigidity matrix R (one row per edge (i, j):
        ``p_i - p_j`` in the columns of agent i, ``p_j - p_i`` in those of agent j) must
        have rank ``s n - n (n + 1) / 2`` for s >= n + 1 agents, ``s (s - 1) / 2`` for
        fewer; a lower rank means the shape can flex. With distances only there is no
        configuration to test (finding one is an embedding problem), so nothing is said.
        """
        if agents < 2:
            return
        expected = (agents * dim - dim * (dim + 1) // 2 if agents >= dim + 1
                    else agents * (agents - 1) // 2)
        if target is None:  # distances only: no configuration to test
            return
        if agents * dim > 3000:  # a dense SVD beyond this is not worth a warning
            return
        rows = np.zeros((len(edges), agents * dim))
        p = np.asarray(target, dtype=float)
        for k, (i, j) in enumerate(edges):
            rows[k, i * dim:(i + 1) * dim] = p[i] - p[j]
            rows[k, j * dim:(j + 1) * dim] = p[j] - p[i]
        rank = int(np.linalg.matrix_rank(rows)) if len(edges) else 0
        if rank < expected:
            self.warn(("potential", "target"),
                      f"the target shape is not infinitesimally rigid with these edges "
                      f"(rigidity matrix rank {rank}, expected {expected}); the formation "
                      f"can flex")

    # -- the whole spec ----------------------------------------------------------------

    def spec(self) -> Spec:
        """Validate the document; raise on any error, else return the spec."""
        doc = self.doc
        self.keys(doc, (), _TOP_KEYS, _TOP_REQUIRED)
        # Sizes first: nothing below should expand a list longer than the limits allow.
        dim = (self.integer(doc["dimension"], ("dimension",), "the dimension n", 1,
                            self.limits.dimension, "VIGEN_MAX_DIMENSION")
               if "dimension" in doc else None)
        masses = self.agents(doc["agents"]) if "agents" in doc else None
        agents = len(masses) if masses is not None else None
        edges, count = self.graph(doc["graph"], agents) if "graph" in doc else (None, None)
        if self.too_big:
            self.raise_errors()
        name = self.name(doc["name"]) if "name" in doc else None
        potential, target = (self.potential(doc["potential"], agents, dim, edges, count)
                             if "potential" in doc else (None, None))
        force = self.force(doc["force"], count) if "force" in doc else None
        agent_force = (self.agent_term(doc["agent_force"], "agent_force", agents)
                       if "agent_force" in doc else None)
        lagrangian = (self.agent_term(doc["lagrangian"], "lagrangian", agents)
                      if "lagrangian" in doc else None)
        disc = self.discretization(doc["discretization"]) if "discretization" in doc else None
        initial = self.initial(doc["initial"], agents, dim) if "initial" in doc else None
        horizon = None
        if "horizon" in doc:
            horizon = self.number(doc["horizon"], ("horizon",), "a horizon (simulated time)",
                                  True)
            if horizon is not None and disc is not None:
                steps = horizon / disc.step
                if steps > self.limits.steps:
                    self.error(("horizon",), f"needs {steps:.3g} steps of {disc.step!r}, above "
                                             f"the limit {self.limits.steps}; expected a shorter "
                                             f"horizon (raise it with VIGEN_MAX_STEPS)")
        self.raise_errors()
        assert (name is not None and dim is not None and masses is not None
                and edges is not None and potential is not None and force is not None
                and disc is not None and agents is not None)
        self.check_connected(agents, edges)
        if potential.kind == "distance":
            self.check_rigid(edges, dim, agents, target)
        return Spec(name=name, dimension=dim, masses=masses, edges=edges, potential=potential,
                    force=force, discretization=disc, agent_force=agent_force,
                    lagrangian=lagrangian, initial=initial, horizon=horizon,
                    source=self.file, warnings=tuple(self.warnings))


def _spec_from_doc(doc: CommentedMap, filename: str, limits: Limits) -> Spec:
    return _Checker(doc, filename, limits).spec()


def parse_spec_text(text: str, filename: str, limits: Limits | None = None) -> Spec:
    """Validate the spec in ``text``; ``filename`` names it in messages and ``Spec.source``.

    ``limits`` defaults to :func:`vigen.limits.limits_from_env` (the defaults with any
    ``VIGEN_MAX_*`` override), read at call time.

    Raises :class:`SpecError` (one problem) or :class:`SpecErrors` (several).
    """
    lim = limits_from_env() if limits is None else limits
    return _spec_from_doc(parse_yaml_text(text, filename, lim), filename, lim)


def load_spec(path: str | Path, limits: Limits | None = None) -> Spec:
    """Read and validate the spec file at ``path`` (at most ``limits.spec_bytes`` bytes).

    ``limits`` defaults to :func:`vigen.limits.limits_from_env`, read at call time.

    ``Spec.source`` is ``str(path)``. Raises :class:`SpecError` or :class:`SpecErrors`.
    """
    name = str(path)
    lim = limits_from_env() if limits is None else limits
    return _spec_from_doc(load_yaml(path, lim), name, lim)


# -- normalized YAML ---------------------------------------------------------------------


def _float(x: float) -> str:
    return repr(float(x))


def _floats(xs: Iterable[float]) -> str:
    return "[" + ", ".join(_float(x) for x in xs) + "]"


def _quoted(text: str) -> str:
    """A YAML 1.2 double-quoted scalar (JSON string syntax is a subset of it)."""
    return json.dumps(text, ensure_ascii=True)


def _rule_lines(key: str, rule: QuadratureRule) -> list[str]:
    if rule.is_builtin:
        return [f"  {key}: {rule.name}"]
    nodes = ", ".join(_quoted(str(t)) for t in rule.nodes)
    weights = ", ".join(_quoted(str(w)) for w in rule.weights)
    return [f"  {key}:", f"    nodes: [{nodes}]", f"    weights: [{weights}]"]


def _term_lines(kind: str | None, expr: Expression | None,
                params: tuple[Parameter, ...]) -> list[str]:
    out = [f"  type: {kind}"] if kind is not None else []
    if expr is not None:
        out.append(f"  expr: {_quoted(expr.text)}")
    if params:
        out.append("  parameters:")
        out.extend(f"    {p.name}: {_floats(p.values)}" for p in params)
    return out


def _matrix_lines(key: str, rows: tuple[tuple[float, ...], ...], indent: str) -> list[str]:
    return [f"{indent}{key}:"] + [f"{indent}  - {_floats(r)}" for r in rows]


def normalized_yaml(spec: Spec) -> str:
    """Canonical YAML text of ``spec``: loading it gives back an equal spec.

    Keys in a fixed order, defaults written out, floats as ``repr``, one value per
    edge (or agent) for every per-edge (per-agent) quantity, built-in rules by name and
    other rules as ``{nodes: [...], weights: [...]}`` of exact rational strings,
    expressions as double-quoted strings, LF line endings, a final newline. A target
    shape is written as the distances it implies.
    """
    lines = [f"name: {spec.name}", f"dimension: {spec.dimension}"]
    if all(m == 1.0 for m in spec.masses):
        lines.append(f"agents: {spec.agents}")
    else:
        lines.append("agents:")
        lines.extend(f"  - {{mass: {_float(m)}}}" for m in spec.masses)
    lines.append("graph:")
    if spec.edges:
        lines.append("  edges:")
        lines.extend(f"    - [{i}, {j}]" for i, j in spec.edges)
    else:
        lines.append("  edges: []")
    pot = spec.potential
    lines.append("potential:")
    if pot.kind == "distance":
        lines += [f"  type: {pot.kind}", f"  distance: {_floats(pot.distances)}"]
    else:
        lines += _term_lines(pot.kind, pot.expr, pot.parameters)
    frc = spec.force
    lines.append("force:")
    if frc.kind == "consensus":
        lines += [f"  type: {frc.kind}", f"  gain: {_floats(frc.gains)}"]
    else:
        lines += _term_lines(frc.kind, frc.expr, frc.parameters)
    for key, term in (("agent_force", spec.agent_force), ("lagrangian", spec.lagrangian)):
        if term is not None:
            lines.append(f"{key}:")
            lines += _term_lines("expression", term.expr, term.parameters)
    disc = spec.discretization
    lines += ["discretization:", f"  step: {_float(disc.step)}"]
    if disc.preset is not None:  # the preset fixes the rules, the start and allow_inconsistent
        lines.append(f"  preset: {disc.preset}")
    else:
        lines += _rule_lines("lagrangian", disc.lagrangian)
        if disc.potential is not None:
            lines += _rule_lines("potential", disc.potential)
        lines += _rule_lines("force", disc.force)
        lines.append(f"  start: {disc.start.value}")
    lines += ["  newton:",
              f"    tolerance: {_float(disc.newton.tolerance)}",
              f"    max_iterations: {disc.newton.max_iterations}"]
    if disc.preset is None:
        lines.append(f"  allow_inconsistent: {'true' if disc.allow_inconsistent else 'false'}")
    lines.append(f"  energy: {disc.energy.value}")
    if spec.initial is not None:
        lines.append("initial:")
        lines += _matrix_lines("positions", spec.initial.positions, "  ")
        lines += _matrix_lines("velocities", spec.initial.velocities, "  ")
    if spec.horizon is not None:
        lines.append(f"horizon: {_float(spec.horizon)}")
    return "\n".join(lines) + "\n"
