"""Blow-up inputs: expressions within the documented limits that made the symbolic stages
multiply out powers of sums.

``potential: {type: expression, expr: "dot(r, r)**64"}`` on the paper's triangle ran
``vigen build`` past 300 s and 3 GB, all of it ``sp.expand`` in the consistency check
(``**16`` took 25 s, ``**24`` 110 s); so did ``exp(64*log(dot(r, r)))`` and a product of
40 sums. What the tests prove:

1. ``vigen build`` (the real command line, in a subprocess) on a corpus of such
   expressions, in the potential, the agent Lagrangian (in q and in v), the edge and the
   agent forces, nested ``exp``/``log``/``sqrt``, fractional powers of big sums, sums at
   the length limit and nesting at the depth limit, either builds (exit 0, consistent,
   as the rules say) or refuses the spec up front (exit 2, one ``FILE:LINE: field: ...;
   expected ...`` line naming the field). The ``timeout`` is a hang guard only.
2. The consistency check works on the unexpanded tree and still sees what matters: a
   force rule with weights 1, 1 next to a potential gradient 10**90 times larger, or a
   transcendental one, is reported inconsistent with the right equation.
3. The truncated-series arithmetic agrees with SymPy's own series on small expressions.
4. The bounded helpers stay bounded: ``expansion_size`` never builds the expansion,
   ``expand_if_small`` refuses a large one, the Kronecker test of :mod:`vigen.scheme` no
   longer calls ``sp.simplify``, and the energy kernel in six dimensions is not expanded.
"""

from __future__ import annotations

import json
import re
from fractions import Fraction
from pathlib import Path

import pytest
import sympy as sp

from tests.helpers import EXAMPLES, run_vigen
from vigen import consistency as cons
from vigen.consistency import consistency_of
from vigen.discrete import H
from vigen.expr import derivative_size, expand_if_small, expansion_size
from vigen.scheme import _scalar_identity, scheme_for
from vigen.spec import parse_spec_text

TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text(encoding="utf-8")
HANG_GUARD = 600  # seconds; a hang guard for the subprocess, not a speed requirement


def spec_text(name: str, *, potential: str | None = None, force: str | None = None,
              agent_force: str | None = None, lagrangian: str | None = None,
              discretization: str | None = None, dimension: int = 2) -> str:
    """The paper's triangle without initial data (the build's self check then uses small
    states, where a 64th power stays finite), with some terms replaced by expressions."""
    text = TRIANGLE[:TRIANGLE.index("initial:")].replace("name: paper_triangle", f"name: {name}")
    text = text.replace("dimension: 2", f"dimension: {dimension}")
    if potential is not None:
        text = text.replace("potential:\n  type: distance\n  distance: 10.0\n",
                            f'potential: {{type: expression, expr: "{potential}"}}\n')
    if force is not None:
        text = text.replace("force:\n  type: consensus\n  gain: 1.0\n",
                            f'force: {{type: expression, expr: "{force}"}}\n')
    if discretization is not None:
        text = text[:text.index("discretization:")] + "discretization:\n" + discretization
    if agent_force is not None:
        text += f'agent_force: {{type: expression, expr: "{agent_force}"}}\n'
    if lagrangian is not None:
        text += f'lagrangian: {{type: expression, expr: "{lagrangian}"}}\n'
    return text


def _sum_up_to(terms: list[str], limit: int) -> str:
    out = terms[0]
    for t in terms[1:]:
        if len(out) + 3 + len(t) > limit:
            break
        out += " + " + t
    return out


PROD40 = "*".join(f"(r[0] + {k})" for k in range(1, 41))
BIG_SUM = _sum_up_to([f"r[{k % 2}]**{1 + k % 64}*r[{(k + 1) % 2}]**{7 * k % 64}/{k}" for k in range(1, 400)], 1990)
MANY_QUOTIENTS = _sum_up_to([f"{k}/({k} + dot(r, r))" for k in range(1, 400)], 1990)
NEST_SIN = "sin(" * 49 + "r[0]" + ")" * 49
NEST_SQRT = "r[0]"
for _ in range(24):
    NEST_SQRT = f"sqrt(1 + {NEST_SQRT}**2)"
NEST_SQUARES = "r[0]"
for _ in range(16):
    NEST_SQUARES = f"({NEST_SQUARES}**2 + 1)"
MIDPOINT = "  step: 0.005\n  lagrangian: midpoint\n  force: midpoint\n"

CORPUS: dict[str, dict[str, str]] = {
    # the review's three
    "pow64": {"potential": "dot(r, r)**64"},
    "explog64": {"potential": "exp(64*log(dot(r, r)))"},
    "product40": {"potential": PROD40},
    # powers and products of sums, both signs, fractional, nested
    "pow16": {"potential": "dot(r, r)**16"},
    "pow64_implicit": {"potential": "dot(r, r)**64", "discretization": MIDPOINT},
    "separable_pow64_implicit": {"potential": "(r[0] + 1)**64 + (r[1] + 1)**64", "discretization": MIDPOINT},
    "negative_and_root_powers": {"potential": "dot(r, r)**(-64) + (1 + dot(r, r))**(63/64)"},
    "power_of_power": {"potential": "((r[0] + 1)**64)**64"},
    "power_tower": {"potential": "(((r[0]**64)**64)**64)**64"},
    "product_of_powers": {"potential": "(r[0] + r[1] + 1)**64*(r[0] - r[1] + 2)**64*(dot(r, r) + 3)**64"},
    "root_of_big_sum": {"potential": "(1 + dot(r, r) + r[0] + r[1] + r[0]*r[1] + r[0]**3 + r[1]**3)**(1/2)"
                                     " + (2 + dot(r, r)**8)**(1/64)"},
    # nested transcendental functions
    "nested_exp": {"potential": "exp(exp(exp(dot(r, r)/100)))"},
    "nested_log": {"potential": "log(1 + log(1 + log(1 + dot(r, r))))"},
    "nested_sqrt": {"potential": NEST_SQRT},
    # at the length and depth limits
    "sum_at_length_limit": {"potential": BIG_SUM},
    "quotients_at_length_limit": {"potential": MANY_QUOTIENTS},
    "sin_at_depth_limit": {"potential": NEST_SIN},
    "nested_squares": {"potential": NEST_SQUARES},
    # the agent Lagrangian, in v and in q
    "lagrangian_v64": {"lagrangian": "m*dot(v, v)/2 + dot(v, v)**32"},
    "lagrangian_q128": {"lagrangian": "m*dot(v, v)/2 - dot(q, q)**64"},
    "lagrangian_qv64": {"lagrangian": "m*dot(v, v)/2 + dot(q, v)**64/1000"},
    "lagrangian_products": {"lagrangian": "m*dot(v, v)/2*(1 + q[0]**2)**32 - "
                                          + "*".join(f"(q[0] + {k})" for k in range(1, 41))},
    # forces
    "edge_force_pow": {"force": "-(v_i - v_j)*dot(v_i - v_j, v_i - v_j)**32"},
    "edge_force_mixed": {"force": "-r*dot(r, r)**32 - (v_i - v_j)*exp(-dot(v_i - v_j, v_i - v_j))"},
    "agent_force_pow": {"agent_force": "-v*dot(v, v)**32"},
    "agent_force_nested": {"agent_force": "-v*exp(exp(dot(v, v)/100)) - q*sqrt(1 + dot(q, q))**63"},
}

SIX_DIMENSIONS: dict[str, dict[str, str]] = {
    # in six dimensions dot(q, q)**64 expands to 10**7 monomials: the energy kernel used to
    "lagrangian_q128_6d": {"lagrangian": "m*dot(v, v)/2 - dot(q, q)**64", "potential": "dot(r, r)**64"},
}

OVER_LIMITS: dict[str, tuple[dict[str, str], str, str]] = {
    # name: (terms, the field the message must name, what it must say)
    "exponent_65": ({"potential": "dot(r, r)**65"}, "potential.expr", "VIGEN_MAX_EXPONENT"),
    "depth_51": ({"potential": "sin(" * 51 + "r[0]" + ")" * 51}, "potential.expr", "VIGEN_MAX_EXPR_DEPTH"),
    "length_2001": ({"lagrangian": "m*dot(v, v)/2" + " + q[0]" * 332}, "lagrangian.expr", "2000"),
    "constant_digits": ({"force": "-(v_i - v_j)*((r[0] + 3)**64)**64"}, "force.expr", "digits"),
    # the Hessian of a product of 40 sums: 3 million operations under an implicit rule
    "product40_implicit": ({"potential": PROD40, "discretization": MIDPOINT}, "potential.expr",
                           "VIGEN_MAX_JACOBIAN_OPS"),
    "lagrangian_v_product": ({"lagrangian": "m*dot(v, v)/2 + " + PROD40.replace("r[0]", "v[0]")},
                             "lagrangian.expr", "VIGEN_MAX_JACOBIAN_OPS"),
}


def _build(tmp_path: Path, name: str, text: str) -> tuple[int, str, Path]:
    path = tmp_path / f"{name}.yaml"
    path.write_text(text, encoding="utf-8")
    proc = run_vigen("build", str(path), "-o", str(tmp_path / "gen"), timeout=HANG_GUARD)
    return proc.returncode, proc.stderr, path


def _assert_built_or_refused(code: int, stderr: str, path: Path, tmp_path: Path, name: str) -> None:
    assert code in (0, 2), f"exit {code}: {stderr}"
    if code == 2:
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in stderr, stderr
        assert re.match(rf"^{re.escape(str(path))}:\d+: [a-z_]+(\.[a-z_]+)*: .*; expected ", lines[0]), stderr
        return
    manifest = json.loads((tmp_path / "gen" / name / "manifest.json").read_text())
    assert manifest["consistency"]["consistent"] is True, manifest["consistency"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CORPUS))
def test_corpus_builds_or_is_refused(tmp_path: Path, name: str) -> None:
    code, stderr, path = _build(tmp_path, name, spec_text(name, **CORPUS[name]))
    _assert_built_or_refused(code, stderr, path, tmp_path, name)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SIX_DIMENSIONS))
def test_six_dimensions_build_or_are_refused(tmp_path: Path, name: str) -> None:
    code, stderr, path = _build(tmp_path, name, spec_text(name, dimension=6, **SIX_DIMENSIONS[name]))
    _assert_built_or_refused(code, stderr, path, tmp_path, name)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(OVER_LIMITS))
def test_over_the_limits_is_refused_naming_the_field(tmp_path: Path, name: str) -> None:
    terms, field, says = OVER_LIMITS[name]
    code, stderr, path = _build(tmp_path, name, spec_text(name, **terms))
    assert code == 2, stderr
    assert stderr.startswith(f"{path}:") and f": {field}: " in stderr and says in stderr, stderr
    assert not (tmp_path / "gen" / name).exists()


def test_the_jacobian_ceiling_comes_from_the_environment(tmp_path: Path) -> None:
    import os

    path = EXAMPLES / "paper_triangle_midpoint.yaml"
    env = {**os.environ, "VIGEN_MAX_JACOBIAN_OPS": "100"}
    proc = run_vigen("build", str(path), "-o", str(tmp_path / "gen"), env=env, timeout=HANG_GUARD)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"{path}: discretization: the Newton matrix") and "at most 100" in proc.stderr


# ---------------------------------------------------------------- the verdict itself

WEIGHTS_1_1 = ("  step: 0.005\n  lagrangian: trapezoidal\n  force: {nodes: [0, 1], weights: [1, 1]}\n"
               "  allow_inconsistent: true\n")


@pytest.mark.parametrize("potential", [
    "dot(r, r)**64",                      # exact rationals, gradients 10**90 times the force
    "exp(3*dot(r, r))**6",               # intervals
    "exp(exp(dot(r, r)))",               # intervals whose sizes force more precision
    "sqrt(1 + dot(r, r))**63",           # fractional powers
    PROD40,
])
@pytest.mark.slow
def test_a_small_mismatch_next_to_a_huge_gradient_is_seen(potential: str) -> None:
    """The force rule counts the force twice; the potential's gradient dwarfs the force at
    the sample points, and the difference must still show (and be fitted exactly)."""
    spec = parse_spec_text(spec_text("mismatch", potential=potential, discretization=WEIGHTS_1_1), "spec.yaml")
    r = consistency_of(scheme_for(spec).system)
    assert not r.consistent
    assert r.scheme_equation.endswith(" - 2 sum_j w_ij (qdot_i - qdot_j)"), r.scheme_equation
    assert r.difference == "-sum_j w_ij (qdot_i - qdot_j) (right-hand sides)"
    assert (r.order, r.leading_power, r.scale) == (2, 1, "1")


def test_the_review_case_is_consistent_and_fitted() -> None:
    spec = parse_spec_text(spec_text("review", potential="dot(r, r)**64"), "spec.yaml")
    r = consistency_of(scheme_for(spec).system)
    assert r.consistent and r.difference == "0" and r.order == 2 and r.notes == ()
    assert r.scheme_equation == ("m qddot_i = -sum_j dV_ij/dq_i [V = dot(r, r)**64] - sum_j w_ij "
                                 "(qdot_i - qdot_j)")


def test_a_model_that_is_nowhere_real_is_refused() -> None:
    from vigen.errors import UserError

    spec = parse_spec_text(spec_text("nowhere", potential="sqrt(-1 - dot(r, r))"), "spec.yaml")
    with pytest.raises(UserError, match=r"^potential.expr: V_ij = sqrt\(-1 - dot\(r, r\)\): not real-valued"):
        consistency_of(scheme_for(spec).system)


# ------------------------------------------------------------ the series arithmetic

X, Y, Z = sp.symbols("x y z", real=True)
SERIES_CASES = [
    (X + H * Y + H**2 * Z) ** 7,
    1 / (X + H * Y + H**2 * Z) ** 3,
    sp.sqrt(X + H * Y) ** 5 / (1 + H * Z),
    (X + H * Y) ** sp.Rational(3, 4),
    sp.exp(X + H * Y + H**2 * Z),
    sp.log(X + H * Y + H**2 * Z),
    sp.sin(X + H * Y) * sp.cos(X - H * Z),
    sp.tanh(X + H * Y - H**2 * Z),
    sp.Abs(X + H * Y) + sp.sign(X - H),
    (sp.exp(H * Y) - 1) / H + (X + H * Y) ** -1,
]


@pytest.mark.parametrize("expr", SERIES_CASES, ids=[str(i) for i in range(len(SERIES_CASES))])
def test_truncated_series_agree_with_sympy(expr: sp.Expr) -> None:
    point = {X: Fraction(7, 5), Y: Fraction(-3, 4), Z: Fraction(2, 9)}
    cap = 5
    leaves = {s: cons._constant(v, cap) for s, v in point.items()}
    leaves[H] = cons._series(1, [Fraction(1)] + [Fraction(0)] * (cap - 2))
    ours = cons._Evaluator(leaves, cap)(expr)
    exact = sp.series(expr.xreplace({s: sp.Rational(v.numerator, v.denominator) for s, v in point.items()}),
                      H, 0, cap).removeO()
    for p in range(ours.low, min(ours.top, cap)):
        want = sp.N(exact.coeff(H, p), 60)
        got = ours.at(p)
        if isinstance(got, Fraction):
            assert sp.Rational(got.numerator, got.denominator) == exact.coeff(H, p), (p, got, want)
        else:  # an interval must contain the true value
            lo, hi = (sp.Float(str(cons._MP.make_mpf(e)), 60) for e in got._mpi_)
            assert lo - sp.Float("1e-50") <= want <= hi + sp.Float("1e-50"), (p, got, want)


# ---------------------------------------------------------------- bounded helpers


def test_expansion_size_bounds_without_expanding() -> None:
    r = sp.symbols("r0:6", real=True)
    big = sum(x**2 for x in r) ** 64                     # 10**7 monomials in six variables
    assert expansion_size(big) > 10**6
    assert expand_if_small(big) is big                  # not expanded
    small = (r[0] + r[1]) ** 3 * (r[0] - 1)
    assert expansion_size(small) >= len(sp.Add.make_args(sp.expand(small)))
    assert expand_if_small(small) == sp.expand(small)


def test_derivative_size_bounds_without_differentiating() -> None:
    x, y = sp.symbols("x y", real=True)
    for e in [x**3 * y + sp.sin(x * y), (x + y) ** 5 * sp.exp(x), sp.sqrt(1 + x**2) / (x + y), y**2]:
        assert derivative_size(e, x) >= sp.count_ops(sp.diff(e, x), visual=False), e
    assert derivative_size(y**2, x) == 0
    product = sp.Mul(*[x + k for k in range(1, 41)])
    hessian_row = sp.diff(product, x)  # 40 products of 39 factors
    assert derivative_size(hessian_row, x) > 50_000      # ... whose derivative is far larger


def test_kronecker_test_is_bounded() -> None:
    a, b = sp.symbols("a b", real=True)
    six = sp.symbols("s0:6", real=True)
    total = sum(six)
    # Equal, but only an expansion to 10**7 terms would show it: undecided, so not
    # Kronecker (always safe: the backends then solve with the full matrix).
    equal_but_big = (total**64, sp.Integer(0), sp.Integer(0), total**63 * six[0] + total**63 * sum(six[1:]))
    assert not _scalar_identity(equal_but_big, 2)
    assert _scalar_identity((3 * (a + 1) ** 2, sp.Integer(0), sp.Integer(0), 3 * a**2 + 6 * a + 3), 2)
    assert not _scalar_identity((a, sp.Integer(1), sp.Integer(0), a), 2)
    assert not _scalar_identity((a**2, sp.Integer(0), sp.Integer(0), b**2), 2)
