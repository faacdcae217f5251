"""``vigen schema``: the JSON Schema of a spec, generated from the pydantic models.

The schema is for editors (``# yaml-language-server: $schema=./vigen.schema.json``). It
must accept every spec vigen accepts (all good specs of the repository, and random
variations of them that vigen accepts), refuse what is structurally wrong, and be the
same bytes on every run.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigen.cli import main as cli_main
from vigen.errors import UserError
from vigen.schema import json_schema, json_schema_text
from vigen.spec import parse_spec_text, plain_data
from vigen.yamlio import parse_yaml_text

ROOT = Path(__file__).resolve().parent.parent
GOOD = sorted([*ROOT.glob("examples/*.yaml"), *ROOT.glob("tests/specs/*.yaml"), *ROOT.glob("generated/*/spec.yaml")])
BAD = ROOT / "tests" / "specs_bad"

STRUCTURALLY_BAD = [
    "agent_force_bad_type", "agent_unknown_key", "allow_inconsistent_not_bool", "bad_name_number",
    "bad_name_too_long", "bad_name_uppercase", "bad_name_keyword", "bad_name_c_keyword", "bool_agents",
    "distance_and_target", "distance_negative", "distance_per_edge_zero", "edge_not_pair",
    "expr_missing", "expr_not_string", "gain_per_edge_string", "horizon_negative",
    "initial_missing_velocities", "mass_negative_block", "mass_zero", "missing_edges", "missing_gain",
    "missing_potential_type", "missing_step", "missing_top_name", "neither_distance_nor_target",
    "newton_iterations_zero", "newton_iterations_huge", "newton_tolerance_zero", "newton_tolerance_huge",
    "newton_tolerance_one", "param_bad_name", "param_reserved_name", "potential_none_extra_key",
    "potential_not_mapping", "rule_bad_rational", "string_step", "step_negative", "step_zero", "unknown_energy",
    "unknown_force_key", "unknown_potential_type", "unknown_preset", "unknown_rule", "unknown_start",
    "unknown_top_key", "wrong_type_dimension", "zero_agents", "merge_key_flow", "merge_key_block",
    "merge_key_top", "merge_key_quoted", "merge_key_in_parameters", "yaml11_value_key", "yaml11_boolean_word",
]
"""Bad specs whose fault is in their structure alone: the schema must refuse them too.

(Not ``edge_float_index`` or ``float_dimension``: JSON Schema counts ``2.0`` as an integer.)"""


def _load(path: Path) -> Any:
    """The spec at ``path`` as plain data, read as vigen reads it (YAML 1.2 core: no merge keys)."""
    return plain_data(parse_yaml_text(path.read_text(encoding="utf-8"), str(path)))


@pytest.fixture(scope="module")
def validator() -> jsonschema.protocols.Validator:
    schema = json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_cli_prints_the_schema() -> None:
    result = CliRunner().invoke(cli_main, ["schema"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert result.stdout == json_schema_text()
    schema = json.loads(result.stdout)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=True) + "\n" == result.stdout  # sorted keys
    assert result.stdout.isascii() and result.stdout.endswith("}\n")


def test_same_bytes_in_every_process() -> None:
    outs = {subprocess.run([sys.executable, "-m", "vigen.cli", "schema"], capture_output=True, check=True,
                           env={**os.environ, "PYTHONHASHSEED": seed}, timeout=120).stdout
            for seed in ("0", "1", "12345")}
    assert len(outs) == 1
    assert outs.pop().decode("ascii") == json_schema_text()


def test_schema_names_the_structure() -> None:
    schema = json_schema()
    top = schema["properties"]
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {"name", "dimension", "agents", "graph", "potential", "force", "discretization"}
    assert set(top) == {"name", "dimension", "agents", "graph", "potential", "force", "agent_force", "lagrangian",
                        "discretization", "initial", "horizon", "runtime", "control", "attitude"}
    newton = schema["$defs"]["NewtonModel"]["properties"]
    assert newton["tolerance"]["minimum"] == 1e-15 and newton["tolerance"]["exclusiveMaximum"] == 1
    assert newton["max_iterations"]["maximum"] == 1000
    assert top["name"]["pattern"] == "^[a-z][a-z0-9_]*$"
    assert all(d.get("additionalProperties") is False for d in schema["$defs"].values())


@pytest.mark.parametrize("path", GOOD, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_good_spec_is_valid(validator: jsonschema.protocols.Validator, path: Path) -> None:
    parse_spec_text(path.read_text(encoding="utf-8"), str(path))  # vigen accepts it...
    errors = [f"{e.json_path}: {e.message}" for e in validator.iter_errors(_load(path))]
    assert not errors, errors                                      # ...and so does the schema


def test_there_are_good_specs() -> None:
    assert len(GOOD) >= 8


@pytest.mark.parametrize("name", STRUCTURALLY_BAD)
def test_structurally_bad_specs_are_invalid(validator: jsonschema.protocols.Validator, name: str) -> None:
    path = BAD / f"{name}.yaml"
    with pytest.raises(UserError):
        parse_spec_text(path.read_text(encoding="utf-8"), str(path))
    assert not validator.is_valid(_load(path)), name


@pytest.mark.parametrize(("edit", "value"), [
    (("discretization", "preset"), "paper-eq20"),                 # a preset together with explicit rules
    (("discretization", "lagrangian"), None),                     # no rule and no preset
    (("discretization", "lagrangian"), {"nodes": [], "weights": []}),
    (("discretization", "lagrangian"), {"nodes": ["1/x"], "weights": [1]}),
    (("potential", "parameters"), {"k": 1}),                      # parameters of a distance potential
    (("agents",), []),
    (("agents",), [{"mass": 1, "charge": 2}]),
    (("graph", "edges"), [[0, 1, 2]]),
    (("initial",), None),
    (("horizon",), "10"),
])
def test_inline_bad_specs_are_invalid(validator: jsonschema.protocols.Validator, edit: tuple[str, ...],
                                      value: Any) -> None:
    doc = _load(ROOT / "examples" / "paper_triangle.yaml")
    holder = doc
    for key in edit[:-1]:
        holder = holder[key]
    if value is None and edit[-1] in holder and edit[-1] != "initial":
        del holder[edit[-1]]
    else:
        holder[edit[-1]] = value
    assert not validator.is_valid(doc)
    with pytest.raises(UserError):
        parse_spec_text(json.dumps(doc), "inline.yaml")


# -- what vigen accepts, the schema accepts -------------------------------------------------------

BASES = [_load(p) for p in GOOD]
LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-3, 5), st.sampled_from([0.0, 0.5, 1e-12, 2.0, -1.0]),
                   st.sampled_from(["midpoint", "simpson", "euler", "paper", "none", "1/3", "paper-eq20", "x"]))


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    out: list[tuple[Any, ...]] = []
    for key, value in items:
        out.append(prefix + (key,))
        out.extend(_paths(value, prefix + (key,)))
    return out


WORDS = ["left", "right", "midpoint", "trapezoidal", "simpson", "legendre", "euler", "discrete", "paper",
         "consensus", "distance", "expression", "none", "1/3", "1/2", "paper-eq20"]


def _tweak(draw: st.DrawFn, value: Any) -> Any:
    """Another value of the same kind (so that many variations stay valid)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return draw(st.integers(0, 4))
    if isinstance(value, float):
        return draw(st.sampled_from([0.5, 1.0, 2.0, 1e-3, 0.1, 1e-9]))
    if isinstance(value, str):
        return draw(st.sampled_from(WORDS))
    if isinstance(value, list) and value:
        return value[: draw(st.integers(1, len(value)))]
    return value


@st.composite
def variations(draw: st.DrawFn) -> Any:
    doc = copy.deepcopy(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths(doc)))
        holder = doc
        for key in path[:-1]:
            holder = holder[key]
        action = draw(st.sampled_from(["tweak", "tweak", "tweak", "replace", "delete", "add"]))
        if action == "tweak":
            holder[path[-1]] = _tweak(draw, holder[path[-1]])
        elif action == "replace":
            holder[path[-1]] = draw(LEAVES)
        elif action == "delete":
            del holder[path[-1]]
        elif isinstance(holder, dict):
            holder[draw(st.sampled_from(["potential", "preset", "newton", "start", "energy", "mass", "k"]))] = \
                draw(LEAVES)
    return doc


@pytest.mark.slow
@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(variations())
def test_what_vigen_accepts_the_schema_accepts(validator: jsonschema.protocols.Validator, doc: Any) -> None:
    try:
        parse_spec_text(json.dumps(doc, allow_nan=False), "v.yaml")
    except UserError:
        return
    errors = [f"{e.json_path}: {e.message}" for e in validator.iter_errors(doc)]
    assert not errors, (doc, errors)
