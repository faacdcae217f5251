"""Scheme class, derived from the equations (docs/math.md section 4), and the expected order.

The update solves ``p^-(q_k, q_{k+1}) = p`` for ``q_{k+1}``. Write ``B = dp^-/dq_{k+1}``:

- ``explicit-local``:  p^- is affine in q_{k+1} with a constant B that is block diagonal
  per agent: ``q_{k+1,i} = B_ii^{-1} (p_i - p_i^-(q_k, 0))``, each agent needs only its
  neighbours' current and previous states.
- ``explicit-global``: affine with a constant B that couples neighbours: one constant
  linear solve, factored once.
- ``implicit``: B depends on the state (or p^- is not affine): Newton on the residual.

When every n x n block of B is a multiple of the identity, ``B = B_s ⊗ I_n`` and a single
s x s factor serves all n coordinates (``kronecker``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import sympy as sp

from .discrete import (
    TIME_K,
    DiscreteSystem,
    H,
    JacobianTooLarge,
    Kernel,
    derivative,
    derive,
    legendre_transforms,
    make_symbols,
)
from .errors import SpecError, UserError
from .expr import derivative_size, expand_if_small
from .model import Model, build_model
from .quadrature import QuadratureRule
from .spec_model import Expression, Galerkin, Spec, Start


class SchemeClass(str, Enum):
    EXPLICIT_LOCAL = "explicit-local"
    EXPLICIT_GLOBAL = "explicit-global"
    IMPLICIT = "implicit"


@dataclass(frozen=True)
class Scheme:
    """What the backends generate, with the derived facts about it.

    ``reason`` is one sentence saying why the class is what it is.
    ``kronecker`` says that B = B_s ⊗ I_n. ``order`` is the expected global order of
    accuracy with this start.
    """

    system: DiscreteSystem
    scheme_class: SchemeClass
    reason: str
    kronecker: bool
    order: int
    start: Start

    @property
    def explicit(self) -> bool:
        return self.scheme_class is not SchemeClass.IMPLICIT


def _state_symbols(system: DiscreteSystem) -> set[sp.Symbol]:
    """The states, and the time t_k: a B that changes with time cannot be factored once."""
    sy = system.symbols
    out: set[sp.Symbol] = {TIME_K}
    for table in (sy.agent, sy.edge_i, sy.edge_j):
        for syms in table.values():
            out |= set(syms)
    return out


def _constant(exprs: tuple[sp.Expr, ...], state: set[sp.Symbol]) -> bool:
    return all(e.free_symbols.isdisjoint(state) for e in exprs)


_KRON_EXPAND_TERMS = 2000
"""Largest sum (in terms) that the Kronecker test may build to compare diagonal entries."""


def _scalar_identity(block: tuple[sp.Expr, ...], n: int) -> bool:
    """True when the row-major n x n block is provably c * I_n.

    Every off-diagonal entry must be 0 and every diagonal entry equal the first, either
    structurally or because their difference expands to 0 within ``_KRON_EXPAND_TERMS``
    terms. The test is bounded: ``sp.simplify`` ran past 300 s on the diagonal Hessian
    of ``(r[0] + 1)**64 + (r[1] + 1)**64`` under the midpoint rule. An undecided block
    counts as not Kronecker, which is always safe: the backends then solve with the full
    matrix instead of one factor per coordinate.
    """
    if any(block[r * n + c] != 0 for r in range(n) for c in range(n) if r != c):
        return False
    diag = block[0]
    for r in range(1, n):
        e = block[r * n + r]
        if e != diag and expand_if_small(e - diag, _KRON_EXPAND_TERMS) != 0:
            return False
    return True


def _term_nonaffine(model: Model, lag: QuadratureRule, frc: QuadratureRule, pot: QuadratureRule) -> list[str]:
    """Which terms of p^- make it non-affine in q_{k+1} (for the implicit reason)."""
    names: list[str] = []
    sy = make_symbols(model)
    col = sp.Matrix
    A, Ei, Ej = sy.agent, sy.edge_i, sy.edge_j
    nexts = set(A["q_next"]) | set(Ei["q_next"]) | set(Ej["q_next"])
    state = set(A["q"]) | set(Ei["q"]) | set(Ej["q"]) | nexts

    def bad(m: sp.Matrix) -> bool:
        for e in m:
            for x in nexts:
                if not sp.diff(e, x).free_symbols.isdisjoint(state):
                    return True
        return False

    parts = {
        "the kinetic term (agent Lagrangian)": (True, False, False),
        "the potential": (False, True, False),
        "the forces": (False, False, True),
    }
    from dataclasses import replace

    for label, (keep_l, keep_v, keep_f) in parts.items():
        ag = replace(model.agent, lagrangian=model.agent.lagrangian if keep_l else sp.Integer(0),
                     force=model.agent.force if keep_f else sp.zeros(model.dim, 1))
        ed = replace(model.edge, potential=model.edge.potential if keep_v else sp.Integer(0),
                     force_i=model.edge.force_i if keep_f else sp.zeros(model.dim, 1),
                     force_j_given=model.edge.force_j_given if keep_f else None)
        t = legendre_transforms(replace(model, agent=ag, edge=ed), lag, frc,
                                col(A["q"]), col(A["q_next"]), col(Ei["q"]), col(Ei["q_next"]),
                                col(Ej["q"]), col(Ej["q_next"]), pot)
        if bad(t.agent_minus) or bad(t.edge_minus_i) or bad(t.edge_minus_j):
            names.append(label)
    return names


def _interior(rule: QuadratureRule) -> str:
    inner = [str(t) for t in rule.nodes if 0 < t < 1]
    return ", ".join(inner)


def expected_order(lag: QuadratureRule, frc: QuadratureRule, forced: bool, start: Start,
                   pot: QuadratureRule | None = None) -> int:
    """Global order: 2 when the discrete Lagrangian (and, if there are forces, the force
    rule) is symmetric under tau -> 1 - tau and the start is the Legendre one; else 1.
    An inconsistent rule (weights not summing to 1) gives order 0: the scheme does not
    converge to the model.

    The linear interpolant caps every rule at order 2, symmetric rules reach it, and
    ``q_1 = q_0 + h v_0`` costs an order (docs/math.md section 3). Verified by measurement in
    the tests.
    """
    pot = lag if pot is None else pot
    if not (lag.consistent and pot.consistent and (frc.consistent or not forced)):
        return 0
    sym = lag.symmetric and pot.symmetric and (frc.symmetric or not forced)
    if start is Start.EULER:
        return 1
    return 2 if sym else 1


def classify(system: DiscreteSystem, start: Start) -> Scheme:
    """Derive the scheme class from ``B = dp^-/dq_{k+1}`` (module docstring)."""
    n = system.model.dim
    state = _state_symbols(system)
    jac = system.jacobian
    blocks_const = _constant(jac.agent_out["aa"], state) and all(
        _constant(b, state) for b in jac.edge_out.values())
    lag, frc, pot = system.lagrangian_rule, system.force_rule, system.potential_rule
    forced = system.model.has_edge_force or system.model.has_agent_force
    order = expected_order(lag, frc, forced, start, pot)
    kron = all(_scalar_identity(b, n) for b in [jac.agent_out["aa"], *jac.edge_out.values()])

    if not blocks_const:
        culprits = _term_nonaffine(system.model, lag, frc, pot)
        where = []
        for c in culprits:
            rule = {"the forces": frc, "the potential": pot}.get(c, lag)
            inner = _interior(rule)
            how = (f"evaluated at tau = {inner} between q_k and q_{{k+1}}" if inner
                   else "through v_k = (q_{k+1} - q_k)/h")
            verb = "depend" if c == "the forces" else "depends"
            where.append(f"{c} under the {rule.name} rule {verb} nonlinearly on q_{{k+1}} ({how})")
        reason = "implicit: " + ("; ".join(where) if where else "dp^-/dq_{k+1} depends on the state or on time")
        return Scheme(system, SchemeClass.IMPLICIT, reason, kron, order, start)

    coupled = any(any(e != 0 for e in jac.edge_out[t]) for t in ("ij", "ji"))
    if coupled:
        reason = (f"explicit-global: p^- is affine in q_{{k+1}} with a constant matrix, but the "
                  f"{frc.name} force rule evaluates the edge force with v_k = (q_{{k+1}} - q_k)/h, "
                  "coupling q_{k+1} of neighbours: one constant linear solve, factored once")
        return Scheme(system, SchemeClass.EXPLICIT_GLOBAL, reason, kron, order, start)
    reason = ("explicit-local: p^- is affine in q_{k+1} with a constant block-diagonal matrix, "
              "so each agent's q_{k+1} needs only its own and its neighbours' q_k, q_{k-1}")
    return Scheme(system, SchemeClass.EXPLICIT_LOCAL, reason, kron, order, start)


def derive_scheme(model: Model, lag: QuadratureRule, frc: QuadratureRule, start: Start,
                  pot: QuadratureRule | None = None) -> Scheme:
    """Derive the discrete system for ``model`` with these rules and classify it."""
    return classify(derive(model, lag, frc, pot), start)


def scheme_for(spec: Spec) -> Scheme:
    """Run the symbolic stages for ``spec``: model, discrete system, scheme class.

    A Jacobian over its ceiling is reported at the spec line of the term whose second
    derivatives make it large (:func:`_largest_term`).
    """
    d = spec.discretization
    model = build_model(spec)
    if d.galerkin is not None:
        try:
            return galerkin_scheme(model, d.galerkin, d.start)
        except SpecError:
            raise
        except UserError as exc:  # say which spec and field
            raise UserError(f"{spec.source}: discretization.lagrangian: {exc}") from None
    try:
        scheme = derive_scheme(model, d.lagrangian, d.force, d.start, d.potential_rule)
    except JacobianTooLarge as exc:
        where = _largest_term(spec, model)
        if where is None:
            raise SpecError(spec.source, None, "discretization", str(exc)) from None
        raise SpecError(spec.source, where.line, where.path, str(exc)) from None
    comp = d.composition
    if comp is None:
        return scheme
    # The spec stage refused a base that is not symmetric and second order (docs/math.md 12).
    assert scheme.order == 2, scheme.order
    return replace(scheme, order=comp.order,
                   reason=f"{scheme.reason}; composed as {comp.name} ({comp.describe}), each stage this scheme "
                          f"at gamma_i h: a symmetric composition of a symmetric second-order map, order "
                          f"{comp.order}")


def galerkin_scheme(model: Model, g: Galerkin, start: Start) -> Scheme:
    """The augmented system of a Galerkin discrete Lagrangian (:mod:`vigen.galerkin`), classified
    from its B: implicit whenever the polynomial's inner nodes see a nonlinear term. The expected
    order is 2r, or min(2r, d + 1) with the spec's own force rule of degree d (to round-off, its
    ``numeric_degree``) and forces."""
    from .galerkin import derive_galerkin

    system = derive_galerkin(model, g, g.force)
    forced = model.has_edge_force or model.has_agent_force
    order = g.order if g.force is None or not forced else min(g.order, g.force.numeric_degree + 1)
    state = _state_symbols(system)
    jac = system.jacobian
    const = _constant(jac.agent_out["aa"], state) and all(_constant(b, state) for b in jac.edge_out.values())
    inner = f"{g.degree - 1} inner control point" + ("s" if g.degree > 2 else "")
    what = (f"a {g.describe()}: one step solves for the {inner} and q_{{k+1}} of every agent together"
            if g.degree > 1 else f"a {g.describe()}")
    if not const:
        reason = (f"implicit: {what}, and the terms at the quadrature nodes depend nonlinearly on them "
                  f"(Newton on {g.degree} n unknowns per agent); expected order {order}")
        return Scheme(system, SchemeClass.IMPLICIT, reason, False, order, start)
    if g.degree > 1:
        # The explicit path of the steppers solves on the nodes' shape, not the augmented one.
        raise UserError(f"{g.describe()}: the model is linear in the states (a constant Newton matrix), which the "
                        "Galerkin steppers do not run yet; expected a model with a nonlinear potential, or a "
                        "composition of the trapezoidal scheme")
    coupled = any(any(e != 0 for e in jac.edge_out[t]) for t in ("ij", "ji"))
    kind = SchemeClass.EXPLICIT_GLOBAL if coupled else SchemeClass.EXPLICIT_LOCAL
    reason = f"{kind.value}: {what}, affine in them with a constant matrix; expected order {order}"
    return Scheme(system, kind, reason, False, order, start)


def _largest_term(spec: Spec, model: Model) -> Expression | None:
    """The user expression with the largest (estimated) second derivatives in the states,
    the ones the Newton matrix is made of; None when no term is an expression."""
    ag, ed = model.agent, model.edge
    states = {"lagrangian": (*ag.q, *ag.v), "agent_force": (*ag.q, *ag.v),
              "potential": (*ed.qi, *ed.qj), "force": (*ed.qi, *ed.qj, *ed.vi, *ed.vj)}
    firsts = {"lagrangian": [derivative(ag.lagrangian, x) for x in states["lagrangian"]],
              "agent_force": list(ag.force),
              "potential": [derivative(ed.potential, x) for x in states["potential"]],
              "force": list(ed.force_i)}
    terms = {"lagrangian": spec.lagrangian.expr if spec.lagrangian else None,
             "agent_force": spec.agent_force.expr if spec.agent_force else None,
             "potential": spec.potential.expr, "force": spec.force.expr}
    best: tuple[int, Expression] | None = None
    for name, expr in terms.items():
        if expr is None:
            continue
        ops = sum(derivative_size(f, x) for f in firsts[name] for x in states[name])
        if best is None or ops > best[0]:
            best = (ops, expr)
    return None if best is None else best[1]


__all__ = ["H", "Kernel", "Scheme", "SchemeClass", "classify", "derive_scheme", "expected_order", "scheme_for"]
