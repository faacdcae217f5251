"""Consistency check: which continuous equation does a discrete scheme approximate?

The forced DEL residual (docs/math.md section 3) of agent i is an agent kernel plus one edge
kernel per neighbour,

    R_i(q_{k-1}, q_k, q_{k+1}) = p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1})
                               = A(q_{k-1,i}, q_{k,i}, q_{k+1,i}) + sum_{j in N_i} E(..., i-side, j-side).

Along a smooth curve x(t) put ``q_{k-1} = x(t - h)``, ``q_k = x(t)``, ``q_{k+1} = x(t + h)`` as
Taylor polynomials,

    x(t +- h) = x +- h xdot + h^2/2 xddot +- h^3/6 x3dot + h^4/24 x4dot,

with symbols ``x, xdot, xddot, x3dot, x4dot`` per agent (for the edge kernel: for i and for j),
and expand each kernel in powers of h. The lowest power ``h^p0`` (``p0 = 1`` for every
sensible rule) gives the continuous equation the scheme is consistent with,

    lead_A + sum_j lead_E = 0.

It is compared with the model's forced Euler-Lagrange equation, per agent and per edge,

    EL_A = -d/dt dL_i/dv + dL_i/dq + F_i,      EL_E = -dV_ij/dq_i + f_ij,

after scaling the scheme by the constant ``c`` that makes the acceleration terms equal
(``c = d lead_A / d xddot  /  d EL_A / d xddot``; ``c = 1`` for consistent rules, the DEL
residual being ``h`` times the EL residual). The scheme is consistent when
``lead_A / c - EL_A`` and ``lead_E / c - EL_E`` vanish identically.

The order of consistency is the first power ``h^(p0 + r)``, ``r >= 1``, at which the scaled
expansion differs from its leading term: the local truncation error of
``R / (c h^p0)`` on an arbitrary smooth curve is ``O(h^r)`` (a lower bound on the
order on solutions). The check stops at ``r = 2`` (the linear interpolant caps
vigen's variational integrators at order 2). ``start: euler`` costs one order of the
*global* error whatever this says (docs/math.md section 3).

For printing, each leading part is fitted as a combination of the model's own terms,

    lead_A / c = -alpha d/dt dL/dv + beta dL/dq + gamma F_i,
    lead_E / c = -delta dV_ij/dq_i + eps f_ij,

so that the equation reads like ``m qddot_i = -1/2 sum_j (|q_ij|^2 - d_ij^2) q_ij - 2 sum_j
w_ij (qdot_i - qdot_j)`` (the model has all coefficients 1).

How the expansion is computed, and why it stays small
-----------------------------------------------------

Nothing is ever expanded symbolically. Expanding the substituted kernels multiplies out
powers of sums (``dot(r, r)**64`` becomes millions of monomials) and took minutes and
gigabytes. Instead every Taylor coefficient and every identity above is evaluated at
``SAMPLE_POINTS`` random points: exact rationals for the Taylor symbols and for the
parameters. At one point each leaf of the (unexpanded, shared) SymPy tree of a kernel
becomes a truncated power series in h with *numeric* coefficients (a state leaf the
Taylor polynomial above, ``h`` itself ``0 + 1 h``), and the tree is evaluated bottom-up
in truncated series arithmetic: sums and products truncated at every node, integer
powers by repeated squaring, and ``f(b0 + delta)`` for ``exp, log, sin, cos, tanh``,
fractional powers, ``Abs`` and ``sign`` by the standard recurrences of automatic
differentiation (``(b**a)' = a b**a b'/b`` and so on). The work is linear in the number
of distinct subtrees times the square of the (small) number of powers of h kept,
whatever the degree of the polynomial the tree stands for.

The numbers are exact rationals (:class:`fractions.Fraction`) as long as only rational
operations occur and the numbers stay below ``2**MAX_EXACT_BITS``; a transcendental
function, a root, or a larger number turns the value into an interval (``mpmath.iv``,
256 bits to start with), whose rounding is rigorous. A value is *nonzero* when it is a
nonzero rational or an interval that excludes 0; that verdict is certain. It is *zero*
when it is 0 at every point (a rational 0, or an interval containing 0).

Precision follows the sizes of the terms: a potential gradient ``10**90`` times larger
than the force next to it cancels between scheme and model, and a 256-bit interval of
the sum would hide a wrong force weight. So each point is re-evaluated, once, at the
precision at which every interval is narrower than ``2**-RESOLUTION_BITS`` of the
smallest nonzero model term there (:func:`_deficit`), up to ``MAX_PRECISION_BITS``;
points that would need more are used only when no better ones turn up, with a note.

Why "zero at every point" means "identically zero": a Taylor coefficient, a difference
``lead / c - EL`` or a fitted remainder is, for rational models, a rational function of
the sampled variables of total degree D (a few hundred at the expression limits). By
the Schwartz-Zippel lemma a nonzero polynomial of degree D vanishes at a point drawn
uniformly from a grid of N values per coordinate with probability at most D/N; here
N = 2**31, so a false "zero" at ``SAMPLE_POINTS = 4`` independent points has probability
below (D / 2**31)**4 < 1e-25. For models with exp, log, roots or trig functions the
coefficients are real-analytic; a nonzero one vanishes only on a set of measure zero,
and a false "zero" needs it to be below 2**-64 of every model term at every point,
which is as unlikely. The points come from a fixed seed, so the verdict (and the text
``vigen build`` writes) is deterministic. A point outside a term's real domain (``log``
or a root of a negative number, a pole) is replaced by another one; if none of
``MAX_DRAWS`` points works, the spec is refused with a message naming the term.

Readable forms need no symbolic algebra either: the coefficients of the fit are exact
rationals from an exact solve at the points, checked at all of them. Only when no fit
exists is the leading term printed raw, from the same series evaluation with symbols as
leaves, expanded where :func:`vigen.expr.expand_if_small` finds that cheap.
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import sympy as sp
from mpmath.ctx_iv import MPIntervalContext
from mpmath.ctx_mp import MPContext

from .discrete import TIME_K, DiscreteSystem, H, derivative
from .errors import UserError
from .expr import expand_if_small
from .model import TIME, Model
from .spec_model import Spec

DERIVATIVES = ("x", "xdot", "xddot", "x3dot", "x4dot")
"""The Taylor symbols per agent, in order of the derivative."""
EXTRA_ORDERS = 2
"""How many powers of h beyond the leading one are expanded (for the order)."""
SAMPLE_POINTS = 4
"""Random points at which every coefficient and identity is evaluated (module docstring)."""
MAX_DRAWS = 48
"""Points tried before a model that is not real-valued anywhere is refused."""
MAX_ROUGH = 12
"""Points that cannot be resolved (see :func:`_deficit`) tried before settling for them."""
PRECISION_BITS = 256
"""Starting bits of the interval arithmetic used once a value is not an exact rational."""
MAX_PRECISION_BITS = 1 << 14
"""The interval precision is raised at a point up to this many bits (module docstring)."""
RESOLUTION_BITS = 64
"""Intervals at a point must be narrower than 2**-64 of its smallest nonzero model term."""
MAX_EXACT_BITS = 8192
"""A rational whose numerator or denominator is longer turns into an interval."""
SEED = 20240601
"""Seed of the sample points: the verdict is deterministic."""
PRINT_LIMIT = 600
"""Characters of one raw expression printed when the leading terms cannot be fitted."""


@dataclass(frozen=True)
class ConsistencyReport:
    """What ``vigen consistency`` prints.

    ``consistent``: the leading-order equation equals the model's forced Euler-Lagrange
    equation (their difference vanishes identically, tested as in the module docstring).
    ``scheme_equation`` and ``model_equation`` are readable one-line equations for agent i;
    ``difference`` is ``scheme - model`` (``0`` when consistent). ``order`` is the order
    of consistency of the scheme with ``scheme_equation`` (``None`` when it is at least
    ``EXTRA_ORDERS + 1``); ``leading_power`` the power of h of the leading term of the DEL
    residual; ``scale`` the constant c (module docstring).
    """

    consistent: bool
    scheme_equation: str
    model_equation: str
    difference: str
    order: int | None
    leading_power: int
    scale: str
    notes: tuple[str, ...] = ()

    def text(self) -> str:
        order = f"{self.order}" if self.order is not None else f">= {EXTRA_ORDERS + 1}"
        lines = [
            f"scheme (leading order h^{self.leading_power} of the DEL residual, divided by c = {self.scale}):",
            f"  {self.scheme_equation}",
            "model (forced Euler-Lagrange):",
            f"  {self.model_equation}",
            f"difference (scheme - model): {self.difference}",
            f"order of consistency with the scheme's own equation: {order}",
            "consistent with the model: " + ("yes" if self.consistent else "NO"),
        ]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# ----------------------------------------------------------------------- symbols


@dataclass(frozen=True)
class _Curve:
    """Taylor symbols of one agent: ``d[k][a]`` is component a of the k-th derivative."""

    d: tuple[tuple[sp.Symbol, ...], ...]

    @staticmethod
    def make(tag: str, n: int) -> _Curve:
        names = ("q", "qdot", "qddot", "q3dot", "q4dot")
        return _Curve(tuple(tuple(sp.Symbol(f"{nm}_{tag}{a}", real=True) for a in range(n)) for nm in names))

    def symbols(self) -> list[sp.Symbol]:
        return [s for row in self.d for s in row]


# --------------------------------------------------------------- number domain
#
# A coefficient is a Fraction (exact), an mpmath interval (rigorous enclosure), or, for
# the symbolic pass that prints a leading term no fit could describe, a SymPy
# expression. The helpers below combine any two of them.

_LOCK = threading.Lock()
_IV = MPIntervalContext()
_IV.prec = PRECISION_BITS
_MP = MPContext()
_MP.prec = PRECISION_BITS
_Interval = type(_IV.mpf(0))
_ZERO = Fraction(0)
_ONE = Fraction(1)

Num = Any
"""A coefficient: Fraction, interval (``mpmath.iv`` number) or SymPy expression."""


class _BadPoint(Exception):
    """The sample point is outside the real domain of a subexpression: draw another."""


class _NotSeries(Exception):
    """The expression is not a Laurent series in h at this point (e.g. sqrt(h))."""


def _is_sym(x: Num) -> bool:
    return isinstance(x, sp.Basic)


def _sym(x: Num) -> sp.Expr:
    if isinstance(x, Fraction):
        return sp.Rational(x.numerator, x.denominator)
    return x


def _interval(x: Num) -> Num:
    if isinstance(x, Fraction):
        return _IV.mpf(x.numerator) / x.denominator
    return x


def _exact_or_interval(x: Fraction) -> Num:
    """``x``, or its interval once it has grown past :data:`MAX_EXACT_BITS`."""
    if x.numerator.bit_length() > MAX_EXACT_BITS or x.denominator.bit_length() > MAX_EXACT_BITS:
        return _interval(x)
    return x


def _add(a: Num, b: Num) -> Num:
    if type(a) is Fraction and type(b) is Fraction:
        return _exact_or_interval(a + b)
    if _is_sym(a) or _is_sym(b):
        return _sym(a) + _sym(b)
    return _interval(a) + _interval(b)


def _sub(a: Num, b: Num) -> Num:
    return _add(a, _neg(b))


def _neg(a: Num) -> Num:
    return -a


def _mul(a: Num, b: Num) -> Num:
    if type(a) is Fraction and type(b) is Fraction:
        return _exact_or_interval(a * b)
    if _is_sym(a) or _is_sym(b):
        return _sym(a) * _sym(b)
    return _interval(a) * _interval(b)


def _div(a: Num, b: Num) -> Num:
    if _is_sym(a) or _is_sym(b):
        return _sym(a) / _sym(b)
    if _maybe_zero(b):
        raise _BadPoint
    if type(a) is Fraction and type(b) is Fraction:
        return _exact_or_interval(a / b)
    return _interval(a) / _interval(b)


def _maybe_zero(x: Num) -> bool:
    """Zero as far as this point can tell: a rational 0 or an interval containing 0
    (for SymPy values: structurally 0)."""
    if type(x) is Fraction:
        return x == 0
    if isinstance(x, _Interval):
        return bool(x.a <= 0 <= x.b)
    return bool(x == 0)


def _exact_zero(x: Num) -> bool:
    if type(x) is Fraction:
        return x == 0
    if isinstance(x, _Interval):
        return bool(x.a == 0 and x.b == 0)
    return bool(x == 0)


def _nonzero(x: Num) -> bool:
    """Certainly nonzero (the negation of :func:`_maybe_zero`)."""
    return not _maybe_zero(x)


def _positive(x: Num) -> bool:
    if type(x) is Fraction:
        return x > 0
    return bool(x.a > 0)


def _sign(x: Num) -> Num:
    if _is_sym(x):
        return sp.sign(x)
    if _maybe_zero(x):
        raise _BadPoint
    if type(x) is Fraction:
        return _ONE if x > 0 else -_ONE
    return _ONE if x.a > 0 else -_ONE


def _f_exp(x: Num) -> Num:
    if _is_sym(x):
        return sp.exp(x)
    return _ONE if _exact_zero(x) else _IV.exp(_interval(x))


def _f_log(x: Num) -> Num:
    if _is_sym(x):
        return sp.log(x)
    if not _positive(x):
        raise _BadPoint
    return _ZERO if x == 1 else _IV.log(_interval(x))


def _f_sin(x: Num) -> Num:
    if _is_sym(x):
        return sp.sin(x)
    return _ZERO if _exact_zero(x) else _IV.sin(_interval(x))


def _f_cos(x: Num) -> Num:
    if _is_sym(x):
        return sp.cos(x)
    return _ONE if _exact_zero(x) else _IV.cos(_interval(x))


def _f_tanh(x: Num) -> Num:
    if _is_sym(x):
        return sp.tanh(x)
    if _exact_zero(x):
        return _ZERO
    return 1 - 2 / (_IV.exp(2 * _interval(x)) + 1)


def _f_pow(x: Num, alpha: Num) -> Num:
    """``x**alpha`` for a non-integer constant alpha (real only for x > 0)."""
    if _is_sym(x) or _is_sym(alpha):
        return _sym(x) ** _sym(alpha)
    if not _positive(x):
        raise _BadPoint
    if x == 1:
        return _ONE
    return _IV.exp(_interval(alpha) * _IV.log(_interval(x)))


# ----------------------------------------------------------------- power series


@dataclass(frozen=True)
class _Series:
    """``sum_k c[k] h^(low + k) + O(h^top)``, ``top = low + len(c)``; leading exact zeros
    are stripped, so an empty ``c`` means ``O(h^low)``."""

    low: int
    c: tuple[Num, ...]

    @property
    def top(self) -> int:
        return self.low + len(self.c)

    def at(self, p: int) -> Num:
        """The coefficient of h^p (p < top)."""
        if p < self.low:
            return _ZERO
        if p >= self.top:
            raise _NotSeries(f"the coefficient of h^{p} is beyond the computed precision")
        return self.c[p - self.low]


def _series(low: int, c: Sequence[Num]) -> _Series:
    k = 0
    while k < len(c) and _exact_zero(c[k]):
        k += 1
    return _Series(low + k, tuple(c[k:]))


def _constant(x: Num, cap: int) -> _Series:
    return _series(0, [x] + [_ZERO] * (cap - 1))


def _s_add(a: _Series, b: _Series) -> _Series:
    low, top = min(a.low, b.low), min(a.top, b.top)
    if top <= low:
        return _Series(top, ())
    return _series(low, [_add(a.at(p), b.at(p)) for p in range(low, top)])


def _s_scale(a: _Series, x: Num) -> _Series:
    return _series(a.low, [_mul(x, y) for y in a.c])


def _s_mul(a: _Series, b: _Series, cap: int) -> _Series:
    low = a.low + b.low
    top = min(a.top + b.low, b.top + a.low, cap)
    if top <= low:
        return _Series(max(top, low), ())
    out: list[Num] = []
    for k in range(top - low):
        acc: Num = _ZERO
        for i in range(max(0, k - len(b.c) + 1), min(k, len(a.c) - 1) + 1):
            acc = _add(acc, _mul(a.c[i], b.c[k - i]))
        out.append(acc)
    return _series(low, out)


def _strip(b: _Series, below: int | None = None) -> _Series:
    """Drop leading coefficients that are zero as far as the point tells (intervals
    containing 0), for operations that need a nonzero leading coefficient; with
    ``below``, only those at powers below it."""
    c = list(b.c)
    low = b.low
    while c and _maybe_zero(c[0]) and (below is None or low < below):
        c.pop(0)
        low += 1
    return _Series(low, tuple(c))


def _s_inv(b: _Series, cap: int) -> _Series:
    b = _strip(b)
    if not b.c:
        raise _BadPoint  # a division by zero at this point (or identically)
    n = min(len(b.c), cap + b.low)
    if n <= 0:
        return _Series(cap, ())
    r: list[Num] = [_div(_ONE, b.c[0])]
    for k in range(1, n):
        acc: Num = _ZERO
        for j in range(1, min(k, len(b.c) - 1) + 1):
            acc = _add(acc, _mul(b.c[j], r[k - j]))
        r.append(_neg(_mul(acc, r[0])))
    return _series(-b.low, r)


def _s_pow_int(b: _Series, k: int, cap: int) -> _Series:
    if k < 0:
        return _s_pow_int(_s_inv(b, cap), -k, cap)
    result = _constant(_ONE, cap)
    base = b
    while k:
        if k & 1:
            result = _s_mul(result, base, cap)
        k >>= 1
        if k:
            base = _s_mul(base, base, cap)
    return result


def _s_pow(b: _Series, alpha: Num, cap: int) -> _Series:
    """``b**alpha`` for a constant non-integer alpha: ``p' = alpha p b'/b``."""
    b = _strip(b)
    if not b.c:
        raise _BadPoint
    shift = b.low * alpha
    if b.low and not (isinstance(shift, Fraction) and shift.denominator == 1):
        raise _NotSeries("a fractional power of a quantity that vanishes with h")
    low = int(shift) if b.low else 0
    n = min(len(b.c), cap - low)
    if n <= 0:
        return _Series(cap, ())
    c, p = b.c, [_f_pow(b.c[0], alpha)]
    a1 = _add(alpha, _ONE)
    for k in range(1, n):
        acc: Num = _ZERO
        for j in range(1, min(k, len(c) - 1) + 1):
            w = _sub(_mul(a1, Fraction(j)), Fraction(k))
            acc = _add(acc, _mul(w, _mul(c[j], p[k - j])))
        p.append(_div(acc, _mul(Fraction(k), c[0])))
    return _series(low, p)


def _taylor_args(b: _Series, cap: int) -> list[Num]:
    """The coefficients b_0, b_1, ... of an argument of a smooth function (no pole)."""
    b = _strip(b, below=0)
    if b.low < 0:
        raise _NotSeries("a smooth function of a quantity with a pole in h")
    c = [_ZERO] * b.low + list(b.c)
    if not c:
        c = [_ZERO] * max(b.top, 0)
    return c[:cap]


def _conv(js: Sequence[Num], ks: Sequence[Num], k: int) -> Num:
    """``(1/k) sum_{j=1..k} j js[j] ks[k-j]``: the recurrence of ``f' = g b'``."""
    acc: Num = _ZERO
    for j in range(1, k + 1):
        if j < len(js):
            acc = _add(acc, _mul(Fraction(j), _mul(js[j], ks[k - j])))
    return _mul(acc, Fraction(1, k))


def _s_func(name: str, arg: _Series, cap: int) -> _Series:
    """``f(b0 + delta)`` truncated: Taylor recurrences of automatic differentiation."""
    b = _taylor_args(arg, cap)
    n = len(b)
    if n == 0:
        return _Series(max(arg.top, 0), ())
    if name == "exp":
        e = [_f_exp(b[0])]
        for k in range(1, n):
            e.append(_conv(b, e, k))
        return _series(0, e)
    if name == "log":
        lg = [_f_log(b[0])]
        for k in range(1, n):
            acc: Num = _ZERO
            for j in range(1, k):
                acc = _add(acc, _mul(Fraction(j), _mul(lg[j], b[k - j])))
            lg.append(_div(_sub(b[k], _mul(acc, Fraction(1, k))), b[0]))
        return _series(0, lg)
    if name in ("sin", "cos", "tan"):
        s, co = [_f_sin(b[0])], [_f_cos(b[0])]
        for k in range(1, n):
            s_k, c_k = _conv(b, co, k), _neg(_conv(b, s, k))
            s.append(s_k)
            co.append(c_k)
        if name == "tan":
            return _s_mul(_series(0, s), _s_inv(_series(0, co), cap), cap)
        return _series(0, s if name == "sin" else co)
    if name == "tanh":
        t = [_f_tanh(b[0])]
        u = [_sub(_ONE, _mul(t[0], t[0]))]          # u = 1 - t^2, t' = u b'
        for k in range(1, n):
            t.append(_conv(b, u, k))
            acc = _ZERO
            for i in range(k + 1):
                acc = _add(acc, _mul(t[i], t[k - i]))
            u.append(_neg(acc))
        return _series(0, t)
    if name in ("sinh", "cosh"):
        plus, minus = _s_func("exp", arg, cap), _s_func("exp", _s_scale(arg, -_ONE), cap)
        sign = -_ONE if name == "sinh" else _ONE
        return _s_scale(_s_add(plus, _s_scale(minus, sign)), Fraction(1, 2))
    if name == "Abs":
        return _s_scale(_series(0, b), _sign(b[0]))
    if name == "sign":
        return _constant(_sign(b[0]), n)
    if name == "Heaviside":
        if _is_sym(b[0]):
            return _constant(sp.Heaviside(b[0]), n)
        return _constant(_ONE if _sign(b[0]) == 1 else _ZERO, n)
    if name == "DiracDelta":
        _sign(b[0])  # zero away from the origin; at it, draw another point
        return _Series(n, ())
    raise _NotSeries(f"the function {name} is not supported by the consistency check")


_FUNCTIONS = frozenset({"exp", "log", "sin", "cos", "tan", "tanh", "sinh", "cosh", "Abs", "sign",
                        "Heaviside", "DiracDelta"})


class _Evaluator:
    """Truncated power series in h of SymPy trees, at one point.

    ``leaves`` maps every free symbol (the state, the parameters, ``h``) to its series;
    ``cap`` is the power of h up to which (exclusive) coefficients are kept. Subtrees are
    evaluated once (``memo``), so a shared subtree costs one evaluation however often it
    occurs. ``symbolic`` evaluates numbers as SymPy numbers (for printing).
    """

    def __init__(self, leaves: Mapping[sp.Basic, _Series], cap: int, symbolic: bool = False) -> None:
        self.leaves = leaves
        self.cap = cap
        self.symbolic = symbolic
        self.memo: dict[sp.Basic, _Series] = {}

    def __call__(self, e: sp.Basic) -> _Series:
        hit = self.memo.get(e)
        if hit is None:
            hit = self._eval(e)
            self.memo[e] = hit
        return hit

    def number(self, e: sp.Basic) -> Num:
        if self.symbolic:
            return e
        if e.is_Rational:
            return Fraction(int(e.p), int(e.q))
        if e.is_Float:
            r = sp.Rational(e)
            return Fraction(int(r.p), int(r.q))
        if e is sp.pi:
            return _IV.pi
        if e is sp.E:
            return _IV.e
        raise _NotSeries(f"the number {e} is not supported by the consistency check")

    def _eval(self, e: sp.Basic) -> _Series:
        cap = self.cap
        leaf = self.leaves.get(e)
        if leaf is not None:
            return leaf
        if e.is_Number or isinstance(e, sp.NumberSymbol):
            return _constant(self.number(e), cap)
        if isinstance(e, sp.Symbol):
            raise ValueError(f"consistency check: no value for the symbol {e}")
        if isinstance(e, sp.Add):
            acc = self(e.args[0])
            for a in e.args[1:]:
                acc = _s_add(acc, self(a))
            return acc
        if isinstance(e, sp.Mul):
            acc = self(e.args[0])
            for a in e.args[1:]:
                acc = _s_mul(acc, self(a), cap)
            return acc
        if isinstance(e, sp.Pow):
            base, expo = e.args
            if base == H and expo.is_Integer:   # h^k exactly
                k = int(expo)
                return _series(k, [_ONE] + [_ZERO] * max(cap - k - 1, 0)) if k < cap else _Series(cap, ())
            if expo.is_Integer:
                return _s_pow_int(self(base), int(expo), cap)
            if expo.is_Rational:
                alpha: Num = expo if self.symbolic else Fraction(int(expo.p), int(expo.q))
                return _s_pow(self(base), alpha, cap)
            if expo.is_number:
                return _s_pow(self(base), self.number(expo) if expo.is_Atom else self(expo).at(0), cap)
            # b**x with a symbolic exponent: exp(x log b)
            return _s_func("exp", _s_mul(self(expo), _s_func("log", self(base), cap), cap), cap)
        if isinstance(e, sp.Function) and len(e.args) == 1:
            name = type(e).__name__
            if name in _FUNCTIONS:
                return _s_func(name, self(e.args[0]), cap)
        raise _NotSeries(f"{type(e).__name__} is not supported by the consistency check")


# ------------------------------------------------------------------ sample points


def _draw(rng: random.Random, symbols: Sequence[sp.Symbol], spread: Fraction) -> dict[sp.Symbol, Fraction]:
    """Random exact values, uniform on a grid of 2**31 rationals: in [1/2, 5/2] for
    positive symbols (masses, distances, gains), minus that for negative ones, and in
    [-2, 2] * spread for the other real ones (the Taylor symbols, user parameters)."""
    out: dict[sp.Symbol, Fraction] = {}
    for s in symbols:
        if s.is_positive or s.is_nonnegative:
            out[s] = Fraction(rng.randint(1 << 28, 5 << 28), 1 << 29)
        elif s.is_negative or s.is_nonpositive:
            out[s] = -Fraction(rng.randint(1 << 28, 5 << 28), 1 << 29)
        else:
            out[s] = Fraction(rng.randint(-(1 << 30), 1 << 30), 1 << 29) * spread
    return out


def _curve_series(coeffs: Sequence[Num], sign: int, cap: int) -> _Series:
    """x(t + sign h) from x, xdot, ..., x4dot: ``sum_k sign^k d_k / k! h^k`` (exact)."""
    c: list[Num] = []
    for k in range(cap):
        if k >= len(coeffs) or (sign == 0 and k > 0):
            c.append(_ZERO)
        else:
            c.append(_mul(Fraction(sign**k, math.factorial(k)), coeffs[k]))
    return _series(0, c)


@dataclass(frozen=True)
class _Setting:
    """What is evaluated at each point: the residual kernels and the model's terms."""

    system: DiscreteSystem
    ci: _Curve
    cj: _Curve
    terms: _Terms
    need: int   # coefficients of h^p for p < need are wanted

    def residual(self) -> dict[str, tuple[sp.Expr, ...]]:
        # Every agent's own equation (no prescribed row pinned), at the model's time t = t_k.
        res = self.system.residual if self.system.free_residual is None else self.system.free_residual
        at = {TIME_K: TIME}
        return {"a": tuple(e.xreplace(at) for e in res.agent_out["i"]),
                "i": tuple(e.xreplace(at) for e in res.edge_out["i"]),
                "j": tuple(e.xreplace(at) for e in res.edge_out["j"])}

    def roles(self) -> list[tuple[tuple[sp.Symbol, ...], _Curve, int]]:
        """(state symbols, curve, sign) for every role of the agent and edge kernels."""
        sy = self.system.symbols
        out = []
        for table, curve in ((sy.agent, self.ci), (sy.edge_i, self.ci), (sy.edge_j, self.cj)):
            for role, sign in (("q_prev", -1), ("q", 0), ("q_next", 1)):
                if role in table:
                    out.append((table[role], curve, sign))
        return out

    def free(self) -> list[sp.Symbol]:
        """Every symbol a value is drawn for: the Taylor symbols, then the rest (parameters)."""
        state: set[sp.Symbol] = {H}
        for syms, _, _ in self.roles():
            state |= set(syms)
        curve = self.ci.symbols() + self.cj.symbols()
        rest: set[sp.Symbol] = set()
        for exprs in [*self.residual().values(), *self.terms.all()]:
            for x in exprs:
                rest |= {s for s in x.free_symbols if isinstance(s, sp.Symbol)}
        rest -= state | set(curve)
        return curve + sorted(rest, key=str)

    def leaves(self, values: Mapping[sp.Symbol, Num], cap: int) -> dict[sp.Basic, _Series]:
        out: dict[sp.Basic, _Series] = {H: _series(1, [_ONE] + [_ZERO] * (cap - 2))}
        for syms, curve, sign in self.roles():
            for a, s in enumerate(syms):
                out[s] = _curve_series([values[curve.d[k][a]] for k in range(len(curve.d))], sign, cap)
        for s, v in values.items():
            out.setdefault(s, _constant(v, cap))
        return out


@dataclass(frozen=True)
class _Values:
    """Everything evaluated at one point: residual series per kernel and component
    (``res['a'|'i'|'j']``), the model's terms (``terms[name][component]``)."""

    res: dict[str, list[_Series]]
    terms: dict[str, list[Num]]


def _evaluate(setting: _Setting, values: Mapping[sp.Symbol, Num], symbolic: bool = False,
              kernels: Sequence[str] = ("a", "i", "j"), terms: Sequence[str] | None = None) -> _Values:
    """The residual series to h^(need - 1) and the model terms at ``values``.

    The leaves are kept to a few more powers than needed (``extra``), because a
    division by h (``v = (x1 - x0)/h``) loses one; when the result falls short the
    evaluation is repeated with more.
    """
    need, extra = setting.need, 2
    residual = setting.residual()
    while True:
        cap = need + extra
        ev = _Evaluator(setting.leaves(values, cap), cap, symbolic)
        res = {k: [ev(x) for x in residual[k]] for k in kernels}
        short = need - min((s.top for ss in res.values() for s in ss), default=need)
        if short <= 0:
            break
        if extra > 16:
            raise _NotSeries("the residual loses too many powers of h")
        extra += short
    plain = _Evaluator(setting.leaves(values, 1), 1, symbolic)
    wanted = setting.terms.named()
    return _Values(res, {name: [plain(x).at(0) for x in wanted[name]] for name in (terms or wanted)})


# ------------------------------------------------------------------ model terms


@dataclass(frozen=True)
class _Terms:
    """The model's continuous terms at the Taylor symbols, per component (unexpanded)."""

    kinetic: tuple[sp.Expr, ...]      # d/dt dL/dv
    dldq: tuple[sp.Expr, ...]         # dL/dq
    agent_force: tuple[sp.Expr, ...]  # F_i
    grad_i: tuple[sp.Expr, ...]       # dV_ij/dq_i
    grad_j: tuple[sp.Expr, ...]       # dV_ij/dq_j
    force_i: tuple[sp.Expr, ...]      # f_ij (on i)
    force_j: tuple[sp.Expr, ...]      # f_ji (on j)

    def named(self) -> dict[str, tuple[sp.Expr, ...]]:
        return {"kinetic": self.kinetic, "dldq": self.dldq, "agent_force": self.agent_force,
                "grad_i": self.grad_i, "grad_j": self.grad_j, "force_i": self.force_i,
                "force_j": self.force_j}

    def all(self) -> list[tuple[sp.Expr, ...]]:
        return list(self.named().values())


_EL_PARTS: dict[str, tuple[tuple[int, str], ...]] = {
    "a": ((-1, "kinetic"), (1, "dldq"), (1, "agent_force")),   # -d/dt dL/dv + dL/dq + F
    "i": ((-1, "grad_i"), (1, "force_i")),                       # -dV/dq_i + f_ij
    "j": ((-1, "grad_j"), (1, "force_j")),
}
"""The model's forced Euler-Lagrange residual of each kernel, as signed terms."""


def _el(terms: Mapping[str, Sequence[Num]], kernel: str, comp: int) -> Num:
    acc: Num = _ZERO
    for sign, name in _EL_PARTS[kernel]:
        x = terms[name][comp]
        acc = _add(acc, x if sign > 0 else _neg(x))
    return acc


def _model_terms(model: Model, ci: _Curve, cj: _Curve) -> _Terms:
    ag: Any = model.agent  # SymPy matrices are untyped
    ed: Any = model.edge
    n = model.dim
    xa, va, aa = ci.d[0], ci.d[1], ci.d[2]
    sub_a = {ag.q[b]: xa[b] for b in range(n)} | {ag.v[b]: va[b] for b in range(n)}
    L = ag.lagrangian
    kin, dldq = [], []
    for a in range(n):
        lv = derivative(L, ag.v[a])
        dt = sum((derivative(lv, ag.q[b]) * ag.v[b] for b in range(n)), sp.Integer(0))
        kin.append(dt.xreplace(sub_a) + sum((derivative(lv, ag.v[b]).xreplace(sub_a) * aa[b] for b in range(n)),
                                            sp.Integer(0)))
        dldq.append(derivative(L, ag.q[a]).xreplace(sub_a))
    fa = tuple(ag.force[a].xreplace(sub_a) for a in range(n))
    sub_e: dict[sp.Symbol, sp.Expr] = {}
    for a in range(n):
        sub_e |= {ed.qi[a]: ci.d[0][a], ed.qj[a]: cj.d[0][a], ed.vi[a]: ci.d[1][a], ed.vj[a]: cj.d[1][a]}
    gi = tuple(derivative(ed.potential, ed.qi[a]).xreplace(sub_e) for a in range(n))
    gj = tuple(derivative(ed.potential, ed.qj[a]).xreplace(sub_e) for a in range(n))
    fj_model = ed.force_j()
    fi = tuple(ed.force_i[a].xreplace(sub_e) for a in range(n))
    fj = tuple(fj_model[a].xreplace(sub_e) for a in range(n))
    return _Terms(tuple(kin), tuple(dldq), fa, gi, gj, fi, fj)


# ------------------------------------------------------------------- the sample


@dataclass(frozen=True)
class _Point:
    """One sample point: the values, and the evaluation there and with ``xddot_i0 + 1``
    (the finite difference that gives the acceleration coefficients, exact because the
    leading equation and the model are affine in the acceleration), at ``bits`` bits."""

    values: dict[sp.Symbol, Fraction]
    at: _Values
    bumped: _Values
    bits: int   # the interval precision the point needed


def _model_parts(model: Model) -> list[tuple[str, list[sp.Expr]]]:
    """The model's own expressions, named by their spec fields (for messages)."""
    ag, ed = model.agent, model.edge
    return [(f"lagrangian.expr: L_i = {ag.lagrangian_text}", [ag.lagrangian]),
            (f"agent_force.expr: F_i = {ag.force_text}", list(ag.force)),
            (f"potential.expr: V_ij = {ed.potential_text}", [ed.potential]),
            (f"force.expr: f_ij = {ed.force_text}", list(ed.force_i))]


def _culprit(model: Model, ci: _Curve, cj: _Curve, values: Mapping[sp.Symbol, Fraction]) -> str | None:
    """The first model term that cannot be evaluated at ``values`` (for the message)."""
    ag, ed = model.agent, model.edge
    n = model.dim
    here: dict[sp.Basic, _Series] = {s: _constant(v, 1) for s, v in values.items()}
    for a in range(n):
        for sym, val in ((ag.q[a], ci.d[0][a]), (ag.v[a], ci.d[1][a]), (ed.qi[a], ci.d[0][a]),
                         (ed.qj[a], cj.d[0][a]), (ed.vi[a], ci.d[1][a]), (ed.vj[a], cj.d[1][a])):
            here[sym] = _constant(values[val], 1)
    for label, exprs in _model_parts(model):
        try:
            ev = _Evaluator(here, 1)
            for x in exprs:
                ev(x)
        except (_BadPoint, ValueError):
            return label
    return None


def _spread(draw: int) -> Fraction:
    """The scale of the state values of the ``draw``-th point: 1 for the first
    ``SAMPLE_POINTS``, then alternately larger and smaller (a larger range finds the
    domain of ``log(dot(r, r) - 50)``, a smaller one tames ``exp(exp(dot(r, r)))``)."""
    if draw < SAMPLE_POINTS:
        return _ONE
    j = (draw - SAMPLE_POINTS) // 2 + 1
    return Fraction(2**j) if draw % 2 == 0 else Fraction(1, 2**j)


def _width_and_size(x: Num) -> tuple[Any, Any]:
    """(width, magnitude) of a value, as mpmath floats (width 0 for a rational)."""
    if isinstance(x, Fraction):
        return _MP.mpf(0), abs(_to_mp(x))
    a, b = (_MP.make_mpf(e) for e in x._mpi_)
    return b - a, max(abs(a), abs(b))


def _deficit(at: _Values, bumped: _Values) -> int:
    """How many more bits the point needs: 0 when every interval is narrower than
    2**-RESOLUTION_BITS of the smallest nonzero model term at this point.

    Then a difference of scheme and model that is 0 within its rounding is below that
    fraction of every term: a mismatch of a rule weight, or of any other term, shows. (A
    sum that cancels a huge potential gradient against itself must not hide a small
    force, so precision follows the ratio of the largest interval width to the smallest
    term, which the first evaluation already measures.)
    """
    values = [x for v in (at, bumped) for xs in v.terms.values() for x in xs]
    sizes = [_width_and_size(x) for x in values]
    nonzero = [m for (_, m), x in zip(sizes, values, strict=True) if _nonzero(x)]
    if not nonzero:
        return 0
    floor = min(nonzero) * _MP.mpf(2) ** -RESOLUTION_BITS
    series = [s for v in (at, bumped) for ss in v.res.values() for s in ss]
    worst = max([w for w, _ in sizes] + [_width_and_size(c)[0] for s in series for c in s.c])
    if worst <= floor:
        return 0
    return int(_MP.ceil(_MP.log(worst / floor, 2))) + 32


def _evaluate_point(setting: _Setting, values: dict[sp.Symbol, Fraction]) -> tuple[_Point, bool]:
    """The point evaluated at PRECISION_BITS, then again at the precision the first
    evaluation says it needs (:func:`_deficit`) as long as that is at most
    MAX_PRECISION_BITS; the flag says whether the result is resolved."""
    acc0 = setting.ci.d[2][0]
    bits = PRECISION_BITS
    for _ in range(3):
        with _precision(bits):
            at = _evaluate(setting, values)
            bumped = _evaluate(setting, values | {acc0: values[acc0] + 1}, kernels=("a",),
                               terms=("kinetic", "dldq", "agent_force"))
            more = _deficit(at, bumped)
        if more == 0:
            return _Point(values, at, bumped, bits), True
        if bits + more > MAX_PRECISION_BITS:
            break
        bits = -(-(bits + more) // 64) * 64
    return _Point(values, at, bumped, bits), False


def _sample(setting: _Setting, model: Model) -> tuple[list[_Point], list[str]]:
    """``SAMPLE_POINTS`` points at which every kernel and term is real and resolved
    (module docstring), and notes on what could not be had."""
    rng = random.Random(SEED)
    free = setting.free()
    good: list[_Point] = []
    rough: list[_Point] = []
    last: dict[sp.Symbol, Fraction] = {}
    for draw in range(MAX_DRAWS):
        values = _draw(rng, free, _spread(draw))
        last = values
        try:
            point, ok = _evaluate_point(setting, values)
        except _BadPoint:
            continue
        (good if ok else rough).append(point)
        if len(good) == SAMPLE_POINTS:
            return good, []
        if len(rough) >= MAX_ROUGH and len(good) + len(rough) >= SAMPLE_POINTS:
            break  # the sizes will not come closer: stop paying for evaluations
    if good or rough:
        rough.sort(key=lambda p: p.bits)
        return (good + rough)[:SAMPLE_POINTS], [
            f"the model's terms differ in size by more than 2^{MAX_PRECISION_BITS - RESOLUTION_BITS} at "
            "some sampled states; there the check resolves differences only relative to the largest term"]
    where = _culprit(model, setting.ci, setting.cj, last) or "discretization: the DEL residual"
    raise UserError(f"{where}: not real-valued at any of {MAX_DRAWS} random states (the consistency check "
                    "met a log, root or fractional power of a negative number, or a division by zero); "
                    "expected expressions that are real-valued on an open set of states")


class _precision:
    """Context: the interval and float arithmetic at ``bits`` bits (restored on exit)."""

    def __init__(self, bits: int) -> None:
        self.bits = bits
        self.saved = (_IV.prec, _MP.prec)

    def __enter__(self) -> None:
        self.saved = (_IV.prec, _MP.prec)
        _IV.prec = _MP.prec = self.bits

    def __exit__(self, *exc: object) -> None:
        _IV.prec, _MP.prec = self.saved


def _all_zero(values: Sequence[Num]) -> bool:
    return all(_maybe_zero(x) for x in values)


# --------------------------------------------------------------------- fitting


def _to_mp(x: Num) -> Any:
    if isinstance(x, Fraction):
        return _MP.mpf(x.numerator) / x.denominator
    a, b = x._mpi_
    return (_MP.make_mpf(a) + _MP.make_mpf(b)) / 2


def _to_fraction(x: Any) -> Fraction:
    """The exact value of an mpmath number (sign, mantissa, binary exponent)."""
    sign, man, exp, _ = x._mpf_
    man = -int(man) if sign else int(man)
    return Fraction(man * 2**exp) if exp >= 0 else Fraction(man, 2**-exp)


def _rational(x: Num) -> Fraction:
    """The simplest rational (denominator at most 10**12) that ``x`` stands for."""
    return x if isinstance(x, Fraction) else _to_fraction(_to_mp(x)).limit_denominator(10**12)


def _exact_row(row: Sequence[Num]) -> list[Fraction]:
    """Rationals for one row of a linear system: the values themselves when they are all
    rational, else the midpoints scaled by a common power of two so that the largest is
    about 1, rounded to the working precision (an interval of 2**10**6 must not become a
    million-bit fraction; a row may be scaled freely)."""
    if all(isinstance(x, Fraction) for x in row):
        return [x for x in row if isinstance(x, Fraction)]
    mids = [_to_mp(x) for x in row]
    top = max(abs(m) for m in mids)
    shift = int(_MP.floor(_MP.log(top, 2))) if top != 0 else 0
    unit = 1 << (_MP.prec + 64)
    return [Fraction(int(_MP.nint(_MP.ldexp(m, -shift) * unit)), unit) for m in mids]


def _fit(target: Sequence[Num], basis: Sequence[Sequence[Num]]) -> list[sp.Expr] | None:
    """Constants ``a_k`` with ``target == sum_k a_k basis_k`` at every sample row, or None.

    ``target[r]`` and ``basis[k][r]`` are values at row r (a point and a component). The
    system is solved exactly (rational Gauss-Jordan elimination with the largest pivot,
    on the midpoints of intervals, :func:`_exact_row`): floating least squares loses a
    small force next to a gradient 10**100 times larger. The solution is rounded to the simplest rationals
    (denominators up to 10**12) and stands only if the remainder is zero at every row.
    """
    if not basis:
        return [] if _all_zero(target) else None
    cols = len(basis)
    rows = [_exact_row([basis[k][r] for k in range(cols)] + [target[r]]) for r in range(len(target))]
    pivots: list[int] = []
    for k in range(cols):
        free = [r for r in range(len(rows)) if r not in pivots and rows[r][k] != 0]
        if not free:
            return None  # the terms are linearly dependent at the sample: no unique fit
        best = max(free, key=lambda r: abs(rows[r][k]))
        pr = rows[best]
        for r in range(len(rows)):
            if r != best and rows[r][k] != 0:
                f = rows[r][k] / pr[k]
                rows[r] = [x - f * y for x, y in zip(rows[r], pr, strict=True)]
        pivots.append(best)
    coeffs = [(rows[pr][cols] / rows[pr][k]).limit_denominator(10**12) for k, pr in enumerate(pivots)]
    for r in range(len(target)):
        rest = target[r]
        for k in range(cols):
            rest = _sub(rest, _mul(coeffs[k], basis[k][r]))
        if not _maybe_zero(rest):
            return None
    return [sp.Rational(c.numerator, c.denominator) for c in coeffs]


def _common_rational(values: Sequence[Num]) -> Fraction | None:
    """The rational all ``values`` equal (contain), or None when they differ."""
    if not values:
        return None
    cand = _rational(values[0])
    for v in values:
        if not _maybe_zero(_sub(v, cand)):
            return None
    return cand


# -------------------------------------------------------------------- printing


def _coef_text(c: sp.Expr, first: bool) -> str:
    """``c`` as a signed prefix: ``- 1/2 ``, ``+ 2 ``, ``- `` ..."""
    neg = bool(c < 0) if c.is_number else False
    mag = -c if neg else c
    body = "" if mag == 1 else f"{mag} "
    if first:
        return ("-" if neg else "") + body
    return (" - " if neg else " + ") + body


@dataclass(frozen=True)
class _Labels:
    kinetic: str
    dldq: str
    agent_force: str
    grad: str
    force: str
    force_sign: int  # the printed force text is force_sign * f_ij


def _labels(model: Model) -> _Labels:
    ag, ed = model.agent, model.edge
    kinetic = "m qddot_i" if ag.lagrangian_text == "m/2 |v|^2" else f"d/dt dL_i/dv [L_i = {ag.lagrangian_text}]"
    dldq = f"dL_i/dq [L_i = {ag.lagrangian_text}]"
    agent_force = f"F_i [F = {ag.force_text}]"
    if ed.potential_text == "1/4 (|q_i - q_j|^2 - d^2)^2":
        grad = "sum_j (|q_ij|^2 - d_ij^2) q_ij"
    else:
        grad = f"sum_j dV_ij/dq_i [V = {ed.potential_text}]"
    if ed.remainder_text is not None:  # a directed potential's remainder is part of f (docs/math.md 10)
        own = f"{ed.force_text} + " if ed.force_text else ""
        force, sign = f"sum_j f_ij [f = {own}r_ij, r_ij = ({ed.remainder_text})]", 1
    elif ed.force_text == "-w (v_i - v_j)":
        force, sign = "sum_j w_ij (qdot_i - qdot_j)", -1
    else:
        force, sign = f"sum_j f_ij [f = {ed.force_text}]", 1
    return _Labels(kinetic, dldq, agent_force, grad, force, sign)


def _equation(labels: _Labels, agent: dict[str, sp.Expr], edge: dict[str, sp.Expr]) -> str:
    """``kinetic = rhs`` from the fitted coefficients (agent: kinetic, dldq, force; edge: grad, force)."""
    parts: list[tuple[sp.Expr, str]] = []
    if "dldq" in agent:
        parts.append((agent["dldq"], labels.dldq))
    if "force" in agent:
        parts.append((agent["force"], labels.agent_force))
    if "grad" in edge:
        parts.append((-edge["grad"], labels.grad))
    if "force" in edge:
        parts.append((labels.force_sign * edge["force"], labels.force))
    parts = [(c, t) for c, t in parts if c != 0]
    rhs = "".join(_coef_text(c, k == 0) + t for k, (c, t) in enumerate(parts)) or "0"
    kin = agent.get("kinetic", sp.Integer(1))
    lhs = labels.kinetic if kin == 1 else f"{kin} {labels.kinetic}"
    return f"{lhs} = {rhs}"


def _clip(text: str) -> str:
    if len(text) <= PRINT_LIMIT:
        return text
    return f"{text[:PRINT_LIMIT]}... ({len(text)} characters)"


def _raw_equation(agent: tuple[sp.Expr, ...], edge: tuple[sp.Expr, ...]) -> str:
    comps = [f"[{a}] {_clip(sp.sstr(x))} + sum_j ({_clip(sp.sstr(e))}) = 0"
             for a, (x, e) in enumerate(zip(agent, edge, strict=True))]
    return "; ".join(comps)


def _symbolic_leads(setting: _Setting, p0: int, c: sp.Expr) -> tuple[tuple[sp.Expr, ...], tuple[sp.Expr, ...],
                                                                       tuple[sp.Expr, ...], tuple[sp.Expr, ...]]:
    """The scaled leading coefficients of the agent and i-side edge kernels as SymPy
    expressions in the Taylor symbols, and their differences from the model, for the raw
    printout. The same truncated series as the numeric pass, with symbols as leaves;
    expanded only where :func:`vigen.expr.expand_if_small` finds that cheap."""
    symbols = {s: s for s in setting.free()}
    vals = _evaluate(setting, symbols, symbolic=True, kernels=("a", "i"))
    scale = c if c != 0 else sp.Integer(1)
    lead_a = tuple(expand_if_small(_sym(s.at(p0)) / scale) for s in vals.res["a"])
    lead_i = tuple(expand_if_small(_sym(s.at(p0)) / scale) for s in vals.res["i"])
    terms = {k: [_sym(x) for x in v] for k, v in setting.terms.named().items()}
    diff_a = tuple(expand_if_small(x - _sym(_el(terms, "a", k))) for k, x in enumerate(lead_a))
    diff_i = tuple(expand_if_small(x - _sym(_el(terms, "i", k))) for k, x in enumerate(lead_i))
    return lead_a, lead_i, diff_a, diff_i


# ------------------------------------------------------------------------ main


def consistency_of(system: DiscreteSystem, model: Model | None = None,
                   extra_orders: int = EXTRA_ORDERS) -> ConsistencyReport:
    """Expand the DEL residual of ``system`` in h and compare with ``model`` (module docstring).

    ``model`` is the continuous model to compare with; default: the one ``system`` was
    derived from. Works for whatever rules produced ``system``. ``extra_orders`` powers
    of h beyond the leading one are expanded to find the order; ``vigen build`` asks
    for 0 (leading order only: is the scheme consistent, and with what).

    Every coefficient is evaluated at random exact points by truncated series arithmetic
    on the unexpanded kernels (module docstring), so the cost grows with the size of the
    kernels' trees, not with the size of their expansions. Raises :class:`UserError`
    when a model term is not real-valued at any of the points tried.
    """
    model = model if model is not None else system.model
    n = system.model.dim
    ci, cj = _Curve.make("i", n), _Curve.make("j", n)
    upto = 1 + extra_orders
    setting = _Setting(system, ci, cj, _model_terms(model, ci, cj), upto + 1)
    with _LOCK:  # the precision of the private number contexts is shared state
        try:
            sample, notes = _sample(setting, model)
        except _NotSeries as exc:
            raise ValueError(f"consistency check: {exc}") from exc
        with _precision(max(pt.bits for pt in sample)):
            return _report(setting, model, sample, notes, upto)


def _report(setting: _Setting, model: Model, sample: list[_Point], notes: list[str],
            upto: int) -> ConsistencyReport:
    """The verdict and the texts from the values at the sample points (module docstring)."""
    terms = setting.terms
    labels = _labels(model)
    series = [s for pt in sample for ss in pt.at.res.values() for s in ss]

    def nonzero_at(p: int) -> bool:
        return any(_nonzero(s.at(p)) for s in series)

    if any(nonzero_at(p) for p in range(min(s.low for s in series), -1)):
        raise ValueError("the residual has a pole of order > 1 in h")
    present = {name: any(_nonzero(x) for pt in sample for x in pt.at.terms[name]) for name in terms.named()}
    model_text = _equation(labels, _agent_coefs(present, (1, 1, 1)), _edge_coefs(present, (1, 1)))
    p0 = next((p for p in range(-1, upto + 1) if nonzero_at(p)), None)
    if p0 is None:
        return ConsistencyReport(False, "0 = 0 (the residual vanishes to the expanded order)", model_text,
                                 "the scheme has no leading term", None, upto, "1", tuple(notes))

    # The scale c: match the acceleration coefficient of component 0 (module docstring).
    nums = [_sub(pt.bumped.res["a"][0].at(p0), pt.at.res["a"][0].at(p0)) for pt in sample]
    dens = [_sub(_el(pt.bumped.terms, "a", 0), _el(pt.at.terms, "a", 0)) for pt in sample]
    c = _ONE
    if _all_zero(dens):
        notes.append("the model has no acceleration term; the scheme is compared unscaled")
    elif _all_zero(nums):
        notes.append("the scheme's leading equation has no acceleration term: not a second-order equation")
        c = _ZERO
    else:
        common = _common_rational([_div(a, b) for a, b in zip(nums, dens, strict=True) if _nonzero(b)])
        if common is None:
            notes.append("the scale c = (d lead / d qddot) / (d EL / d qddot) is not constant (it depends "
                         "on the state); the scheme is compared unscaled")
        else:
            c = common
    c_sym = sp.Rational(c.numerator, c.denominator)
    scale = c if c != 0 else _ONE
    c_text = "1" if c == 0 else str(c_sym)

    def scaled(pt: _Point, kernel: str) -> list[Num]:
        return [_div(s.at(p0), scale) for s in pt.at.res[kernel]]

    def rows(kernel: str) -> list[Num]:
        return [x for pt in sample for x in scaled(pt, kernel)]

    diffs = [_sub(x, _el(pt.at.terms, k, comp)) for pt in sample for k in ("a", "i", "j")
             for comp, x in enumerate(scaled(pt, k))]
    consistent = c != 0 and _all_zero(diffs)

    # Readable forms by fitting the model's terms.
    a_names = [k for k, t in (("kinetic", "kinetic"), ("dldq", "dldq"), ("force", "agent_force")) if present[t]]
    a_keys = {"kinetic": "kinetic", "dldq": "dldq", "force": "agent_force"}
    e_names = [k for k, t in (("grad", "grad_i"), ("force", "force_i")) if present[t]]
    e_keys = {"grad": "grad_i", "force": "force_i"}
    fa = _fit(rows("a"), [[x for pt in sample for x in pt.at.terms[a_keys[k]]] for k in a_names])
    fe = _fit(rows("i"), [[x for pt in sample for x in pt.at.terms[e_keys[k]]] for k in e_names])
    if fa is not None and fe is not None:
        # Stored with the model's signs: agent = -kin + dldq + F, edge = -grad + f.
        ac = {k: (-v if k == "kinetic" else v) for k, v in zip(a_names, fa, strict=True)}
        ec = {k: (-v if k == "grad" else v) for k, v in zip(e_names, fe, strict=True)}
        kin = ac.pop("kinetic", sp.Integer(1))
        if kin not in (0, 1):  # keep "m qddot_i = ..." by dividing through
            ac = {k: v / kin for k, v in ac.items()}
            ec = {k: v / kin for k, v in ec.items()}
        scheme_text = _equation(labels, ac, ec)
        if consistent:
            diff_text = "0"
        else:
            da: dict[str, sp.Expr] = {k: ac.get(k, sp.Integer(0)) - 1 for k in ("dldq", "force") if k in a_names}
            de = {k: ec.get(k, sp.Integer(0)) - 1 for k in e_names}
            diff_text = _equation(labels, da, de).split(" = ", 1)[1] + " (right-hand sides)"
            if kin != 1:
                diff_text += f"; acceleration coefficient {kin} instead of 1"
    else:
        notes.append("the leading terms are not a combination of the model's terms; printed raw")
        lead_a, lead_i, diff_a, diff_i = _symbolic_leads(setting, p0, c_sym)
        scheme_text = _raw_equation(lead_a, lead_i)
        diff_text = "0" if consistent else _raw_equation(diff_a, diff_i)

    order = next((p - p0 for p in range(p0 + 1, upto + 1) if nonzero_at(p)), None)
    return ConsistencyReport(consistent, scheme_text, model_text, diff_text, order, p0, c_text, tuple(notes))


def _agent_coefs(present: Mapping[str, bool], ones: tuple[int, int, int]) -> dict[str, sp.Expr]:
    out: dict[str, sp.Expr] = {}
    if present["dldq"]:
        out["dldq"] = sp.Integer(ones[1])
    if present["agent_force"]:
        out["force"] = sp.Integer(ones[2])
    return out


def _edge_coefs(present: Mapping[str, bool], ones: tuple[int, int]) -> dict[str, sp.Expr]:
    out: dict[str, sp.Expr] = {}
    if present["grad_i"]:
        out["grad"] = sp.Integer(ones[0])
    if present["force_i"]:
        out["force"] = sp.Integer(ones[1])
    return out


def consistency_report(spec: Spec) -> ConsistencyReport:
    """Derive the scheme of ``spec`` and check it against the spec's continuous model."""
    from dataclasses import replace

    from .scheme import scheme_for as derive
    from .spec_model import Start

    report = consistency_of(derive(spec).system)
    if spec.discretization.start is Start.EULER:
        note = ("start: euler (q_1 = q_0 + h v_0) makes the global error first order whatever the "
                "order of consistency")
        report = replace(report, notes=report.notes + (note,))
    return report
