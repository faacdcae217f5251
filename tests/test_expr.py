"""Tests of vigen.expr, the whitelist expression parser."""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigen.errors import SpecError
from vigen.expr import ExprLimits, parse_expression, validate_expression_text
from vigen.spec_model import Expression

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LIMITS = ExprLimits()


def vec(prefix: str, dim: int) -> sympy.Matrix:
    return sympy.Matrix(sympy.symbols(f"{prefix}0:{dim}", real=True))


def make_env(dim: int) -> tuple[dict[str, sympy.Matrix | sympy.Expr], dict[str, sympy.Symbol]]:
    q_i, q_j, v_i, v_j = vec("qi", dim), vec("qj", dim), vec("vi", dim), vec("vj", dim)
    variables: dict[str, sympy.Matrix | sympy.Expr] = {
        "r": q_i - q_j, "q_i": q_i, "q_j": q_j, "v_i": v_i, "v_j": v_j,
        "q": vec("q", dim), "v": vec("v", dim), "m": sympy.Symbol("m", positive=True),
    }
    parameters = {name: sympy.Symbol(name, positive=True) for name in ("c", "d", "k")}
    return variables, parameters


def parse(text: str, shape: str = "scalar", dim: int = 2,
          limits: ExprLimits = DEFAULT_LIMITS) -> sympy.Expr | sympy.Matrix:
    variables, parameters = make_env(dim)
    return parse_expression(Expression(text, "potential.expr", 7), variables, parameters,
                            shape=shape, dim=dim, limits=limits)  # type: ignore[arg-type]


def error(text: str, shape: str = "scalar", dim: int = 2,
          limits: ExprLimits = DEFAULT_LIMITS) -> SpecError:
    with pytest.raises(SpecError) as info:
        parse(text, shape, dim, limits)
    err = info.value
    assert err.line == 7 and err.path == "potential.expr" and err.file == "<spec>"
    assert "\n" not in str(err)
    return err


def numeric_equal(a: sympy.Expr | sympy.Matrix, b: sympy.Expr | sympy.Matrix,
                  trials: int = 5) -> bool:
    """a == b at random points (both scalar or both matrices of one shape)."""
    am = a if isinstance(a, sympy.MatrixBase) else sympy.Matrix([a])
    bm = b if isinstance(b, sympy.MatrixBase) else sympy.Matrix([b])
    if am.shape != bm.shape:
        return False
    symbols = sorted(am.free_symbols | bm.free_symbols, key=str)
    rng = random.Random(1234)
    for _ in range(trials):
        point = {s: sympy.Rational(rng.randint(1, 97), rng.randint(1, 13)) for s in symbols}
        for x, y in zip(am, bm, strict=True):
            xv = complex(sympy.N(x.subs(point), 30))
            yv = complex(sympy.N(y.subs(point), 30))
            if abs(xv - yv) > 1e-12 * (1 + abs(yv)):
                return False
    return True


# ------------------------------------------------------------------ correctness


@pytest.mark.parametrize("dim", [2, 3])
def test_distance_potential_example(dim: int) -> None:
    variables, p = make_env(dim)
    r = variables["r"]
    assert isinstance(r, sympy.MatrixBase)
    rr = (r.T * r)[0, 0]
    got = parse("(dot(r, r) - d**2)**2/4 + k/dot(r, r)", dim=dim)
    want = (rr - p["d"] ** 2) ** 2 / 4 + p["k"] / rr
    assert isinstance(got, sympy.Expr)
    assert sympy.simplify(got - want) == 0
    assert numeric_equal(got, want)


@pytest.mark.parametrize("dim", [2, 3])
def test_cubic_damping_force_example(dim: int) -> None:
    variables, p = make_env(dim)
    v_i, v_j = variables["v_i"], variables["v_j"]
    assert isinstance(v_i, sympy.MatrixBase) and isinstance(v_j, sympy.MatrixBase)
    dv = v_i - v_j
    want = -p["c"] * dv * (dv.T * dv)[0, 0]
    got = parse("-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)", shape="vector", dim=dim)
    assert isinstance(got, sympy.MatrixBase) and got.shape == (dim, 1)
    assert numeric_equal(got, want)
    assert (got - want).applyfunc(sympy.expand) == sympy.zeros(dim, 1)


@pytest.mark.parametrize(("text", "want"), [
    ("-d**2", lambda d, k, c: -(d ** 2)),
    ("(-d)**2", lambda d, k, c: d ** 2),
    ("(2**3)**2", lambda d, k, c: sympy.Integer(64)),
    ("d**-1", lambda d, k, c: 1 / d),
    ("d**-1/2", lambda d, k, c: 1 / (2 * d)),                # (d**-1)/2, as in Python
    ("d**(-3/2)", lambda d, k, c: d ** sympy.Rational(-3, 2)),
    ("d**0.5", lambda d, k, c: sympy.sqrt(d)),
    ("d**(1/2)", lambda d, k, c: sympy.sqrt(d)),
    ("1 + 2*3", lambda d, k, c: sympy.Integer(7)),
    ("(1 + 2)*3", lambda d, k, c: sympy.Integer(9)),
    ("d - k - c", lambda d, k, c: d - k - c),               # left-associative
    ("d/k/c", lambda d, k, c: d / (k * c)),
    ("d/k*c", lambda d, k, c: d * c / k),
    ("- -d", lambda d, k, c: d),
    ("+d", lambda d, k, c: d),
    ("-d*k", lambda d, k, c: -d * k),
    ("2*-d", lambda d, k, c: -2 * d),
    ("1e-3*d", lambda d, k, c: d / 1000),
    ("1.5E+2 + .25 + 3.", lambda d, k, c: sympy.Rational(6130, 40)),
    ("pi*d", lambda d, k, c: sympy.pi * d),
    ("sqrt(d) + exp(k) - log(c)", lambda d, k, c: sympy.sqrt(d) + sympy.exp(k) - sympy.log(c)),
    ("sin(d)*cos(k) + tanh(c)", lambda d, k, c: sympy.sin(d) * sympy.cos(k) + sympy.tanh(c)),
    ("d**0", lambda d, k, c: sympy.Integer(1)),
    ("d**64 + d**-64", lambda d, k, c: d ** 64 + d ** -64),
])
def test_scalar_arithmetic(text: str, want: object) -> None:
    _, p = make_env(2)
    expected = want(p["d"], p["k"], p["c"])  # type: ignore[operator]
    got = parse(text)
    assert numeric_equal(got, expected), (text, got, expected)


def test_numbers_are_exact_rationals() -> None:
    got = parse("0.1 + 1e-3 + 2.5e1")
    assert got == sympy.Rational(1, 10) + sympy.Rational(1, 1000) + 25
    assert isinstance(got, sympy.Rational)
    assert parse("3") == sympy.Integer(3) and isinstance(parse("3"), sympy.Integer)


@pytest.mark.parametrize("dim", [2, 3])
def test_components_norm_and_vector_ops(dim: int) -> None:
    variables, p = make_env(dim)
    r, q_i, q_j, v = variables["r"], variables["q_i"], variables["q_j"], variables["v"]
    assert isinstance(r, sympy.MatrixBase) and isinstance(v, sympy.MatrixBase)
    assert isinstance(q_i, sympy.MatrixBase) and isinstance(q_j, sympy.MatrixBase)
    for k in range(dim):
        assert sympy.expand(parse(f"r[{k}]", dim=dim) - r[k]) == 0
        assert sympy.expand(parse(f"(q_i - q_j)[{k}]", dim=dim) - r[k]) == 0
    assert numeric_equal(parse("norm(r)", dim=dim), sympy.sqrt(sum(x ** 2 for x in r)))
    assert numeric_equal(parse("dot(q_i, v)", dim=dim), (q_i.T * v)[0, 0])
    cases = {
        "q_i - q_j": r,
        "r + v": r + v,
        "-r": -r,
        "2*r": 2 * r,
        "r*2": 2 * r,
        "r/d": r / p["d"],
        "d*r/k - v*3": p["d"] * r / p["k"] - 3 * v,
        "r*d*k": r * p["d"] * p["k"],
        "r[0]*v": r[0] * v,
        "r/norm(r)**3": r / sympy.sqrt(sum(x ** 2 for x in r)) ** 3,
        "(r)": r,
    }
    for text, want in cases.items():
        got = parse(text, shape="vector", dim=dim)
        assert isinstance(got, sympy.Matrix) and got.shape == (dim, 1), text
        assert numeric_equal(got, want), text


def test_scalar_variable_and_whitespace() -> None:
    variables, _ = make_env(2)
    v = variables["v"]
    assert isinstance(v, sympy.MatrixBase)
    got = parse("m * dot(v, v) / 2\n\t+ 0")
    assert numeric_equal(got, variables["m"] * (v[0] ** 2 + v[1] ** 2) / 2)


@pytest.mark.slow
def test_deterministic_across_hash_seeds() -> None:
    code = (
        "import sympy\n"
        "from vigen.expr import parse_expression\n"
        "from vigen.spec_model import Expression\n"
        "r = sympy.Matrix(sympy.symbols('r0:3'))\n"
        "v = sympy.Matrix(sympy.symbols('v0:3'))\n"
        "p = {n: sympy.Symbol(n) for n in ('d', 'k', 'c')}\n"
        "e = Expression('(dot(r, r) - d**2)**2/4 + k/dot(r, r) + c*sin(r[0])*norm(v)'"
        ", 'p', 1)\n"
        "print(sympy.srepr(parse_expression(e, {'r': r, 'v': v}, p, shape='scalar', dim=3)))\n"
        "f = Expression('-c*(v - r)*dot(v - r, v - r) + k*r/d', 'p', 1)\n"
        "print(sympy.srepr(parse_expression(f, {'r': r, 'v': v}, p, shape='vector', dim=3)))\n"
    )
    outputs = set()
    for seed in ("0", "1", "12345"):
        env = dict(os.environ, PYTHONHASHSEED=seed, PYTHONPATH=str(ROOT))
        out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                             capture_output=True, text=True).stdout
        outputs.add(out)
    assert len(outputs) == 1


def test_same_text_same_structure() -> None:
    a = parse("(dot(r, r) - d**2)**2/4 + k/dot(r, r)")
    b = parse("(dot(r, r) - d**2)**2/4 + k/dot(r, r)")
    assert sympy.srepr(a) == sympy.srepr(b)


# ------------------------------------------------------------------------ errors


def col(err: SpecError) -> int:
    m = re.search(r"column (\d+)", err.problem)
    assert m is not None, err.problem
    return int(m.group(1))


@pytest.mark.parametrize(("text", "column", "fragment"), [
    ("1 + os", 5, "unknown name 'os'"),
    ("d @ 2", 3, "unexpected '@'"),
    ("d ^ 2", 3, "use **"),
    ("r.T", 2, "attribute access"),
    ("d + 'a'", 5, "strings are not allowed"),
    ('"abc"', 1, "strings are not allowed"),
    ("`d`", 1, "strings are not allowed"),
    ("lambda: 1", 1, "'lambda'"),
    ("d if k else c", 3, "'if'"),
    ("__import__('os')", 1, "'__import__' at column 1 is not allowed"),
    ("d; k", 2, "';'"),
    ("d = 1", 3, "'='"),
    ("d == 1", 3, "'='"),
    ("d, k", 2, "unexpected ','"),
    ("(d, k)", 3, "unexpected ','"),
    ("[d]", 1, "unexpected '['"),
    ("{d}", 1, "unexpected '{'"),
    ("d]", 2, "unexpected ']'"),
    ("d)", 2, "unmatched ')'"),
    ("(d", 1, "missing ')'"),
    ("sqrt(d", 5, "missing ')'"),
    ("d +", 4, "unexpected end"),
    ("d k", 3, "unexpected 'k'"),
    ("2d", 1, "malformed number"),
    ("1.2.3", 1, "malformed number"),
    ("1_000", 1, "malformed number"),
    ("d\u0430", 2, "non-ASCII character U+0430"),   # Cyrillic a
    ("\uff44", 1, "non-ASCII"),                    # fullwidth d
    ("d\u00a0+ k", 2, "non-ASCII"),                # no-break space
    ("d\x00", 2, "U+0000"),
    ("d // k", 4, "unexpected '/'"),
    ("d % k", 3, "unexpected '%'"),
    ("foo(d)", 1, "unknown function 'foo'"),
    ("eval(d)", 1, "unknown function 'eval'"),
    ("r(0)", 1, "'r' at column 1 is not a function"),
    ("sqrt", 1, "is a function"),
    ("dot(r)", 1, "takes 2 arguments"),
    ("sqrt(d, k)", 1, "takes 1 argument"),
    ("dot(r, r,)", 10, "unexpected ')'"),
    ("d**k", 4, "must be a constant number"),
    ("d**(1 + 1)", 4, "must be a constant number"),
    ("d**1000", 4, "too large"),
    ("d**-65", 4, "too large"),
    ("d**(1/100)", 4, "denominator"),
    ("d**0.001", 4, "denominator"),
    ("2**2**d", 7, "must be a constant number"),
    ("2**3**2", 4, "exponent '3**2'"),        # right-associative: 2**(3**2)
    ("r[-1]", 3, "non-negative integer literal"),
    ("r[0.5]", 3, "non-negative integer literal"),
    ("r[k]", 3, "non-negative integer literal"),
    ("r[2]", 2, "out of range"),
    ("r[10]", 2, "out of range"),
    ("d[0]", 2, "component of a scalar"),
    ("r[0][0]", 5, "component of a scalar"),
    ("r[0", 2, "missing ']'"),
    ("1/0", 2, "division by zero"),
    ("d/(k - k)", 2, "division by zero"),
    ("0**-1", 2, "zero raised to a negative power"),
    ("log(0)", 1, "log(0)"),
    ("1" * 41, 1, "too many digits"),
    ("1e51", 1, "too large an exponent"),
    ("1e-999999999999", 1, "too large an exponent"),
    ("r*r", 2, "use dot(a, b)"),
    ("r**2", 2, "use dot(a, b)"),
    ("d + r", 3, "cannot add a scalar and a vector"),
    ("r - d", 3, "cannot subtract a scalar and a vector"),
    ("d/r", 2, "cannot divide by a vector"),
    ("sqrt(r)", 1, "expects a scalar"),
    ("exp(r)", 1, "expects a scalar"),
    ("dot(r, d)", 1, "argument 2 (column 8) is a scalar"),
    ("norm(d)", 1, "is a scalar"),
])
def test_error_messages_and_columns(text: str, column: int, fragment: str) -> None:
    err = error(text)
    assert fragment in err.problem, err.problem
    assert col(err) == column, err.problem


def test_unknown_name_lists_allowed_names() -> None:
    err = error("(dot(r, r) - d**2) + os")
    assert err.problem.startswith("unknown name 'os' at column 22; expected one of: ")
    allowed = err.problem.split("expected one of: ")[1].split(", ")
    assert allowed == sorted(allowed)
    assert {"c", "d", "k", "r", "q_i", "q_j", "v_i", "v_j", "m", "pi"} <= set(allowed)
    assert str(err).startswith("<spec>:7: potential.expr: unknown name 'os'")


def test_file_keyword() -> None:
    variables, parameters = make_env(2)
    with pytest.raises(SpecError) as info:
        parse_expression(Expression("os", "force.expr", None), variables, parameters,
                         shape="scalar", dim=2, file="model.yaml")
    assert info.value.file == "model.yaml" and info.value.line is None
    assert str(info.value).startswith("model.yaml: force.expr: unknown name 'os'")


def test_shape_mismatch() -> None:
    assert "expected a scalar expression, got a vector" in error("r").problem
    assert "expected a vector (2 components) expression, got a scalar" in \
        error("d", shape="vector").problem


def test_empty_and_blank() -> None:
    assert "empty expression" in error("").problem
    assert "empty expression" in error("  \n ").problem


def test_limits() -> None:
    assert "too long" in error("d+" * 1000 + "d").problem
    assert "nested too deeply" in error("(" * 51 + "d" + ")" * 51).problem
    parse("(" * 49 + "d" + ")" * 49)
    small = ExprLimits(max_tokens=10)
    assert "too many tokens" in error("d+d+d+d+d+d", limits=small).problem
    parse("d+d+d+d+d", limits=small)
    assert "nested too deeply" in error("-" * 60 + "d").problem
    assert "nested too deeply" in error("d" + "**1" * 60).problem
    assert "nested too deeply" in error("sqrt(" * 60 + "d" + ")" * 60).problem
    with pytest.raises(ValueError):
        ExprLimits(max_depth=0)


def test_parameter_clash_and_caller_errors() -> None:
    r = sympy.Matrix(sympy.symbols("r0:2"))
    with pytest.raises(SpecError, match="same name as a variable"):
        parse_expression(Expression("r", "p", 1), {"r": r}, {"r": sympy.Symbol("r")},
                         shape="vector", dim=2)
    with pytest.raises(ValueError):
        parse_expression(Expression("r", "p", 1), {"r": r}, {}, shape="vector", dim=3)
    with pytest.raises(ValueError):
        parse_expression(Expression("r", "p", 1), {"r": r}, {}, shape="vector", dim=0)


# ------------------------------------------------------------------- hostile input


HOSTILE = [
    "__import__('os').system('x')",
    "__import__",
    "().__class__",
    "().__class__.__bases__[0].__subclasses__()",
    "eval(\"1\")",
    "exec('import os')",
    "open('/etc/passwd')",
    "os.system('rm -rf /')",
    "globals()",
    "9**9**9**9",
    "9**(9**9)",
    "(9**9)**9**9",
    "d**1000",
    "d**10**10",
    "2**64**64",
    "((((((1e40**64)**64)**64)**64)**64)**64)",
    "(1e40**64)**64",
    "exp(log(2)*1e30)",
    "exp(1e30*log(d))",
    "exp(log(3)*64)*exp(log(3)*64)*exp(log(3)*64)**64",
    "(" * 1000 + "d" + ")" * 1000,
    "d" + "+d" * 5000,
    "1" * 10_000,
    "\"abc\"",
    "'abc'",
    "lambda: 1",
    "lambda x: x",
    "[x for x in ()]",
    "r.T",
    "d.real",
    "d.__class__",
    "d\u0430",
    "\u0440",               # Cyrillic er, looks like p
    "\u2212d",             # minus sign
    "d\u2217k",            # asterisk operator
    "\u0455qrt(d)",         # Cyrillic dze, looks like s
    "d\u200b",             # zero-width space
    "d #comment",
    "d\\\nk",
    "f'{d}'",
    "b'x'",
    "d if d else k",
    "not d",
    "d and k",
    "d := 1",
    "d; import os",
    "@d",
    "$d",
    "1j",
    "0x10",
    "1e99999999999999999999999999999999999",
    "1" + "0" * 4000,
    "{}",
    "d[::-1]",
    "r[0:1]",
    "r[()]",
    "*r",
    "**r",
    "d**",
    "sqrt()",
    "dot(,)",
]


# caught only when SymPy objects are built (they need the value of the argument)
BUILD_ONLY = {"exp(log(2)*1e30)", "exp(1e30*log(d))"}


@pytest.mark.parametrize("text", HOSTILE)
def test_hostile_corpus_rejected_quickly(text: str) -> None:
    start = time.perf_counter()
    with pytest.raises(SpecError):
        parse(text)
    if text not in BUILD_ONLY:
        with pytest.raises(SpecError):
            validate_expression_text(Expression(text, "p", 1), {"d", "k", "r"})
    assert time.perf_counter() - start < 1.0


def test_ten_kilobyte_string() -> None:
    text = "d*" * 5000 + "d"
    start = time.perf_counter()
    assert "too long" in error(text).problem
    assert time.perf_counter() - start < 0.1


def test_deep_parentheses_with_raised_length_limit() -> None:
    limits = ExprLimits(max_length=10_000, max_tokens=10_000)
    err = error("(" * 1000 + "d" + ")" * 1000, limits=limits)
    assert "nested too deeply" in err.problem and col(err) == 51
    # a huge depth limit must still give a SpecError, not a RecursionError
    deep = ExprLimits(max_length=100_000, max_depth=100_000, max_tokens=100_000)
    with pytest.raises(SpecError):
        parse("(" * 20_000 + "d" + ")" * 20_000, limits=deep)


def test_big_numbers_are_bounded() -> None:
    start = time.perf_counter()
    big = [str(random.Random(i).randrange(10**38, 10**39) | 1) for i in range(40)]
    # products of many long numbers under roots would make SymPy test huge numbers
    # for perfect powers; the shared root budget rejects them
    assert "roots" in error("*".join(f"sqrt({b})" for b in big[:10])).problem
    assert "digits" in error(f"(({big[0]})**64)**2").problem
    assert "exponent" in error(f"exp(log({big[0]})*100)").problem
    assert time.perf_counter() - start < 2.0
    # ... while moderate ones are fine
    assert parse(f"sqrt({big[0]})") == sympy.sqrt(sympy.Integer(big[0]))
    assert parse("2**64") == 2 ** 64


def test_fuzz_corpus_with_real_eval_not_called(monkeypatch: pytest.MonkeyPatch) -> None:
    """The parser never calls sympify/eval: make them explode and parse anyway."""
    import builtins

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("eval-like function called")

    monkeypatch.setattr(builtins, "eval", boom)
    monkeypatch.setattr(builtins, "exec", boom)
    monkeypatch.setattr(builtins, "compile", boom)
    monkeypatch.setattr(sympy, "sympify", boom)
    monkeypatch.setattr(sympy, "parse_expr", boom, raising=False)
    got = parse("(dot(r, r) - d**2)**2/4 + k/dot(r, r) + sin(r[0])*norm(v)")
    assert isinstance(got, sympy.Expr)
    with pytest.raises(SpecError):
        parse("__import__('os')")


# ------------------------------------------------------------------ validation


def test_validate_expression_text() -> None:
    names = {"d", "k", "r", "q_i", "q_j"}
    validate_expression_text(Expression("(dot(r, r) - d**2)**2/4 + k/dot(r, r)", "p", 1),
                             names, file="s.yaml", limits=ExprLimits())
    with pytest.raises(SpecError) as info:
        validate_expression_text(Expression("d + os", "potential.expr", 4), names,
                                 file="s.yaml", limits=ExprLimits())
    assert str(info.value) == ("s.yaml:4: potential.expr: unknown name 'os' at column 5; "
                               "expected one of: d, k, pi, q_i, q_j, r")
    for bad in ("d**k", "9**9**9**9", "d^2", "r.T", "2[0]", "foo(d)", "dot(d)"):
        with pytest.raises(SpecError):
            validate_expression_text(Expression(bad, "p", 1), names)
    # shapes are only checked when the vector names are given
    validate_expression_text(Expression("r*r", "p", 1), names)
    with pytest.raises(SpecError, match="use dot"):
        validate_expression_text(Expression("r*r", "p", 1), names,
                                 vector_names={"r", "q_i", "q_j"})
    with pytest.raises(SpecError, match="out of range"):
        validate_expression_text(Expression("r[3]", "p", 1), names,
                                 vector_names={"r"}, dim=3)


# ------------------------------------------------------------------------ fuzzing


ALPHABET = list("rdkqvij_0123456789.eE+-*/^()[], \t\n'\"@;=:`{}#!~<>%&|\\") + [
    "**", "dot(", "norm(", "sqrt(", "exp(", "log(", "sin(", "cos(", "tanh(", "pi",
    "r[0]", "r[1]", "r[2]", "q_i", "v_j", "__", "lambda", ".__class__", "9**9",
    "\u0430", "\u2212", "\u00e9", "\U0001d41d", "\x00", "1e40", "1e-40",
]


@settings(max_examples=400, deadline=1000, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(ALPHABET), max_size=60).map("".join))
def test_fuzz_random_text_only_raises_spec_error(text: str) -> None:
    for shape in ("scalar", "vector"):
        try:
            parse(text, shape=shape, dim=3)
        except SpecError:
            pass
    try:
        validate_expression_text(Expression(text, "p", 1), {"r", "d", "k", "q_i", "v_j"})
    except SpecError:
        pass


@st.composite
def expressions(draw: st.DrawFn, depth: int = 0) -> str:
    """Syntactically plausible expressions, to get past the tokenizer more often."""
    leaves = ["d", "k", "c", "m", "r", "v", "r[0]", "v[1]", "2", "0", "0.5", "1e-3",
              "pi", "123456789012345678901234567890"]
    if depth > 4 or draw(st.integers(0, 3)) == 0:
        return draw(st.sampled_from(leaves))
    kind = draw(st.integers(0, 4))
    a = draw(expressions(depth + 1))
    if kind == 0:
        b = draw(expressions(depth + 1))
        return f"({a} {draw(st.sampled_from(['+', '-', '*', '/']))} {b})"
    if kind == 1:
        e = draw(st.sampled_from(["2", "-1", "(1/2)", "(-3/2)", "64", "65", "k", "0"]))
        return f"{a}**{e}"
    if kind == 2:
        f = draw(st.sampled_from(["sqrt", "exp", "log", "sin", "cos", "tanh", "norm"]))
        return f"{f}({a})"
    if kind == 3:
        b = draw(expressions(depth + 1))
        return f"dot({a}, {b})"
    return f"-{a}"


@pytest.mark.slow
@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(expressions(), st.sampled_from(["scalar", "vector"]), st.sampled_from([2, 3]))
def test_fuzz_grammar_only_raises_spec_error(text: str, shape: str, dim: int) -> None:
    try:
        got = parse(text, shape=shape, dim=dim)
    except SpecError:
        return
    if shape == "scalar":
        assert isinstance(got, sympy.Expr)
    else:
        assert isinstance(got, sympy.Matrix) and got.shape == (dim, 1)
