"""``manifest.json``: what a stepper folder says about itself, typed and validated.

A stepper folder is untrusted input to :func:`vigen.load`: a folder can be copied,
shared or edited by hand. Everything the loader uses comes from :func:`read_manifest`,
which refuses, with one clear :class:`ManifestError` (a :class:`vigen.errors.UserError`)
of the form ``<folder>/manifest.json: field: what is wrong; expected ...``:

- a ``manifest.json`` that is not a regular file (a symlink, a FIFO, a directory), that
  is larger than :data:`MAX_MANIFEST_BYTES` (``VIGEN_MAX_MANIFEST_BYTES``), that is not
  UTF-8 JSON, that repeats a key or that holds ``NaN``/``Infinity``;
- a ``format_version`` this vigen does not know (a manifest without one is version 1,
  what vigen wrote before the field existed);
- a missing or unknown field, or a field of the wrong type or value (``name`` must match
  ``[a-z][a-z0-9_]{0,63}``: it names the files the loader imports and compiles);
- a file name in ``files`` that is not one plain name (no ``/``, no ``..``, no leading
  dot), a listed file that is missing, a symlink or not a regular file, or a sha256 that
  is not 64 lowercase hex digits.

:func:`read_file` then reads one listed file (``O_NOFOLLOW``, size cap) and refuses it
unless its bytes have the sha256 the manifest lists; the loader uses those bytes, never
a second read of the path.

:class:`Manifest` is a frozen dataclass; :meth:`Manifest.create` is the constructor
``vigen build`` calls (it hashes the files itself), :meth:`Manifest.to_json` gives the
deterministic bytes (sorted keys, indent 2, trailing newline). A version-1 manifest read
and written back gives the same bytes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path
from types import MappingProxyType
from typing import Any, NoReturn

from .errors import UserError
from .fsio import read_at_most

FORMAT_VERSION = 2
"""The format :meth:`Manifest.create` writes. Version 2 added ``format_version`` and ``backends``."""

SUPPORTED_VERSIONS = (1, 2)
"""Formats :func:`read_manifest` reads (1: no ``format_version`` field, no ``backends``)."""

BACKENDS = ("python", "c", "casadi")
"""Backends a folder can support, in their canonical order."""

SCHEMES = ("explicit-local", "explicit-global", "implicit")
"""Values of ``scheme`` (:class:`vigen.scheme.SchemeClass`; a test keeps them equal)."""

STARTS = ("legendre", "euler")
"""Values of ``start`` (:class:`vigen.spec_model.Start`)."""

ENERGIES = ("discrete", "paper")
"""Values of ``energy`` (:class:`vigen.spec_model.EnergyDefinition`)."""

PRESETS = ("paper-eq20",)
"""Values of ``preset`` besides ``null`` (:data:`vigen.spec.PRESETS`)."""

RULE_KINDS = ("lagrangian", "potential", "force")
"""The keys of ``rules``."""

NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")
"""A stepper name: it becomes ``<name>.py``, ``<name>.c`` and C symbols."""

FILE_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
"""A file name in ``files``: one path component, no leading dot."""

SHA256_RE = re.compile(r"[0-9a-f]{64}")
RATIONAL_RE = re.compile(r"-?[0-9]{1,40}(?:/[0-9]{1,40})?")
TOOL_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")

MAX_MANIFEST_BYTES = 1 << 20
"""Default ceiling on the size of ``manifest.json`` (``VIGEN_MAX_MANIFEST_BYTES``)."""

MAX_FILE_BYTES = 1 << 28
"""Default ceiling on the size of one listed file (``VIGEN_MAX_STEPPER_FILE_BYTES``)."""

MAX_TEXT = 1 << 16
"""Longest accepted free-text field (``reason``, ``consistency.equation``, ``c_backend``)."""

MAX_COUNT = 1 << 31
"""Largest accepted ``agents``, ``dimension``, ``edges`` or ``order``."""

_FIELDS_V1 = ("agents", "c_backend", "consistency", "dimension", "edges", "energy", "files",
              "kronecker", "name", "order", "preset", "reason", "rules", "scheme", "spec_sha256",
              "start", "step", "tools")
_FIELDS_V2 = (*_FIELDS_V1, "backends", "format_version")
_OPTIONAL_V2 = ("rigid",)
"""Format-2 fields written only when set: ``rigid`` (true: agents with attitudes, docs/math.md 14)."""


class ManifestError(UserError):
    """A manifest (or a file it lists) that cannot be trusted.

    The message reads ``<where>: <field>: <problem>; expected <expected>``.
    """

    def __init__(self, where: str, field: str, problem: str, expected: str) -> None:
        self.where = where
        self.field = field
        self.problem = problem
        self.expected = expected
        super().__init__(f"{where}: {field}: {problem}; expected {expected}")

    def located(self, where: str) -> ManifestError:
        """The same problem, reported at ``where`` (the path of the manifest)."""
        return ManifestError(where, self.field, self.problem, self.expected)


def _fail(field: str, problem: str, expected: str) -> NoReturn:
    raise ManifestError("manifest", field, problem, expected)


def _describe(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, (int, float)):
        text = repr(value) if not isinstance(value, int) or value.bit_length() < 200 else "a huge integer"
        return f"the number {text}"
    if isinstance(value, str):
        return f"the string {value[:70]!r}" + ("..." if len(value) > 70 else "")
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, Mapping):
        return "an object"
    return f"a {type(value).__name__}"


# ------------------------------------------------------------------ field checks


def _str(value: object, field: str, expected: str = "a string", limit: int = MAX_TEXT) -> str:
    if not isinstance(value, str):
        _fail(field, f"got {_describe(value)}", expected)
    if len(value) > limit:
        _fail(field, f"a string of {len(value)} characters", f"{expected} of at most {limit} characters")
    return value


def _choice(value: object, field: str, choices: Sequence[str]) -> str:
    expected = "one of " + ", ".join(repr(c) for c in choices)
    text = _str(value, field, expected)
    if text not in choices:
        _fail(field, f"unknown value {text[:70]!r}", expected)
    return text


def _bool(value: object, field: str) -> bool:
    if not isinstance(value, bool):
        _fail(field, f"got {_describe(value)}", "true or false")
    return value


def _int(value: object, field: str, low: int, high: int = MAX_COUNT) -> int:
    expected = f"an integer in {low}..{high}"
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(field, f"got {_describe(value)}", expected)
    if not low <= value <= high:
        _fail(field, f"got {_describe(value)}", expected)
    return value


def _step(value: object, field: str) -> float:
    expected = "a finite number > 0"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(field, f"got {_describe(value)}", expected)
    try:
        h = float(value)
    except OverflowError:
        _fail(field, "a number too large for a float", expected)
    if not (math.isfinite(h) and h > 0):
        _fail(field, f"got {_describe(value)}", expected)
    return h


def _sha(value: object, field: str) -> str:
    text = _str(value, field, "a sha256 of 64 lowercase hex digits", 64)
    if not SHA256_RE.fullmatch(text):
        _fail(field, f"got {_describe(value)}", "a sha256 of 64 lowercase hex digits")
    return text


def _name(value: object, field: str = "name") -> str:
    expected = "a name matching [a-z][a-z0-9_]{0,63}"
    text = _str(value, field, expected, 64)
    if not NAME_RE.fullmatch(text):
        _fail(field, f"invalid name {text[:70]!r}", expected)
    return text


def _file_name(value: object, field: str) -> str:
    expected = "a plain file name inside the folder (letters, digits, '_', '.', '-'; no '/', no '..', no leading dot)"
    text = _str(value, field, expected, 128)
    if not FILE_RE.fullmatch(text) or ".." in text:
        _fail(field, f"invalid file name {text[:70]!r}", expected)
    if text == "manifest.json":
        _fail(field, "the manifest lists itself", "the other files of the folder")
    return text


def _mapping(value: object, field: str, expected: str = "an object") -> Mapping[Any, Any]:
    if not isinstance(value, Mapping):
        _fail(field, f"got {_describe(value)}", expected)
    return value


def _keys(value: Mapping[Any, Any], field: str, required: Sequence[str]) -> None:
    """Exactly the keys ``required``: a missing or an unknown key is refused."""
    where = f"{field}." if field else ""
    for key in value:
        if not isinstance(key, str) or key not in required:
            _fail(f"{where}{key}" if isinstance(key, str) else field or "(top level)",
                  "unknown field", "only the fields " + ", ".join(required))
    for key in required:
        if key not in value:
            _fail(f"{where}{key}", "missing", "this field to be present")


def _sequence(value: object, field: str, expected: str) -> Sequence[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
        _fail(field, f"got {_describe(value)}", expected)
    return value


def _rational(value: object, field: str) -> str:
    expected = "an exact rational as a string, such as '1/2' or '0'"
    text = _str(value, field, expected, 81)
    if not RATIONAL_RE.fullmatch(text):
        _fail(field, f"got {_describe(value)}", expected)
    if "/" in text and int(text.split("/")[1]) == 0:
        _fail(field, f"zero denominator in {text!r}", expected)
    return text


# ------------------------------------------------------------------ value types


@dataclass(frozen=True)
class Rule:
    """One quadrature rule as the manifest records it: exact nodes and weights as strings."""

    name: str
    nodes: tuple[str, ...]
    weights: tuple[str, ...]
    symmetric: bool

    def __post_init__(self) -> None:
        for part in ("nodes", "weights"):
            if isinstance(getattr(self, part), list):
                object.__setattr__(self, part, tuple(getattr(self, part)))
        _check_rule(self, "rule")

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of the rule."""
        return {"name": self.name, "nodes": list(self.nodes), "weights": list(self.weights),
                "symmetric": self.symmetric}

    def control_factors(self) -> tuple[float, float]:
        """(c_minus, c_plus) = (sum_m w_m (1 - tau_m), sum_m w_m tau_m), exactly, then rounded:
        the shares of a force held on an interval in F_d^- and F_d^+ (docs/math.md section 9)."""
        nodes = [Fraction(x) for x in self.nodes]
        weights = [Fraction(x) for x in self.weights]
        c_minus = sum((w * (1 - t) for t, w in zip(nodes, weights, strict=True)), Fraction(0))
        c_plus = sum((w * t for t, w in zip(nodes, weights, strict=True)), Fraction(0))
        return float(c_minus), float(c_plus)


def _check_rule(rule: Rule, field: str) -> None:
    _str(rule.name, f"{field}.name", "a rule name", 128)
    if not rule.name:
        _fail(f"{field}.name", "empty", "a rule name")
    for part in ("nodes", "weights"):
        values = getattr(rule, part)
        if not isinstance(values, tuple):
            _fail(f"{field}.{part}", f"got {_describe(values)}", "a list of rational strings")
        if not 1 <= len(values) <= 64:
            _fail(f"{field}.{part}", f"{len(values)} entries", "1 to 64 entries")
        for i, v in enumerate(values):
            _rational(v, f"{field}.{part}[{i}]")
    if len(rule.nodes) != len(rule.weights):
        _fail(f"{field}.weights", f"{len(rule.weights)} weights for {len(rule.nodes)} nodes",
              "one weight per node")
    _bool(rule.symmetric, f"{field}.symmetric")


def _rule_from_json(value: object, field: str) -> Rule:
    m = _mapping(value, field, "an object {name, nodes, weights, symmetric}")
    _keys(m, field, ("name", "nodes", "weights", "symmetric"))
    nodes = _sequence(m["nodes"], f"{field}.nodes", "a list of rational strings")
    weights = _sequence(m["weights"], f"{field}.weights", "a list of rational strings")
    try:
        return Rule(m["name"], tuple(nodes), tuple(weights), m["symmetric"])
    except ManifestError as exc:  # reported under this rule's field path
        raise ManifestError(exc.where, exc.field.replace("rule", field, 1), exc.problem,
                            exc.expected) from None


@dataclass(frozen=True)
class Rules:
    """The three rules of the discrete Lagrangian and forces."""

    lagrangian: Rule
    potential: Rule
    force: Rule

    def to_dict(self) -> dict[str, Any]:
        """The JSON object ``{lagrangian, potential, force}``."""
        return {k: getattr(self, k).to_dict() for k in RULE_KINDS}


@dataclass(frozen=True)
class Consistency:
    """The leading-order consistency check ``vigen build`` ran."""

    consistent: bool
    equation: str

    def to_dict(self) -> dict[str, Any]:
        """The JSON object ``{consistent, equation}``."""
        return {"consistent": self.consistent, "equation": self.equation}


@dataclass(frozen=True)
class Manifest:
    """A stepper folder's ``manifest.json``, every field validated (module docstring).

    ``files`` maps each file of the folder (``manifest.json`` excepted) to its sha256;
    ``tools`` the name of each tool to its version; both are read-only mappings.
    ``backends`` lists the backends the folder supports, in the order of :data:`BACKENDS`.
    ``format_version`` is the format the manifest was read in (or :data:`FORMAT_VERSION`).
    """

    name: str
    scheme: str
    reason: str
    kronecker: bool
    order: int
    start: str
    step: float
    agents: int
    dimension: int
    edges: int
    rules: Rules
    preset: str | None
    consistency: Consistency
    energy: str
    c_backend: str
    spec_sha256: str
    tools: Mapping[str, str]
    files: Mapping[str, str]
    backends: tuple[str, ...]
    format_version: int = FORMAT_VERSION
    rigid: bool = False
    """Rigid agents with attitudes (docs/math.md section 14): the steppers' API is the rigid one."""

    def __post_init__(self) -> None:
        for part in ("tools", "files"):
            value = getattr(self, part)
            _mapping(value, part)
            object.__setattr__(self, part, MappingProxyType(dict(sorted(value.items(), key=lambda kv: str(kv[0])))))
        if isinstance(self.backends, str) or not isinstance(self.backends, (list, tuple)):
            _fail("backends", f"got {_describe(self.backends)}", "a list of backend names")
        object.__setattr__(self, "backends", tuple(self.backends))
        _check_manifest(self)

    def __hash__(self) -> int:
        return hash(self.to_json())

    @classmethod
    def create(cls, *, name: str, scheme: str, reason: str, kronecker: bool, order: int, start: str,
               step: float, agents: int, dimension: int, edges: int,
               rules: Rules | Mapping[str, Mapping[str, Any]], preset: str | None,
               consistency: Consistency | Mapping[str, Any], energy: str, c_backend: str,
               spec_sha256: str, tools: Mapping[str, str], files: Mapping[str, bytes],
               backends: Sequence[str] | None = None, rigid: bool = False) -> Manifest:
        """The manifest ``vigen build`` writes (format :data:`FORMAT_VERSION`).

        ``files`` holds the bytes of every other file of the folder; their sha256 are
        computed here. ``rules`` and ``consistency`` may be given as the JSON objects
        (``{"lagrangian": {"name", "nodes", "weights", "symmetric"}, ...}``,
        ``{"consistent", "equation"}``). ``backends`` defaults to what the files provide:
        python with ``<name>.py``, c with ``<name>.c`` and ``<name>.h`` (and
        ``c_backend == "generated"``; a composed stepper also ``<name>_base.c`` and ``.h``),
        casadi with ``spec.yaml``.
        """
        try:
            hashes = {k: hashlib.sha256(v).hexdigest() for k, v in _mapping(files, "files").items()}
            if not isinstance(rules, Rules):
                m = _mapping(rules, "rules")
                _keys(m, "rules", RULE_KINDS)
                rules = Rules(*(_rule_from_json(m[k], f"rules.{k}") for k in RULE_KINDS))
            if not isinstance(consistency, Consistency):
                c = _mapping(consistency, "consistency")
                _keys(c, "consistency", ("consistent", "equation"))
                consistency = Consistency(c["consistent"], c["equation"])
            chosen = (tuple(backends) if backends is not None
                      else _derived_backends(_name(name), c_backend, hashes))
            return cls(name=name, scheme=scheme, reason=reason, kronecker=kronecker, order=order,
                       start=start, step=step, agents=agents, dimension=dimension, edges=edges,
                       rules=rules, preset=preset, consistency=consistency, energy=energy,
                       c_backend=c_backend, spec_sha256=spec_sha256, tools=tools, files=hashes,
                       backends=chosen, format_version=FORMAT_VERSION, rigid=rigid)
        except (TypeError, ValueError) as exc:  # bytes that are not bytes: a caller's bug
            raise ManifestError("manifest", "files", f"cannot hash ({exc})", "bytes per file") from None

    def to_dict(self) -> dict[str, Any]:
        """The JSON object (a version-1 manifest has neither ``format_version`` nor ``backends``)."""
        out: dict[str, Any] = {
            "name": self.name, "scheme": self.scheme, "reason": self.reason, "kronecker": self.kronecker,
            "order": self.order, "start": self.start, "step": self.step, "agents": self.agents,
            "dimension": self.dimension, "edges": self.edges, "rules": self.rules.to_dict(),
            "preset": self.preset, "consistency": self.consistency.to_dict(), "energy": self.energy,
            "c_backend": self.c_backend, "spec_sha256": self.spec_sha256, "tools": dict(self.tools),
            "files": dict(self.files),
        }
        if self.format_version >= 2:
            out["format_version"] = self.format_version
            out["backends"] = list(self.backends)
            if self.rigid:
                out["rigid"] = True
        return out

    def to_json(self) -> bytes:
        """Deterministic bytes: sorted keys, indent 2, ASCII, trailing newline."""
        return (json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n").encode("ascii")

    def upgraded(self) -> Manifest:
        """The same manifest in the current format (:data:`FORMAT_VERSION`)."""
        return replace(self, format_version=FORMAT_VERSION)

    def supports(self, backend: str) -> bool:
        """Whether the folder provides the files ``backend`` runs."""
        return backend in self.backends

    def backend_files(self, backend: str) -> tuple[str, ...]:
        """The files ``backend`` imports, compiles or derives from."""
        return _backend_files(self.name, backend, self.files)


def _backend_files(name: str, backend: str, files: Mapping[str, object] | None = None) -> tuple[str, ...]:
    """The files of ``backend``; a composed C stepper (docs/math.md section 12) also compiles its
    base, ``<name>_base.c`` and ``<name>_base.h``, which its files include: both are then
    required when ``files`` lists either."""
    if backend == "c":
        base = (f"{name}_base.c", f"{name}_base.h")
        composed = files is not None and any(f in files for f in base)
        return (f"{name}.c", f"{name}.h", *(base if composed else ()))
    return {"python": (f"{name}.py",), "casadi": ("spec.yaml",)}[backend]


def _derived_backends(name: str, c_backend: object, files: Mapping[str, object]) -> tuple[str, ...]:
    """The backends a version-1 manifest's files provide."""
    out = []
    for b in BACKENDS:
        if b == "c" and c_backend != "generated":
            continue
        if all(f in files for f in _backend_files(name, b, files)):
            out.append(b)
    return tuple(out)


def _check_manifest(m: Manifest) -> None:
    """Every field of ``m`` has the right type and value (else :class:`ManifestError`)."""
    version = m.format_version
    if isinstance(version, bool) or not isinstance(version, int) or version not in SUPPORTED_VERSIONS:
        _fail("format_version", f"got {_describe(version)} (this vigen reads formats "
                                f"{', '.join(map(str, SUPPORTED_VERSIONS))})",
              f"one of {', '.join(map(str, SUPPORTED_VERSIONS))}; a newer vigen wrote this folder")
    name = _name(m.name)
    _choice(m.scheme, "scheme", SCHEMES)
    _str(m.reason, "reason")
    _bool(m.kronecker, "kronecker")
    _int(m.order, "order", 0)
    _choice(m.start, "start", STARTS)
    _step(m.step, "step")
    _int(m.agents, "agents", 1)
    _int(m.dimension, "dimension", 1)
    _int(m.edges, "edges", 0)
    if not isinstance(m.rules, Rules):
        _fail("rules", f"got {_describe(m.rules)}", "a Rules value")
    for k in RULE_KINDS:
        rule = getattr(m.rules, k)
        if not isinstance(rule, Rule):
            _fail(f"rules.{k}", f"got {_describe(rule)}", "a Rule value")
        _check_rule(rule, f"rules.{k}")
    if m.preset is not None:
        _choice(m.preset, "preset", PRESETS)
    if not isinstance(m.consistency, Consistency):
        _fail("consistency", f"got {_describe(m.consistency)}", "a Consistency value")
    _bool(m.consistency.consistent, "consistency.consistent")
    _str(m.consistency.equation, "consistency.equation")
    _choice(m.energy, "energy", ENERGIES)
    _bool(m.rigid, "rigid")
    if m.rigid and version < 2:
        _fail("rigid", "set in a format-1 manifest", "format_version 2")
    c_backend = _str(m.c_backend, "c_backend", "'generated' or 'skipped: <why>'")
    if c_backend != "generated" and not c_backend.startswith("skipped: "):
        _fail("c_backend", f"got {_describe(c_backend)}", "'generated' or 'skipped: <why>'")
    spec_sha = _sha(m.spec_sha256, "spec_sha256")
    for tool, ver in m.tools.items():
        if not isinstance(tool, str) or not TOOL_RE.fullmatch(tool):
            _fail("tools", f"invalid tool name {_describe(tool)}", "tool names of letters, digits, '_', '.', '-'")
        _str(ver, f"tools.{tool}", "a version string", 128)
    for file, digest in m.files.items():
        _file_name(file, "files")
        _sha(digest, f"files.{file}")
    if "spec.yaml" not in m.files:
        _fail("files", "spec.yaml is not listed", "the folder's spec.yaml among the files")
    if m.files["spec.yaml"] != spec_sha:
        _fail("spec_sha256", "differs from the sha256 listed for spec.yaml", "the sha256 of spec.yaml")
    if not m.backends:
        _fail("backends", "empty", "at least one of " + ", ".join(BACKENDS))
    seen: list[str] = []
    for i, b in enumerate(m.backends):
        _choice(b, f"backends[{i}]", BACKENDS)
        if b in seen:
            _fail(f"backends[{i}]", f"{b!r} listed twice", "each backend once")
        seen.append(b)
    if seen != [b for b in BACKENDS if b in seen]:
        _fail("backends", f"order {seen}", f"the order {list(BACKENDS)}")
    if ("c" in seen) != (c_backend == "generated"):
        _fail("backends", f"{'lists' if 'c' in seen else 'omits'} 'c' while c_backend is {c_backend[:70]!r}",
              "'c' listed exactly when c_backend is 'generated'")
    for b in seen:
        for f in _backend_files(name, b, m.files):
            if f not in m.files:
                _fail("files", f"{f} is not listed, but backends lists {b!r}", f"{f} among the files")


# ------------------------------------------------------------------ JSON


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            _fail(k, "the key appears twice", "each key once")
        out[k] = v
    return out


def _no_constant(text: str) -> NoReturn:
    _fail("(value)", f"the non-standard JSON constant {text}", "finite numbers only")


def manifest_from_json(data: bytes) -> Manifest:
    """Parse and validate manifest bytes (errors name no file; :func:`parse_manifest` does)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        _fail("(file)", f"not UTF-8 ({exc.reason} at byte {exc.start})", "a UTF-8 JSON file")
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        _fail("(file)", f"not JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})", "a JSON object")
    except (RecursionError, ValueError) as exc:  # nesting too deep; an integer of > 4300 digits
        _fail("(file)", f"not readable JSON ({type(exc).__name__})", "a JSON object")
    top = _mapping(obj, "(top level)", "a JSON object")
    version = top.get("format_version", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version not in SUPPORTED_VERSIONS:
        _fail("format_version", f"got {_describe(version)} (this vigen reads formats "
                                f"{', '.join(map(str, SUPPORTED_VERSIONS))})",
              f"one of {', '.join(map(str, SUPPORTED_VERSIONS))}; a newer vigen wrote this folder")
    optional = {k: top[k] for k in _OPTIONAL_V2 if k in top} if version >= 2 else {}
    _keys({k: v for k, v in top.items() if k not in optional}, "", _FIELDS_V1 if version == 1 else _FIELDS_V2)
    rigid = _bool(optional.get("rigid", False), "rigid")
    if "rigid" in optional and not rigid:
        _fail("rigid", "false", "the field only when true (a point-mass stepper omits it)")
    rules_obj = _mapping(top["rules"], "rules", "an object {lagrangian, potential, force}")
    _keys(rules_obj, "rules", RULE_KINDS)
    rules = Rules(*(_rule_from_json(rules_obj[k], f"rules.{k}") for k in RULE_KINDS))
    cons = _mapping(top["consistency"], "consistency", "an object {consistent, equation}")
    _keys(cons, "consistency", ("consistent", "equation"))
    consistency = Consistency(_bool(cons["consistent"], "consistency.consistent"),
                              _str(cons["equation"], "consistency.equation"))
    tools = _mapping(top["tools"], "tools", "an object {tool: version}")
    files = _mapping(top["files"], "files", "an object {file name: sha256}")
    name = _name(top["name"])
    if version == 1:
        backends: tuple[str, ...] = _derived_backends(name, top["c_backend"], files)
    else:
        backends = tuple(_sequence(top["backends"], "backends", "a list of backend names"))
    step = _step(top["step"], "step")
    return Manifest(name=name, scheme=top["scheme"], reason=top["reason"], kronecker=top["kronecker"],
                    order=top["order"], start=top["start"], step=step, agents=top["agents"],
                    dimension=top["dimension"], edges=top["edges"], rules=rules, preset=top["preset"],
                    consistency=consistency, energy=top["energy"], c_backend=top["c_backend"],
                    spec_sha256=top["spec_sha256"], tools=tools, files=files, backends=backends,
                    format_version=version, rigid=rigid)


def parse_manifest(data: bytes, where: str = "manifest.json") -> Manifest:
    """The validated :class:`Manifest` of ``data``; :class:`ManifestError` naming ``where``."""
    try:
        return manifest_from_json(data)
    except ManifestError as exc:
        raise exc.located(where) from None


# ------------------------------------------------------------------ files


def _ceiling(variable: str, default: int) -> int:
    raw = os.environ.get(variable)
    if raw is None:
        return default
    if not re.fullmatch(r"[0-9]{1,19}", raw) or int(raw) <= 0:
        raise UserError(f"${variable}: {raw[:40]!r} is not a positive decimal integer; expected "
                        f"digits only, such as {default}")
    return int(raw)


def max_manifest_bytes() -> int:
    """The ceiling on ``manifest.json`` (``$VIGEN_MAX_MANIFEST_BYTES``, default 1 MiB)."""
    return _ceiling("VIGEN_MAX_MANIFEST_BYTES", MAX_MANIFEST_BYTES)


def max_file_bytes() -> int:
    """The ceiling on one listed file (``$VIGEN_MAX_STEPPER_FILE_BYTES``, default 256 MiB)."""
    return _ceiling("VIGEN_MAX_STEPPER_FILE_BYTES", MAX_FILE_BYTES)


def _read_plain(path: Path, limit: int, where: str, field: str) -> bytes:
    """The bytes of the regular file ``path`` (not a symlink, FIFO, device or directory)."""
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    expected = f"a regular file of at most {limit} bytes inside the folder"
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise ManifestError(where, field, "no such file", expected) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ManifestError(where, field, "a symbolic link", expected) from None
        raise ManifestError(where, field, f"cannot be opened ({exc.strerror})", expected) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a directory" if stat.S_ISDIR(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "a device or special file")
            raise ManifestError(where, field, f"{kind}, not a regular file", expected)
        if st.st_size > limit:
            raise ManifestError(where, field, f"{st.st_size} bytes", expected)
        data = read_at_most(fd, limit)
        if len(data) > limit:  # grew while being read
            raise ManifestError(where, field, f"more than {limit} bytes", expected)
        return data
    finally:
        os.close(fd)


def read_manifest(folder: str | Path) -> Manifest:
    """The validated manifest of the stepper folder ``folder`` (module docstring).

    Also checks that every listed file is a regular file (not a symlink) in the folder;
    their contents are checked by :func:`read_file`.
    """
    folder = Path(folder)
    path = folder / "manifest.json"
    where = str(path)
    if not folder.is_dir():
        raise UserError(f"{folder}: not a vigen stepper folder (not a directory)")
    if not os.path.lexists(path):
        raise UserError(f"{folder}: not a vigen stepper folder (no manifest.json)")
    data = _read_plain(path, max_manifest_bytes(), where, "(file)")
    manifest = parse_manifest(data, where)
    for file in manifest.files:
        try:
            st = os.lstat(folder / file)
        except FileNotFoundError:
            raise ManifestError(where, f"files.{file}", "listed but missing from the folder",
                                "every listed file present") from None
        if stat.S_ISLNK(st.st_mode):
            raise ManifestError(where, f"files.{file}", "a symbolic link", "a regular file inside the folder")
        if not stat.S_ISREG(st.st_mode):
            raise ManifestError(where, f"files.{file}", "not a regular file", "a regular file inside the folder")
    return manifest


def read_file(folder: str | Path, manifest: Manifest, file: str) -> bytes:
    """The bytes of ``folder/file``, refused unless the manifest lists them with that sha256."""
    folder = Path(folder)
    where = str(folder / "manifest.json")
    if file not in manifest.files:
        raise ManifestError(where, "files", f"{file} is not listed", f"{file} among the files")
    data = _read_plain(folder / file, max_file_bytes(), str(folder / file), "(file)")
    digest = hashlib.sha256(data).hexdigest()
    if digest != manifest.files[file]:
        raise ManifestError(where, f"files.{file}", f"{file} on disk has sha256 {digest[:16]}..., the "
                            f"manifest lists {manifest.files[file][:16]}... (edited after the build?)",
                            "the file vigen built; rebuild the folder with `vigen build`")
    return data


def read_files(folder: str | Path, manifest: Manifest) -> dict[str, bytes]:
    """Every listed file, each checked as :func:`read_file` checks it."""
    return {f: read_file(folder, manifest, f) for f in manifest.files}

