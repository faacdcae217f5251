"""Discrete mechanics: the discrete Lagrangian, the discrete forces and the forced
discrete Euler-Lagrange equations, derived once per agent and once per edge.

On ``[t_k, t_k + h]`` the path is the linear interpolant ``x(tau) = (1-tau) x0 + tau x1``
with velocity ``v = (x1 - x0)/h``. With quadrature nodes ``tau_m`` and weights ``w_m``
(docs/math.md section 2):

    D1 L_d(x0, x1) = h sum_m w_m [(1 - tau_m) dL/dq(x_m, v) - (1/h) dL/dv(x_m, v)]
    D2 L_d(x0, x1) = h sum_m w_m [   tau_m    dL/dq(x_m, v) + (1/h) dL/dv(x_m, v)]
    F_d^-(x0, x1)  = h sum_m w_m (1 - tau_m) F(x_m, v)
    F_d^+(x0, x1)  = h sum_m w_m    tau_m    F(x_m, v)

(the Lagrangian rule for the D L_d terms, the force rule for F_d^±) and the discrete
Legendre transforms (docs/math.md section 3)

    p^-(x0, x1) = -D1 L_d(x0, x1) - F_d^-(x0, x1),   p^+(x0, x1) = D2 L_d(x0, x1) + F_d^+(x0, x1).

The forced DEL equation ``D2 L_d(q_{k-1},q_k) + D1 L_d(q_k,q_{k+1}) + F_d^+ + F_d^- = 0``
is exactly ``p^-(q_k, q_{k+1}) = p^+(q_{k-1}, q_k)``, and the Legendre start solves
``p^-(q_0, q_1) = M v_0``: one equation, ``p^-(q, q_next) = p``, serves both.

Each quantity is a sum over agents and edges, so it is derived for one generic agent
(a :class:`Kernel` block in that agent's own rows) and one generic edge (blocks that
land in the rows of i and of j) and assembled over the graph by the backends.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import sympy as sp

from .errors import UserError
from .expr import derivative_size, expand_if_small
from .limits import limits_from_env
from .model import TIME, Lead, Model, vector_symbols
from .quadrature import QuadratureRule

H = sp.Symbol("h", positive=True)
"""The time step; kept symbolic so that the equations can be expanded in h."""

TIME_K = sp.Symbol("t_k", real=True)
"""The time of the state ``q`` (t_k) in a kernel: an interval (q_k, q_{k+1}) starts at t_k and
(q_{k-1}, q_k) at t_k - h; a force depending on time is evaluated at each node's time."""

ROLES = ("q_prev", "q", "q_next")
"""Names of the three consecutive states q_{k-1}, q_k, q_{k+1}."""

_EXPAND_TERMS = 2000
"""Largest sum (in terms) the energy kernel may build when it collects terms by expanding."""


def rational(x: Fraction) -> sp.Rational:
    return sp.Rational(x.numerator, x.denominator)


@dataclass(frozen=True)
class Kernel:
    """A per-agent and per-edge symbolic kernel over some of the states in ``ROLES``.

    ``agent_out[c]`` is component c of the agent's own contribution (rows of agent i);
    ``edge_out['i'][c]`` / ``edge_out['j'][c]`` the contribution of edge (i, j) to the
    rows of i and of j. Jacobian kernels use the tags 'ii', 'ij', 'ji', 'jj' for the
    four n x n blocks (flattened row-major) and the agent tag 'aa'.
    Symbols: ``agent_state[role]`` (n symbols), ``edge_state[role]`` = (i-side, j-side).
    """

    name: str
    roles: tuple[str, ...]
    agent_out: dict[str, tuple[sp.Expr, ...]]
    edge_out: dict[str, tuple[sp.Expr, ...]]


@dataclass(frozen=True)
class Symbols:
    """The state symbols shared by every kernel of one scheme."""

    dim: int
    agent: dict[str, tuple[sp.Symbol, ...]]
    edge_i: dict[str, tuple[sp.Symbol, ...]]
    edge_j: dict[str, tuple[sp.Symbol, ...]]
    agent_params: tuple[sp.Symbol, ...]
    edge_params: tuple[sp.Symbol, ...]


def make_symbols(model: Model) -> Symbols:
    n = model.dim
    short = {"q_prev": "qp", "q": "qc", "q_next": "qn"}
    agent = {r: tuple(vector_symbols(short[r], n)) for r in ROLES}
    agent["v0"] = tuple(vector_symbols("v0", n))
    edge_i = {r: tuple(vector_symbols(short[r] + "i", n)) for r in ROLES}
    edge_j = {r: tuple(vector_symbols(short[r] + "j", n)) for r in ROLES}
    return Symbols(n, agent, edge_i, edge_j, model.agent.params, model.edge.params)


@lru_cache(maxsize=4096)
def derivative(expr: sp.Expr, x: sp.Symbol) -> sp.Expr:
    """``sp.diff(expr, x)``, remembered: every scheme derives the continuous gradients of
    the same Lagrangian and potential several times (p^- and p^+, the implicit-reason
    probe, the consistency check), and a potential at the expression-length limit takes
    about half a second per component."""
    result: sp.Expr = sp.diff(expr, x)
    return result


def _grad(expr: sp.Expr, xs: sp.Matrix) -> sp.Matrix:
    return sp.Matrix([derivative(expr, x) for x in xs])


def _interp(x0: sp.Matrix, x1: sp.Matrix, tau: sp.Rational) -> sp.Matrix:
    if tau == 0:
        return x0
    if tau == 1:
        return x1
    return (1 - tau) * x0 + tau * x1


@dataclass(frozen=True)
class Transforms:
    """``p^-`` and ``p^+`` of one interval ``(x0, x1)``, agent block and edge blocks."""

    agent_minus: sp.Matrix
    agent_plus: sp.Matrix
    edge_minus_i: sp.Matrix
    edge_minus_j: sp.Matrix
    edge_plus_i: sp.Matrix
    edge_plus_j: sp.Matrix


def legendre_transforms(model: Model, lag: QuadratureRule, frc: QuadratureRule,
                        x0a: sp.Matrix, x1a: sp.Matrix,
                        x0i: sp.Matrix, x1i: sp.Matrix, x0j: sp.Matrix, x1j: sp.Matrix,
                        pot: QuadratureRule | None = None, start: sp.Expr | None = None) -> Transforms:
    """p^-(x0, x1) and p^+(x0, x1) for the interval, per agent and per edge (module docstring).

    ``lag`` discretizes the agents' Lagrangians, ``pot`` (default: ``lag``) the edge
    potentials and ``frc`` every force. ``start`` is the interval's start time: a force that
    depends on time is evaluated at ``start + tau_m h`` (default: time left as the model's t).
    """
    pot = lag if pot is None else pot
    ag, ed = model.agent, model.edge
    n = model.dim
    # Continuous gradients, derived once and then evaluated at the quadrature nodes.
    Lq, Lv = _grad(ag.lagrangian, ag.q), _grad(ag.lagrangian, ag.v)
    Vqi, Vqj = _grad(ed.potential, ed.qi), _grad(ed.potential, ed.qj)
    fi, fj = ed.force_i, ed.force_j()

    def when(tau: sp.Rational) -> dict[sp.Basic, sp.Basic]:
        return {} if start is None else {TIME: start + tau * H}

    def at_agent(expr: sp.Matrix, tau: sp.Rational) -> sp.Matrix:
        x, v = _interp(x0a, x1a, tau), (x1a - x0a) / H
        sub = {ag.q[a]: x[a] for a in range(n)} | {ag.v[a]: v[a] for a in range(n)} | when(tau)
        return expr.xreplace(sub)

    def at_edge(expr: sp.Matrix, tau: sp.Rational) -> sp.Matrix:
        xi, xj = _interp(x0i, x1i, tau), _interp(x0j, x1j, tau)
        vi, vj = (x1i - x0i) / H, (x1j - x0j) / H
        sub: dict[sp.Basic, sp.Basic] = when(tau)
        for a in range(n):
            sub |= {ed.qi[a]: xi[a], ed.qj[a]: xj[a], ed.vi[a]: vi[a], ed.vj[a]: vj[a]}
        return expr.xreplace(sub)

    z = sp.zeros(n, 1)
    a_m, a_p, mi, mj, pi, pj = z, z, z, z, z, z
    for tau_f, w_f in zip(lag.nodes, lag.weights):
        tau, w = rational(tau_f), rational(w_f)
        lq, lv = at_agent(Lq, tau), at_agent(Lv, tau)
        # -D1 L_d and D2 L_d of the agent's own Lagrangian.
        a_m = a_m - H * w * (1 - tau) * lq + w * lv
        a_p = a_p + H * w * tau * lq + w * lv
    for tau_f, w_f in zip(pot.nodes, pot.weights):
        tau, w = rational(tau_f), rational(w_f)
        # The edge Lagrangian is -V: dL/dq_i = -dV/dq_i, no velocity dependence.
        gi, gj = at_edge(Vqi, tau), at_edge(Vqj, tau)
        mi = mi + H * w * (1 - tau) * gi
        mj = mj + H * w * (1 - tau) * gj
        pi = pi - H * w * tau * gi
        pj = pj - H * w * tau * gj
    agent_force = ag.force
    for tau_f, w_f in zip(frc.nodes, frc.weights):
        tau, w = rational(tau_f), rational(w_f)
        if any(c != 0 for c in agent_force):
            fa = at_agent(agent_force, tau)
            a_m = a_m - H * w * (1 - tau) * fa
            a_p = a_p + H * w * tau * fa
        if any(c != 0 for c in fi):
            ffi, ffj = at_edge(fi, tau), at_edge(fj, tau)
            mi = mi - H * w * (1 - tau) * ffi
            mj = mj - H * w * (1 - tau) * ffj
            pi = pi + H * w * tau * ffi
            pj = pj + H * w * tau * ffj
    return Transforms(a_m, a_p, mi, mj, pi, pj)


@dataclass(frozen=True)
class DiscreteSystem:
    """Every kernel a backend needs, derived for one generic agent and one generic edge.

    - ``p_minus``  over (q, q_next):  p^-(q_k, q_{k+1})
    - ``p_plus``   over (q_prev, q):  p^+(q_{k-1}, q_k)  (the momentum ``momentum`` reports)
    - ``jacobian`` over (q, q_next):  d p^-(q_k, q_{k+1}) / d q_{k+1}  (blocks)
    - ``residual`` over all three:    R = D2 L_d + D1 L_d + F_d^+ + F_d^- = p^+ - p^-
    - ``energy``   over (q, q_next):  per-agent discrete energy E_{k,i} (docs/math.md section 5)
    """

    model: Model
    lagrangian_rule: QuadratureRule
    force_rule: QuadratureRule
    potential_rule: QuadratureRule
    symbols: Symbols
    p_minus: Kernel
    p_plus: Kernel
    jacobian: Kernel
    residual: Kernel
    energy: Kernel
    energy_paper: Kernel
    p_initial: Kernel
    dr_dqprev: Kernel
    dr_dq: Kernel
    dstart_dq: Kernel
    dstart_dv0: Kernel
    derivatives_skipped: str | None = None
    """Why the derivative kernels are zero placeholders (over ``VIGEN_MAX_DERIVATIVE_OPS``), or None."""
    derivative_ops: int = 0
    """Their estimated size (operations, all blocks)."""
    p_target: Kernel | None = None
    """With prescribed agents: p^+ with their rows pinned to the prescribed positions, what the
    solve matches (``p_plus`` stays every agent's physical momentum); None without."""
    free_residual: Kernel | None = None
    """The DEL residual of every agent, no row pinned (what the consistency check expands)."""
    p_jump: Kernel | None = None
    """p^+(q_k, q_{k+1}) - p^-(q_k, q_{k+1}) over one interval (roles q, q_next): the impulse of the
    interval, ``h sum_m w_m (dL/dq + F)`` at its nodes, with no (q_{k+1} - q_k)/h in it. The composed
    layer advances the momentum by it (docs/math.md section 12.3)."""

    @property
    def solve_plus(self) -> Kernel:
        """The right-hand side the step solves for: ``p_target`` with prescribed agents, else ``p_plus``."""
        return self.p_plus if self.p_target is None else self.p_target

    def kernels(self) -> tuple[Kernel, ...]:
        extra = () if self.p_target is None else (self.p_target,)
        return (self.p_minus, self.p_plus, self.jacobian, self.residual, self.energy,
                self.energy_paper, self.p_initial, self.dr_dqprev, self.dr_dq, self.dstart_dq,
                self.dstart_dv0, *extra)

    def residual_derivative(self, symbol: sp.Symbol, name: str) -> Kernel:
        """``dR/d theta`` for one model parameter (or the step ``H``): per agent and per edge,
        over (q_prev, q, q_next); with B it gives ``dq_{k+1}/d theta = B^{-1} dR/d theta``
        (docs/math.md section 9). Zeros when the derivatives were skipped."""
        r = self.residual
        if self.derivatives_skipped is not None:
            return Kernel(name, ROLES, {"i": (sp.Integer(0),) * len(r.agent_out["i"])},
                          {t: (sp.Integer(0),) * len(r.edge_out[t]) for t in ("i", "j")})
        return Kernel(name, ROLES, {"i": tuple(sp.diff(e, symbol) for e in r.agent_out["i"])},
                      {t: tuple(sp.diff(e, symbol) for e in r.edge_out[t]) for t in ("i", "j")})

    def increment_kernels(self) -> tuple[Kernel, Kernel]:
        """The two kernels of an explicit update, p^- being affine in q_{k+1}.

        The unknown is the increment ``dq = q_{k+1} - q_k``, not q_{k+1} itself:
        ``p^-(q_k, q_k + dq) = p^-(q_k, q_k) + B dq``, so

        - ``step_rhs``  over (q_prev, q): p^+(q_{k-1}, q_k) - p^-(q_k, q_k)
        - ``start_rhs`` over (q):         -p^-(q_0, q_0)   (add the initial momentum p_0)

        and ``q_{k+1} = q_k + B^{-1} step_rhs``, ``q_1 = q_0 + B^{-1} (p_0 + start_rhs)``.
        Solving for the increment keeps round-off relative to |dq| instead of |q|, which
        is what keeps the total momentum constant to round-off over long runs.
        """
        here: dict[sp.Basic, sp.Basic] = {}
        for t in (self.symbols.agent, self.symbols.edge_i, self.symbols.edge_j):
            here |= dict(zip(t["q_next"], t["q"]))

        def z(xs: tuple[sp.Expr, ...]) -> tuple[sp.Expr, ...]:
            return tuple(x.xreplace(here) for x in xs)

        pm, pp = self.p_minus, self.solve_plus
        step_rhs = Kernel(
            "step_increment_rhs", ("q_prev", "q"),
            {"i": tuple(a - b for a, b in zip(pp.agent_out["i"], z(pm.agent_out["i"])))},
            {t: tuple(a - b for a, b in zip(pp.edge_out[t], z(pm.edge_out[t]))) for t in ("i", "j")})
        start_rhs = Kernel(
            "start_increment_rhs", ("q",), {"i": tuple(-x for x in z(pm.agent_out["i"]))},
            {t: tuple(-x for x in z(pm.edge_out[t])) for t in ("i", "j")})
        return step_rhs, start_rhs


def _tup(m: sp.Matrix) -> tuple[sp.Expr, ...]:
    return tuple(m[k] for k in range(m.shape[0]))


def _jac(f: sp.Matrix, xs: tuple[sp.Symbol, ...]) -> tuple[sp.Expr, ...]:
    """Row-major flattening of df/dx."""
    return tuple(sp.diff(f[r], x) for r in range(f.shape[0]) for x in xs)


class JacobianTooLarge(UserError):
    """``B = dp^-/dq_{k+1}`` would have more operations than the ``jacobian_ops`` ceiling
    (estimated before differentiating); :func:`vigen.scheme.scheme_for` names the field."""

    def __init__(self, ops: int, limit: int) -> None:
        self.ops = ops
        self.limit = limit
        super().__init__(
            f"the Newton matrix dp^-/dq_{{k+1}} would have about {ops} operations; expected at most "
            f"{limit} (limit VIGEN_MAX_JACOBIAN_OPS): fewer or smaller factors, or rules without "
            "interior nodes")


def _check_jacobian_size(blocks: list[tuple[sp.Matrix, tuple[sp.Symbol, ...]]]) -> None:
    """Refuse a Jacobian whose estimated size (:func:`vigen.expr.derivative_size`, summed
    over every entry) exceeds the ``jacobian_ops`` ceiling, before SymPy builds it: the
    product rule squares the size of a product of sums, and under an implicit rule a
    product of 40 needs about 3 million operations (minutes to derive and to print)."""
    limit = limits_from_env().jacobian_ops
    cap = 100 * limit  # enough to say how far over the ceiling it is
    ops = 0
    for f, xs in blocks:
        for r in range(f.shape[0]):
            for x in xs:
                ops = min(cap, ops + derivative_size(f[r], x, cap=cap))
    if ops > limit:
        raise JacobianTooLarge(ops, limit)


def derive(model: Model, lag: QuadratureRule, frc: QuadratureRule,
           pot: QuadratureRule | None = None) -> DiscreteSystem:
    """Derive every kernel of the forced variational integrator (module docstring).

    ``pot`` is the rule for the potential part of L_d (default: the Lagrangian rule).
    Raises :class:`JacobianTooLarge` when the Jacobian would exceed its ceiling.
    """
    pot = lag if pot is None else pot
    sy = make_symbols(model)
    col = sp.Matrix
    A, Ei, Ej = sy.agent, sy.edge_i, sy.edge_j
    nxt = legendre_transforms(model, lag, frc, col(A["q"]), col(A["q_next"]),
                              col(Ei["q"]), col(Ei["q_next"]), col(Ej["q"]), col(Ej["q_next"]), pot, TIME_K)
    prv = legendre_transforms(model, lag, frc, col(A["q_prev"]), col(A["q"]),
                              col(Ei["q_prev"]), col(Ei["q"]), col(Ej["q_prev"]), col(Ej["q"]), pot, TIME_K - H)
    # The momentum the steppers report is the physical p^+ of every agent; the solve uses the
    # transforms with the prescribed agents' rows pinned (pinned, docs/math.md section 11).
    p_plus = Kernel("p_plus", ("q_prev", "q"), {"i": _tup(prv.agent_plus)},
                    {"i": _tup(prv.edge_plus_i), "j": _tup(prv.edge_plus_j)})
    free_residual = Kernel(
        "residual", ROLES, {"i": _tup(prv.agent_plus - nxt.agent_minus)},
        {"i": _tup(prv.edge_plus_i - nxt.edge_minus_i), "j": _tup(prv.edge_plus_j - nxt.edge_minus_j)},
    )
    lead = model.lead
    ag = model.agent
    sub = {ag.q[a]: A["q"][a] for a in range(model.dim)} | {ag.v[a]: A["v0"][a] for a in range(model.dim)}
    p0 = _grad(ag.lagrangian, ag.v).xreplace(sub)
    if lead is not None:
        nxt, prv, p0 = _pinned(lead, nxt, prv, p0, sy)
    p_minus = Kernel("p_minus", ("q", "q_next"), {"i": _tup(nxt.agent_minus)},
                     {"i": _tup(nxt.edge_minus_i), "j": _tup(nxt.edge_minus_j)})
    p_target = None if lead is None else Kernel("p_target", ("q_prev", "q"), {"i": _tup(prv.agent_plus)},
                                                {"i": _tup(prv.edge_plus_i), "j": _tup(prv.edge_plus_j)})
    _check_jacobian_size([(nxt.agent_minus, A["q_next"]), (nxt.edge_minus_i, Ei["q_next"]),
                          (nxt.edge_minus_i, Ej["q_next"]), (nxt.edge_minus_j, Ei["q_next"]),
                          (nxt.edge_minus_j, Ej["q_next"])])
    jacobian = Kernel(
        "jacobian", ("q", "q_next"), {"aa": _jac(nxt.agent_minus, A["q_next"])},
        {"ii": _jac(nxt.edge_minus_i, Ei["q_next"]), "ij": _jac(nxt.edge_minus_i, Ej["q_next"]),
         "ji": _jac(nxt.edge_minus_j, Ei["q_next"]), "jj": _jac(nxt.edge_minus_j, Ej["q_next"])},
    )
    residual = Kernel(
        "residual", ROLES, {"i": _tup(prv.agent_plus - nxt.agent_minus)},
        {"i": _tup(prv.edge_plus_i - nxt.edge_minus_i), "j": _tup(prv.edge_plus_j - nxt.edge_minus_j)},
    )
    energy, energy_paper = _energy_kernels(model, sy)
    # p_0 = dL/dv(q_0, v_0): the momentum the Legendre start matches.
    p_initial = Kernel("p_initial", ("q", "v0"), {"i": _tup(p0)}, {})
    # The step's derivatives by the implicit function theorem (docs/math.md section 9): with
    # R(q_{k-1}, q_k, q_{k+1}) = p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1}) = 0 and B = dp^-/dq_{k+1},
    # dq_{k+1}/dq_{k-1} = B^{-1} dR/dq_{k-1} and dq_{k+1}/dq_k = B^{-1} dR/dq_k. The Legendre start
    # p^-(q_0, q_1) = p_0(q_0, v_0) likewise with S = p_0 - p^-(q_0, q_1).
    pp_a, pp_i, pp_j = prv.agent_plus, prv.edge_plus_i, prv.edge_plus_j
    r_a, r_i, r_j = pp_a - nxt.agent_minus, pp_i - nxt.edge_minus_i, pp_j - nxt.edge_minus_j

    Blocks = tuple[dict[str, tuple[sp.Expr, ...]], dict[str, tuple[sp.Expr, ...]]]

    def raw(fa: sp.Matrix, fi: sp.Matrix, fj: sp.Matrix, role: str) -> Blocks:
        return {"aa": _jac(fa, A[role])}, {"ii": _jac(fi, Ei[role]), "ij": _jac(fi, Ej[role]),
                                           "ji": _jac(fj, Ei[role]), "jj": _jac(fj, Ej[role])}

    def minus(a: Blocks, b: Blocks) -> Blocks:
        """Block by block a - b: each derivative is taken once (dp^-/dq_k serves dR/dq_k and dS/dq_0)."""
        return ({t: tuple(x - y for x, y in zip(a[0][t], b[0][t], strict=True)) for t in a[0]},
                {t: tuple(x - y for x, y in zip(a[1][t], b[1][t], strict=True)) for t in a[1]})

    # Their size is estimated first (vigen.expr.derivative_size): a potential that is a product
    # of 40 sums has a Hessian of about 10^5 operations per block, minutes of SymPy and of CSE
    # for every build, a derivative nobody asked for. Over VIGEN_MAX_DERIVATIVE_OPS they are zero
    # placeholders and the steppers refuse the derivative calls, saying why.
    ops = _derivative_ops([(pp_a, A["q_prev"]), (pp_i, Ei["q_prev"]), (pp_i, Ej["q_prev"]), (pp_j, Ei["q_prev"]),
                           (pp_j, Ej["q_prev"]), (r_a, A["q"]), (r_i, Ei["q"]), (r_i, Ej["q"]), (r_j, Ei["q"]),
                           (r_j, Ej["q"])])
    skipped = None
    zero = (sp.Integer(0),) * (model.dim * model.dim)
    ceiling = limits_from_env().derivative_ops
    if ops > ceiling:
        skipped = (f"the derivative kernels dR/dq_(k-1), dR/dq_k would have about {ops} operations (more than "
                   f"{ceiling}, VIGEN_MAX_DERIVATIVE_OPS), so this stepper was built without them")
        nothing: Blocks = ({"aa": zero}, {"ii": zero, "ij": zero, "ji": zero, "jj": zero})
        d_prev = d_cur = d_start = nothing
        d_v0 = zero
    else:
        d_prev = raw(pp_a, pp_i, pp_j, "q_prev")
        d_minus = raw(nxt.agent_minus, nxt.edge_minus_i, nxt.edge_minus_j, "q")
        d_cur = minus(raw(pp_a, pp_i, pp_j, "q"), d_minus)
        d_start = minus(({"aa": _jac(p0, A["q"])}, {t: zero for t in d_minus[1]}), d_minus)
        d_v0 = _jac(p0, A["v0"])
    dr_dqprev = Kernel("dr_dqprev", ("q_prev", "q"), *d_prev)
    dr_dq = Kernel("dr_dq", ROLES, *d_cur)
    dstart_dq = Kernel("dstart_dq", ("q", "q_next", "v0"), *d_start)
    dstart_dv0 = Kernel("dstart_dv0", ("q", "v0"), {"aa": d_v0}, {})
    # The kinetic terms w_m dL/dv of p^+ and p^- are the same expressions: they cancel here, exactly.
    p_jump = Kernel("p_jump", ("q", "q_next"), {"i": _tup(nxt.agent_plus - nxt.agent_minus)},
                    {"i": _tup(nxt.edge_plus_i - nxt.edge_minus_i), "j": _tup(nxt.edge_plus_j - nxt.edge_minus_j)})
    return DiscreteSystem(model, lag, frc, pot, sy, p_minus, p_plus, jacobian, residual, energy,
                          energy_paper, p_initial, dr_dqprev, dr_dq, dstart_dq, dstart_dv0, skipped, ops,
                          p_target, free_residual, p_jump)


def _pinned(lead: Lead, nxt: Transforms, prv: Transforms, p0: sp.Matrix,
            sy: Symbols) -> tuple[Transforms, Transforms, sp.Matrix]:
    """The transforms with the prescribed agents' rows pinned (docs/math.md section 11).

    A prescribed agent's row of the solve is ``q_{k+1} = target(q_k, t_{k+1})``: its p^- is
    ``q_{k+1}`` itself and its p^+ (and the start's p_0) the target
    ``vel (q_k + h velocity) + sum_L selectors[L] paths[L](t_k + h)``, so ``B``'s row is the
    identity and the residual's row ``target - q_{k+1}``; the edges' contributions to its rows
    are dropped. ``pin`` is exactly 0 or 1, so a follower's rows are the unpinned ones, bit for bit.
    """
    A = sy.agent
    q, q_next = sp.Matrix(A["q"]), sp.Matrix(A["q_next"])
    target = lead.vel * (q + H * sp.Matrix(lead.velocity))
    for sel, path in zip(lead.selectors, lead.paths, strict=True):
        target = target + sel * path.xreplace({TIME: TIME_K + H})
    keep, keep_i, keep_j = 1 - lead.pin, 1 - lead.pin_i, 1 - lead.pin_j

    def rows(t: Transforms, agent_minus: sp.Matrix, agent_plus: sp.Matrix) -> Transforms:
        return Transforms(agent_minus, agent_plus, keep_i * t.edge_minus_i, keep_j * t.edge_minus_j,
                          keep_i * t.edge_plus_i, keep_j * t.edge_plus_j)

    nxt_p = rows(nxt, keep * nxt.agent_minus + lead.pin * q_next, keep * nxt.agent_plus)
    prv_p = rows(prv, keep * prv.agent_minus, keep * prv.agent_plus + lead.pin * target)
    return nxt_p, prv_p, keep * p0 + lead.pin * target


def _derivative_ops(blocks: list[tuple[sp.Matrix, tuple[sp.Symbol, ...]]]) -> int:
    """The estimated operations of the derivatives of ``blocks`` (capped just above the ceiling)."""
    cap = 10**7
    ops = 0
    for f, xs in blocks:
        for r in range(f.shape[0]):
            for x in xs:
                ops = min(cap, ops + derivative_size(f[r], x, cap=cap))
    return ops


def _energy_kernels(model: Model, sy: Symbols) -> tuple[Kernel, Kernel]:
    """Per-agent discrete energy over (q_k, q_{k+1}), v_k = (q_{k+1} - q_k)/h.

    Default (docs/math.md section 5), consistent with the trapezoidal rule:
        E_{k,i} = (1/2)[e_i(q_k, v_k) + e_i(q_{k+1}, v_k)] + 1/2 sum_{j in N_i} 1/2 (V_ij(q_k) + V_ij(q_{k+1}))
    with the agent's energy function e_i = v . dL_i/dv - L_i (= 1/2 m_i |v|^2 by default);
    each edge's potential is shared equally by its two agents, so the total counts it once.

    The paper's printed definition (docs/math.md section 6, item 5), kept to reproduce its plots:
        E^paper_{k,i} = 1/(2h) |q_{k+1,i} - q_{k,i}|^2 + h/4 sum_{j in N_i} (|q_{k,ij}|^2 - d_ij^2)^2
                      = h (1/2 |v_k|^2 + sum_{j in N_i} V_ij(q_k))   (unit mass; for other
    masses the kinetic term carries m_i and for other potentials V_ij replaces the quartic).
    """
    ag, ed = model.agent, model.edge
    n = model.dim
    A, Ei, Ej = sy.agent, sy.edge_i, sy.edge_j
    x0, x1 = sp.Matrix(A["q"]), sp.Matrix(A["q_next"])
    v = (x1 - x0) / H
    e_fun = sum((ag.v[a] * sp.diff(ag.lagrangian, ag.v[a]) for a in range(n)), sp.Integer(0)) - ag.lagrangian
    if e_fun.is_polynomial(*ag.v):
        # v.dL/dv - L = m|v|^2 - m|v|^2/2 would cancel in floating point; collect it to m|v|^2/2.
        # Each summand is expanded only where that stays small (dot(q, q)**64 in six
        # dimensions would make 10**7 monomials); when all are small this is exactly
        # sp.expand(e_fun), which expands a sum summand by summand.
        e_fun = sp.Add(*[expand_if_small(t, _EXPAND_TERMS) for t in sp.Add.make_args(e_fun)])

    def e_at(x: sp.Matrix) -> sp.Expr:
        sub = {ag.q[a]: x[a] for a in range(n)} | {ag.v[a]: v[a] for a in range(n)}
        return e_fun.xreplace(sub)

    def V_at(role: str) -> sp.Expr:
        sub: dict[sp.Basic, sp.Basic] = {}
        for a in range(n):
            sub |= {ed.qi[a]: Ei[role][a], ed.qj[a]: Ej[role][a]}
        return ed.potential.xreplace(sub)

    kin = (e_at(x0) + e_at(x1)) / 2
    if kin.free_symbols.isdisjoint(set(ag.q)) and e_at(x0) == e_at(x1):
        kin = e_at(x0)
    shared = (V_at("q") + V_at("q_next")) / 4
    energy = Kernel("energy", ("q", "q_next"), {"i": (kin,)}, {"i": (shared,), "j": (shared,)})
    paper_kin = H * e_at(x0)
    paper_pot = H * V_at("q")
    energy_paper = Kernel("energy_paper", ("q", "q_next"), {"i": (paper_kin,)},
                          {"i": (paper_pot,), "j": (paper_pot,)})
    return energy, energy_paper
