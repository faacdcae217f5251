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

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from .errors import CheckFailure
from .model import build_model
from .spec_model import Spec

Array = NDArray[np.float64]


def _vectorized(exprs: list[sp.Expr], args: list[sp.Symbol]) -> Callable[..., list[Array]]:
    """numpy function of ``args`` (arrays) returning one array per expression."""
    fn = sp.lambdify(args, exprs, modules="numpy")

    def call(*values: Array) -> list[Array]:
        size = values[0].shape[0]
        return [np.broadcast_to(np.asarray(r, dtype=np.float64), (size,)) for r in fn(*values)]

    return call


def expression_callables(spec: Spec) -> tuple[Callable[[Array], Array], Callable[[Array, Array], Array]]:
    """``grad_V(q) -> (s, n)`` and ``force(q, v) -> (s, n)`` of the spec's continuous model."""
    model = build_model(spec)
    n, s = model.dim, model.agents
    ag, ed = model.agent, model.edge
    edges = np.array(model.edges, dtype=np.intp).reshape(-1, 2)
    I, J = edges[:, 0], edges[:, 1]
    eargs = [*ed.qi, *ed.qj, *ed.vi, *ed.vj, *ed.params]
    aargs = [*ag.q, *ag.v, *ag.params]
    grad_i = [sp.diff(ed.potential, x) for x in ed.qi]
    grad_j = [sp.diff(ed.potential, x) for x in ed.qj]
    fi, fj = list(ed.force_i), list(ed.force_j())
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

    def edge_terms(q: Array, v: Array) -> list[Array]:
        cols = [q[I, a] for a in range(n)] + [q[J, a] for a in range(n)]
        cols += [v[I, a] for a in range(n)] + [v[J, a] for a in range(n)]
        return edge_fn(*cols, *eparams)

    def scatter(on_i: list[Array], on_j: list[Array]) -> Array:
        out = np.zeros((s, n))
        np.add.at(out, I, np.column_stack(on_i))
        np.add.at(out, J, np.column_stack(on_j))
        return out

    def grad_v(q: Array) -> Array:
        r = edge_terms(q, np.zeros_like(q))
        out = scatter(r[:n], r[n:2 * n])
        if has_agent_potential:
            cols = [q[:, a] for a in range(n)] + [np.zeros(s) for _ in range(n)]
            out += np.column_stack(agent_grad_fn(*cols, *aparams))
        return out

    def force(q: Array, v: Array) -> Array:
        r = edge_terms(q, v)
        out = scatter(r[2 * n:3 * n], r[3 * n:])
        if model.has_agent_force:
            cols = [q[:, a] for a in range(n)] + [v[:, a] for a in range(n)]
            out += np.column_stack(agent_fn(*cols, *aparams))
        return out

    return grad_v, force
