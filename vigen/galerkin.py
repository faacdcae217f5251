"""Galerkin discrete Lagrangians (docs/math.md section 13): a degree-r polynomial per interval.

On ``[t_k, t_k + h]`` agent i's path is the polynomial of degree r through the control points
``Q_0 = q_k, Q_1, ..., Q_r = q_{k+1}`` at ``c_nu = nu / r`` (Lagrange basis ``l_nu``),

    x(tau) = sum_nu l_nu(tau) Q_nu,        v(tau) = (1/h) sum_nu l_nu'(tau) Q_nu,

and a quadrature (``gauss``: r nodes, ``lobatto``: r + 1 nodes, both exact to degree 2r - 1,
weights b_m) gives ``L_d = h sum_m b_m L(x(tau_m), v(tau_m))`` and the virtual work of the forces
``sum_nu F_nu . dQ_nu``, ``F_nu = h sum_m b'_m l_nu(tau'_m) F(x(tau'_m), v(tau'_m), t_k + tau'_m h)``
(the force rule b', tau' defaults to the same quadrature). With ``G_nu = dL_d/dQ_nu + F_nu`` the
Lagrange-d'Alembert principle gives, from (q_k, p_k),

    G_nu = 0 (nu = 1 .. r-1),    -G_0 = p_k,    p_{k+1} = G_r.

vigen writes this as the forced DEL system of an *augmented* formation whose agents carry
``z_k = (Q^{k-1}_1, ..., Q^{k-1}_{r-1}, q_k)`` (r n coordinates: the previous interval's inner
control points and the node): with

    p^-(z_k, z_{k+1}) = (G_1, ..., G_{r-1}, -(G_0 + G_1 + ... + G_{r-1}))   over (q_k, Q^k, q_{k+1}),
    p^+(z_{k-1}, z_k) = (0, ..., 0, G_r)                                     over (q_{k-1}, Q^{k-1}, q_k),

``p^-(z_k, z_{k+1}) = p^+(z_{k-1}, z_k)`` is exactly the system above (the last block is
``-G_0 - sum G_nu = p_k`` with the inner G_nu = 0), p^- reads only the node of z_k, and its
Jacobian in z_{k+1} is, at leading order, ``(1/h) K (x) M`` with K the stiffness matrix
``int l_mu' l_nu'`` on nu, mu = 1..r: symmetric positive definite, so the sparse LU without
pivoting of the Newton solve meets no small pivot. The plan and every backend then treat it as
an implicit scheme of r n coordinates per agent; the steppers' public states are the nodes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mpmath
import sympy as sp

from .discrete import TIME_K, DiscreteSystem, H, Kernel, _energy_kernels, _grad, _jac, _tup, make_symbols
from .model import TIME, Model
from .quadrature import QuadratureRule, galerkin_nodes, galerkin_rule
from .spec_model import Galerkin

FAMILIES = ("gauss", "lobatto")
DIGITS = 17
"""Nodes, weights and basis values enter the kernels as numbers of this many digits."""


def _basis(degree: int, tau: mpmath.mpf) -> tuple[list[mpmath.mpf], list[mpmath.mpf]]:
    """l_nu(tau) and l_nu'(tau) of the Lagrange basis on c_nu = nu / r, nu = 0..r (40 digits)."""
    c = [mpmath.mpf(nu) / degree for nu in range(degree + 1)]
    values, slopes = [], []
    for nu in range(degree + 1):
        others = [c[mu] for mu in range(degree + 1) if mu != nu]
        denom = mpmath.fprod(c[nu] - x for x in others)
        values.append(mpmath.fprod(tau - x for x in others) / denom)
        slope = mpmath.mpf(0)
        for skip in range(len(others)):
            slope += mpmath.fprod(tau - x for k, x in enumerate(others) if k != skip)
        slopes.append(slope / denom)
    return values, slopes


def _num(x: mpmath.mpf) -> sp.Expr:
    """A 40-digit number as an exact-looking SymPy number: 0, +-1 exactly, else a Float of
    :data:`DIGITS` digits."""
    if abs(x) < mpmath.mpf(10) ** -30:
        return sp.Integer(0)
    for k in (1, -1):
        if abs(x - k) < mpmath.mpf(10) ** -30:
            return sp.Integer(k)
    return sp.Float(mpmath.nstr(x, DIGITS), DIGITS)


@dataclass(frozen=True)
class _Nodes:
    """Per quadrature node m: weight b_m, l_nu(tau_m), l_nu'(tau_m), and tau_m (SymPy numbers)."""

    tau: tuple[sp.Expr, ...]
    weight: tuple[sp.Expr, ...]
    value: tuple[tuple[sp.Expr, ...], ...]
    slope: tuple[tuple[sp.Expr, ...], ...]


def _nodes(degree: int, nodes: tuple[mpmath.mpf, ...], weights: tuple[mpmath.mpf, ...]) -> _Nodes:
    with mpmath.workdps(40):
        vals, slopes = zip(*(_basis(degree, t) for t in nodes), strict=True)
        return _Nodes(tuple(_num(t) for t in nodes), tuple(_num(w) for w in weights),
                      tuple(tuple(_num(x) for x in row) for row in vals),
                      tuple(tuple(_num(x) for x in row) for row in slopes))


def _force_nodes(g: Galerkin, force: QuadratureRule | None) -> _Nodes:
    if force is None:
        return _nodes(g.degree, *galerkin_nodes(g.family, g.degree))
    with mpmath.workdps(40):
        return _nodes(g.degree, tuple(mpmath.mpf(t.numerator) / t.denominator for t in force.nodes),
                      tuple(mpmath.mpf(w.numerator) / w.denominator for w in force.weights))


def _stage_terms(model: Model, g: Galerkin, force: QuadratureRule | None,
                 qa: list[sp.Matrix], qi: list[sp.Matrix], qj: list[sp.Matrix],
                 start: sp.Expr) -> tuple[list[sp.Matrix], list[sp.Matrix], list[sp.Matrix], tuple[sp.Matrix, ...]]:
    """G_nu = dL_d/dQ_nu + F_nu (nu = 0..r) for one interval: the agent part over the agent's
    control points ``qa`` and the edge's parts on i and on j over ``qi``, ``qj``; and their sum
    over nu, the interval's impulse ``h sum_m b_m (dL/dq + F)`` (agent, edge on i, edge on j),
    written with sum_nu l_nu = 1 and sum_nu l_nu' = 0 so that no (Q_r - Q_0)/h is left in it."""
    r = g.degree
    ag, ed = model.agent, model.edge
    n = model.dim
    lag = _nodes(r, *galerkin_nodes(g.family, g.degree))
    frc = _force_nodes(g, force)
    Lq, Lv = _grad(ag.lagrangian, ag.q), _grad(ag.lagrangian, ag.v)
    Vqi, Vqj = _grad(ed.potential, ed.qi), _grad(ed.potential, ed.qj)
    fi, fj = ed.force_i, ed.force_j()
    z = sp.zeros(n, 1)
    ga, gi, gj = [z] * (r + 1), [z] * (r + 1), [z] * (r + 1)
    ja, ji, jj = z, z, z

    def path(points: list[sp.Matrix], nodes: _Nodes, m: int) -> tuple[sp.Matrix, sp.Matrix]:
        x = sum((nodes.value[m][nu] * points[nu] for nu in range(r + 1)), sp.zeros(n, 1))
        v = sum((nodes.slope[m][nu] * points[nu] for nu in range(r + 1)), sp.zeros(n, 1)) / H
        return x, v

    def at_agent(expr: sp.Matrix, nodes: _Nodes, m: int) -> sp.Matrix:
        x, v = path(qa, nodes, m)
        sub = {ag.q[a]: x[a] for a in range(n)} | {ag.v[a]: v[a] for a in range(n)}
        return expr.xreplace(sub | {TIME: start + nodes.tau[m] * H})

    def at_edge(expr: sp.Matrix, nodes: _Nodes, m: int) -> sp.Matrix:
        xi, vi = path(qi, nodes, m)
        xj, vj = path(qj, nodes, m)
        sub: dict[sp.Basic, sp.Basic] = {TIME: start + nodes.tau[m] * H}
        for a in range(n):
            sub |= {ed.qi[a]: xi[a], ed.qj[a]: xj[a], ed.vi[a]: vi[a], ed.vj[a]: vj[a]}
        return expr.xreplace(sub)

    for m in range(len(lag.tau)):
        b = lag.weight[m]
        lq, lv = at_agent(Lq, lag, m), at_agent(Lv, lag, m)
        vi_, vj_ = at_edge(Vqi, lag, m), at_edge(Vqj, lag, m)
        ja, ji, jj = ja + H * b * lq, ji - H * b * vi_, jj - H * b * vj_
        for nu in range(r + 1):
            ell, slope = lag.value[m][nu], lag.slope[m][nu]
            if ell != 0 or slope != 0:
                ga[nu] = ga[nu] + H * b * ell * lq + b * slope * lv
            if ell != 0:
                gi[nu] = gi[nu] - H * b * ell * vi_
                gj[nu] = gj[nu] - H * b * ell * vj_
    agent_force = ag.force
    for m in range(len(frc.tau)):
        b = frc.weight[m]
        fa = at_agent(agent_force, frc, m) if any(c != 0 for c in agent_force) else None
        ffi, ffj = (at_edge(fi, frc, m), at_edge(fj, frc, m)) if any(c != 0 for c in fi) else (None, None)
        if fa is not None:
            ja = ja + H * b * fa
        if ffi is not None and ffj is not None:
            ji, jj = ji + H * b * ffi, jj + H * b * ffj
        for nu in range(r + 1):
            ell = frc.value[m][nu]
            if ell == 0:
                continue
            if fa is not None:
                ga[nu] = ga[nu] + H * b * ell * fa
            if ffi is not None and ffj is not None:
                gi[nu] = gi[nu] + H * b * ell * ffi
                gj[nu] = gj[nu] + H * b * ell * ffj
    return ga, gi, gj, (ja, ji, jj)


def _split(vec: tuple[sp.Symbol, ...], r: int, n: int) -> list[sp.Matrix]:
    """An augmented state (r n symbols) as its r blocks of n."""
    return [sp.Matrix(vec[k * n:(k + 1) * n]) for k in range(r)]


def derive_galerkin(model: Model, g: Galerkin, force: QuadratureRule | None) -> DiscreteSystem:
    """Every kernel of the augmented formation (module docstring); the derivative kernels are zero
    placeholders (a Galerkin stepper has no step derivatives, docs/math.md section 13)."""
    r, n = g.degree, model.dim
    big = replace(model, dim=r * n)
    sy = make_symbols(big)
    A, Ei, Ej = sy.agent, sy.edge_i, sy.edge_j

    def points(table: dict[str, tuple[sp.Symbol, ...]], first: str, rest: str) -> list[sp.Matrix]:
        """Q_0 = the node of role ``first``, Q_1..Q_r = the blocks of role ``rest``."""
        return [_split(table[first], r, n)[-1], *_split(table[rest], r, n)]

    # The interval (q_k, Q^k, q_{k+1}) starts at t_k; (q_{k-1}, Q^{k-1}, q_k) at t_k - h.
    nxt = _stage_terms(model, g, force, points(A, "q", "q_next"), points(Ei, "q", "q_next"),
                       points(Ej, "q", "q_next"), TIME_K)
    prv = _stage_terms(model, g, force, points(A, "q_prev", "q"), points(Ei, "q_prev", "q"),
                       points(Ej, "q_prev", "q"), TIME_K - H)

    def minus(gs: list[sp.Matrix]) -> sp.Matrix:
        last = -sum(gs[:r], sp.zeros(n, 1))
        return sp.Matrix.vstack(*gs[1:r], last) if r > 1 else last

    def plus(gs: list[sp.Matrix]) -> sp.Matrix:
        return sp.Matrix.vstack(sp.zeros(n * (r - 1), 1), gs[r]) if r > 1 else gs[r]

    ma, mi, mj = minus(nxt[0]), minus(nxt[1]), minus(nxt[2])  # type: ignore[arg-type]
    pa, pi, pj = plus(prv[0]), plus(prv[1]), plus(prv[2])
    p_minus = Kernel("p_minus", ("q", "q_next"), {"i": _tup(ma)}, {"i": _tup(mi), "j": _tup(mj)})
    p_plus = Kernel("p_plus", ("q_prev", "q"), {"i": _tup(pa)}, {"i": _tup(pi), "j": _tup(pj)})
    jump = tuple(_jump_rows(part, r, n) for part in nxt[3])
    p_jump = Kernel("p_jump", ("q", "q_next"), {"i": _tup(jump[0])}, {"i": _tup(jump[1]), "j": _tup(jump[2])})
    jacobian = Kernel("jacobian", ("q", "q_next"), {"aa": _jac(ma, A["q_next"])},
                      {"ii": _jac(mi, Ei["q_next"]), "ij": _jac(mi, Ej["q_next"]),
                       "ji": _jac(mj, Ei["q_next"]), "jj": _jac(mj, Ej["q_next"])})
    residual = Kernel("residual", ("q_prev", "q", "q_next"), {"i": _tup(pa - ma)},
                      {"i": _tup(pi - mi), "j": _tup(pj - mj)})
    # The energies and p_0 of the nodes: the linear system's kernels on the nodes' symbols.
    small = make_symbols(model)
    node: dict[sp.Symbol, sp.Symbol] = {}
    for role in ("q_prev", "q", "q_next", "v0"):
        for table_small, table_big in ((small.agent, A), (small.edge_i, Ei), (small.edge_j, Ej)):
            if role in table_small:
                node |= dict(zip(table_small[role], table_big[role][(r - 1) * n:]))
    energy, energy_paper = _energy_kernels(model, small)
    energy = _on(energy, node)
    energy_paper = _on(energy_paper, node)
    ag = model.agent
    p0 = _grad(ag.lagrangian, ag.v).xreplace({ag.q[a]: A["q"][(r - 1) * n + a] for a in range(n)}
                                              | {ag.v[a]: A["v0"][(r - 1) * n + a] for a in range(n)})
    p_initial = Kernel("p_initial", ("q", "v0"), {"i": (*(sp.Integer(0),) * ((r - 1) * n), *_tup(p0))}, {})
    zero = (sp.Integer(0),) * (r * n) ** 2
    blocks = ({"aa": zero}, {"ii": zero, "ij": zero, "ji": zero, "jj": zero})
    skipped = ("a Galerkin stepper: the derivatives of its step are not generated (docs/math.md section 13)")
    rule = galerkin_rule(g.family, g.degree)
    return DiscreteSystem(big, rule, rule if force is None else force, rule, sy, p_minus, p_plus, jacobian,
                          residual, energy, energy_paper, p_initial, Kernel("dr_dqprev", ("q_prev", "q"), *blocks),
                          Kernel("dr_dq", ("q_prev", "q", "q_next"), *blocks),
                          Kernel("dstart_dq", ("q", "q_next", "v0"), *blocks),
                          Kernel("dstart_dv0", ("q", "v0"), {"aa": zero}, {}), skipped, 0, None, residual, p_jump)


def _jump_rows(part: sp.Matrix, r: int, n: int) -> sp.Matrix:
    """The impulse in the augmented layout: zero inner rows, the node's last."""
    return sp.Matrix.vstack(sp.zeros(n * (r - 1), 1), part) if r > 1 else part


def _on(kernel: Kernel, node: dict[sp.Symbol, sp.Symbol]) -> Kernel:
    """``kernel`` with its symbols replaced by ``node``'s (the nodes of the augmented states)."""
    def on(out: dict[str, tuple[sp.Expr, ...]]) -> dict[str, tuple[sp.Expr, ...]]:
        return {t: tuple(e.xreplace(node) for e in es) for t, es in out.items()}

    return Kernel(kernel.name, kernel.roles, on(kernel.agent_out), on(kernel.edge_out))
