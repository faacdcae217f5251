"""SymPy -> CasADi SX, deterministically, and the constant matrix of explicit schemes.

The translation walks the SymPy tree itself (no ``lambdify``, no string round trip):
``Add`` and ``Mul`` fold their arguments left to right in SymPy's canonical order,
integer powers become products of squares, ``x**(1/2)`` becomes ``sqrt``; ``h`` is
replaced by its numeric value so CasADi folds it into the constants. Each kernel block
comes from the plan after one ``sympy.cse(order='canonical')`` (the same form the
Python backend prints), so the operation order, and the generated C, is the same on
every run.

Public pieces, used by the C code generator and by the CasADi runtime backend; all of
them read the plan (:mod:`vigen.plan`), whose blocks are already tidied and CSE'd:

- :func:`to_sx` one expression;
- :func:`kernel_functions` the agent block and the edge block of a plan kernel as
  ``casadi.Function`` objects with one input per role (and ``par``);
- :func:`apply_factor` ``B^{-1} rhs`` in SX by substitution with the plan's factor;
- :func:`sx_step_function` the whole explicit step of a small formation as one SX
  function (the plan's :class:`~vigen.plan.Unrolled` and its factor, numbers folded in).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction

import casadi as ca
import sympy as sp

from ...codeform import Block
from ...factor import SparseFactor
from ...plan import STEP_NAME, KernelPlan, Plan

_UNARY: dict[type, Callable[[ca.SX], ca.SX]] = {
    sp.exp: ca.exp,
    sp.log: ca.log,
    sp.sin: ca.sin,
    sp.cos: ca.cos,
    sp.tan: ca.tan,
    sp.tanh: ca.tanh,
    sp.sinh: ca.sinh,
    sp.cosh: ca.cosh,
    sp.atan: ca.atan,
    sp.asin: ca.asin,
    sp.acos: ca.acos,
    sp.Abs: ca.fabs,
}


def _int_power(x: ca.SX, k: int) -> ca.SX:
    """x**k for an integer k >= 1 by squaring (x**2 is CasADi's ``sq``)."""
    if k == 1:
        return x
    half = _int_power(x, k // 2)
    sq = half * half if k // 2 > 1 else x**2
    return sq * x if k % 2 else sq


def to_sx(expr: sp.Expr, table: dict[sp.Symbol, ca.SX], memo: dict[sp.Expr, ca.SX] | None = None) -> ca.SX:
    """The SX of ``expr``; ``table`` maps every free symbol to an SX (or a number).

    ``memo`` shares identical subtrees (structural equality), so a repeated
    subexpression is computed once.
    """
    if memo is None:
        memo = {}
    hit = memo.get(expr)
    if hit is not None:
        return hit
    out: ca.SX
    if isinstance(expr, sp.Symbol):
        if expr not in table:
            raise KeyError(f"symbol {expr} has no SX value")
        out = table[expr]
    elif isinstance(expr, sp.Integer):
        out = ca.SX(float(int(expr)))
    elif isinstance(expr, sp.Rational):
        out = ca.SX(float(Fraction(int(expr.p), int(expr.q))))
    elif isinstance(expr, sp.Float):
        out = ca.SX(float(expr))
    elif isinstance(expr, sp.NumberSymbol):  # pi, and E from exp(1)
        out = ca.SX(float(expr))
    elif isinstance(expr, sp.Add):
        args = [to_sx(a, table, memo) for a in expr.args]
        out = args[0]
        for a in args[1:]:
            out = out + a
    elif isinstance(expr, sp.Mul):
        coeff, rest = expr.as_coeff_Mul()
        if coeff == -1:
            out = -to_sx(rest, table, memo)
        else:
            args = [to_sx(a, table, memo) for a in expr.args]
            out = args[0]
            for a in args[1:]:
                out = out * a
    elif isinstance(expr, sp.Pow):
        base, e = expr.args
        b = to_sx(base, table, memo)
        if isinstance(e, sp.Integer):
            k = int(e)
            if k == 0:
                out = ca.SX(1.0)
            elif k > 0:
                out = _int_power(b, k)
            else:
                out = 1 / _int_power(b, -k)
        elif isinstance(e, sp.Rational) and e.q == 2:
            root = ca.sqrt(b)
            k = int(e.p)
            if k == 1:
                out = root
            elif k == -1:
                out = 1 / root
            elif k > 0:
                out = _int_power(b, k // 2) * root
            else:
                out = 1 / (_int_power(b, (-k) // 2) * root)
        elif isinstance(e, (sp.Rational, sp.Float)):
            out = b ** float(e)
        else:
            out = b ** to_sx(e, table, memo)
    elif type(expr) in _UNARY:
        out = _UNARY[type(expr)](to_sx(expr.args[0], table, memo))
    else:
        raise NotImplementedError(f"no CasADi translation for {type(expr).__name__}: {expr}")
    memo[expr] = out
    return out


def block_to_sx(block: Block, table: dict[sp.Symbol, ca.SX]) -> dict[str, ca.SX]:
    """Every output of a plan block (tag -> column SX), temporaries first."""
    tab = dict(table)
    memo: dict[sp.Expr, ca.SX] = {}
    for sym, e in block.temps:
        tab[sym] = to_sx(e, tab, memo)
    return {tag: ca.vertcat(*[to_sx(e, tab, memo) for e in block.outputs[tag]]) if block.outputs[tag]
            else ca.SX(0, 1) for tag in sorted(block.outputs)}


@dataclass(frozen=True)
class KernelFunctions:
    """The CasADi functions of one plan kernel.

    ``agent(role..., par) -> (tag...)`` for one agent, ``par`` being the agent's
    parameter row (mass first); ``edge(role_i, role_j, ..., [par]) -> (tag...)`` for one
    edge (``None`` when the kernel has no edge part); ``par`` is present only when the
    model has edge parameters. Inputs and outputs are named; outputs in sorted tag order.
    """

    kernel: KernelPlan
    agent: ca.Function
    edge: ca.Function | None


def _param_table(plan: Plan, kind: str, par: ca.SX) -> dict[sp.Symbol, ca.SX]:
    table = plan.agent_params if kind == "agent" else plan.edge_params
    return {sp.Symbol(code): par[k] for k, code in enumerate(table.code)}


def kernel_functions(plan: Plan, kernel: KernelPlan, step: float, prefix: str = "") -> KernelFunctions:
    """CasADi functions for the agent and edge blocks of ``kernel`` with ``h = step``."""
    n = plan.dim
    a_par = ca.SX.sym("par", len(plan.agent_params))
    table: dict[sp.Symbol, ca.SX] = {sp.Symbol(STEP_NAME): ca.SX(float(step))} | _param_table(plan, "agent", a_par)
    a_in: list[ca.SX] = []
    for role, syms in kernel.agent.inputs.items():
        x = ca.SX.sym(role, n)
        a_in.append(x)
        for a, s in enumerate(syms):
            table[s] = x[a]
    a_out = block_to_sx(kernel.agent, table)
    agent = ca.Function(f"{prefix}{kernel.name}_agent", [*a_in, a_par], list(a_out.values()),
                        [*kernel.agent.inputs, "par"], list(a_out))
    edge = None
    if kernel.edge is not None:
        e_table: dict[sp.Symbol, ca.SX] = {sp.Symbol(STEP_NAME): ca.SX(float(step))}
        e_in: list[ca.SX] = []
        for name, syms in kernel.edge.inputs.items():
            x = ca.SX.sym(name, n)
            e_in.append(x)
            for a, s in enumerate(syms):
                e_table[s] = x[a]
        names = list(kernel.edge.inputs)
        if len(plan.edge_params):
            e_par = ca.SX.sym("par", len(plan.edge_params))
            e_table |= _param_table(plan, "edge", e_par)
            e_in.append(e_par)
            names.append("par")
        e_out = block_to_sx(kernel.edge, e_table)
        edge = ca.Function(f"{prefix}{kernel.name}_edge", e_in, list(e_out.values()), names, list(e_out))
    return KernelFunctions(kernel, agent, edge)


# --------------------------------------------------------------- the factor in SX


def apply_factor(f: SparseFactor, rhs: Sequence[ca.SX], width: int) -> list[ca.SX]:
    """``B^{-1} rhs`` by forward and back substitution with ``f`` (numbers folded in).

    ``rhs`` is the flat agent-major right-hand side; a row of the factor covers
    ``width`` consecutive entries (an agent's n coordinates under ``B = B_s ⊗ I_n``).
    The operations are those of :func:`vigen.sparse.substitute`, row by row.
    """
    rows = [[rhs[f.perm[k] * width + c] for c in range(width)] for k in range(f.size)]
    for k in range(f.size):
        for p in range(f.ptr[k], f.ptr[k + 1]):
            lkj = f.l[p]
            if lkj != 0.0:
                j = f.cols[p]
                rows[k] = [a - lkj * b for a, b in zip(rows[k], rows[j], strict=True)]
    for k in range(f.size - 1, -1, -1):
        rows[k] = [a * f.inv_diag[k] for a in rows[k]]
        for p in range(f.ptr[k], f.ptr[k + 1]):
            ujk = f.u[p]
            if ujk != 0.0:
                j = f.cols[p]
                rows[j] = [a - ujk * b for a, b in zip(rows[j], rows[k], strict=True)]
    out: list[ca.SX] = [ca.SX(0.0)] * (f.size * width)
    for k in range(f.size):
        for c in range(width):
            out[f.perm[k] * width + c] = rows[k][c]
    return out


# ------------------------------------------------------------------ whole-step SX


def sx_step_function(plan: Plan, step: float, name: str = "step_full") -> ca.Function:
    """The whole explicit step ``q_{k+1} = q_k + B^{-1} rhs(q_{k-1}, q_k)`` as one SX function.

    ``rhs = p^+(q_{k-1}, q_k) - p^-(q_k, q_k)`` from the plan's :class:`~vigen.plan.Unrolled`
    (every agent and edge written out, one CSE), ``B^{-1}`` applied by substitution with
    the plan's factor; h and the factor's entries are numbers. Inputs ``q_prev``,
    ``q`` and output ``q_next``, each ``s*n`` agent-major. Parameters are numbers too,
    except run-time ones (B does not depend on them, or there would be no unrolled
    step): their columns are read from two more inputs, ``apar`` (the agent table,
    row-major, ``s * len(agent_params)``) and, with edge parameters, ``epar`` (likewise),
    the layout of the C work struct's tables.
    """
    un, f = plan.unrolled, plan.solve.factor
    if un is None or f is None:
        raise ValueError("sx_step_function needs an explicit plan with an unrolled step")
    s, n = plan.agents, plan.dim
    qp = ca.SX.sym("q_prev", s * n)
    qc = ca.SX.sym("q", s * n)
    table: dict[sp.Symbol, ca.SX] = {sp.Symbol(STEP_NAME): ca.SX(float(step))}
    for i in range(s):
        for a in range(n):
            table[un.qp[i][a]] = qp[i * n + a]
            table[un.qc[i][a]] = qc[i * n + a]
    tables = {t.code[k]: t for t in (plan.agent_params, plan.edge_params) for k in range(len(t))}
    inputs, names = [qp, qc], ["q_prev", "q"]
    arrays: dict[str, ca.SX] = {}
    if plan.has_runtime:
        for t, count, key in ((plan.agent_params, s, "apar"), (plan.edge_params, len(plan.edges), "epar")):
            if len(t) and count:
                arrays[t.kind] = ca.SX.sym(key, count * len(t))
                inputs.append(arrays[t.kind])
                names.append(key)
    for local, code, index in un.params:
        t = tables[code]
        col = t.code.index(code)
        if t.runtime and t.runtime[col]:
            table[sp.Symbol(local)] = arrays[t.kind][index * len(t) + col]
        else:
            table[sp.Symbol(local)] = ca.SX(float(t.values[col][index]))
    memo: dict[sp.Expr, ca.SX] = {}
    for sym, e in un.temps:
        table[sym] = to_sx(e, table, memo)
    rhs = [to_sx(e, table, memo) for e in un.rhs]
    inc = apply_factor(f, rhs, plan.solve.width)
    out = [qc[r] + inc[r] for r in range(s * n)]
    return ca.Function(name, inputs, [ca.vertcat(*out)], names, ["q_next"])
