"""Tests of spec loading, validation, warnings and normalization (vigen.spec, yamlio, limits).

Every bad spec must fail with ``FILE:LINE: field.path: problem`` naming the exact line
and field. The corpus in ``tests/specs_bad/`` holds one tiny file per bad case, its
first line ``# expect: LINE: field.path`` (or ``# expect: LINE:`` for file-level
problems); the CLI tests reuse it to check exit status 2.
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import IO

import pytest

from vigen import yamlio
from vigen.errors import SpecError, SpecErrors, UserError
from vigen.limits import DEFAULT_LIMITS, Limits, limits_from_env
from vigen.quadrature import BUILTIN
from vigen.spec import load_spec, normalized_yaml, parse_spec_text
from vigen.spec_model import (
    EnergyDefinition,
    Expression,
    Spec,
    Start,
)
from vigen.yamlio import line_of, parse_yaml_text

BAD = Path(__file__).parent / "specs_bad"
F = "spec.yaml"

PAPER = """\
name: paper_triangle
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: distance
  distance: 10.0
force:
  type: consensus
  gain: 1.0
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
"""

RICH = """\
name: rich_square
dimension: 2
agents: [{mass: 1.0}, {mass: 2.5}, {}, {mass: 0.5}]
graph:
  edges:
    - [0, 1]
    - [1, 2]
    - [2, 3]
    - [3, 0]
    - [0, 2]
potential:
  type: distance
  distance: [1, 1, 1, 1, 1.4142135623730951]
force:
  type: consensus
  gain: [0.5, 1, 2, 3e-1, 1e-3]
discretization:
  step: 1e-3
  lagrangian: {nodes: ["1/3", 0.5, 1], weights: ["1/4", "1/2", "1/4"]}
  force: simpson
  start: euler
  newton: {tolerance: 1e-10, max_iterations: 20}
  allow_inconsistent: true
  energy: paper
"""

EXPR = """\
name: expr_pair
dimension: 3
agents: 2
graph:
  edges: [[1, 0]]
potential:
  type: expression
  expr: |
    k * (dot(r, r) - d**2)**2 / 4
  parameters: {k: 2, d: [3.5]}
force:
  type: expression
  expr: "-c * (v_i - v_j)"
  parameters:
    c: 0.25
agent_force:
  type: expression
  expr: -b * v
  parameters: {b: [0.1, 0.2]}
lagrangian:
  type: expression
  expr: m * dot(v, v) / 2 - g * q[2]
  parameters: {g: 9.81}
discretization:
  step: 0.01
  lagrangian: midpoint
  force: midpoint
"""


def parse(text: str) -> Spec:
    return parse_spec_text(text, F)


def error_of(text: str) -> str:
    """The message of the error that ``text`` must raise."""
    with pytest.raises((SpecError, SpecErrors)) as info:
        parse(text)
    return str(info.value)


def without_lines(spec: Spec) -> Spec:
    """``spec`` with every Expression.line blanked (it moves when the text is normalized)."""

    def strip(e: Expression | None) -> Expression | None:
        return None if e is None else dataclasses.replace(e, line=None)

    pot = dataclasses.replace(spec.potential, expr=strip(spec.potential.expr))
    frc = dataclasses.replace(spec.force, expr=strip(spec.force.expr))
    agent_force, lagrangian = (
        None if term is None else dataclasses.replace(term, expr=dataclasses.replace(term.expr, line=None))
        for term in (spec.agent_force, spec.lagrangian))
    return dataclasses.replace(spec, potential=pot, force=frc, agent_force=agent_force,
                               lagrangian=lagrangian)


# -- valid specs ---------------------------------------------------------------------------


def test_paper_spec_loads() -> None:
    spec = parse(PAPER)
    assert spec.name == "paper_triangle"
    assert spec.dimension == 2 and spec.agents == 3
    assert spec.masses == (1.0, 1.0, 1.0)
    assert spec.edges == ((0, 1), (1, 2), (0, 2))
    assert spec.potential.kind == "distance" and spec.potential.distances == (10.0,) * 3
    assert spec.force.kind == "consensus" and spec.force.gains == (1.0,) * 3
    disc = spec.discretization
    assert disc.step == 0.005
    assert disc.lagrangian == BUILTIN["trapezoidal"] and disc.force == BUILTIN["trapezoidal"]
    assert disc.start is Start.LEGENDRE and disc.energy is EnergyDefinition.DISCRETE
    assert spec.initial is not None
    assert spec.initial.positions[2] == (-2.33, 12.28)
    assert spec.initial.velocities[0] == (2.80, -2.90)
    assert spec.horizon == 10.0
    assert spec.source == F
    assert spec.warnings == ()


def test_load_spec_from_file(tmp_path: Path) -> None:
    path = tmp_path / "paper.yaml"
    path.write_text(PAPER)
    spec = load_spec(path)
    assert spec.source == str(path)
    assert spec == parse_spec_text(PAPER, str(path))


@pytest.mark.parametrize("text", [PAPER, RICH], ids=["paper", "rich"])
def test_round_trip(text: str) -> None:
    spec = parse(text)
    norm = normalized_yaml(spec)
    again = parse(norm)
    assert again == spec
    assert normalized_yaml(again) == norm
    assert "\r" not in norm and norm.endswith("\n")


def test_round_trip_expressions() -> None:
    spec = parse(EXPR)
    norm = normalized_yaml(spec)
    again = parse(norm)
    assert without_lines(again) == without_lines(spec)
    assert normalized_yaml(again) == norm
    assert again.potential.expr is not None
    assert again.potential.expr.path == "potential.expr"
    assert again.potential.expr.line == norm.splitlines().index(
        next(ln for ln in norm.splitlines() if ln.startswith("  expr:"))) + 1


def test_rich_values() -> None:
    spec = parse(RICH)
    assert spec.masses == (1.0, 2.5, 1.0, 0.5)
    assert spec.force.gains == (0.5, 1.0, 2.0, 0.3, 0.001)
    disc = spec.discretization
    assert isinstance(disc.step, float) and disc.step == 0.001   # 1e-3 is a float in YAML 1.2
    assert disc.lagrangian.nodes == (Fraction(1, 3), Fraction(1, 2), Fraction(1))
    assert disc.lagrangian.weights == (Fraction(1, 4), Fraction(1, 2), Fraction(1, 4))
    assert disc.force == BUILTIN["simpson"]
    assert disc.start is Start.EULER and disc.energy is EnergyDefinition.PAPER
    assert disc.newton.tolerance == 1e-10 and disc.newton.max_iterations == 20
    assert disc.allow_inconsistent and disc.preset is None


def test_paper_preset_expands_to_the_printed_scheme() -> None:
    text = PAPER.replace("  lagrangian: trapezoidal\n  force: trapezoidal\n  start: legendre\n",
                            "  preset: paper-eq20\n")
    assert "preset" in text
    disc = parse(text).discretization
    assert disc.preset == "paper-eq20" and disc.start is Start.EULER and disc.allow_inconsistent
    assert disc.lagrangian == BUILTIN["trapezoidal"]
    assert disc.potential_rule.weights == (Fraction(1, 4), Fraction(1, 4))
    assert sum(disc.force.weights) == 2
    assert parse(normalized_yaml(parse(text))) == parse(text)
    with pytest.raises(SpecError, match=r"discretization.force: is set by discretization.preset"):
        parse(text.replace("  preset: paper-eq20\n", "  preset: paper-eq20\n  force: right\n"))


def test_normalized_text_of_rules_and_lists() -> None:
    norm = normalized_yaml(parse(RICH))
    assert '  lagrangian:\n    nodes: ["1/3", "1/2", "1"]\n    weights: ["1/4", "1/2", "1/4"]\n' in norm
    assert "  force: simpson\n" in norm
    assert "  gain: [0.5, 1.0, 2.0, 0.3, 0.001]\n" in norm
    assert "    - [3, 0]\n" in norm
    assert "  - {mass: 2.5}\n" in norm
    paper = normalized_yaml(parse(PAPER))
    assert paper.startswith("name: paper_triangle\ndimension: 2\nagents: 3\n")
    assert "  distance: [10.0, 10.0, 10.0]\n" in paper
    assert "  start: legendre\n" in paper and "  energy: discrete\n" in paper


def test_expression_values() -> None:
    spec = parse(EXPR)
    assert spec.potential.kind == "expression" and spec.potential.expr is not None
    assert spec.potential.expr.text == "k * (dot(r, r) - d**2)**2 / 4"
    assert spec.potential.expr.line == 8
    assert [(p.name, p.values) for p in spec.potential.parameters] == [("d", (3.5,)),
                                                                       ("k", (2.0,))]
    assert spec.force.expr is not None and spec.force.expr.text == "-c * (v_i - v_j)"
    assert spec.agent_force is not None
    assert spec.agent_force.parameters[0].values == (0.1, 0.2)
    assert spec.lagrangian is not None and spec.lagrangian.parameters[0].values == (9.81, 9.81)


def test_target_gives_distances() -> None:
    text = PAPER.replace("  distance: 10.0\n", "  target: [[0, 0], [3, 0], [0, 4]]\n")
    spec = parse(text)
    assert spec.potential.distances == (3.0, 5.0, 4.0)
    assert spec.warnings == ()
    assert parse(normalized_yaml(spec)) == spec


def test_allow_inconsistent_turns_error_into_warning() -> None:
    bad = PAPER.replace("  force: trapezoidal\n",
                        "  force:\n    nodes: [0, 1]\n    weights: [1, 1]\n")
    assert f"{F}:17: discretization.force.weights: weights sum to 2" in error_of(bad)
    ok = bad.replace("  start: legendre\n", "  start: legendre\n  allow_inconsistent: true\n")
    spec = parse(ok)
    assert spec.discretization.force.weights == (1, 1)
    assert not spec.discretization.force.consistent
    assert len(spec.warnings) == 1
    assert spec.warnings[0].startswith(f"{F}:17: discretization.force.weights: ")
    assert "inconsistent" in spec.warnings[0]


# -- warnings --------------------------------------------------------------------------------


def test_disconnected_graph_warns() -> None:
    text = PAPER.replace("agents: 3", "agents: 5").replace(
        "  edges: [[0, 1], [1, 2], [0, 2]]", "  edges: [[0, 1], [1, 2], [0, 2], [3, 4]]")
    text = text.replace("\ninitial:", "\nxinitial:").split("\nxinitial:")[0] + "\n"
    spec = parse(text)
    warning = next(w for w in spec.warnings if "disconnected" in w)
    assert warning.startswith(f"{F}:5: graph.edges: ")
    assert "2 connected components" in warning


def test_no_edges_warns() -> None:
    text = PAPER.replace("  edges: [[0, 1], [1, 2], [0, 2]]", "  edges: []")
    spec = parse(text)
    assert spec.edges == () and spec.potential.distances == ()
    assert any(w.startswith(f"{F}:5: graph.edges: ") and "no edges" in w for w in spec.warnings)
    assert any("3 connected components" in w for w in spec.warnings)
    assert parse(normalized_yaml(spec)) == spec


def test_non_rigid_target_warns() -> None:
    # A collinear triangle flexes to first order: rank 2 < 3.
    text = PAPER.replace("  distance: 10.0\n", "  target: [[0, 0], [1, 0], [3, 0]]\n")
    spec = parse(text)
    assert len(spec.warnings) == 1
    assert spec.warnings[0].startswith(f"{F}:8: potential.target: ")
    assert "not infinitesimally rigid" in spec.warnings[0] and "rank 2, expected 3" in spec.warnings[0]


def test_square_without_diagonal_warns_with_diagonal_does_not() -> None:
    square = """\
name: square
dimension: 2
agents: 4
graph:
  edges: [[0, 1], [1, 2], [2, 3], [3, 0]]
potential:
  type: distance
  target: [[0, 0], [1, 0], [1, 1], [0, 1]]
force: {type: none}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
"""
    flexible = parse(square)
    assert any("rank 4, expected 5" in w for w in flexible.warnings)
    braced = parse(square.replace("[3, 0]]", "[3, 0], [0, 2]]"))
    assert braced.warnings == ()


def test_distances_only_skip_the_rigidity_check() -> None:
    text = PAPER.replace("[[0, 1], [1, 2], [0, 2]]", "[[0, 1], [1, 2]]")
    assert parse(text).warnings == ()


def test_three_agents_in_3d_rigid_target() -> None:
    text = PAPER.replace("dimension: 2", "dimension: 3").replace(
        "  distance: 10.0\n", "  target: [[0, 0, 0], [1, 0, 0], [0, 1, 0]]\n")
    text = text.split("initial:")[0]
    assert parse(text).warnings == ()


def test_warnings_do_not_affect_equality() -> None:
    spec = parse(PAPER)
    assert dataclasses.replace(spec, warnings=("x",)) == spec


# -- the bad-spec corpus ---------------------------------------------------------------------

_EXPECT = re.compile(r"# expect: (\d+):(?: (\S+))?\s*$")


def _corpus() -> list[Path]:
    return sorted(BAD.glob("*.yaml"))


def test_corpus_is_there() -> None:
    assert len(_corpus()) >= 40


@pytest.mark.parametrize("path", _corpus(), ids=lambda p: p.stem)
def test_bad_spec_names_line_and_field(path: Path) -> None:
    header = path.read_bytes().split(b"\n", 1)[0].decode("ascii")
    match = _EXPECT.fullmatch(header)
    assert match, f"{path.name}: first line must be '# expect: LINE: field.path'"
    line, field = match.group(1), match.group(2)
    with pytest.raises((SpecError, SpecErrors)) as info:
        load_spec(path)
    assert isinstance(info.value, UserError)
    exc = info.value
    errors = exc.errors if isinstance(exc, SpecErrors) else [exc] if isinstance(exc, SpecError) else []
    prefix = f"{path}:{line}: " + (f"{field}: " if field else "")
    messages = [str(e) for e in errors]
    assert any(m.startswith(prefix) for m in messages), messages
    for e in errors:
        assert "\n" not in str(e)          # one line per problem
        assert "; expected " in e.problem  # what is wrong; expected what
        assert e.file == str(path)
        assert "Traceback" not in str(e)
    if not field:                           # file-level problems have no field path
        assert any(e.path == "" and str(e.line) == line for e in errors)


# -- bad specs, inline, with exact messages --------------------------------------------------


def test_nonexistent_agent_exact_message() -> None:
    text = PAPER.replace("[[0, 1], [1, 2], [0, 2]]", "[[0, 1], [1, 7], [0, 2]]")
    assert error_of(text) == (f"{F}:5: graph.edges[1]: agent 7 does not exist; "
                              f"expected indices in agents: 0..2")


def test_several_problems_one_message_each_sorted_by_line() -> None:
    text = PAPER.replace("dimension: 2", "dimension: 0").replace("  step: 0.005", "  step: -1")
    text = text.replace("  gain: 1.0", "  gain: [1, 2]")
    with pytest.raises(SpecErrors) as info:
        parse(text)
    lines = str(info.value).splitlines()
    assert [ln.split(":")[1] for ln in lines] == ["2", "11", "13"]
    assert lines[0].startswith(f"{F}:2: dimension: got 0; expected")
    assert lines[1].startswith(f"{F}:11: force.gain: got a list of 2; expected")
    assert lines[2].startswith(f"{F}:13: discretization.step: got -1.0; expected a time step > 0")


def test_duplicate_key_in_nested_mapping() -> None:
    text = PAPER.replace("  gain: 1.0\n", "  gain: 1.0\n  gain: 2.0\n")
    message = error_of(text)
    assert message.startswith(f"{F}:12: duplicate key 'gain'")


def test_reversed_duplicate_edge() -> None:
    text = PAPER.replace("[[0, 1], [1, 2], [0, 2]]", "[[0, 1], [1, 2], [2, 1]]")
    assert error_of(text).startswith(f"{F}:5: graph.edges[2]: duplicate edge [2, 1] "
                                     f"(same as graph.edges[1])")


def test_boolean_edge_index_rejected() -> None:
    text = PAPER.replace("[[0, 1], [1, 2], [0, 2]]", "[[0, 1], [true, 2], [0, 2]]")
    assert error_of(text).startswith(f"{F}:5: graph.edges[1]: got [boolean true, integer 2]")


def test_empty_zero_byte_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_bytes(b"")
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert str(info.value).startswith(f"{path}:1: the spec is empty")


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert str(info.value).startswith(f"{path}: cannot read the spec")


def test_non_utf8_line(tmp_path: Path) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes(PAPER.replace("name: paper_triangle", "name: caf\xe9").encode("latin-1"))
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert str(info.value).startswith(f"{path}:1: byte 0xe9 is not valid UTF-8")


def test_utf8_bom_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.yaml"
    path.write_bytes(b"\xef\xbb\xbf" + PAPER.encode())
    assert load_spec(path).name == "paper_triangle"


@pytest.mark.parametrize(("text", "start"), [
    ("- 1\n- 2\n", f"{F}:1: the top level is a list"),
    ("\n\n42\n", f"{F}:3: the top level is the scalar '42'"),
    ("# only a comment\n", f"{F}:1: the spec is empty"),
    ("a: [1, 2\n", f"{F}:2: invalid YAML"),
])
def test_file_level_problems(text: str, start: str) -> None:
    assert error_of(text).startswith(start)


def test_billion_laughs_rejected_before_expansion() -> None:
    text = 'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    for k in range(1, 9):
        text += f"{'abcdefghij'[k]}: &{'abcdefghij'[k]} [" + ", ".join(
            [f"*{'abcdefghij'[k - 1]}"] * 9) + "]\n"
    assert error_of(text).startswith(f"{F}:1: anchor &a")


def test_yaml_node_and_depth_limits() -> None:
    many = "xs: [" + ", ".join(["1"] * 50) + "]\n"
    with pytest.raises(SpecError, match=r"more than 20 YAML nodes"):
        parse_spec_text(many, F, Limits(yaml_nodes=20))
    deep = "x: " + "[" * 200 + "]" * 200 + "\n"
    assert "nested more than 64 deep" in error_of(deep)


def test_size_limit(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    path.write_text(PAPER + "#" * 2000 + "\n")
    limits = Limits(spec_bytes=1000)
    with pytest.raises(SpecError, match=r"larger than 1000 bytes"):
        load_spec(path, limits)
    with pytest.raises(SpecError, match=r"larger than 1000 bytes"):
        parse_spec_text(path.read_text(), str(path), limits)
    assert load_spec(path).name == "paper_triangle"


def test_agent_and_edge_limits() -> None:
    limits = Limits(agents=2)
    with pytest.raises(SpecError) as info:
        parse_spec_text(PAPER, F, limits)
    assert str(info.value).startswith(f"{F}:3: agents: got 3, above the limit 2")
    with pytest.raises(SpecError) as info:
        parse_spec_text(PAPER, F, Limits(edges=2))
    assert str(info.value).startswith(f"{F}:5: graph.edges: got 3 edges, above the limit 2")


def test_huge_agent_count_fails_fast() -> None:
    text = PAPER.replace("agents: 3", "agents: 1000000000000")
    message = error_of(text)
    assert message.startswith(f"{F}:3: agents: got 1000000000000, above the limit 200000")
    assert "\n" not in message   # nothing else is checked once a size limit is exceeded


def test_expression_length_limit() -> None:
    text = EXPR.replace('"-c * (v_i - v_j)"', '"' + "-c * (v_i - v_j)" + " + 0" * 600 + '"')
    assert error_of(text).startswith(f"{F}:13: force.expr: expression of ")


def test_expression_per_agent_list_and_reserved_names() -> None:
    text = EXPR.replace("{b: [0.1, 0.2]}", "{b: [0.1, 0.2, 0.3]}")
    assert error_of(text).startswith(f"{F}:19: agent_force.parameters.b: got a list of 3; "
                                     f"expected one number or a list of 2 (one per agent)")
    text = EXPR.replace("{g: 9.81}", "{pi: 3.14}")
    assert error_of(text).startswith(f"{F}:23: lagrangian.parameters.pi: parameter name 'pi' "
                                     f"is reserved")


def test_string_number_names_expected_type() -> None:
    text = PAPER.replace("  gain: 1.0", "  gain: strong")
    assert error_of(text) == (f"{F}:11: force.gain: got string 'strong'; expected a gain > 0: "
                              f"one number, a list with one number per edge, or a .csv or .npy data file "
                              f"(a path relative to the spec's folder)")


def test_rule_name_and_user_rule_errors() -> None:
    text = PAPER.replace("  lagrangian: trapezoidal", "  lagrangian: gauss")
    assert error_of(text).startswith(f"{F}:14: discretization.lagrangian: unknown quadrature "
                                     f"rule 'gauss'")
    text = PAPER.replace("  lagrangian: trapezoidal", "  lagrangian: {nodes: [0.5], weights: [2]}")
    assert error_of(text).startswith(f"{F}:14: discretization.lagrangian.weights: weights sum "
                                     f"to 2; expected 1")


# -- yamlio and limits ---------------------------------------------------------------------


def test_line_of_and_fallback() -> None:
    doc = parse_yaml_text("a: 1\ngraph:\n  edges:\n    - [0, 1]\n    - [1, 2]\n"
                          "    - [2, 3]\n    - [3, 0]\n", F)
    assert line_of(doc, ("graph", "edges", 3)) == 7
    assert line_of(doc, ("graph", "edges")) == 3
    assert line_of(doc, ("graph", "edges", 9)) == 3       # past the end: the parent's line
    assert line_of(doc, ("graph", "weights")) == 2        # missing key: the parent's line
    assert line_of(doc, ("graph", "edges", 3, 1)) == 7    # inside a flow sequence
    assert line_of(doc, ("a", "b")) == 1                   # into a scalar
    assert line_of(doc, ()) == 1


def test_yaml12_scalars() -> None:
    doc = parse_yaml_text("a: 1e-3\nb: yes\nc: 0o17\n", F)
    assert isinstance(doc["a"], float) and doc["a"] == 0.001
    assert doc["b"] == "yes"           # YAML 1.2: not a boolean
    assert doc["c"] == 15


def test_limits_defaults_and_env() -> None:
    assert DEFAULT_LIMITS == Limits(agents=200_000, edges=2_000_000, dimension=6, steps=10**8,
                                    expression_length=2000, expression_depth=50, exponent=64,
                                    spec_bytes=1 << 20, yaml_nodes=200000, data_bytes=1 << 28)
    env = {"VIGEN_MAX_AGENTS": "50", "VIGEN_MAX_SPEC_BYTES": " 4096 "}
    limits = limits_from_env(env)
    assert limits.agents == 50 and limits.spec_bytes == 4096
    assert limits.edges == DEFAULT_LIMITS.edges
    assert limits_from_env({}) == DEFAULT_LIMITS
    for bad in ("0", "-3", "1e3", "10**8", "many", ""):
        with pytest.raises(UserError, match="VIGEN_MAX_DIMENSION"):
            limits_from_env({"VIGEN_MAX_DIMENSION": bad})


def test_limits_from_os_environ(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VIGEN_MAX_EDGES", "7")
    assert limits_from_env().edges == 7


def test_complex_mapping_key_rejected() -> None:
    text = PAPER.replace("  start: legendre\n", "  [0, 1]: legendre\n")
    assert error_of(text) == (f"{F}:16: a list or mapping used as a mapping key; "
                              f"expected a plain key")


def test_non_string_key_rejected() -> None:
    text = PAPER.replace("horizon: 10.0\n", "horizon: 10.0\n7: seven\n")
    assert error_of(text).startswith(f"{F}:21: key integer 7 is not a string; expected one of: name")


# -- special files: only a regular file is read ------------------------------------------


def _finishes(fn: Callable[[], object], seconds: float = 20.0) -> BaseException | None:
    """Run ``fn`` in a daemon thread; the exception it raised (``None`` if none), or fail if it
    has not returned after ``seconds`` (a read that blocks forever shows as a failure, not a hang)."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            outcome.append(exc)
        else:
            outcome.append(None)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert outcome, f"still blocked after {seconds} s"
    return outcome[0]


def _unblock(fifo: Path) -> None:
    """Open ``fifo`` for writing without blocking, releasing a reader stuck in open()."""
    try:
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    except OSError:
        pass


def _refused(exc: BaseException | None, path: Path | str, kind: str) -> None:
    assert isinstance(exc, SpecError), exc
    assert str(exc).startswith(f"{path}: the spec is {kind}, not a regular file; expected a regular file")
    assert exc.line is None and exc.path == ""


def test_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "s.yaml"
    os.mkfifo(fifo)
    try:
        _refused(_finishes(lambda: load_spec(fifo)), fifo, "a FIFO (named pipe)")
    finally:
        _unblock(fifo)


def test_fifo_swapped_in_after_the_check_is_refused_on_the_descriptor(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The race: stat() saw a regular file, a FIFO is opened. O_NONBLOCK keeps open() from
    blocking and fstat() on the descriptor refuses it."""
    fifo = tmp_path / "s.yaml"
    os.mkfifo(fifo)
    regular = os.stat(__file__)
    monkeypatch.setattr(yamlio.os, "stat", lambda path, *a, **k: regular)
    try:
        _refused(_finishes(lambda: load_spec(fifo)), fifo, "a FIFO (named pipe)")
    finally:
        _unblock(fifo)


def test_symlink_to_a_fifo_is_refused(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    link = tmp_path / "s.yaml"
    link.symlink_to(fifo)
    try:
        _refused(_finishes(lambda: load_spec(link)), link, "a FIFO (named pipe)")
    finally:
        _unblock(fifo)


@pytest.mark.parametrize(("path", "kind"), [("/dev/zero", "a character device"),
                                            ("/dev/null", "a character device"),
                                            ("/dev/urandom", "a character device")])
def test_devices_are_refused(path: str, kind: str) -> None:
    _refused(_finishes(lambda: load_spec(path)), path, kind)


def test_directory_and_socket_are_refused(tmp_path: Path) -> None:
    folder = tmp_path / "spec.yaml"
    folder.mkdir()
    _refused(_finishes(lambda: load_spec(folder)), folder, "a directory")
    sock_path = tmp_path / "sock.yaml"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.bind(str(sock_path))
        _refused(_finishes(lambda: load_spec(sock_path)), sock_path, "a socket")


def test_symlink_to_a_regular_file_is_read(tmp_path: Path) -> None:
    real = tmp_path / "real.yaml"
    real.write_text(PAPER)
    link = tmp_path / "link.yaml"
    link.symlink_to(real)
    assert load_spec(link).name == "paper_triangle"


def _cli(args: list[str], stdin: int | IO[bytes] | None, cwd: Path) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run([sys.executable, "-m", "vigen.cli", *args], stdin=stdin, capture_output=True,
                          timeout=120, cwd=cwd)


def test_cli_refuses_a_fifo_and_stdin_pipe_with_exit_2(tmp_path: Path) -> None:
    """``mkfifo s.yaml; vigen build s.yaml`` used to block forever; so did a pipe behind /dev/stdin."""
    fifo = tmp_path / "s.yaml"
    os.mkfifo(fifo)
    try:
        proc = _cli(["build", str(fifo), "-o", str(tmp_path / "out")], subprocess.DEVNULL, tmp_path)
    finally:
        _unblock(fifo)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.decode().strip() == (f"{fifo}: the spec is a FIFO (named pipe), not a regular file; "
                                            f"expected a regular file holding the spec")
    piped = subprocess.Popen([sys.executable, "-m", "vigen.cli", "build", "/dev/stdin", "-o", str(tmp_path / "out")],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        _, err = piped.communicate(timeout=120)  # closes stdin only after the process is done
    finally:
        if piped.poll() is None:
            piped.kill()
    assert piped.returncode == 2, err
    assert "/dev/stdin: the spec is a FIFO (named pipe), not a regular file" in err.decode()
    assert len(err.decode().strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_stdin_redirected_from_a_regular_file_is_read(tmp_path: Path) -> None:
    spec = tmp_path / "paper.yaml"
    spec.write_text(PAPER)
    with open(spec, "rb") as handle:
        code = "from vigen.spec import load_spec; print(load_spec('/dev/stdin').name)"
        proc = subprocess.run([sys.executable, "-c", code], stdin=handle, capture_output=True, timeout=120,
                              cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.decode().strip() == "paper_triangle"


# -- YAML merge keys and other YAML 1.1 types are not honoured -----------------------------


def test_merge_key_is_an_unknown_key_not_a_merge() -> None:
    """``force: {type: consensus, <<: {gain: 2.0}}`` used to build with gain 2."""
    text = PAPER.replace("force:\n  type: consensus\n  gain: 1.0\n", "force: {type: consensus, <<: {gain: 2.0}}\n")
    message = error_of(text)
    assert (f"{F}:9: force['<<']: unknown key '<<' for force type consensus (a YAML merge key: merging is not "
            f"supported); expected one of: type, gain") in message.splitlines()
    assert (f"{F}:9: force.gain: missing required key 'gain' for force type consensus; expected gain: w_ij > 0, "
            f"one number, one per edge, or {{ij: ..., ji: ...}} (one for each edge end: agent i uses w_ij, "
            f"agent j w_ji)") in message.splitlines()


@pytest.mark.parametrize(("old", "new", "prefix"), [
    ("  gain: 1.0\n", "  <<:\n    gain: 2.0\n", f"{F}:11: force['<<']: unknown key '<<'"),
    ("name: paper_triangle\n", "<<: {name: paper_triangle}\n", f"{F}:1: ['<<']: unknown key '<<'"),
    ("  start: legendre\n", "  start: legendre\n  <<: {start: euler}\n", f"{F}:17: discretization['<<']: unknown"),
    ("  distance: 10.0\n", "  distance: 10.0\n  << : {target: [[0, 0], [1, 0], [0, 1]]}\n",
     f"{F}:9: potential['<<']: unknown key '<<' for potential type distance"),
    ("agents: 3\n", "agents: [{mass: 1}, {<<: {mass: 2}}, {mass: 1}]\n", f"{F}:3: agents[1]['<<']: unknown key"),
    ("  gain: 1.0\n", "  gain: 1.0\n  '<<': {gain: 2.0}\n", f"{F}:12: force['<<']: unknown key '<<'"),
])
def test_merge_key_refused_everywhere(old: str, new: str, prefix: str) -> None:
    assert new != old and old in PAPER
    assert any(line.startswith(prefix) for line in error_of(PAPER.replace(old, new)).splitlines())


def test_merge_key_in_parameters_is_an_invalid_name() -> None:
    text = EXPR.replace("  parameters:\n    c: 0.25\n", "  parameters:\n    <<: {c: 0.25}\n")
    assert f"{F}:15: force.parameters['<<']: invalid parameter name '<<'" in error_of(text)


def test_merge_through_an_alias_is_refused_at_the_anchor() -> None:
    text = "defaults: &d {gain: 2.0}\n" + PAPER.replace("  gain: 1.0\n", "  <<: *d\n")
    assert error_of(text).startswith(f"{F}:1: anchor &d; expected plain data")
    assert error_of(PAPER.replace("  gain: 1.0\n", "  !!merge <<: {gain: 2.0}\n")).startswith(
        f"{F}:11: tag tag:yaml.org,2002:merge; expected plain data")


def test_yaml11_types_are_plain_strings() -> None:
    """``=`` (YAML 1.1 value key), dates (1.1 timestamps), ``yes``/``on`` (1.1 booleans) are strings."""
    doc = parse_yaml_text("a: =\nb: 2024-01-01\nc: 2001-12-14t21:59:43.10-05:00\nd: on\ne: <<\n", F)
    assert dict(doc) == {"a": "=", "b": "2024-01-01", "c": "2001-12-14t21:59:43.10-05:00", "d": "on", "e": "<<"}
    assert all(type(v) is str for v in doc.values())
    assert error_of(PAPER.replace("name: paper_triangle", "name: 2024-01-01")).startswith(
        f"{F}:1: name: invalid name '2024-01-01'")


# -- Newton settings in a documented range ----------------------------------------------------


@pytest.mark.parametrize("tol", ["1e300", "1", "1.0", "2", "1e-300", "1e-16", "5e-324"])
def test_newton_tolerance_out_of_range(tol: str) -> None:
    text = PAPER.replace("  start: legendre\n", f"  start: legendre\n  newton: {{tolerance: {tol}}}\n")
    message = error_of(text)
    assert message.startswith(f"{F}:17: discretization.newton.tolerance: got ")
    assert message.endswith("; expected a tolerance >= 1e-15 and < 1")


@pytest.mark.parametrize("tol", [1e-15, 1e-12, 1e-6, 0.5, 0.999])
def test_newton_tolerance_in_range(tol: float) -> None:
    text = PAPER.replace("  start: legendre\n", f"  start: legendre\n  newton: {{tolerance: {tol!r}}}\n")
    assert parse(text).discretization.newton.tolerance == tol


@pytest.mark.parametrize(("its", "ok"), [(1, True), (1000, True), (1001, False), (10**20, False), (0, False)])
def test_newton_max_iterations_range(its: int, ok: bool) -> None:
    text = PAPER.replace("  start: legendre\n", f"  start: legendre\n  newton: {{max_iterations: {its}}}\n")
    if ok:
        assert parse(text).discretization.newton.max_iterations == its
    else:
        assert error_of(text) == (f"{F}:17: discretization.newton.max_iterations: got {its}; expected the "
                                  f"iteration cap: an integer >= 1 and <= 1000")


# -- strings that are not Unicode text ----------------------------------------------------------


def test_lone_surrogates_are_refused_where_they_stand() -> None:
    text = PAPER.replace("name: paper_triangle", 'name: "tri\\ud800"').replace(
        "  gain: 1.0\n", '  gain: 1.0\n  "g\\udc00": 2\n')
    lines = error_of(text).splitlines()
    assert lines[0] == (f"{F}:1: name: got text with the lone surrogate U+D800 (not Unicode text); expected a "
                        f"name matching [a-z][a-z0-9_]*, at most 64 characters")
    assert lines[1].startswith(f"{F}:12: force['g\\udc00']: unknown key 'g\\udc00' for force type consensus, text "
                               f"with the lone surrogate U+DC00")


# -- pydantic errors land on the YAML line of their field ---------------------------------------


def test_every_structural_problem_of_one_spec_in_one_pass() -> None:
    text = """\
name: Bad-Name
dimension: two
agents: [{mass: -1}, {mass: 1, colour: red}]
graph: {edges: [[0, 1], [0, true]]}
potential: {type: distance, distance: .nan}
force: {type: consensus, gain: [1, x]}
discretization:
  step: 0
  lagrangian: gauss
  force: {nodes: [0, "1/x"], weights: [1]}
  start: later
  energy: 3
  newton: {tolerance: 1e300, max_iterations: 0.5}
  allow_inconsistent: yes
horizon: -1
"""
    assert [line.split(": ", 2)[:2] for line in error_of(text).splitlines()] == [
        [f"{F}:1", "name"], [f"{F}:2", "dimension"], [f"{F}:3", "agents[0].mass"], [f"{F}:3", "agents[1].colour"],
        [f"{F}:4", "graph.edges[1]"], [f"{F}:5", "potential.distance"], [f"{F}:6", "force.gain[1]"],
        [f"{F}:8", "discretization.step"], [f"{F}:9", "discretization.lagrangian"],
        [f"{F}:10", "discretization.force.nodes[1]"], [f"{F}:11", "discretization.start"],
        [f"{F}:12", "discretization.energy"], [f"{F}:13", "discretization.newton.tolerance"],
        [f"{F}:13", "discretization.newton.max_iterations"], [f"{F}:14", "discretization.allow_inconsistent"],
        [f"{F}:15", "horizon"]]


def test_structure_is_checked_by_the_pydantic_models() -> None:
    """The models of vigen.schema are what refuses a bad structure (not a second hand-written check)."""
    from pydantic import ValidationError

    from vigen.schema import SpecModel
    from vigen.spec import plain_data

    good = plain_data(parse_yaml_text(PAPER, F))
    assert SpecModel.model_validate(good).discretization.step == 0.005
    for key, value in (("horizon", "10"), ("dimension", True), ("colour", "red")):
        with pytest.raises(ValidationError):
            SpecModel.model_validate({**good, key: value})
