"""Continuous-model callables for expression-valued specs, for the reference integrator.

The hand-written :class:`vigen.reference.ResidualVI` does the discrete mechanics
(quadrature, Legendre transforms, root finding) itself; it needs ``grad V(q)`` and
``F(q, v)`` of the whole formation. For the built-in model those are hand-written too;
for user expressions they are taken from the parsed continuous model (gradients by
SymPy, evaluated with numpy over all edges at once). The discrete derivation, which is
what the generated steppers add, stays independent of SymPy's kernels.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from .errors import CheckFailure
from .model import TIME, build_model
from .spec_model import Spec

Array = NDArray[np.float64]


def time_dependent(spec: Spec) -> bool:
    """Whether the spec's forces or paths depend on time (then ``force`` takes ``t``):
    :attr:`vigen.model.Model.time_dependent`."""
    return build_model(spec).time_dependent


def path_expressions(spec: Spec) -> dict[int, list[sp.Expr]]:
    """Each path leader's coordinates as SymPy expressions in :data:`vigen.model.TIME` (the
    whitelist parser), by agent: what the reference and the continuous comparisons evaluate."""
    from .expr import parse_expression

    return {lead.agent: [parse_expression(e, {"t": TIME}, {}, shape="scalar", dim=spec.dimension,
                                          file=spec.source) for e in lead.path]
            for lead in spec.leaders if lead.path is not None}


def path_functions(spec: Spec) -> dict[int, Callable[[float], Array]]:
    """Each path leader's position ``t -> (n,)``, from its expressions (:func:`path_expressions`, numpy)."""
    out: dict[int, Callable[[float], Array]] = {}
    for agent, comps in path_expressions(spec).items():
        fn = sp.lambdify([TIME], comps, modules="numpy")

        def position(t: float, fn: Callable[..., Any] = fn, size: int = len(comps)) -> Array:
            # numpy scalars: a pole or an overflow gives inf or nan (reported as such), not an exception
            with np.errstate(all="ignore"):
                try:
                    return np.asarray([float(c) for c in fn(np.float64(t))], dtype=np.float64)
                except (ArithmeticError, ValueError, TypeError):
                    return np.full(size, np.nan)

        out[agent] = position
    return out


def _vectorized(exprs: list[sp.Expr], args: list[sp.Symbol]) -> Callable[..., list[Array]]:
    """numpy function of ``args`` (arrays) returning one array per expression."""
    fn = sp.lambdify(args, exprs, modules="numpy")

    def call(*values: Array) -> list[Array]:
        size = values[0].shape[0]
        return [np.broadcast_to(np.asarray(r, dtype=np.float64), (size,)) for r in fn(*values)]

    return call


def expression_callables(spec: Spec) -> tuple[Callable[[Array], Array], Callable[..., Array]]:
    """``grad_V(q) -> (s, n)`` and ``force(q, v) -> (s, n)`` of the spec's continuous model."""
    model = build_model(spec)
    n, s = model.dim, model.agents
    ag, ed = model.agent, model.edge
    edges = np.array(model.edges, dtype=np.intp).reshape(-1, 2)
    I, J = edges[:, 0], edges[:, 1]
    eargs = [*ed.qi, *ed.qj, *ed.vi, *ed.vj, *ed.params, TIME]
    aargs = [*ag.q, *ag.v, *ag.params, TIME]
    # A directed edge (docs/math.md section 10) is split here by numbers, not by the model's
    # symbolic split: each end's gradient of the potential as written, with its own parameters.
    directed = ed.raw_potential is not None and ed.spec_force is not None
    potential = ed.raw_potential if directed else ed.potential
    assert potential is not None
    grad_i = [sp.diff(potential, x) for x in ed.qi]
    grad_j = [sp.diff(potential, x) for x in ed.qj]
    fi, fj = (list(ed.force_i), list(ed.force_j())) if ed.spec_force is None else \
        (list(ed.spec_force[0]), list(ed.spec_force[1]))
    edge_fn = _vectorized(grad_i + grad_j + fi + fj, eargs)
    agent_fn = _vectorized(list(ag.force), aargs)
    # The reference's Lagrangian is sum_i m_i|v_i|^2/2 - V(q): a user agent Lagrangian
    # L_i = m|v|^2/2 - U_i(q) enters it as the agent potential U_i.
    m = ag.params[0]
    extra = sp.expand(ag.lagrangian - m * sum((x**2 for x in ag.v), sp.Integer(0)) / 2)
    if not extra.free_symbols.isdisjoint(set(ag.v)):
        raise CheckFailure("the reference integrator needs an agent Lagrangian of the form "
                           "m*dot(v, v)/2 - U(q); this one cannot be checked against it")
    agent_grad = [sp.diff(-extra, x) for x in ag.q]
    has_agent_potential = any(g != 0 for g in agent_grad)
    agent_grad_fn = _vectorized(agent_grad, aargs)
    eparams = [np.asarray(v, dtype=np.float64) for v in ed.values]
    aparams = [np.asarray(v, dtype=np.float64) for v in ag.values]
    # The same tables with every directed parameter's two ends exchanged.
    position = {p: k for k, p in enumerate(ed.params)}
    swapped = list(eparams)
    for a_end, b_end in ed.ends:
        swapped[position[a_end]], swapped[position[b_end]] = eparams[position[b_end]], eparams[position[a_end]]

    def edge_terms(q: Array, v: Array, params: list[Array] = eparams, t: float = 0.0) -> list[Array]:
        cols = [q[I, a] for a in range(n)] + [q[J, a] for a in range(n)]
        cols += [v[I, a] for a in range(n)] + [v[J, a] for a in range(n)]
        return edge_fn(*cols, *params, np.full(len(I), t))

    def edge_gradients(q: Array) -> tuple[list[Array], list[Array]]:
        """dV_c/dq_i and dV_c/dq_j per edge: each the mean of the ends' gradients."""
        r = edge_terms(q, np.zeros_like(q))
        if not directed:
            return r[:n], r[n:2 * n]
        other = edge_terms(q, np.zeros_like(q), swapped)
        return ([(r[a] + other[a]) / 2 for a in range(n)], [(r[n + a] + other[n + a]) / 2 for a in range(n)])

    def remainder(q: Array) -> Array:
        """-dV/dq_i with end i's parameters, -dV/dq_j with end j's, less the conservative part."""
        r = edge_terms(q, np.zeros_like(q))
        other = edge_terms(q, np.zeros_like(q), swapped)
        gi, gj = edge_gradients(q)
        return scatter([-r[a] + gi[a] for a in range(n)], [-other[n + a] + gj[a] for a in range(n)])

    def scatter(on_i: list[Array], on_j: list[Array]) -> Array:
        out = np.zeros((s, n))
        np.add.at(out, I, np.column_stack(on_i))
        np.add.at(out, J, np.column_stack(on_j))
        return out

    def grad_v(q: Array) -> Array:
        out = scatter(*edge_gradients(q))
        if has_agent_potential:
            cols = [q[:, a] for a in range(n)] + [np.zeros(s) for _ in range(n)]
            out += np.column_stack(agent_grad_fn(*cols, *aparams, np.zeros(s)))
        return out

    def force(q: Array, v: Array, t: float = 0.0) -> Array:
        """Every non-conservative force at time t (a force without t ignores it)."""
        r = edge_terms(q, v, eparams, t)
        out = scatter(r[2 * n:3 * n], r[3 * n:])
        if directed:
            out += remainder(q)
        if model.has_agent_force:
            cols = [q[:, a] for a in range(n)] + [v[:, a] for a in range(n)]
            out += np.column_stack(agent_fn(*cols, *aparams, np.full(s, t)))
        return out

    return grad_v, force
