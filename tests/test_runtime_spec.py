"""The ``runtime`` key of a spec: model parameters that become run-time inputs of the steppers.

Each name must be an identifier, listed once, and name exactly one parameter of *this*
spec: ``h`` (the step), ``m`` (the masses), ``d`` (the distances of a distance potential),
``w`` (the gains of a consensus force) or a declared expression parameter. Anything else
is a spec error at the line of ``runtime[k]`` (exit status 2). The normalized spec writes
``runtime`` only when it is not empty, so every other spec keeps its bytes.
"""

from __future__ import annotations

from pathlib import Path

import jsonschema
import pytest
from click.testing import CliRunner

from vigen.cli import main as cli_main
from vigen.errors import SpecError, SpecErrors
from vigen.schema import json_schema
from vigen.spec import load_spec, normalized_yaml, parse_spec_text, plain_data
from vigen.yamlio import parse_yaml_text

F = "spec.yaml"
ROOT = Path(__file__).resolve().parent.parent

PAPER = (ROOT / "examples" / "paper_triangle.yaml").read_text()

EXPR = """\
name: expr_pair
dimension: 2
agents: 2
graph:
  edges: [[0, 1]]
potential:
  type: expression
  expr: k * (dot(r, r) - L**2)**2 / 4
  parameters: {k: 2, L: [3.5]}
force:
  type: expression
  expr: "-c * (v_i - v_j)"
  parameters: {c: 0.25, k: 2}
agent_force:
  type: expression
  expr: -b * v
  parameters: {b: [0.1, 0.2]}
discretization:
  step: 0.01
  lagrangian: midpoint
  force: midpoint
"""


def with_runtime(text: str, names: str) -> str:
    return text.rstrip("\n") + f"\nruntime: {names}\n"


def error_of(text: str) -> str:
    with pytest.raises((SpecError, SpecErrors)) as info:
        parse_spec_text(text, F)
    return str(info.value)


def runtime_line(text: str) -> int:
    return text.splitlines().index(next(ln for ln in text.splitlines() if ln.startswith("runtime:"))) + 1


# -- accepted --------------------------------------------------------------------------------------


def test_default_is_empty_and_bytes_are_unchanged() -> None:
    spec = parse_spec_text(PAPER, F)
    assert spec.runtime == ()
    assert "runtime" not in normalized_yaml(spec)
    generated = ROOT / "generated" / "paper_triangle" / "spec.yaml"
    assert normalized_yaml(load_spec(generated)) == generated.read_text()


def test_builtin_names_in_the_given_order() -> None:
    spec = parse_spec_text(with_runtime(PAPER, "[w, h, d, m]"), F)
    assert spec.runtime == ("w", "h", "d", "m")
    text = normalized_yaml(spec)
    assert text.endswith("horizon: 10.0\nruntime: [w, h, d, m]\n")
    again = parse_spec_text(text, F)
    assert again == spec and normalized_yaml(again) == text


def test_runtime_is_part_of_the_spec() -> None:
    """Two specs that differ only in runtime are different specs, with different normalized text (and sha)."""
    a, b = parse_spec_text(with_runtime(PAPER, "[h]"), F), parse_spec_text(with_runtime(PAPER, "[w]"), F)
    assert a != b and normalized_yaml(a) != normalized_yaml(b)
    assert parse_spec_text(with_runtime(PAPER, "[]"), F) == parse_spec_text(PAPER, F)


def test_expression_parameters() -> None:
    spec = parse_spec_text(with_runtime(EXPR, "[k, b, L, c, h, m]"), F)
    assert spec.runtime == ("k", "b", "L", "c", "h", "m")   # k: one parameter shared by potential and force
    assert parse_spec_text(normalized_yaml(spec), F).runtime == spec.runtime


def test_quoted_names_round_trip() -> None:
    """A parameter name YAML 1.1 reads as a boolean is written quoted."""
    text = EXPR.replace("{b: [0.1, 0.2]}", "{y: [0.1, 0.2]}").replace("-b * v", "-y * v")
    spec = parse_spec_text(with_runtime(text, '["y"]'), F)
    norm = normalized_yaml(spec)
    assert norm.endswith('runtime: ["y"]\n')
    assert parse_spec_text(norm, F).runtime == ("y",)


# -- refused -----------------------------------------------------------------------------------------


BAD = {
    # case: (spec text, runtime value, expected message after "runtime[k]: ", k)
    "d_without_distance": (EXPR, "[h, d]", "'d' is not a parameter of this spec (d is potential.distance (of a "
                           "distance potential), which this spec does not have); expected one of: h, m, L, b, c, k",
                           1),
    "w_without_consensus": (EXPR, "[w]", "'w' is not a parameter of this spec (w is force.gain (of a consensus "
                            "force), which this spec does not have); expected one of: h, m, L, b, c, k", 0),
    "undeclared": (PAPER, "[h, gain]", "'gain' is not a parameter of this spec; expected one of: h, m, d, w", 1),
    "twice": (PAPER, "[h, w, h]", "'h' is listed twice (also runtime[0]); expected each name once", 2),
    "h_parameter": (EXPR.replace("{c: 0.25, k: 2}", "{c: 0.25, k: 2, h: 1}"), "[h]",
                    "'h' is ambiguous: it names discretization.step (the step) and force.parameters.h; expected a "
                    "name of one parameter (rename the other)", 0),
    "w_parameter_and_consensus": (
        EXPR.replace('  type: expression\n  expr: "-c * (v_i - v_j)"\n  parameters: {c: 0.25, k: 2}\n',
                     "  type: consensus\n  gain: 1.0\n").replace("{k: 2, L: [3.5]}", "{k: 2, L: [3.5], w: 3}"),
        "[w]", "'w' is ambiguous: it names force.gain (of a consensus force) and potential.parameters.w; expected "
               "a name of one parameter (rename the other)", 0),
    "d_parameter_and_distance": (
        PAPER.replace("  type: consensus\n  gain: 1.0\n",
                      '  type: expression\n  expr: "-d * (v_i - v_j)"\n  parameters: {d: 0.5}\n'),
        "[d]", "'d' is ambiguous: it names potential.distance (of a distance potential) and force.parameters.d; "
               "expected a name of one parameter (rename the other)", 0),
    "agent_and_edge_parameter": (EXPR.replace("{b: [0.1, 0.2]}", "{b: [0.1, 0.2], k: 1}"), "[k]",
                                 "'k' is ambiguous: it names potential.parameters.k and agent_force.parameters.k; "
                                 "expected a name of one parameter (rename the other)", 0),
    "not_identifier": (PAPER, '[h, "a b"]', "invalid parameter name 'a b'; expected an identifier "
                       "[A-Za-z_][A-Za-z0-9_]*, at most 64 characters", 1),
    "number": (PAPER, "[h, 3]", "got integer 3; expected a parameter name (an identifier)", 1),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_runtime_names(case: str) -> None:
    base, names, expected, k = BAD[case]
    text = with_runtime(base, names)
    assert error_of(text) == f"{F}:{runtime_line(text)}: runtime[{k}]: {expected}"


def test_not_a_list() -> None:
    text = with_runtime(PAPER, "h")
    assert error_of(text) == (f"{F}:{runtime_line(text)}: runtime: got string 'h'; expected a list of parameter "
                              f"names (runtime: [h, m, d, w or parameter names])")


def test_each_entry_on_its_own_line() -> None:
    text = PAPER.rstrip("\n") + "\nruntime:\n  - h\n  - nope\n  - h\n"
    message = error_of(text)
    line = runtime_line(text)
    assert message.splitlines() == [
        f"{F}:{line + 2}: runtime[1]: 'nope' is not a parameter of this spec; expected one of: h, m, d, w",
        f"{F}:{line + 3}: runtime[2]: 'h' is listed twice (also runtime[0]); expected each name once"]


@pytest.mark.parametrize("case", ["d_without_distance", "twice", "number"])
def test_cli_exit_2(tmp_path: Path, case: str) -> None:
    base, names, expected, k = BAD[case]
    path = tmp_path / "spec.yaml"
    text = with_runtime(base, names)
    path.write_text(text)
    result = CliRunner().invoke(cli_main, ["build", str(path), "-o", str(tmp_path / "out")], catch_exceptions=False)
    assert result.exit_code == 2, result.output
    assert result.stderr == f"{path}:{runtime_line(text)}: runtime[{k}]: {expected}\n"
    assert not (tmp_path / "out").exists()


def test_json_schema_has_runtime() -> None:
    schema = json_schema()
    runtime = schema["properties"]["runtime"]
    assert runtime["type"] == "array" and runtime["uniqueItems"] is True
    assert runtime["items"]["pattern"] == "^[A-Za-z_][A-Za-z0-9_]*$"
    assert "runtime" not in schema["required"]
    validator = jsonschema.Draft202012Validator(schema)
    data = plain_data(parse_yaml_text(with_runtime(PAPER, "[h, w]"), F))
    assert not list(validator.iter_errors(data))
    for bad in (["h", "h"], ["a b"], "h", [1]):
        data["runtime"] = bad
        assert list(validator.iter_errors(data)), bad
