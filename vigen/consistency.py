"""Symbolic consistency check: which continuous equation does a discrete scheme approximate?

The forced DEL residual (MATH.md section 3) of agent i is an agent kernel plus one edge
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
``lead_A / c - EL_A`` and ``lead_E / c - EL_E`` simplify to zero.

The order of consistency is the first power ``h^(p0 + r)``, ``r >= 1``, at which the scaled
expansion differs from its leading term: the local truncation error of
``R / (c h^p0)`` on an arbitrary smooth curve is ``O(h^r)`` (a lower bound on the
order on solutions). The check stops at ``r = 2`` (the linear interpolant caps
vigen's variational integrators at order 2). ``start: euler`` costs one order of the
*global* error whatever this says (MATH.md section 3).

For printing, each leading part is fitted as a combination of the model's own terms,

    lead_A / c = -alpha d/dt dL/dv + beta dL/dq + gamma F_i,
    lead_E / c = -delta dV_ij/dq_i + eps f_ij,

so that the equation reads like ``m qddot_i = -1/2 sum_j (|q_ij|^2 - d_ij^2) q_ij - 2 sum_j
w_ij (qdot_i - qdot_j)`` (the model has all coefficients 1).
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

import sympy as sp

from .discrete import DiscreteSystem, H
from .model import Model
from .spec_model import Spec

DERIVATIVES = ("x", "xdot", "xddot", "x3dot", "x4dot")
"""The Taylor symbols per agent, in order of the derivative."""
EXTRA_ORDERS = 2
"""How many powers of h beyond the leading one are expanded (for the order)."""


@dataclass(frozen=True)
class ConsistencyReport:
    """What ``vigen consistency`` prints.

    ``consistent``: the leading-order equation equals the model's forced Euler-Lagrange
    equation (their symbolic difference simplifies to zero). ``scheme_equation`` and
    ``model_equation`` are readable one-line equations for agent i; ``difference`` is
    ``scheme - model`` (``0`` when consistent). ``order`` is the order of consistency of
    the scheme with ``scheme_equation`` (``None`` when it is at least ``EXTRA_ORDERS + 1``);
    ``leading_power`` the power of h of the leading term of the DEL residual; ``scale`` the
    constant c (module docstring).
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

    def at(self, sign: int) -> tuple[sp.Expr, ...]:
        """x(t + sign h) as a Taylor polynomial, per component."""
        n = len(self.d[0])
        return tuple(sum((sp.Integer(sign) ** k * H**k / sp.factorial(k) * self.d[k][a]
                          for k in range(len(self.d))), sp.Integer(0)) for a in range(n))

    def symbols(self) -> list[sp.Symbol]:
        return [s for row in self.d for s in row]


def _substitution(roles: dict[str, tuple[sp.Symbol, ...]], curve: _Curve) -> dict[sp.Symbol, sp.Expr]:
    sub: dict[sp.Symbol, sp.Expr] = {}
    for role, sign in (("q_prev", -1), ("q", 0), ("q_next", 1)):
        if role not in roles:
            continue
        vals = curve.at(sign) if sign else tuple(curve.d[0])
        sub |= dict(zip(roles[role], vals, strict=True))
    return sub


def _low(e: sp.Expr) -> int:
    """A lower bound on the lowest power of h in ``e`` (exact for h^k, conservative for sums)."""
    if e == H:
        return 1
    if not e.has(H):
        return 0
    if isinstance(e, sp.Add):
        return min(_low(a) for a in e.args)
    if isinstance(e, sp.Mul):
        return sum(_low(a) for a in e.args)
    if isinstance(e, sp.Pow) and e.exp.is_Integer:
        if e.base == H:
            return int(e.exp)
        if int(e.exp) > 0:
            return int(e.exp) * _low(e.base)
    if _composable(e):
        if _low(_inner(e)) >= 0:
            return 0  # f(b0 + O(h)) with f analytic at b0 (conservative: may be higher)
    raise _NotPolynomial


def _composable(e: sp.Expr) -> bool:
    """A smooth function of one h-dependent argument: exp, log, sin, ..., or x**c."""
    if isinstance(e, sp.Pow):
        return not e.exp.has(H) and e.base.has(H) and e.base != H
    return isinstance(e, sp.Function) and len(e.args) == 1


def _inner(e: sp.Expr) -> sp.Expr:
    return e.base if isinstance(e, sp.Pow) else e.args[0]


class _NotPolynomial(Exception):
    """``e`` is not a polynomial in h, 1/h and h-free factors (use ``sp.series``)."""


def _truncated(e: sp.Expr, cap: int) -> dict[int, sp.Expr]:
    """Coefficients of h^p, p <= cap, of ``e``, built bottom-up with truncated products.

    Expanding the whole substituted kernel creates powers up to h^12 for a cubic
    gradient; truncating every product at the power that can still matter keeps the
    expansion small. Raises :class:`_NotPolynomial` for anything but sums, products and
    integer powers (then the caller falls back to ``sp.series``).
    """
    if not e.has(H):
        return {0: e}
    if e == H:
        return {1: sp.Integer(1)} if cap >= 1 else {}
    if isinstance(e, sp.Add):
        out: dict[int, sp.Expr] = {}
        for a in e.args:
            for p, c in _truncated(a, cap).items():
                out[p] = out.get(p, sp.Integer(0)) + c
        return out
    if isinstance(e, sp.Mul):
        lows = [_low(a) for a in e.args]
        total = sum(lows)
        acc: dict[int, sp.Expr] = {0: sp.Integer(1)}
        rest = total
        for a, lo in zip(e.args, lows, strict=True):
            rest -= lo  # the factors still to come can lower the power by at most -rest
            acc = _times(acc, _truncated(a, cap - (total - lo)), cap - rest)
        return acc
    if isinstance(e, sp.Pow) and e.exp.is_Integer:
        k = int(e.exp)
        if e.base == H:
            return {k: sp.Integer(1)} if k <= cap else {}
        if k > 0:
            lo = _low(e.base)
            base = _truncated(e.base, cap - (k - 1) * lo)
            acc = {0: sp.Integer(1)}
            for m in range(1, k + 1):
                acc = _times(acc, base, cap - (k - m) * lo)
            return acc
    if _composable(e) and cap >= 0:
        return _composed(e, cap)
    raise _NotPolynomial


def _composed(e: sp.Expr, cap: int) -> dict[int, sp.Expr]:
    """``f(b(h))`` for smooth f (1/x, sqrt, exp, ...) and b = b0 + b1 h + ...: the Taylor
    series ``sum_m f^(m)(b0)/m! (b - b0)^m`` truncated at h^cap.

    This is what keeps ``vigen build`` fast on potentials such as ``k/dot(r, r)``:
    SymPy's general ``series`` took a minute on them. Needs f analytic at b0 (the
    caller falls back to ``sp.series`` when b has a pole).
    """
    inner = _truncated(_inner(e), cap)
    if any(p < 0 and c != 0 for p, c in inner.items()):
        raise _NotPolynomial
    b0 = inner.get(0, sp.Integer(0))
    delta = {p: c for p, c in inner.items() if p >= 1}
    x = sp.Dummy("x")
    f = e.func(x, e.exp) if isinstance(e, sp.Pow) else e.func(x)
    out: dict[int, sp.Expr] = {0: f.xreplace({x: b0})}
    power: dict[int, sp.Expr] = {0: sp.Integer(1)}
    deriv = f
    for m in range(1, cap + 1):
        power = _times(power, delta, cap)
        if not power:
            break
        deriv = sp.diff(deriv, x)
        coef = deriv.xreplace({x: b0}) / sp.factorial(m)
        for p, c in power.items():
            out[p] = out.get(p, sp.Integer(0)) + coef * c
    return {p: sp.expand(c) for p, c in out.items()}


def _times(a: dict[int, sp.Expr], b: dict[int, sp.Expr], cap: int) -> dict[int, sp.Expr]:
    out: dict[int, sp.Expr] = {}
    for p, x in a.items():
        for q, y in b.items():
            if p + q <= cap:
                out[p + q] = out.get(p + q, sp.Integer(0)) + x * y
    return {p: sp.expand(c) for p, c in out.items()}


def _series(expr: sp.Expr, upto: int) -> dict[int, sp.Expr]:
    """Coefficients of h^p, p = -1 .. upto, of ``expr`` (a Laurent series in h)."""
    try:
        coeffs = _truncated(expr, upto)
    except _NotPolynomial:
        e = sp.expand(sp.series(expr, H, 0, upto + 1).removeO())
        coeffs = {p: e.coeff(H, p) for p in range(-1, upto + 1)}
    if any(p < -1 for p, c in coeffs.items() if sp.expand(c) != 0):
        raise ValueError("the residual has a pole of order > 1 in h")
    return {p: sp.expand(coeffs.get(p, sp.Integer(0))) for p in range(-1, upto + 1)}


# ------------------------------------------------------------------ model terms


@dataclass(frozen=True)
class _Terms:
    """The model's continuous terms at the Taylor symbols, per component."""

    kinetic: tuple[sp.Expr, ...]      # d/dt dL/dv
    dldq: tuple[sp.Expr, ...]         # dL/dq
    agent_force: tuple[sp.Expr, ...]  # F_i
    grad_i: tuple[sp.Expr, ...]       # dV_ij/dq_i
    grad_j: tuple[sp.Expr, ...]       # dV_ij/dq_j
    force_i: tuple[sp.Expr, ...]      # f_ij (on i)
    force_j: tuple[sp.Expr, ...]      # f_ji (on j)

    def el_agent(self) -> tuple[sp.Expr, ...]:
        return tuple(-k + q + f for k, q, f in zip(self.kinetic, self.dldq, self.agent_force, strict=True))

    def el_edge(self, side: str) -> tuple[sp.Expr, ...]:
        g, f = (self.grad_i, self.force_i) if side == "i" else (self.grad_j, self.force_j)
        return tuple(-a + b for a, b in zip(g, f, strict=True))


def _model_terms(model: Model, ci: _Curve, cj: _Curve) -> _Terms:
    ag: Any = model.agent  # SymPy matrices are untyped
    ed: Any = model.edge
    n = model.dim
    xa, va, aa = ci.d[0], ci.d[1], ci.d[2]
    sub_a = {ag.q[b]: xa[b] for b in range(n)} | {ag.v[b]: va[b] for b in range(n)}
    L = ag.lagrangian
    kin, dldq = [], []
    for a in range(n):
        lv = sp.diff(L, ag.v[a])
        dt = sum((sp.diff(lv, ag.q[b]) * ag.v[b] for b in range(n)), sp.Integer(0))
        dt_sub = dt.xreplace(sub_a) + sum((sp.diff(lv, ag.v[b]).xreplace(sub_a) * aa[b] for b in range(n)),
                                          sp.Integer(0))
        kin.append(sp.expand(dt_sub))
        dldq.append(sp.expand(sp.diff(L, ag.q[a]).xreplace(sub_a)))
    fa = tuple(sp.expand(ag.force[a].xreplace(sub_a)) for a in range(n))
    sub_e: dict[sp.Symbol, sp.Expr] = {}
    for a in range(n):
        sub_e |= {ed.qi[a]: ci.d[0][a], ed.qj[a]: cj.d[0][a], ed.vi[a]: ci.d[1][a], ed.vj[a]: cj.d[1][a]}
    gi = tuple(sp.expand(sp.diff(ed.potential, ed.qi[a]).xreplace(sub_e)) for a in range(n))
    gj = tuple(sp.expand(sp.diff(ed.potential, ed.qj[a]).xreplace(sub_e)) for a in range(n))
    fj_model = ed.force_j()
    fi = tuple(sp.expand(ed.force_i[a].xreplace(sub_e)) for a in range(n))
    fj = tuple(sp.expand(fj_model[a].xreplace(sub_e)) for a in range(n))
    return _Terms(tuple(kin), tuple(dldq), fa, gi, gj, fi, fj)


# --------------------------------------------------------------------- fitting


def _is_zero(e: sp.Expr) -> bool:
    e = sp.expand(e)
    return e == 0 or sp.simplify(e) == 0


def _fit(target: tuple[sp.Expr, ...], basis: list[tuple[sp.Expr, ...]], free: list[sp.Symbol],
         seed: int = 5) -> list[sp.Expr] | None:
    """Constants ``a_k`` with ``target == sum_k a_k basis_k`` identically, or None.

    The a_k are found from exact values at random rational points and then checked
    symbolically (so the answer does not rest on the sampling).
    """
    if not basis:
        return [] if all(_is_zero(t) for t in target) else None
    rng = random.Random(seed)
    a = sp.symbols(f"a0:{len(basis)}")
    eqs = []
    for _ in range(len(basis) + 2):
        pt = {s: sp.Rational(rng.randint(-9, 9), rng.randint(1, 5)) + sp.Rational(1, 7) for s in free}
        for comp in range(len(target)):
            eqs.append(sp.expand(target[comp].xreplace(pt) - sum(
                (a[k] * basis[k][comp].xreplace(pt) for k in range(len(basis))), sp.Integer(0))))
    sol = sp.solve(eqs, a, dict=True)
    if not sol:
        return None
    coeffs = [sp.nsimplify(sol[0].get(a[k], 0)) for k in range(len(basis))]
    if any(c.free_symbols for c in coeffs):
        return None
    for comp in range(len(target)):
        rest = target[comp] - sum((coeffs[k] * basis[k][comp] for k in range(len(basis))), sp.Integer(0))
        if not _is_zero(rest):
            return None
    return coeffs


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
    if ed.force_text == "-w (v_i - v_j)":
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


def _raw_equation(agent: tuple[sp.Expr, ...], edge: tuple[sp.Expr, ...]) -> str:
    comps = [f"[{a}] {sp.sstr(x)} + sum_j ({sp.sstr(e)}) = 0" for a, (x, e) in enumerate(zip(agent, edge, strict=True))]
    return "; ".join(comps)


# ------------------------------------------------------------------------ main


def consistency_of(system: DiscreteSystem, model: Model | None = None,
                   extra_orders: int = EXTRA_ORDERS) -> ConsistencyReport:
    """Expand the DEL residual of ``system`` in h and compare with ``model`` (module docstring).

    ``model`` is the continuous model to compare with; default: the one ``system`` was
    derived from. Works for whatever rules produced ``system``. ``extra_orders`` powers
    of h beyond the leading one are expanded to find the order; ``vigen build`` asks
    for 0 (leading order only: is the scheme consistent, and with what), which is
    several times cheaper.
    """
    model = model if model is not None else system.model
    n = system.model.dim
    sy = system.symbols
    ci, cj = _Curve.make("i", n), _Curve.make("j", n)
    res = system.residual
    upto = 1 + extra_orders
    sub_a = _substitution(sy.agent, ci)
    sub_e = _substitution(sy.edge_i, ci) | _substitution(sy.edge_j, cj)
    ser_a = [_series(x.xreplace(sub_a), upto) for x in res.agent_out["i"]]
    ser_i = [_series(x.xreplace(sub_e), upto) for x in res.edge_out["i"]]
    ser_j = [_series(x.xreplace(sub_e), upto) for x in res.edge_out["j"]]
    everything = ser_a + ser_i + ser_j
    p0 = next((p for p in range(-1, upto + 1) if any(s[p] != 0 for s in everything)), None)
    notes: list[str] = []
    terms = _model_terms(model, ci, cj)
    labels = _labels(model)
    model_text = _equation(labels, _agent_coefs(terms, (1, 1, 1)), _edge_coefs(terms, (1, 1)))
    if p0 is None:
        return ConsistencyReport(False, "0 = 0 (the residual vanishes to the expanded order)", model_text,
                                 "the scheme has no leading term", None, upto, "1", ())
    lead_a = tuple(s[p0] for s in ser_a)
    lead_i = tuple(s[p0] for s in ser_i)
    lead_j = tuple(s[p0] for s in ser_j)
    el_a, el_i, el_j = terms.el_agent(), terms.el_edge("i"), terms.el_edge("j")
    # The scale c: match the acceleration coefficient of component 0.
    acc = ci.d[2][0]
    num, den = sp.diff(lead_a[0], acc), sp.diff(el_a[0], acc)
    state = set(ci.symbols()) | set(cj.symbols())
    c: sp.Expr = sp.Integer(1)
    if den == 0:
        notes.append("the model has no acceleration term; the scheme is compared unscaled")
    elif num == 0:
        notes.append("the scheme's leading equation has no acceleration term: not a second-order equation")
        c = sp.Integer(0)
    else:
        c = sp.simplify(num / den)
        if not c.free_symbols.isdisjoint(state):
            notes.append(f"the scale {c} depends on the state; the scheme is compared unscaled")
            c = sp.Integer(1)
    if c == 0:
        scaled_a, scaled_i, scaled_j = lead_a, lead_i, lead_j
        c_text = "1"
    else:
        scaled_a = tuple(sp.expand(x / c) for x in lead_a)
        scaled_i = tuple(sp.expand(x / c) for x in lead_i)
        scaled_j = tuple(sp.expand(x / c) for x in lead_j)
        c_text = str(c)
    diff_a = [sp.expand(s - m) for s, m in zip(scaled_a, el_a, strict=True)]
    diff_i = [sp.expand(s - m) for s, m in zip(scaled_i, el_i, strict=True)]
    diff_j = [sp.expand(s - m) for s, m in zip(scaled_j, el_j, strict=True)]
    consistent = c != 0 and all(_is_zero(d) for d in diff_a + diff_i + diff_j)

    # Readable forms by fitting the model's terms.
    free = sorted(state | _params(model), key=str)
    a_basis_names = [k for k, t in (("kinetic", terms.kinetic), ("dldq", terms.dldq),
                                    ("force", terms.agent_force)) if any(x != 0 for x in t)]
    a_basis = [_agent_term(terms, k) for k in a_basis_names]
    e_basis_names = [k for k, t in (("grad", terms.grad_i), ("force", terms.force_i)) if any(x != 0 for x in t)]
    e_basis = [terms.grad_i if k == "grad" else terms.force_i for k in e_basis_names]
    fa = _fit(scaled_a, a_basis, free)
    fe = _fit(scaled_i, e_basis, free)
    if fa is not None and fe is not None:
        # Stored with the model's signs: agent = -kin + dldq + F, edge = -grad + f.
        ac = {k: (-v if k == "kinetic" else v) for k, v in zip(a_basis_names, fa, strict=True)}
        ec = {k: (-v if k == "grad" else v) for k, v in zip(e_basis_names, fe, strict=True)}
        kin = ac.pop("kinetic", sp.Integer(1))
        if kin not in (0, 1):  # keep "m qddot_i = ..." by dividing through
            ac = {k: v / kin for k, v in ac.items()}
            ec = {k: v / kin for k, v in ec.items()}
        scheme_text = _equation(labels, ac, ec)
        if consistent:
            diff_text = "0"
        else:
            da: dict[str, sp.Expr] = {k: ac.get(k, sp.Integer(0)) - 1 for k in ("dldq", "force") if k in a_basis_names}
            de = {k: ec.get(k, sp.Integer(0)) - 1 for k in e_basis_names}
            diff_text = _equation(labels, da, de).split(" = ", 1)[1] + " (right-hand sides)"
            if kin != 1:
                diff_text += f"; acceleration coefficient {kin} instead of 1"
    else:
        notes.append("the leading terms are not a combination of the model's terms; printed raw")
        scheme_text = _raw_equation(scaled_a, scaled_i)
        diff_text = "0" if consistent else _raw_equation(tuple(diff_a), tuple(diff_i))

    order = _order(ser_a, ser_i, ser_j, p0, c if c != 0 else sp.Integer(1), upto)
    return ConsistencyReport(consistent, scheme_text, model_text, diff_text, order, p0, c_text, tuple(notes))


def _agent_term(terms: _Terms, key: str) -> tuple[sp.Expr, ...]:
    return {"kinetic": terms.kinetic, "dldq": terms.dldq, "force": terms.agent_force}[key]


def _agent_coefs(terms: _Terms, ones: tuple[int, int, int]) -> dict[str, sp.Expr]:
    out: dict[str, sp.Expr] = {}
    if any(x != 0 for x in terms.dldq):
        out["dldq"] = sp.Integer(ones[1])
    if any(x != 0 for x in terms.agent_force):
        out["force"] = sp.Integer(ones[2])
    return out


def _edge_coefs(terms: _Terms, ones: tuple[int, int]) -> dict[str, sp.Expr]:
    out: dict[str, sp.Expr] = {}
    if any(x != 0 for x in terms.grad_i):
        out["grad"] = sp.Integer(ones[0])
    if any(x != 0 for x in terms.force_i):
        out["force"] = sp.Integer(ones[1])
    return out


def _params(model: Model) -> set[sp.Symbol]:
    out: set[sp.Symbol] = set(model.agent.params) | set(model.edge.params)
    return out


def _order(ser_a: list[dict[int, sp.Expr]], ser_i: list[dict[int, sp.Expr]], ser_j: list[dict[int, sp.Expr]],
           p0: int, c: sp.Expr, upto: int) -> int | None:
    """First r >= 1 with a nonzero h^(p0 + r) coefficient; None if none up to ``upto``."""
    for p in range(p0 + 1, upto + 1):
        if any(not _is_zero(s[p] / c) for s in ser_a + ser_i + ser_j):
            return p - p0
    return None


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
