"""Issue 6, item 6: a fuzzer over specs.

Mutations of valid specs (``examples/paper_triangle.yaml`` and a small expression spec):
values of the wrong type or size, deleted and unknown keys, edited expression strings
and edited raw text. Whatever comes in, vigen either accepts the spec or raises a
:class:`~vigen.errors.UserError` whose message starts with ``FILE:`` (``SpecError``,
``SpecErrors``), never any other exception and never a hang (hypothesis deadlines).

The bulk runs through :func:`vigen.spec.parse_spec_text` and, for expression specs, the
model stage (where the whitelist parser runs). A handful of well-formed mutations are
built with :func:`vigen.build.generate` and must pass :func:`vigen.verify.verify`.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ruamel.yaml import YAML

from vigen.build import generate, write_folder
from vigen.errors import UserError
from vigen.model import build_model
from vigen.runtime import load
from vigen.spec import parse_spec_text
from vigen.verify import verify

ROOT = Path(__file__).resolve().parent.parent
FILE = "fuzz.yaml"


def _plain(node: Any) -> Any:
    if isinstance(node, dict):
        return {str(k): _plain(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_plain(v) for v in node]
    return node


TRIANGLE: dict[str, Any] = _plain(YAML(typ="safe").load((ROOT / "examples" / "paper_triangle.yaml").read_text()))
EXPRESSION: dict[str, Any] = {
    "name": "fuzz_expr",
    "dimension": 2,
    "agents": [{"mass": 1.0}, {"mass": 2.0}, {"mass": 0.5}],
    "graph": {"edges": [[0, 1], [1, 2], [0, 2]]},
    "potential": {"type": "expression", "expr": "(dot(r, r) - d**2)**2/4 + k/dot(r, r)",
                  "parameters": {"d": 3.0, "k": [0.5, 1.0, 2.0]}},
    "force": {"type": "expression", "expr": "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)",
              "parameters": {"c": 0.05}},
    "agent_force": {"type": "expression", "expr": "-g*v", "parameters": {"g": 0.1}},
    "discretization": {"step": 0.01, "lagrangian": "trapezoidal", "force": "trapezoidal"},
}
BASES = [TRIANGLE, EXPRESSION]


def dump(doc: Any) -> str:
    """YAML text of ``doc``: JSON, one item a line (JSON is YAML 1.2); NaN/inf as YAML."""
    text = json.dumps(doc, indent=1, allow_nan=True)
    return text.replace("NaN", ".nan").replace("-Infinity", "-.inf").replace("Infinity", ".inf")


def paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a node of ``doc`` (the root excluded)."""
    out: list[tuple[Any, ...]] = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    for key, value in items:
        out.append(prefix + (key,))
        out.extend(paths(value, prefix + (key,)))
    return out


def parent(doc: Any, path: tuple[Any, ...]) -> Any:
    for key in path[:-1]:
        doc = doc[key]
    return doc


scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**30, 10**30), st.sampled_from([0, 1, -1, 10**6, 2**63]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 1e300, 0.005]),
    st.text(max_size=30), st.sampled_from(["trapezoidal", "midpoint", "distance", "expression", "none",
                                           "legendre", "1/3", "../../x", "__import__('os')", "9**9**9**9",
                                           "dot(r, r)", "q_i", "é", "\x00", "a\nb", "*/"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=3)), max_leaves=8)
EXPR_ALPHABET = "qrvijdkcgm_0123456789.+-*/()[], ^=;'\"\\exposqrtnlidcbhaé"


@st.composite
def mutated(draw: st.DrawFn) -> tuple[str, bool]:
    """A mutated spec text, and whether it is an expression spec."""
    base_index = draw(st.integers(0, 1))
    doc = copy.deepcopy(BASES[base_index])
    for _ in range(draw(st.integers(1, 3))):
        all_paths = paths(doc)
        kind = draw(st.sampled_from(["replace", "delete", "add", "expr", "resize"]))
        if kind == "expr" and base_index == 1:
            where = draw(st.sampled_from([("potential",), ("force",), ("agent_force",)]))
            term = doc.get(where[0])
            if not isinstance(term, dict) or "expr" not in term:  # an earlier mutation removed it
                continue
            text = str(term["expr"])
            pos = draw(st.integers(0, len(text)))
            cut = draw(st.integers(0, 5))
            insert = draw(st.text(alphabet=EXPR_ALPHABET, max_size=6))
            doc[where[0]]["expr"] = text[:pos] + insert + text[pos + cut:]
            continue
        if not all_paths:
            break
        path = draw(st.sampled_from(all_paths))
        holder = parent(doc, path)
        if kind == "replace":
            holder[path[-1]] = draw(values)
        elif kind == "delete":
            del holder[path[-1]]
        elif kind == "add" and isinstance(holder, dict):
            holder[draw(st.sampled_from(["extra", "name", "mass", "edges", "type", "expr", "x"]))] = draw(values)
        elif kind == "resize" and isinstance(holder[path[-1]], list):
            items = holder[path[-1]]
            holder[path[-1]] = items * draw(st.integers(0, 3)) if items else [draw(values)]
    text = dump(doc)
    if draw(st.booleans()):  # raw-text edits: YAML syntax, encodings, control characters
        pos = draw(st.integers(0, len(text)))
        text = text[:pos] + draw(st.text(alphabet="{}[]:,-&*!|>'\"#%@`\t\n \x00\x85\ufeff", max_size=4)) + text[pos:]
    return text, base_index == 1


def check_message(exc: UserError) -> None:
    message = str(exc)
    assert message.strip(), "empty message"
    for line in message.splitlines():
        assert line.startswith(FILE + ":"), message
    assert "Traceback" not in message


@pytest.mark.slow
@settings(max_examples=250, deadline=2000, suppress_health_check=[HealthCheck.too_slow],
          derandomize=True)
@given(mutated())
def test_mutated_specs_parse_or_fail_with_a_message(case: tuple[str, bool]) -> None:
    text, is_expression = case
    try:
        spec = parse_spec_text(text, FILE)
    except UserError as exc:
        check_message(exc)
        return
    if is_expression:  # the whitelist parser runs when the model is built
        try:
            build_model(spec)
        except UserError as exc:
            check_message(exc)


# ------------------------------------------------- a handful of real builds, verified


@st.composite
def good_specs(draw: st.DrawFn) -> dict[str, Any]:
    """Well-formed variations: sizes, masses, gains, distances, rules and starts."""
    n = draw(st.integers(1, 3))
    s = draw(st.integers(2, 4))
    edges = [[i, i + 1] for i in range(s - 1)] + ([[0, s - 1]] if s > 2 and draw(st.booleans()) else [])
    positive = st.floats(0.5, 2.0, allow_nan=False)
    rule = st.sampled_from(["trapezoidal", "left", "right", "midpoint"])
    doc: dict[str, Any] = {
        "name": "fuzz_build", "dimension": n,
        "agents": [{"mass": draw(positive)} for _ in range(s)],
        "graph": {"edges": edges},
        "potential": {"type": "distance", "distance": [draw(st.floats(1.0, 5.0)) for _ in edges]},
        "force": draw(st.one_of(st.just({"type": "none"}),
                                st.builds(lambda g: {"type": "consensus", "gain": g}, positive))),
        "discretization": {"step": draw(st.sampled_from([0.002, 0.005, 0.01])), "lagrangian": draw(rule),
                           "force": draw(rule), "start": draw(st.sampled_from(["legendre", "euler"]))},
    }
    return doc


@settings(max_examples=4, deadline=60_000, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture],
          derandomize=True)
@given(good_specs())
def test_well_formed_mutations_build_and_verify(tmp_path: Path, doc: dict[str, Any]) -> None:
    spec = parse_spec_text(dump(doc), FILE)
    art = generate(spec)
    folder = tmp_path / f"b{abs(hash(dump(doc))) % 10**8}"
    write_folder(folder / spec.name, art.files)
    report = verify(load(folder / spec.name, backend="python"), spec, steps=30)
    assert report.ok(), report.line()
    assert all(math.isfinite(x) for x in (report.one_step, report.trajectory))


@pytest.mark.parametrize("text", ["name: [", "{}", "name: x\n" * 3, "\ufeff", "%YAML 1.2\n---\n[]", "a: *b"])
def test_small_hostile_texts(text: str) -> None:
    with pytest.raises(UserError) as info:
        parse_spec_text(text, FILE)
    check_message(info.value)
