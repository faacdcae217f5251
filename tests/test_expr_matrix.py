"""Tests of the matrix kind of vigen.expr: R[a], R[a][b], mv, mtv, frob, tr."""

from __future__ import annotations

import re

import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vigen.errors import SpecError
from vigen.expr import FUNCTIONS, ExprLimits, parse_expression, validate_expression_text
from vigen.spec_model import Expression

LIMITS = ExprLimits()


def mat(prefix: str, dim: int) -> sympy.Matrix:
    return sympy.Matrix(dim, dim, lambda a, b: sympy.Symbol(f"{prefix}{a}{b}", real=True))


def vec(prefix: str, dim: int) -> sympy.Matrix:
    return sympy.Matrix(sympy.symbols(f"{prefix}0:{dim}", real=True))


def env(dim: int) -> tuple[dict[str, sympy.Matrix | sympy.Expr], dict[str, sympy.Symbol]]:
    variables: dict[str, sympy.Matrix | sympy.Expr] = {
        "R_i": mat("A", dim), "R_j": mat("B", dim), "b": vec("b", dim), "r": vec("r", dim),
        "m": sympy.Symbol("m", positive=True),
    }
    return variables, {"k": sympy.Symbol("k", positive=True)}


def parse(text: str, shape: str = "scalar", dim: int = 3,
          limits: ExprLimits = LIMITS) -> sympy.Expr | sympy.Matrix:
    variables, parameters = env(dim)
    return parse_expression(Expression(text, "potential.expr", 7), variables, parameters,
                            shape=shape, dim=dim, limits=limits)  # type: ignore[arg-type]


def error(text: str, shape: str = "scalar", dim: int = 3,
          limits: ExprLimits = LIMITS) -> str:
    with pytest.raises(SpecError) as info:
        parse(text, shape, dim, limits)
    err = info.value
    assert err.line == 7 and err.path == "potential.expr"
    assert "\n" not in str(err)
    return err.problem


def col(problem: str) -> int:
    m = re.search(r"column (\d+)", problem)
    assert m is not None, problem
    return int(m.group(1))


def same(a: sympy.Expr | sympy.Matrix, b: sympy.Expr | sympy.Matrix) -> bool:
    if isinstance(a, sympy.MatrixBase) or isinstance(b, sympy.MatrixBase):
        assert isinstance(a, sympy.MatrixBase) and isinstance(b, sympy.MatrixBase)
        return a.shape == b.shape and all(sympy.expand(x - y) == 0 for x, y in zip(a, b))
    return sympy.expand(a - b) == 0


# ------------------------------------------------------------------ building


A2 = mat("A", 2)
B2 = mat("B", 2)
b2 = vec("b", 2)
a00, a01, a10, a11 = A2[0, 0], A2[0, 1], A2[1, 0], A2[1, 1]
b00, b01, b10, b11 = B2[0, 0], B2[0, 1], B2[1, 0], B2[1, 1]
x0, x1 = b2[0], b2[1]


@pytest.mark.parametrize(("text", "shape", "expected"), [
    # written out by hand
    ("mv(R_i, b)", "vector", sympy.Matrix([a00 * x0 + a01 * x1, a10 * x0 + a11 * x1])),
    ("mtv(R_i, b)", "vector", sympy.Matrix([a00 * x0 + a10 * x1, a01 * x0 + a11 * x1])),
    ("frob(R_i, R_j)", "scalar", a00 * b00 + a01 * b01 + a10 * b10 + a11 * b11),
    ("tr(R_i)", "scalar", a00 + a11),
    ("R_i[0][1]", "scalar", a01),
    ("R_i[1][0]", "scalar", a10),
    ("R_i[1]", "vector", sympy.Matrix([a10, a11])),
    ("2*R_i[0] - b", "vector", sympy.Matrix([2 * a00 - x0, 2 * a01 - x1])),
])
def test_functions_2x2_by_hand(text: str, shape: str, expected: sympy.Expr | sympy.Matrix) -> None:
    got = parse(text, shape, dim=2)
    assert same(got, expected), (text, got)


def test_functions_3x3_against_sympy_matrices() -> None:
    A, B, x, r = mat("A", 3), mat("B", 3), vec("b", 3), vec("r", 3)
    assert same(parse("mv(R_i, b)", "vector"), A * x)
    assert same(parse("mtv(R_i, b)", "vector"), A.T * x)
    assert same(parse("frob(R_i, R_j)"), (A.T * B).trace())
    assert same(parse("frob(R_i, R_j)"), sum(A[a, c] * B[a, c] for a in range(3) for c in range(3)))
    assert same(parse("tr(R_i)"), A.trace())
    assert same(parse("tr(R_j)"), B[0, 0] + B[1, 1] + B[2, 2])
    assert same(parse("frob(R_i, R_i)"), sum(e**2 for e in A))
    # the mv result is a vector that the vector algebra takes on
    assert same(parse("mv(R_i, b) - 2*r", "vector"), A * x - 2 * r)
    assert same(parse("mv(R_j, mtv(R_i, b))", "vector"), B * (A.T * x))
    assert same(parse("norm(mv(R_i, b))"), sympy.sqrt((A * x).dot(A * x)))
    assert same(parse("mv(R_i, R_j[2])", "vector"), A * B[2, :].T)


def test_attitude_potentials() -> None:
    A, B, x, r = mat("A", 3), mat("B", 3), vec("b", 3), vec("r", 3)
    k = sympy.Symbol("k", positive=True)
    assert same(parse("k*(3 - frob(R_i, R_j))"), k * (3 - (A.T * B).trace()))
    bearing = parse("k*(1 - dot(mv(R_i, b), r)/norm(r))")
    assert same(bearing, k * (1 - (A * x).dot(r) / sympy.sqrt(r.dot(r))))
    # with identity matrices the alignment potential vanishes
    at_identity = parse("k*(3 - frob(R_i, R_j))").subs(
        {**dict(zip(A, sympy.eye(3))), **dict(zip(B, sympy.eye(3)))})
    assert at_identity == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_indexing_every_row_and_entry(dim: int) -> None:
    A = mat("A", dim)
    for a in range(dim):
        assert parse(f"R_i[{a}]", "vector", dim=dim) == A[a, :].T
        assert parse(f"(R_i)[{a}]", "vector", dim=dim) == A[a, :].T
        for c in range(dim):
            assert parse(f"R_i[{a}][{c}]", dim=dim) == A[a, c]
            assert parse(f"R_i[{a}][{c}]*m + k", dim=dim) == A[a, c] * sympy.Symbol("m", positive=True) \
                + sympy.Symbol("k", positive=True)
    assert parse("R_i[0][1]**2", dim=dim) == A[0, 1] ** 2


def test_result_types() -> None:
    assert isinstance(parse("mv(R_i, b)", "vector"), sympy.MatrixBase)
    assert parse("mv(R_i, b)", "vector").shape == (3, 1)
    assert parse("R_i[2]", "vector").shape == (3, 1)
    assert isinstance(parse("tr(R_i)"), sympy.Expr)


def test_variable_shapes() -> None:
    variables, parameters = env(3)
    # a 1 x 1 matrix in dimension 1 is a vector, as before
    got = parse_expression(Expression("q[0] + dot(q, q)", "p", 1), {"q": sympy.Matrix([[sympy.Symbol("z")]])},
                           {}, shape="scalar", dim=1)
    assert got == sympy.Symbol("z") + sympy.Symbol("z") ** 2
    for bad in (sympy.zeros(2, 3), sympy.zeros(3, 2), sympy.zeros(2, 2), sympy.zeros(1, 3)):
        with pytest.raises(ValueError, match="shape"):
            parse_expression(Expression("tr(R_i)", "p", 1), {**variables, "R_i": bad}, parameters,
                             shape="scalar", dim=3)


# ------------------------------------------------------------------ errors


MATRIX_TAIL = "take an entry R_i[a][b], a row R_i[a], or use mv, mtv, frob, tr"


@pytest.mark.parametrize(("text", "column", "fragments"), [
    # kinds of the arguments of the matrix functions
    ("mv(r, b)", 1, ["mv() at column 1", "expects a matrix", "argument 1 (column 4) is a vector"]),
    ("mv(R_i, R_j)", 1, ["mv()", "expects a vector", "argument 2 (column 9) is a 3 x 3 matrix"]),
    ("mv(R_i, k)", 1, ["mv()", "expects a vector", "argument 2 (column 9) is a scalar"]),
    ("mtv(k, b)", 1, ["mtv()", "expects a matrix", "argument 1 (column 5) is a scalar"]),
    ("mtv(R_i, R_i[0][0])", 1, ["mtv()", "expects a vector", "argument 2 (column 10) is a scalar"]),
    ("frob(R_i, r)", 1, ["frob()", "expects a matrix", "argument 2 (column 11) is a vector"]),
    ("frob(R_i[0], R_j)", 1, ["frob()", "expects a matrix", "argument 1 (column 6) is a vector"]),
    ("tr(r)", 1, ["tr()", "expects a matrix", "its argument (column 4) is a vector"]),
    ("k + tr(2)", 5, ["tr() at column 5", "expects a matrix", "(column 8) is a scalar"]),
    ("tr(R_i, R_j)", 1, ["takes 1 argument"]),
    ("mv(R_i)", 1, ["takes 2 arguments"]),
    ("frob(R_i, R_j, R_i)", 1, ["takes 2 arguments"]),
    # indices
    ("R_i[3]", 4, ["index 3", "out of range for a matrix of dimension 3", "valid: 0 to 2"]),
    ("R_i[0][3]", 7, ["index 3", "out of range for a matrix of dimension 3"]),
    ("R_i[10][0]", 4, ["out of range for a matrix of dimension 3"]),
    ("r[3]", 2, ["out of range for a vector of dimension 3"]),
    ("R_i[0][0][0]", 10, ["component of a scalar"]),
    # a matrix in arithmetic or another function
    ("R_i + R_j", 5, ["cannot add a matrix ('+' at column 5)", f"R_i at column 1 is a 3 x 3 matrix; {MATRIX_TAIL}"]),
    ("k + R_i", 3, ["cannot add a matrix", "R_i at column 5 is a 3 x 3 matrix"]),
    ("k - R_i", 3, ["cannot subtract a matrix", "R_i at column 5"]),
    ("R_i - k", 5, ["cannot subtract from a matrix", "R_i at column 1"]),
    ("k*R_i", 2, ["cannot multiply by a matrix ('*' at column 2)", "R_i at column 3 is a 3 x 3 matrix"]),
    ("R_i*b", 4, ["cannot multiply a matrix", "use mv"]),
    ("R_i*R_j", 4, ["cannot multiply a matrix"]),
    ("R_i/k", 4, ["cannot divide a matrix"]),
    ("k/R_i", 2, ["cannot divide by a matrix"]),
    ("R_i**2", 4, ["cannot raise a matrix to a power ('**' at column 4)", MATRIX_TAIL]),
    ("-R_i[0][0] - -R_i", 14, ["cannot negate a matrix ('-' at column 14)", "R_i at column 15"]),
    ("+R_i", 1, ["unary '+'", "R_i at column 2"]),
    ("sin(R_i)", 1, ["cannot pass a matrix to sin() at column 1", "R_i at column 5"]),
    ("sqrt(R_i)", 1, ["cannot pass a matrix to sqrt()"]),
    ("dot(R_i, b)", 1, ["cannot pass a matrix to dot()", "R_i at column 5", MATRIX_TAIL]),
    ("dot(b, R_i)", 1, ["cannot pass a matrix to dot()", "R_i at column 8"]),
    ("norm(R_j)", 1, ["cannot pass a matrix to norm()", "R_j at column 6 is a 3 x 3 matrix"]),
    # a matrix-valued expression
    ("R_i", 1, ["the expression is a matrix", f"R_i at column 1 is a 3 x 3 matrix; {MATRIX_TAIL}"]),
    ("((R_j))", 3, ["the expression is a matrix", "R_j at column 3"]),
])
def test_error_messages(text: str, column: int, fragments: list[str]) -> None:
    problem = error(text)
    for fragment in fragments:
        assert fragment in problem, problem
    assert col(problem) == column, problem


def test_matrix_result_is_an_error_for_both_shapes() -> None:
    for shape in ("scalar", "vector"):
        problem = error("(R_i)", shape=shape)
        assert "the expression is a matrix" in problem and "R_i at column 2" in problem
    assert "2 x 2 matrix" in error("R_j", dim=2)
    # a row is a vector, an entry a scalar: the shape check still applies
    assert "got a vector" in error("R_i[0]")
    assert "got a scalar" in error("R_i[0][0]", shape="vector")
    assert "got a scalar" in error("tr(R_i)", shape="vector")
    assert "got a vector" in error("mv(R_i, b)")


def test_out_of_range_in_dimension_two() -> None:
    assert "matrix of dimension 2 (valid: 0 to 1)" in error("R_i[2][0]", dim=2)
    assert "matrix of dimension 2" in error("R_i[1][2]", dim=2)


def test_unknown_function_lists_the_matrix_functions() -> None:
    assert {"mv", "mtv", "frob", "tr"} <= set(FUNCTIONS)
    problem = error("foo(R_i)")
    allowed = problem.split("expected one of: ")[1].split(", ")
    assert {"mv", "mtv", "frob", "tr", "dot", "norm"} <= set(allowed)
    assert "is a function" in error("tr + 1")


def test_digit_bounds_scale_with_the_dimension() -> None:
    limits = ExprLimits(max_digits=40)
    big = "1" * 15    # 15 digits per component: 3 components exceed 40, 2 do not
    for func in ("mv", "mtv"):
        text = f"{func}(R_i, {big}*b)[0]"
        problem = error(text, dim=3, limits=limits)
        assert "too large" in problem and col(problem) == 1, problem
        assert isinstance(parse(text, dim=2, limits=limits), sympy.Expr)
    # frob and tr only see names, which count nothing; they fold with the rest
    assert isinstance(parse(f"{big}*frob(R_i, R_j) + tr(R_i)", limits=limits), sympy.Expr)
    assert "too large" in error(f"({big}*tr(R_i))**3", limits=limits)


def test_no_eval_like_calls(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("eval-like function called")

    for name in ("eval", "exec", "compile"):
        monkeypatch.setattr(builtins, name, boom)
    monkeypatch.setattr(sympy, "sympify", boom)
    got = parse("k*(3 - frob(R_i, R_j)) + tr(R_i)*dot(mv(R_i, b), mtv(R_j, r))/norm(r) + R_i[0][2]")
    assert isinstance(got, sympy.Expr)


# ------------------------------------------------------------------ validation


NAMES = {"R_i", "R_j", "b", "r", "k"}


def validate(text: str, **kwargs: object) -> None:
    validate_expression_text(Expression(text, "p", 1), NAMES, limits=LIMITS, **kwargs)  # type: ignore[arg-type]


def validate_error(text: str, **kwargs: object) -> str:
    with pytest.raises(SpecError) as info:
        validate(text, **kwargs)
    return info.value.problem


KINDS = {"vector_names": {"b", "r"}, "matrix_names": {"R_i", "R_j"}, "dim": 3}


def test_validate_with_matrix_names() -> None:
    for good in ("k*(3 - frob(R_i, R_j))", "k*(1 - dot(mv(R_i, b), r)/norm(r))", "tr(R_i)",
                 "R_i[2][2]", "mtv(R_i, b)", "R_i[1] + r"):
        validate(good, **KINDS)
    assert "expects a matrix" in validate_error("tr(b)", **KINDS)
    assert "mv() at column 1 expects a vector as argument 2" in validate_error("mv(R_i, R_j)", **KINDS)
    assert "3 x 3 matrix" in validate_error("mv(R_i, R_j)", **KINDS)
    assert "cannot add a matrix" in validate_error("R_i + R_j", **KINDS)
    assert "cannot pass a matrix to dot()" in validate_error("dot(R_i, r)", **KINDS)
    assert "the expression is a matrix" in validate_error("R_i", **KINDS)
    assert "out of range for a matrix of dimension 3" in validate_error("R_i[0][3]", **KINDS)
    assert "use dot" in validate_error("b*r", **KINDS)     # the vector algebra as before
    # without dim: no index range, and matrices have no size in the message
    no_dim = {"vector_names": {"b", "r"}, "matrix_names": {"R_i", "R_j"}}
    validate("R_i[7][9]", **no_dim)
    problem = validate_error("R_i*k", **no_dim)
    assert "R_i at column 1 is a matrix; take an entry" in problem
    assert "argument 2 (column 9) is a matrix" in validate_error("mv(R_i, R_j)", **no_dim)


def test_validate_matrix_names_alone_makes_the_rest_scalars() -> None:
    validate("tr(R_i) + k", matrix_names={"R_i", "R_j"})
    assert "is a scalar" in validate_error("mv(R_i, b)", matrix_names={"R_i", "R_j"})
    assert "cannot multiply a matrix" in validate_error("R_i*2", matrix_names={"R_i"})
    with pytest.raises(ValueError, match="both vectors and matrices"):
        validate("k", vector_names={"R_i"}, matrix_names={"R_i"})


def test_validate_without_kinds_does_not_crash_on_matrix_functions() -> None:
    # kinds unknown: the checks that need a kind are skipped
    for text in ("mv(R_i, b)[0]", "mtv(r, b)[1] + k", "frob(b, r)", "tr(b)", "tr(R_i) + k",
                 "dot(R_i[0], r)", "R_i[0][1]*k", "R_i", "R_i + R_j", "dot(mv(R_i, b), r)"):
        validate(text)
        validate(text, dim=3)
    # what is an error for every kind still is
    assert "expects a matrix" in validate_error("tr(2)")
    assert "expects a vector" in validate_error("mv(R_i, 2)")
    assert "expects a matrix" in validate_error("frob(mv(R_i, b), R_j)")
    assert "component of a scalar" in validate_error("R_i[0][1][2]")
    assert "out of range" in validate_error("R_i[0][3]", dim=3)
    assert "cannot multiply two vectors" in validate_error("mv(R_i, b)*mtv(R_j, r)")
    assert "expects a scalar" in validate_error("sin(mv(R_i, b))")
    assert "takes 2 arguments" in validate_error("frob(R_i)")


# ------------------------------------------------------------------ fuzzing


LEAVES = ["R_i", "R_j", "b", "r", "k", "m", "2", "R_i[0]", "R_j[1][2]", "r[1]", "R_i[3]"]


@st.composite
def expressions(draw: st.DrawFn, depth: int = 0) -> str:
    if depth > 3 or draw(st.booleans()):
        return draw(st.sampled_from(LEAVES))
    form = draw(st.integers(0, 4))
    a = draw(expressions(depth + 1))
    if form == 0:
        func = draw(st.sampled_from(["mv", "mtv", "frob", "dot"]))
        return f"{func}({a}, {draw(expressions(depth + 1))})"
    if form == 1:
        return f"{draw(st.sampled_from(['tr', 'norm', 'sin']))}({a})"
    if form == 2:
        return f"({a} {draw(st.sampled_from(['+', '-', '*', '/']))} {draw(expressions(depth + 1))})"
    if form == 3:
        return f"-{a}"
    return f"{a}[{draw(st.integers(0, 3))}]"


@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(expressions())
def test_fuzz_only_spec_errors(text: str) -> None:
    for shape in ("scalar", "vector"):
        try:
            parse(text, shape=shape)
        except SpecError:
            pass
    for kwargs in ({}, KINDS):
        try:
            validate(text, **kwargs)
        except SpecError:
            pass
