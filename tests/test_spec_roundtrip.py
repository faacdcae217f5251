"""What vigen writes it reads back: ``load -> normalized_yaml -> parse -> normalized_yaml``.

Every spec in the repository (``examples/``, ``tests/specs/``, ``generated/*/spec.yaml``)
and specs whose names, parameter names and expressions are drawn by hypothesis, among
them the words YAML reads as something else (``null``, ``yes``, ``TRUE``, ``~``...):
normalizing a spec, parsing the text and normalizing again gives the same text and an
equal spec. Every string the normalized text holds is also a string, the same one, for
a YAML 1.1 reader (``on`` is a boolean there).
"""

from __future__ import annotations

import keyword
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ruamel.yaml import YAML
from ruamel.yaml.error import MantissaNoDotYAML1_1Warning

from vigen.errors import UserError
from vigen.spec import (
    RESERVED_NAMES,
    SHADOWED_MODULES,
    load_spec,
    normalized_yaml,
    parse_spec_text,
    yaml_scalar,
)
from vigen.spec_model import Spec
from vigen.yamlio import parse_yaml_text

ROOT = Path(__file__).resolve().parent.parent
REPOSITORY_SPECS = sorted([*ROOT.glob("examples/*.yaml"), *ROOT.glob("tests/specs/*.yaml"),
                           *ROOT.glob("generated/*/spec.yaml")])

YAML_WORDS = ["null", "Null", "NULL", "~", "true", "True", "TRUE", "false", "False", "FALSE", "yes", "Yes",
              "YES", "no", "No", "NO", "on", "On", "ON", "off", "Off", "OFF", "y", "Y", "n", "N", "1e3",
              "0x1F", "0o17", "1_000", ".inf", ".nan", "<<", "=", "2024-01-01", "12:30", "a: b", "- x", "#x",
              "", " x", "x ", "*a", "&a", "!t", "%x", "@x", "`x", "'x'", '"x"', "{x}", "[x]", "|", ">", "?",
              "é", "\U0001f600", "a\nb", "\t", "\\", "\x00", "\x85", "\u2028", "\ufeff"]
"""Scalars a careless writer would leave plain and a reader would not read back as text."""


def _yaml11() -> YAML:
    """A YAML 1.1 reader. (It warns that ``1e-12`` has no dot, as YAML 1.1 floats must; vigen
    reads YAML 1.2, and only strings are compared here.)"""
    yaml = YAML(typ="safe", pure=True)
    yaml.version = (1, 1)
    return yaml


def assert_round_trip(spec: Spec) -> str:
    """Normalize ``spec``, parse the text, normalize again: same text, equal spec; the text."""
    text = normalized_yaml(spec)
    again = parse_spec_text(text, spec.source)
    assert again == spec
    assert normalized_yaml(again) == text
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MantissaNoDotYAML1_1Warning)
        doc11 = _yaml11().load(text)  # a YAML 1.1 reader sees the same strings
    assert doc11["name"] == spec.name
    for key in ("potential", "force", "agent_force", "lagrangian"):
        term = getattr(spec, key)
        expr = getattr(term, "expr", None)
        if expr is not None:
            assert doc11[key]["expr"] == expr.text
            assert sorted(doc11[key].get("parameters", {})) == [p.name for p in term.parameters]
    return text


@pytest.mark.parametrize("path", REPOSITORY_SPECS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_spec_round_trips(path: Path) -> None:
    assert_round_trip(load_spec(path))


def test_the_repository_has_specs() -> None:
    assert len(REPOSITORY_SPECS) >= 8


# -- the quoting rule itself ------------------------------------------------------------------


@pytest.mark.parametrize("text", YAML_WORDS)
def test_yaml_scalar_of_special_words_reads_back(text: str) -> None:
    scalar = yaml_scalar(text)
    assert parse_yaml_text(f"k: {scalar}\n", "t.yaml")["k"] == text
    assert _yaml11().load(f"k: {scalar}\n")["k"] == text
    assert parse_yaml_text(f"{scalar}: 1\n", "t.yaml") == {text: 1}


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.text(max_size=20))
def test_yaml_scalar_of_any_text_reads_back(text: str) -> None:
    scalar = yaml_scalar(text)
    assert scalar.isascii() and "\n" not in scalar
    assert parse_yaml_text(f"k: {scalar}\n", "t.yaml")["k"] == text
    assert _yaml11().load(f"k: {scalar}\n")["k"] == text


def test_plain_words_stay_plain() -> None:
    """Ordinary names are written as before (the bytes of generated/*/spec.yaml do not change)."""
    for word in ("paper_triangle", "trapezoidal", "paper-eq20", "k", "_x", "nope", "yesno", "nullable"):
        assert yaml_scalar(word) == word


# -- hypothesis: names, parameter names and expressions ---------------------------------------


def _valid_name(name: str) -> bool:
    return not (keyword.iskeyword(name) or name in SHADOWED_MODULES or name in {"true", "false"})


def _valid_parameter(name: str) -> bool:
    return not (name in RESERVED_NAMES or keyword.iskeyword(name) or keyword.issoftkeyword(name)
                or name.startswith("__"))


names = st.one_of(st.sampled_from(["null", "yes", "no", "on", "off", "y", "n", "nan", "inf", "e3", "x1e3"]),
                  st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True)).filter(_valid_name)
parameter_names = st.one_of(
    st.sampled_from([w for w in YAML_WORDS if w.isascii() and w.isidentifier()]
                    + ["Inf", "NaN", "E1", "_1", "_", "Y_", "N0"]),
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,10}", fullmatch=True)).filter(_valid_parameter)
expressions = st.one_of(st.sampled_from(["dot(r, r)", "k*dot(r, r) # \"x\"", "a: b", "null", "~", "yes"]),
                        st.text(st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp", "Cf")),
                                min_size=1, max_size=30).filter(lambda t: bool(t.strip()) and t.isprintable()))


def _quoted(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


@pytest.mark.slow
@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(name=names, params=st.dictionaries(parameter_names, st.floats(-1e6, 1e6, allow_nan=False), min_size=1,
                                          max_size=4),
       expr=expressions, per_agent=st.booleans())
def test_hypothesis_names_keys_and_expressions_round_trip(name: str, params: dict[str, float], expr: str,
                                                          per_agent: bool) -> None:
    lines = "\n".join(f"    {_quoted(k)}: {v!r}" for k, v in params.items())
    term = f"  type: expression\n  expr: {_quoted(expr)}\n  parameters:\n{lines}\n"
    text = (f"name: {_quoted(name)}\ndimension: 2\nagents: 3\ngraph: {{edges: [[0, 1], [1, 2]]}}\n"
            + ("potential: {type: distance, distance: 1.0}\nagent_force:\n" if per_agent else "potential:\n")
            + term + "force: {type: none}\n"
            + "discretization: {step: 0.01, lagrangian: midpoint, force: midpoint}\n")
    try:
        spec = parse_spec_text(text, "h.yaml")
    except UserError as exc:  # every drawn spec is valid: a refusal is a bug
        pytest.fail(f"{text}\n{exc}")
    normalized = assert_round_trip(spec)
    for key in params:
        assert (f"    {key}: " in normalized) == (yaml_scalar(key) == key)


def test_special_names_are_quoted_and_read_back() -> None:
    """``name: "null"`` used to be written as ``name: null``, which cannot be loaded."""
    base = (ROOT / "examples" / "paper_triangle.yaml").read_text(encoding="utf-8")
    for word in ("null", "yes", "no", "on", "off", "y", "n"):
        spec = parse_spec_text(base.replace("name: paper_triangle", f'name: "{word}"'), "x.yaml")
        text = assert_round_trip(spec)
        assert text.startswith(f'name: "{word}"\n')


def test_special_parameter_names_are_quoted_and_read_back() -> None:
    text = """\
name: keys
dimension: 2
agents: 2
graph: {edges: [[0, 1]]}
potential:
  type: expression
  expr: "TRUE*Null*yes*N*dot(r, r)"
  parameters: {"TRUE": 1.0, "Null": 2.0, "yes": 3.0, "N": 4.0}
force: {type: none}
discretization: {step: 0.01, lagrangian: midpoint, force: midpoint}
"""
    spec = parse_spec_text(text, "k.yaml")
    out = assert_round_trip(spec)
    assert '    "N": [4.0]\n    "Null": [2.0]\n    "TRUE": [1.0]\n    "yes": [3.0]\n' in out


def test_expressions_beyond_the_basic_plane_round_trip() -> None:
    """A character above U+FFFF is written as one \\U escape, not as a surrogate pair."""
    base = (ROOT / "tests" / "specs" / "readme_expr.yaml").read_text(encoding="utf-8")
    spec = load_spec(ROOT / "tests" / "specs" / "readme_expr.yaml")
    assert spec.potential.expr is not None
    old = spec.potential.expr.text
    text = base.replace(old, old + " + 0*\U0001d4b3") if old in base else None
    assert text is not None
    weird = parse_spec_text(text, spec.source)
    out = assert_round_trip(weird)
    assert "\\U0001d4b3" in out

