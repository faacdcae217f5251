"""A whitelist parser for the model expressions users write in a spec.

Spec files are untrusted input, so expressions are never handed to ``eval``,
``exec``, ``sympify``, ``parse_expr`` or Python's ``ast``/``compile``. Instead the
text goes through a small tokenizer and a recursive-descent parser of its own that
knows only this grammar::

    expr    := term (('+' | '-') term)*
    term    := unary (('*' | '/') unary)*
    unary   := ('+' | '-') unary | power
    power   := postfix ('**' unary)?            # right-associative; -x**2 = -(x**2)
    postfix := atom ('[' INTEGER ']')*
    atom    := NUMBER | NAME | NAME '(' expr (',' expr)* ')' | '(' expr ')'

Names are the variables and parameters handed in by the caller, the constant ``pi``
and the functions ``dot``, ``norm``, ``sqrt``, ``exp``, ``log``, ``sin``, ``cos``,
``tanh``, ``mv``, ``mtv``, ``frob`` and ``tr``; nothing else is recognised.

A value is a scalar, a vector of ``dim`` components or a square ``dim`` x ``dim``
matrix (a variable such as a rotation matrix ``R_i``). ``r[a]`` is a component of a
vector, ``R[a]`` a row of a matrix (a vector) and ``R[a][b]`` an entry. A matrix is
only usable through indexing and the matrix functions ``mv(A, x)`` = A x and
``mtv(A, x)`` = A^T x (vectors), ``frob(A, B)`` = sum_ab A_ab B_ab = tr(A^T B) and
``tr(A)`` (scalars); it cannot be added, multiplied, negated, raised to a power, passed
to another function or be the value of the whole expression.

The parser builds a small tree of its own, checks every limit of :class:`ExprLimits`
and the scalar/vector/matrix algebra on it, and only then
constructs SymPy objects, so SymPy never sees an exponent it could blow up on
(``9**9**9**9`` is rejected before anything is computed). Numbers become exact
rationals (via :class:`fractions.Fraction` of the literal text), which makes the
result deterministic.

Every problem raises :class:`vigen.errors.SpecError` naming the offending token and
its 1-based column in the expression text.
"""

from __future__ import annotations

import keyword
import re
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal, NoReturn, TypeAlias, cast

import sympy

from .errors import SpecError
from .limits import Limits, limits_from_env
from .spec_model import Expression

__all__ = [
    "FUNCTIONS",
    "ExprLimits",
    "derivative_size",
    "expand_if_small",
    "expansion_size",
    "parse_expression",
    "validate_expression_text",
]


@dataclass(frozen=True)
class ExprLimits:
    """Bounds on an expression, all checked before any SymPy object is built.

    ``max_digits`` bounds an estimate (an upper bound) of the decimal digits of any
    number SymPy could form by folding the constants of the expression, and
    ``max_root_digits`` the same estimate for the base of a fractional power
    (``sqrt``, ``norm``, ``x**(1/2)``): SymPy tests such numbers for perfect powers,
    which is slow for long numbers.
    """

    max_length: int = 2000          # characters of text
    max_depth: int = 50             # nesting of parentheses, calls, unary signs, powers
    max_tokens: int = 2000
    max_exponent: int = 64          # |p| and q of a constant exponent p/q after '**'
    max_literal_digits: int = 40    # digits of a numeric literal's mantissa
    max_literal_exponent: int = 50  # |e| of the decimal exponent in 1.5e-3
    max_digits: int = 4000
    max_root_digits: int = 200

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ExprLimits.{name} must be a positive integer, got {value!r}")

    @classmethod
    def from_limits(cls, limits: Limits) -> ExprLimits:
        """The expression limits of :class:`vigen.limits.Limits` (length, depth, exponent);
        a longer text also gets as many tokens."""
        return cls(max_length=limits.expression_length, max_depth=limits.expression_depth,
                   max_exponent=limits.exponent,
                   max_tokens=max(cls.max_tokens, limits.expression_length))

    @classmethod
    def from_env(cls) -> ExprLimits:
        """:meth:`from_limits` of :func:`vigen.limits.limits_from_env` (``VIGEN_MAX_*``)."""
        return cls.from_limits(limits_from_env())


#: The functions an expression may call, with their number of arguments.
FUNCTIONS: Mapping[str, int] = {
    "cos": 1,
    "dot": 2,
    "exp": 1,
    "frob": 2,
    "log": 1,
    "mtv": 2,
    "mv": 2,
    "norm": 1,
    "sin": 1,
    "sqrt": 1,
    "tanh": 1,
    "tr": 1,
}
_SCALAR_FUNCTIONS = ("cos", "exp", "log", "sin", "sqrt", "tanh")
_CONSTANTS = ("pi",)

Kind = Literal["scalar", "vector", "matrix", "unknown"]
VectorValue: TypeAlias = "tuple[sympy.Expr, ...]"            # a vector: its components
MatrixValue: TypeAlias = "tuple[tuple[sympy.Expr, ...], ...]"  # a square matrix: its rows
Value: TypeAlias = "sympy.Expr | VectorValue | MatrixValue"

#: The matrix functions and the kind each of their arguments must have.
_MATRIX_FUNCTIONS: Mapping[str, tuple[Kind, ...]] = {
    "frob": ("matrix", "matrix"),
    "mtv": ("matrix", "vector"),
    "mv": ("matrix", "vector"),
    "tr": ("matrix",),
}


# --------------------------------------------------------------------------- errors


class _Where:
    """Where an expression came from; turns a problem text into a SpecError."""

    def __init__(self, expr: Expression, file: str) -> None:
        self.file = file
        self.line = expr.line
        self.path = expr.path

    def fail(self, problem: str) -> NoReturn:
        if not _SAYS_EXPECTED.search(problem):  # every message ends in what was expected
            problem = f"{problem}; expected {_GRAMMAR_HINT}"
        raise SpecError(self.file, self.line, self.path, problem)


_SAYS_EXPECTED = re.compile(r"(?<!un)expected\b")
_GRAMMAR_HINT = ("an expression of numbers, names, + - * / **, parentheses, [k] components (and "
                 "[a][b] matrix entries) and the functions " + ", ".join(sorted(FUNCTIONS)))


def _show(text: str, limit: int = 24) -> str:
    """A token quoted for a message, shortened when long."""
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


# ------------------------------------------------------------------------ tokenizer


@dataclass(frozen=True)
class _Token:
    kind: Literal["num", "name", "op", "end"]
    text: str
    col: int   # 1-based column of the first character


_NUMBER = re.compile(r"(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_WHITESPACE = " \t\r\n"
_SINGLE_OPS = "+-*/()[],"
_QUOTES = "'\"`"


def _tokenize(text: str, where: _Where, limits: ExprLimits) -> list[_Token]:
    tokens: list[_Token] = []
    i = 0
    n = len(text)
    while i < n:
        c = text[i]
        col = i + 1
        if c in _WHITESPACE:
            i += 1
            continue
        if len(tokens) >= limits.max_tokens:
            where.fail(f"expression has too many tokens (more than {limits.max_tokens}) "
                       f"at column {col}")
        if ord(c) > 127:
            where.fail(f"non-ASCII character U+{ord(c):04X} at column {col} is not allowed "
                       "(expressions use plain ASCII letters, digits and operators)")
        if c.isdigit() or (c == "." and i + 1 < n and text[i + 1].isdigit()):
            m = _NUMBER.match(text, i)
            assert m is not None
            end = m.end()
            if end < n and (text[end].isalnum() or text[end] in "_."):
                j = end
                while j < n and (text[j].isalnum() or text[j] in "_."):
                    j += 1
                where.fail(f"malformed number {_show(text[i:j])} at column {col}")
            tokens.append(_Token("num", m.group(), col))
            i = end
            continue
        if c.isalpha() or c == "_":
            m = _NAME.match(text, i)
            assert m is not None
            word = m.group()
            if word.startswith("__"):
                where.fail(f"{_show(word)} at column {col} is not allowed "
                           "(names starting with '__' are reserved)")
            if keyword.iskeyword(word) or keyword.issoftkeyword(word):
                where.fail(f"{_show(word)} at column {col} is not allowed "
                           "(it is a reserved word)")
            tokens.append(_Token("name", word, col))
            i = m.end()
            continue
        if c == "*" and text.startswith("**", i):
            tokens.append(_Token("op", "**", col))
            i += 2
            continue
        if c in _SINGLE_OPS:
            tokens.append(_Token("op", c, col))
            i += 1
            continue
        if c == "^":
            where.fail(f"'^' at column {col} is not allowed; use ** for powers")
        if c == ".":
            if tokens and (tokens[-1].kind == "name" or tokens[-1].text in (")", "]")):
                where.fail(f"attribute access ('.' at column {col}) is not allowed")
            where.fail(f"unexpected '.' at column {col}")
        if c in _QUOTES:
            where.fail(f"strings are not allowed ({c!r} at column {col})")
        if c in ";=":
            where.fail(f"{c!r} at column {col} is not allowed")
        if c.isprintable():
            where.fail(f"unexpected {c!r} at column {col}")
        where.fail(f"unexpected character U+{ord(c):04X} at column {col}")
    tokens.append(_Token("end", "", n + 1))
    return tokens


# ----------------------------------------------------------------------- syntax tree


@dataclass(frozen=True)
class _Num:
    value: Fraction
    col: int


@dataclass(frozen=True)
class _Name:
    name: str
    col: int


@dataclass(frozen=True)
class _Unary:
    op: str          # '+' or '-'
    operand: _Node
    col: int


@dataclass(frozen=True)
class _Chain:
    """``a op b op c ...`` of one precedence level: '+'/'-' or '*'/'/'.

    The first item's operator is '+' (sums) or '*' (products) and its column that of
    the first operand; keeping chains flat keeps the tree shallow.
    """

    kind: Literal["sum", "product"]
    items: tuple[tuple[str, int, _Node], ...]   # (operator, operator column, operand)


@dataclass(frozen=True)
class _Pow:
    base: _Node
    exponent: Fraction
    col: int         # column of '**'


@dataclass(frozen=True)
class _Call:
    func: str
    args: tuple[_Node, ...]
    col: int


@dataclass(frozen=True)
class _Index:
    base: _Node
    index: int
    col: int         # column of '['


_Node: TypeAlias = "_Num | _Name | _Unary | _Chain | _Pow | _Call | _Index"


def _first_col(node: _Node) -> int:
    if isinstance(node, _Chain):
        return node.items[0][1]
    if isinstance(node, (_Pow, _Index)):
        return _first_col(node.base)
    return node.col


# --------------------------------------------------------------------------- parser


class _Parser:
    def __init__(self, text: str, tokens: list[_Token], where: _Where,
                 limits: ExprLimits) -> None:
        self.text = text
        self.tokens = tokens
        self.pos = 0
        self.where = where
        self.limits = limits
        self.depth = 0

    # helpers
    def peek(self) -> _Token:
        return self.tokens[self.pos]

    def next(self) -> _Token:
        tok = self.tokens[self.pos]
        if tok.kind != "end":
            self.pos += 1
        return tok

    def is_op(self, text: str) -> bool:
        tok = self.peek()
        return tok.kind == "op" and tok.text == text

    def enter(self, tok: _Token) -> None:
        self.depth += 1
        if self.depth > self.limits.max_depth:
            self.where.fail(f"expression is nested too deeply (more than "
                            f"{self.limits.max_depth} levels) at column {tok.col}; expected "
                            f"at most {self.limits.max_depth} levels (limit VIGEN_MAX_EXPR_DEPTH)")

    def leave(self) -> None:
        self.depth -= 1

    def unexpected(self, tok: _Token, expected: str) -> NoReturn:
        if tok.kind == "end":
            self.where.fail(f"unexpected end of expression at column {tok.col}; "
                            f"expected {expected}")
        if tok.text == ",":
            self.where.fail(f"unexpected ',' at column {tok.col} "
                            "(commas only separate function arguments)")
        if tok.text in "[]":
            self.where.fail(f"unexpected {tok.text!r} at column {tok.col} "
                            "(brackets are only for components, like r[0])")
        self.where.fail(f"unexpected {_show(tok.text)} at column {tok.col}; "
                        f"expected {expected}")

    def expect(self, text: str, opener: _Token | None = None) -> _Token:
        tok = self.peek()
        if tok.kind == "op" and tok.text == text:
            return self.next()
        if opener is not None and tok.kind == "end":
            self.where.fail(f"missing {text!r} for {opener.text!r} at column {opener.col}")
        self.unexpected(tok, repr(text))

    # grammar
    def parse(self) -> _Node:
        tok = self.peek()
        if tok.kind == "end":
            self.where.fail("empty expression")
        node = self.expr()
        tok = self.peek()
        if tok.kind == "op" and tok.text == ")":
            self.where.fail(f"unmatched ')' at column {tok.col}")
        if tok.kind != "end":
            self.unexpected(tok, "an operator or the end of the expression")
        return node

    def expr(self) -> _Node:
        first = self.peek()
        items: list[tuple[str, int, _Node]] = [("+", first.col, self.term())]
        while self.is_op("+") or self.is_op("-"):
            op = self.next()
            items.append((op.text, op.col, self.term()))
        if len(items) == 1:
            return items[0][2]
        return _Chain("sum", tuple(items))

    def term(self) -> _Node:
        first = self.peek()
        items: list[tuple[str, int, _Node]] = [("*", first.col, self.unary())]
        while self.is_op("*") or self.is_op("/"):
            op = self.next()
            items.append((op.text, op.col, self.unary()))
        if len(items) == 1:
            return items[0][2]
        return _Chain("product", tuple(items))

    def unary(self) -> _Node:
        tok = self.peek()
        if tok.kind == "op" and tok.text in "+-":
            self.next()
            self.enter(tok)
            operand = self.unary()
            self.leave()
            return _Unary(tok.text, operand, tok.col)
        return self.power()

    def power(self) -> _Node:
        base = self.postfix()
        if not self.is_op("**"):
            return base
        op = self.next()
        self.enter(op)
        rhs_tok = self.peek()
        rhs = self.unary()
        self.leave()
        last = self.tokens[self.pos - 1]
        source = self.text[rhs_tok.col - 1:last.col - 1 + len(last.text)]
        return _Pow(base, self.exponent(rhs, rhs_tok, source), op.col)

    def exponent(self, node: _Node, tok: _Token, source: str) -> Fraction:
        value = _constant_value(node)
        lim = self.limits.max_exponent
        if value is None:
            self.where.fail(f"the exponent {_show(source)} at column {tok.col} must be a "
                            f"constant number; expected an integer or a fraction p/q with "
                            f"|p|, q <= {lim} (limit VIGEN_MAX_EXPONENT), or exp(b*log(a)) "
                            f"for a general power")
        if abs(value.numerator) > lim:
            self.where.fail(f"exponent {value} at column {tok.col} is too large; expected "
                            f"at most {lim} in absolute value (limit VIGEN_MAX_EXPONENT)")
        if value.denominator > lim:
            self.where.fail(f"exponent {value} at column {tok.col} has too large a "
                            f"denominator; expected at most {lim} (limit VIGEN_MAX_EXPONENT)")
        return value

    def postfix(self) -> _Node:
        node = self.atom()
        while self.is_op("["):
            bracket = self.next()
            self.enter(bracket)
            tok = self.next()
            if tok.kind != "num" or not tok.text.isdigit():
                self.where.fail(f"the index at column {tok.col} must be a non-negative "
                                f"integer literal, like r[0]; got {_show(tok.text or 'end')}")
            if len(tok.text) > self.limits.max_literal_digits:
                self.where.fail(f"index {_show(tok.text)} at column {tok.col} is too long")
            self.expect("]", bracket)
            self.leave()
            node = _Index(node, int(tok.text), bracket.col)
        return node

    def atom(self) -> _Node:
        tok = self.next()
        if tok.kind == "num":
            return _Num(self.number(tok), tok.col)
        if tok.kind == "name":
            if self.is_op("("):
                paren = self.next()
                self.enter(paren)
                args = [self.expr()]
                while self.is_op(","):
                    self.next()
                    args.append(self.expr())
                self.expect(")", paren)
                self.leave()
                return _Call(tok.text, tuple(args), tok.col)
            return _Name(tok.text, tok.col)
        if tok.kind == "op" and tok.text == "(":
            self.enter(tok)
            node = self.expr()
            self.expect(")", tok)
            self.leave()
            return node
        self.unexpected(tok, "a number, a name or '('")

    def number(self, tok: _Token) -> Fraction:
        text = tok.text.lower()
        mantissa, _, exp = text.partition("e")
        digits = sum(ch.isdigit() for ch in mantissa)
        if digits > self.limits.max_literal_digits:
            self.where.fail(f"number {_show(tok.text)} at column {tok.col} has too many "
                            f"digits (at most {self.limits.max_literal_digits})")
        if exp:
            exp_digits = exp.lstrip("+-").lstrip("0")
            if len(exp_digits) > 6 or int(exp_digits or "0") > self.limits.max_literal_exponent:
                self.where.fail(f"number {_show(tok.text)} at column {tok.col} has too "
                                f"large an exponent (at most "
                                f"{self.limits.max_literal_exponent} in absolute value)")
        return Fraction(tok.text)


def _constant_value(node: _Node) -> Fraction | None:
    """The value of a numeric literal, a signed one, or a quotient of two of them."""
    if isinstance(node, _Num):
        return node.value
    if isinstance(node, _Unary):
        inner = _constant_value(node.operand)
        if inner is None:
            return None
        return -inner if node.op == "-" else inner
    if isinstance(node, _Chain) and node.kind == "product" and len(node.items) == 2:
        (_, _, a), (op, _, b) = node.items
        if op != "/" or isinstance(a, _Chain) or isinstance(b, _Chain):
            return None
        num, den = _constant_value(a), _constant_value(b)
        if num is None or den is None or den == 0:
            return None
        return num / den
    return None


def _parse_tree(expr: Expression, where: _Where, limits: ExprLimits) -> _Node:
    text = expr.text
    if not isinstance(text, str):
        where.fail(f"expected an expression string, got {type(text).__name__}")
    if len(text) > limits.max_length:
        where.fail(f"expression is too long ({len(text)} characters); expected at most "
                   f"{limits.max_length} (limit VIGEN_MAX_EXPR_LENGTH)")
    tokens = _tokenize(text, where, limits)
    try:
        return _Parser(text, tokens, where, limits).parse()
    except RecursionError:
        where.fail("expression is nested too deeply")


# ---------------------------------------------------------------- checks (no SymPy)


def _digits(n: int) -> int:
    """Decimal digits of |n| (0 for 0 and 1, so that plain names count nothing)."""
    n = abs(n)
    return 0 if n <= 1 else len(str(n))


@dataclass(frozen=True)
class _Info:
    kind: Kind
    total: int   # bound on the digits of any number folded from this subtree
    coeff: int   # bound on the digits of its numeric coefficient c in c*rest
    row: bool = False   # a row R[a] of a matrix (of kind unknown: R[a] of an unknown R)


def _combine(parts: Iterable[int]) -> int:
    """Digits bound of a sum or product of numbers with the given digit bounds."""
    numeric = [p for p in parts if p > 0]
    return sum(numeric) + max(0, len(numeric) - 1)


def _contains_log(node: _Node) -> bool:
    if isinstance(node, _Call):
        return node.func == "log" or any(_contains_log(a) for a in node.args)
    if isinstance(node, _Chain):
        return any(_contains_log(item) for _, _, item in node.items)
    if isinstance(node, _Unary):
        return _contains_log(node.operand)
    if isinstance(node, (_Pow, _Index)):
        return _contains_log(node.base)
    return False


class _Checker:
    """Checks names, the scalar/vector/matrix algebra, indices and sizes on the tree.

    ``kinds`` is None when only names are known (early validation); shape checks
    that need the kind of a name are then skipped. A matrix is only ever a name
    (possibly in parentheses): every other use of one is refused where it is seen.
    """

    def __init__(self, where: _Where, names: Collection[str],
                 kinds: Mapping[str, Kind] | None, dim: int | None,
                 limits: ExprLimits) -> None:
        self.where = where
        self.names = names
        self.kinds = kinds
        self.dim = dim
        self.limits = limits
        self.root_digits = 0

    def fail(self, problem: str) -> NoReturn:
        self.where.fail(problem)

    def check_digits(self, info: _Info, col: int) -> _Info:
        if info.total > self.limits.max_digits:
            self.fail(f"the expression at column {col} is too large: its numbers could "
                      f"reach about {info.total} digits (at most {self.limits.max_digits})")
        return info

    def check_root(self, info: _Info, col: int) -> None:
        # SymPy multiplies the numeric bases of equal roots together (sqrt(a)*sqrt(b)
        # becomes sqrt(a*b)) and tests them for perfect powers, so the budget is shared
        # by all the roots of the expression.
        self.root_digits += info.coeff
        if self.root_digits > self.limits.max_root_digits:
            self.fail(f"the root at column {col} brings the numbers under roots to about "
                      f"{self.root_digits} digits (at most {self.limits.max_root_digits})")

    def refuse_matrix(self, node: _Node, context: str) -> NoReturn:
        """Fail on a matrix used where only scalars and vectors are allowed."""
        size = "a matrix" if self.dim is None else f"a {self.dim} x {self.dim} matrix"
        if isinstance(node, _Name):
            name = node.name
            self.fail(f"{context}: {name} at column {node.col} is {size}; take an entry "
                      f"{name}[a][b], a row {name}[a], or use mv, mtv, frob, tr")
        self.fail(f"{context}: the value at column {_first_col(node)} is {size}; take an "
                  "entry A[a][b], a row A[a], or use mv, mtv, frob, tr")

    def result(self, node: _Node) -> _Info:
        """:meth:`check` of the whole expression, which may not be a matrix."""
        info = self.check(node)
        if info.kind == "matrix":
            self.refuse_matrix(node, "the expression is a matrix, not a scalar or a vector")
        return info

    def check(self, node: _Node) -> _Info:
        if isinstance(node, _Num):
            d = _digits(node.value.numerator) + _digits(node.value.denominator)
            return _Info("scalar", d, d)
        if isinstance(node, _Name):
            return self.name(node)
        if isinstance(node, _Unary):
            info = self.check(node.operand)
            if info.kind == "matrix":
                what = "negate a matrix" if node.op == "-" else "apply a unary '+' to a matrix"
                self.refuse_matrix(node.operand, f"cannot {what} ({node.op!r} at column {node.col})")
            return info
        if isinstance(node, _Chain):
            return self.chain(node)
        if isinstance(node, _Pow):
            return self.power(node)
        if isinstance(node, _Call):
            return self.call(node)
        return self.index(node)

    def name(self, node: _Name) -> _Info:
        if node.name in self.names:
            kind: Kind = "unknown" if self.kinds is None else self.kinds[node.name]
            return _Info(kind, 0, 0)
        if node.name in _CONSTANTS:
            return _Info("scalar", 0, 0)
        if node.name in FUNCTIONS:
            self.fail(f"{node.name!r} at column {node.col} is a function; call it as "
                      f"{node.name}(...)")
        allowed = ", ".join(sorted(set(self.names) | set(_CONSTANTS)))
        self.fail(f"unknown name {_show(node.name)} at column {node.col}; "
                  f"expected one of: {allowed}")

    def chain(self, node: _Chain) -> _Info:
        infos = [self.check(item) for _, _, item in node.items]
        for k, ((op, col, item), info) in enumerate(zip(node.items, infos, strict=True)):
            if info.kind == "matrix":
                if k == 0:   # the first operand: name the operator after it
                    op, col = node.items[1][0], node.items[1][1]
                    verb = {"+": "add", "-": "subtract from", "*": "multiply", "/": "divide"}[op]
                else:
                    verb = {"+": "add", "-": "subtract", "*": "multiply by", "/": "divide by"}[op]
                self.refuse_matrix(item, f"cannot {verb} a matrix ({op!r} at column {col})")
        total = _combine(i.total for i in infos)
        coeff = _combine(i.coeff for i in infos)
        if node.kind == "sum":
            kind = self.sum_kind(node, infos)
        else:
            kind = self.product_kind(node, infos)
        return self.check_digits(_Info(kind, total, coeff), node.items[0][1])

    def sum_kind(self, node: _Chain, infos: list[_Info]) -> Kind:
        first: Kind | None = None
        unknown = False
        for (op, col, _), info in zip(node.items, infos, strict=True):
            if info.kind == "unknown":
                unknown = True
            elif first is None:
                first = info.kind
            elif info.kind != first:
                verb = "add" if op == "+" else "subtract"
                self.fail(f"cannot {verb} a scalar and a vector ({op!r} at column {col})")
        if first == "vector":
            return "vector"
        if first == "scalar" and not unknown:
            return "scalar"
        return "unknown"

    def product_kind(self, node: _Chain, infos: list[_Info]) -> Kind:
        acc: Kind = infos[0].kind
        for (op, col, _), info in zip(node.items[1:], infos[1:], strict=True):
            if op == "/":
                if info.kind == "vector":
                    self.fail(f"cannot divide by a vector ('/' at column {col})")
                if info.kind == "unknown" and acc == "scalar":
                    acc = "unknown"
                continue
            if acc == "vector" and info.kind == "vector":
                self.fail(f"cannot multiply two vectors ('*' at column {col}); "
                          "use dot(a, b)")
            if "vector" in (acc, info.kind):
                acc = "vector"
            elif "unknown" in (acc, info.kind):
                acc = "unknown"
        return acc

    def power(self, node: _Pow) -> _Info:
        base = self.check(node.base)
        if base.kind == "matrix":
            self.refuse_matrix(node.base, f"cannot raise a matrix to a power ('**' at column "
                                          f"{node.col})")
        if base.kind == "vector":
            self.fail(f"cannot raise a vector to a power ('**' at column {node.col}); "
                      "use dot(a, b)")
        if node.exponent.denominator != 1:
            self.check_root(base, node.col)
        factor = max(1, abs(node.exponent.numerator))
        info = _Info(base.kind, base.total * factor, base.coeff * factor)
        return self.check_digits(info, node.col)

    def call(self, node: _Call) -> _Info:
        if node.func not in FUNCTIONS:
            if node.func in self.names or node.func in _CONSTANTS:
                self.fail(f"{node.func!r} at column {node.col} is not a function")
            allowed = ", ".join(sorted(FUNCTIONS))
            self.fail(f"unknown function {_show(node.func)} at column {node.col}; "
                      f"expected one of: {allowed}")
        want = FUNCTIONS[node.func]
        if len(node.args) != want:
            plural = "argument" if want == 1 else "arguments"
            self.fail(f"{node.func}() at column {node.col} takes {want} {plural}, "
                      f"got {len(node.args)}")
        infos = [self.check(arg) for arg in node.args]
        dim = self.dim or 1
        if node.func in _MATRIX_FUNCTIONS:
            return self.matrix_call(node, infos, dim)
        for arg, info in zip(node.args, infos, strict=True):
            if info.kind == "matrix":
                self.refuse_matrix(arg, f"cannot pass a matrix to {node.func}() at column "
                                        f"{node.col}")
        if node.func in ("dot", "norm"):
            for k, (arg, info) in enumerate(zip(node.args, infos, strict=True), start=1):
                if info.kind == "scalar":
                    which = f"argument {k}" if want > 1 else "its argument"
                    self.fail(f"{node.func}() at column {node.col} expects vectors, but "
                              f"{which} (column {_first_col(arg)}) is a scalar")
            a, b = infos[0], infos[-1]
            total = _combine([a.total + b.total] * dim)
            info = _Info("scalar", total, total)
            if node.func == "norm":
                self.check_root(info, node.col)
            return self.check_digits(info, node.col)
        (arg_info,) = infos
        if arg_info.kind == "vector":
            self.fail(f"{node.func}() at column {node.col} expects a scalar, got a "
                      "vector; use norm(a) or dot(a, b)")
        if node.func == "sqrt":
            self.check_root(arg_info, node.col)
            return _Info("scalar", arg_info.total, arg_info.coeff)
        if node.func == "exp" and _contains_log(node.args[0]):
            # SymPy turns exp(c*log(a)) into a**c; c is bounded when built.
            self.check_root(_Info("scalar", arg_info.total, arg_info.total), node.col)
            total = arg_info.total * self.limits.max_exponent
            return self.check_digits(_Info("scalar", total, total), node.col)
        if node.func == "log":   # log(exp(c)) is c
            return _Info("scalar", arg_info.total, arg_info.total)
        # sin, cos, tanh (and exp without log) give at most small numbers like sqrt(3)/2
        return _Info("scalar", arg_info.total, 1)

    def matrix_call(self, node: _Call, infos: list[_Info], dim: int) -> _Info:
        """mv, mtv, frob and tr: the kinds of their arguments and their digit bounds."""
        wants = _MATRIX_FUNCTIONS[node.func]
        for k, (arg, info, want) in enumerate(zip(node.args, infos, wants, strict=True), start=1):
            if info.kind not in (want, "unknown"):
                which = f"argument {k}" if len(wants) > 1 else "its argument"
                got = ("a matrix" if self.dim is None else f"a {self.dim} x {self.dim} matrix"
                       ) if info.kind == "matrix" else f"a {info.kind}"
                self.fail(f"{node.func}() at column {node.col} expects a {want} as {which}, "
                          f"but {which} (column {_first_col(arg)}) is {got}")
        a, b = infos[0], infos[-1]
        if node.func == "tr":          # a sum of dim entries
            total = _combine([a.total] * dim)
            kind: Kind = "scalar"
        elif node.func == "frob":      # a sum of dim * dim products of entries
            total = _combine([a.total + b.total] * (dim * dim))
            kind = "scalar"
        else:                          # mv, mtv: each component like dot
            total = _combine([a.total + b.total] * dim)
            kind = "vector"
        return self.check_digits(_Info(kind, total, total), node.col)

    def index(self, node: _Index) -> _Info:
        base = self.check(node.base)
        if base.kind == "scalar":
            self.fail(f"cannot take a component of a scalar ('[' at column {node.col})")
        if self.dim is not None and node.index >= self.dim:
            what = "matrix" if base.kind == "matrix" or base.row else "vector"
            self.fail(f"index {node.index} at column {node.col} is out of range for a "
                      f"{what} of dimension {self.dim} (valid: 0 to {self.dim - 1})")
        if base.kind == "matrix":      # a row
            return _Info("vector", base.total, base.coeff, row=True)
        if base.kind == "unknown" and not base.row:   # x[a] of an unknown x: a component or a row
            return _Info("unknown", base.total, base.coeff, row=True)
        return _Info("scalar", base.total, base.coeff)   # a component, or an entry x[a][b]


# ------------------------------------------------------------------------- building


def _scalar(value: Value) -> sympy.Expr:
    assert not isinstance(value, tuple)
    return value


def _vector(value: Value) -> VectorValue:
    assert isinstance(value, tuple) and not any(isinstance(c, tuple) for c in value)
    return cast("VectorValue", value)


def _matrix(value: Value) -> MatrixValue:
    assert isinstance(value, tuple) and all(isinstance(row, tuple) for row in value)
    return cast("MatrixValue", value)


class _Builder:
    """Builds the SymPy value of a checked tree (matrices only reach indexing and the
    matrix functions: :class:`_Checker` refuses them everywhere else)."""

    def __init__(self, where: _Where, env: Mapping[str, Value], limits: ExprLimits) -> None:
        self.where = where
        self.env = env
        self.limits = limits

    def build(self, node: _Node) -> Value:
        if isinstance(node, _Num):
            return sympy.Rational(node.value.numerator, node.value.denominator)
        if isinstance(node, _Name):
            if node.name in self.env:
                return self.env[node.name]
            return sympy.pi
        if isinstance(node, _Unary):
            value = self.build(node.operand)
            if node.op == "+":
                return value
            if isinstance(value, tuple):
                return tuple(-c for c in _vector(value))
            return -value
        if isinstance(node, _Chain):
            return self.chain(node)
        if isinstance(node, _Pow):
            base = _scalar(self.build(node.base))
            if base.is_zero is True and node.exponent < 0:
                self.where.fail(f"zero raised to a negative power ('**' at column "
                                f"{node.col})")
            exponent = sympy.Rational(node.exponent.numerator, node.exponent.denominator)
            return sympy.Pow(base, exponent)
        if isinstance(node, _Call):
            return self.call(node)
        base = self.build(node.base)
        assert isinstance(base, tuple)
        return base[node.index]   # a component of a vector or a row of a matrix

    def chain(self, node: _Chain) -> Value:
        values = [self.build(item) for _, _, item in node.items]
        if node.kind == "sum":
            signed: list[Value] = []
            for (op, _, _), value in zip(node.items, values, strict=True):
                if op == "-":
                    value = tuple(-c for c in _vector(value)) if isinstance(value, tuple) else -value
                signed.append(value)
            if isinstance(signed[0], tuple):
                vectors = [_vector(v) for v in signed]
                return tuple(sympy.Add(*parts) for parts in zip(*vectors, strict=True))
            return sympy.Add(*[_scalar(v) for v in signed])
        acc = values[0]
        for (op, col, _), value in zip(node.items[1:], values[1:], strict=True):
            if op == "/":
                divisor = _scalar(value)
                if divisor.is_zero is True:
                    self.where.fail(f"division by zero ('/' at column {col})")
                acc = tuple(c / divisor for c in _vector(acc)) if isinstance(acc, tuple) else acc / divisor
            elif isinstance(acc, tuple):
                factor = _scalar(value)
                acc = tuple(c * factor for c in _vector(acc))
            elif isinstance(value, tuple):
                acc = tuple(acc * c for c in _vector(value))
            else:
                acc = acc * value
        return acc

    def check_exp(self, arg: sympy.Expr, col: int) -> None:
        """Bound the powers SymPy makes of exp(c*log(a) + ...): a**c for each such term."""
        lim = self.limits
        for term in sympy.Add.make_args(arg):
            if not term.has(sympy.log):
                continue
            c, _ = term.as_coeff_Mul()
            if not isinstance(c, sympy.Rational):
                continue
            p, q = abs(int(c.p)), int(c.q)
            if p > lim.max_exponent or q > lim.max_exponent:
                self.where.fail(f"exp() at column {col} multiplies a logarithm by {c}, "
                                f"which makes a power with too large an exponent (p/q "
                                f"with |p|, q <= {lim.max_exponent})")
            digits = sum(_digits(int(r.p)) + _digits(int(r.q))
                         for lg in term.atoms(sympy.log)
                         for r in lg.args[0].atoms(sympy.Rational))
            if digits * max(p, 1) > lim.max_digits:
                self.where.fail(f"exp() at column {col} makes a power of a number that "
                                f"could reach about {digits * p} digits "
                                f"(at most {lim.max_digits})")

    def call(self, node: _Call) -> sympy.Expr | VectorValue:
        args = [self.build(arg) for arg in node.args]
        if node.func in ("dot", "norm"):
            a, b = _vector(args[0]), _vector(args[-1])
            dot = sympy.Add(*[x * y for x, y in zip(a, b, strict=True)])
            return sympy.sqrt(dot) if node.func == "norm" else dot
        if node.func in ("mv", "mtv"):
            m, x = _matrix(args[0]), _vector(args[1])
            n = len(x)
            if node.func == "mv":    # (A x)_a = sum_b A_ab x_b
                return tuple(sympy.Add(*[m[a][b] * x[b] for b in range(n)]) for a in range(n))
            return tuple(sympy.Add(*[m[b][a] * x[b] for b in range(n)]) for a in range(n))
        if node.func == "frob":      # sum_ab A_ab B_ab
            m, m2 = _matrix(args[0]), _matrix(args[1])
            return sympy.Add(*[x * y for r1, r2 in zip(m, m2, strict=True)
                               for x, y in zip(r1, r2, strict=True)])
        if node.func == "tr":
            m = _matrix(args[0])
            return sympy.Add(*[m[a][a] for a in range(len(m))])
        arg = _scalar(args[0])
        if node.func == "log" and arg.is_zero is True:
            self.where.fail(f"log(0) at column {node.col}")
        if node.func == "exp":
            self.check_exp(arg, node.col)
        func = {
            "cos": sympy.cos,
            "exp": sympy.exp,
            "log": sympy.log,
            "sin": sympy.sin,
            "sqrt": sympy.sqrt,
            "tanh": sympy.tanh,
        }[node.func]
        result: sympy.Expr = func(arg)
        return result


_UNDEFINED = (sympy.zoo, sympy.nan, sympy.oo, -sympy.oo)

CONSTANT_MAX = 1e100
"""Largest magnitude of a constant subexpression (``exp(300)``, ``10**80``). Derivatives
square and scale constants; this bound keeps every constant of the generated code a
finite double (a larger one became ``inf`` in the C code, an internal failure)."""


def _bad_constant(value: sympy.Expr) -> tuple[sympy.Expr, str] | None:
    """The first constant subexpression of ``value`` that is not a real number of
    magnitude at most :data:`CONSTANT_MAX`, and why; None when there is none."""
    # Innermost first, so exp(exp(exp(1000))) is refused at exp(1000), never evaluated.
    for arg in value.args:
        if isinstance(arg, sympy.Expr):
            found = _bad_constant(arg)
            if found is not None:
                return found
    if not value.is_number:
        return None
    too_big = f"larger than {CONSTANT_MAX:.0e} in magnitude"
    if isinstance(value, sympy.Rational):
        return (value, too_big) if abs(value) > CONSTANT_MAX else None
    try:
        re_part, im_part = sympy.N(value, 17).as_real_imag()
        if im_part != 0:
            return value, "not a real number"
        if not (re_part.is_finite and abs(float(re_part)) <= CONSTANT_MAX):
            return value, too_big
    except (OverflowError, ValueError, TypeError):
        return value, too_big
    return None


# ------------------------------------------------------------------------------ API


def validate_expression_text(expr: Expression, allowed_names: Collection[str], *,
                             file: str = "<spec>", limits: ExprLimits | None = None,
                             vector_names: Collection[str] | None = None,
                             matrix_names: Collection[str] | None = None,
                             dim: int | None = None) -> None:
    """Tokenize, parse and check ``expr`` without building any SymPy object.

    ``allowed_names`` are the variables and parameters the expression may use.
    When ``vector_names`` or ``matrix_names`` (the subsets of them that are vectors
    and square matrices; the rest are scalars, and a missing one of the two is empty)
    is given, the scalar/vector/matrix algebra is checked too, and with ``dim`` also
    indices; a matrix-valued expression is refused as by :func:`parse_expression`.
    Without either, names are of unknown kind and the checks that need a kind are
    skipped (``x[a]`` of such a name may be a component or a row, ``x[a][b]`` is an
    entry).
    Raises :class:`SpecError` on the first problem. ``limits`` defaults to
    :meth:`ExprLimits.from_env`. A name in both subsets raises ValueError.
    """
    if limits is None:
        limits = ExprLimits.from_env()
    where = _Where(expr, file)
    tree = _parse_tree(expr, where, limits)
    names = frozenset(allowed_names)
    kinds: dict[str, Kind] | None = None
    if vector_names is not None or matrix_names is not None:
        vectors = frozenset(vector_names or ())
        matrices = frozenset(matrix_names or ())
        both = vectors & matrices
        if both:
            raise ValueError(f"names {sorted(both)} are given as both vectors and matrices")
        kinds = {name: ("vector" if name in vectors else "matrix" if name in matrices
                        else "scalar") for name in names}
    _Checker(where, names, kinds, dim, limits).result(tree)


def parse_expression(expr: Expression,
                     variables: Mapping[str, sympy.MatrixBase | sympy.Expr],
                     parameters: Mapping[str, sympy.Symbol], *,
                     shape: Literal["scalar", "vector"], dim: int,
                     limits: ExprLimits | None = None,
                     file: str = "<spec>") -> sympy.Expr | sympy.Matrix:
    """Parse the user's expression into SymPy, over ``variables`` and ``parameters``.

    ``variables`` map names to column vectors of shape ``(dim, 1)``, to square
    matrices of shape ``(dim, dim)`` (for ``dim`` >= 2; see the module docstring for
    what an expression can do with one) or to scalar expressions; ``parameters`` map
    names to scalar symbols. The result, never a matrix, is a scalar
    ``sympy.Expr`` for ``shape="scalar"`` and a ``(dim, 1)`` ``sympy.Matrix`` for
    ``shape="vector"``. Any problem in the text raises :class:`SpecError` located by
    ``file``, ``expr.line`` and ``expr.path``; the problem names the token and its
    column. Misuse by the caller (bad shapes, overlapping names) raises ValueError.
    ``limits`` defaults to :meth:`ExprLimits.from_env` (the ``VIGEN_MAX_EXPR_*`` and
    ``VIGEN_MAX_EXPONENT`` ceilings of :mod:`vigen.limits`).
    """
    if limits is None:
        limits = ExprLimits.from_env()
    if not isinstance(dim, int) or dim < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}")
    if shape not in ("scalar", "vector"):
        raise ValueError(f"shape must be 'scalar' or 'vector', got {shape!r}")
    where = _Where(expr, file)
    env: dict[str, Value] = {}
    kinds: dict[str, Kind] = {}
    for name, value in variables.items():
        if isinstance(value, sympy.MatrixBase):
            if value.shape == (dim, 1):
                env[name] = tuple(value[k, 0] for k in range(dim))
                kinds[name] = "vector"
            elif value.shape == (dim, dim):
                env[name] = tuple(tuple(value[a, b] for b in range(dim)) for a in range(dim))
                kinds[name] = "matrix"
            else:
                raise ValueError(f"variable {name!r} has shape {value.shape}, "
                                 f"expected ({dim}, 1) or ({dim}, {dim})")
        elif isinstance(value, sympy.Expr):
            env[name] = value
            kinds[name] = "scalar"
        else:
            raise ValueError(f"variable {name!r} must be a sympy Matrix or Expr, "
                             f"got {type(value).__name__}")
    for name, symbol in parameters.items():
        if name in env:
            where.fail(f"parameter {name!r} has the same name as a variable")
        if not isinstance(symbol, sympy.Expr):
            raise ValueError(f"parameter {name!r} must be a sympy Symbol")
        env[name] = symbol
        kinds[name] = "scalar"

    tree = _parse_tree(expr, where, limits)
    info = _Checker(where, env.keys(), kinds, dim, limits).result(tree)
    if info.kind != shape:
        article = "a vector" if info.kind == "vector" else "a scalar"
        want = f"a vector ({dim} components)" if shape == "vector" else "a scalar"
        where.fail(f"expected {want} expression, got {article}")
    try:
        value = _Builder(where, env, limits).build(tree)
    except (ZeroDivisionError, RecursionError) as exc:
        where.fail(f"cannot evaluate the expression ({type(exc).__name__})")
    parts = _vector(value) if isinstance(value, tuple) else (value,)
    for part in parts:
        if any(part.has(u) for u in _UNDEFINED):
            where.fail("the expression is undefined (it divides by zero or similar)")
        bad = _bad_constant(part)
        if bad is not None:
            where.fail(f"the constant {_show(str(bad[0]), 40)} is {bad[1]}; expected real "
                       f"constants of magnitude at most {CONSTANT_MAX:.0e}")
    if isinstance(value, tuple):
        return sympy.Matrix(dim, 1, list(parts))
    return value


# ------------------------------------------------------------------ bounded expansion


def expansion_size(expr: sympy.Basic, cap: int = 10**12) -> int:
    """An upper bound (at most ``cap``) on the largest sum ``sympy.expand(expr)`` builds.

    ``sympy.expand`` distributes products over sums and raises sums to integer powers by
    the multinomial theorem, so its cost is set by the number of terms of the sums it
    creates. That number is bounded bottom-up over the (shared) tree: a sum has at most
    the terms of its summands together, a product at most the product of its factors'
    counts, ``b**k`` (integer k, either sign; expand also expands a denominator) at most
    ``C(t + |k| - 1, |k|)`` for a base of ``t`` terms (the monomials of degree |k|), and
    a function, or a fractional power, is one term whose arguments are expanded inside.
    The result is the largest count at any node. It is cheap (linear in the number of
    distinct subtrees) and lets callers expand only where expansion is cheap:
    ``dot(r, r)**64`` in dimension 6 would make about 10**7 terms, and its bound says so
    before anything is built.
    """
    memo: dict[sympy.Basic, tuple[int, int]] = {}

    def walk(e: sympy.Basic) -> tuple[int, int]:  # (terms of expand(e), largest sum inside)
        hit = memo.get(e)
        if hit is not None:
            return hit
        if not e.args:
            out = (1, 1)
        else:
            parts = [walk(a) for a in e.args]
            peak = max(p for _, p in parts)
            if isinstance(e, sympy.Add):
                terms = min(cap, sum(t for t, _ in parts))
            elif isinstance(e, sympy.Mul):
                terms = 1
                for t, _ in parts:
                    terms = min(cap, terms * t)
            elif isinstance(e, sympy.Pow) and e.exp.is_Integer and e.exp != 0:
                k, t = abs(int(e.exp)), parts[0][0]
                inner = 1 if t == 1 else _multinomial_bound(t, k, cap)
                peak = max(peak, inner)
                terms = inner if e.exp > 0 else 1
            else:
                terms = 1
            out = (terms, min(cap, max(peak, terms)))
        memo[e] = out
        return out

    return walk(expr)[1]


def _multinomial_bound(t: int, k: int, cap: int) -> int:
    """``min(cap, C(t + k - 1, k))``: the monomials of degree k in t variables."""
    if t >= cap or k >= cap:
        return cap
    small = min(k, t - 1)
    value = 1
    for i in range(1, small + 1):   # C(t + k - 1, small), built up exactly and capped
        value = value * (t + k - small + i - 1) // i
        if value >= cap:
            return cap
    return value


def expand_if_small(expr: sympy.Expr, max_terms: int = 2000) -> sympy.Expr:
    """``sympy.expand(expr)`` when :func:`expansion_size` is at most ``max_terms``, else
    ``expr`` unchanged: the readable expanded form where it is cheap, never a blow-up."""
    if expansion_size(expr, cap=max_terms + 1) <= max_terms:
        result: sympy.Expr = sympy.expand(expr)
        return result
    return expr


def derivative_size(expr: sympy.Basic, x: sympy.Symbol, cap: int = 10**12) -> int:
    """An upper bound (at most ``cap``) on the operations of ``sympy.diff(expr, x)`` as a
    tree, estimated without differentiating.

    The product rule turns a product of m factors into m products of m - 1, so the
    Hessian of a product of 40 sums (what an implicit rule needs of such a potential)
    has about 266000 operations per entry, and sympy takes tens of seconds to build it.
    Bottom-up over the shared tree: the derivative of a sum is the sum of the
    derivatives, of a product ``sum_k f_k' prod_{j != k} f_j``, of ``b**c`` about
    ``c b**(c - 1) b'`` (plus ``log(b) c'`` terms when c depends on x), of ``f(a)``
    about ``f'(a) a'``; subtrees without x contribute nothing.
    """
    has: dict[sympy.Basic, bool] = {}
    size: dict[sympy.Basic, int] = {}
    dsize: dict[sympy.Basic, int] = {}

    def contains(e: sympy.Basic) -> bool:
        hit = has.get(e)
        if hit is None:
            hit = e == x if not e.args else any(contains(a) for a in e.args)
            has[e] = hit
        return hit

    def ops(e: sympy.Basic) -> int:
        hit = size.get(e)
        if hit is None:
            hit = 1 if not e.args else min(cap, 1 + sum(ops(a) for a in e.args))
            size[e] = hit
        return hit

    def d(e: sympy.Basic) -> int:
        hit = dsize.get(e)
        if hit is not None:
            return hit
        if not contains(e):
            out = 0
        elif e == x:
            out = 1
        elif isinstance(e, sympy.Add):
            out = sum(d(a) for a in e.args)
        elif isinstance(e, sympy.Mul):
            total = sum(ops(a) for a in e.args)
            out = sum(d(a) + total - ops(a) + 1 for a in e.args if contains(a))
        elif isinstance(e, sympy.Pow):
            b, c = e.args
            out = d(b) + ops(b) + ops(c) + 3
            if contains(c):
                out += d(c) + 2 * (ops(b) + ops(c))
        else:
            out = sum(d(a) + 2 * ops(a) + 3 for a in e.args if contains(a))
        out = min(cap, out)
        dsize[e] = out
        return out

    return d(expr)
