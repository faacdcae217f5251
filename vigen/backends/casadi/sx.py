"""SymPy -> CasADi SX, deterministically, and the constant matrix of explicit schemes.

The translation walks the SymPy tree itself (no ``lambdify``, no string round trip):
``Add`` and ``Mul`` fold their arguments left to right in SymPy's canonical order,
integer powers become products of squares, ``x**(1/2)`` becomes ``sqrt``; ``h`` is
replaced by its numeric value so CasADi folds it into the constants. Each kernel block
first goes through ``sympy.cse(order='canonical')`` (as the Python backend does), so
the operation order, and hence the generated C, is the same on every run.

Public pieces, used by the C code generator and by the CasADi runtime backend:

- :func:`to_sx` one expression;
- :func:`kernel_functions` the agent block and the edge block of a :class:`Kernel`
  as ``casadi.Function`` objects with one input per role (and ``par``);
- :func:`constant_matrix` ``B = dp^-/dq_{k+1}`` of an explicit scheme, evaluated in
  pure Python floats (the Kronecker factor ``B_s`` when ``B = B_s ⊗ I_n``);
- :func:`sx_step_function` the whole explicit step of a small formation as one SX
  function, unrolled over the edges, with ``B^{-1}`` folded in as numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction

import casadi as ca
import sympy as sp

from ...discrete import H, Kernel, Symbols
from ...scheme import Scheme
from ..printing import cse_block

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
    elif expr is sp.pi:
        out = ca.SX(math.pi)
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


def block_to_sx(outputs: Mapping[str, Sequence[sp.Expr]], table: dict[sp.Symbol, ca.SX]) -> dict[str, ca.SX]:
    """Every output of a block (tag -> column SX), through a canonical CSE first."""
    block = cse_block(dict(outputs), {}, {}, prefix="_cse")
    tab = dict(table)
    memo: dict[sp.Expr, ca.SX] = {}
    for sym, e in block.temps:
        tab[sym] = to_sx(e, tab, memo)
    return {tag: ca.vertcat(*[to_sx(e, tab, memo) for e in block.outputs[tag]]) if block.outputs[tag]
            else ca.SX(0, 1) for tag in sorted(block.outputs)}


@dataclass(frozen=True)
class KernelFunctions:
    """The CasADi functions of one kernel.

    ``agent(role..., par) -> (tag...)`` for one agent, ``par`` being the agent's
    parameter row (mass first); ``edge(role_i, role_j, ..., [par]) -> (tag...)`` for one
    edge (``None`` when the kernel has no nonzero edge part); ``par`` is present only
    when the model has edge parameters. Inputs and outputs are named; outputs are in
    sorted tag order.
    """

    kernel: Kernel
    agent: ca.Function
    edge: ca.Function | None

    @property
    def agent_inputs(self) -> list[str]:
        return [str(x) for x in self.agent.name_in()]

    @property
    def edge_inputs(self) -> list[str]:
        return [] if self.edge is None else [str(x) for x in self.edge.name_in()]

    @property
    def width(self) -> dict[str, int]:
        """Number of components of each output tag."""
        return {t: len(v) for t, v in self.kernel.agent_out.items()} | {
            t: len(v) for t, v in self.kernel.edge_out.items()}


def has_edge_part(kernel: Kernel) -> bool:
    return bool(kernel.edge_out) and any(e != 0 for es in kernel.edge_out.values() for e in es)


def kernel_functions(kernel: Kernel, sy: Symbols, step: float, prefix: str = "") -> KernelFunctions:
    """CasADi functions for the agent and edge blocks of ``kernel`` with ``h = step``."""
    n = sy.dim
    a_par = ca.SX.sym("par", len(sy.agent_params))
    table: dict[sp.Symbol, ca.SX] = {H: ca.SX(float(step))}
    for k, p in enumerate(sy.agent_params):
        table[p] = a_par[k]
    a_in: list[ca.SX] = []
    a_names: list[str] = []
    for role in kernel.roles:
        x = ca.SX.sym(role, n)
        a_in.append(x)
        a_names.append(role)
        for a, s in enumerate(sy.agent[role]):
            table[s] = x[a]
    a_out = block_to_sx(kernel.agent_out, table)
    agent = ca.Function(f"{prefix}{kernel.name}_agent", [*a_in, a_par], list(a_out.values()),
                        [*a_names, "par"], list(a_out))
    edge = None
    if has_edge_part(kernel):
        e_table: dict[sp.Symbol, ca.SX] = {H: ca.SX(float(step))}
        e_in: list[ca.SX] = []
        e_names: list[str] = []
        for role in kernel.roles:
            if role not in sy.edge_i:
                continue
            for side, syms in (("i", sy.edge_i[role]), ("j", sy.edge_j[role])):
                x = ca.SX.sym(f"{role}_{side}", n)
                e_in.append(x)
                e_names.append(f"{role}_{side}")
                for a, s in enumerate(syms):
                    e_table[s] = x[a]
        if sy.edge_params:
            e_par = ca.SX.sym("par", len(sy.edge_params))
            for k, p in enumerate(sy.edge_params):
                e_table[p] = e_par[k]
            e_in.append(e_par)
            e_names.append("par")
        e_out = block_to_sx(kernel.edge_out, e_table)
        edge = ca.Function(f"{prefix}{kernel.name}_edge", e_in, list(e_out.values()), e_names, list(e_out))
    return KernelFunctions(kernel, agent, edge)


# ----------------------------------------------------------------------- constant B


def _evaluator(exprs: Sequence[sp.Expr], params: Sequence[sp.Symbol], state: set[sp.Symbol],
               step: float) -> Callable[[Sequence[float]], list[float]]:
    """Pure-Python float evaluation of state-independent expressions of the parameters.

    Each expression is evaluated in exact rationals (parameters and h are converted
    exactly from their floats) and rounded once, so the numbers do not depend on the
    machine or on the evaluation order.
    """
    zero = {s: sp.Integer(0) for s in state}
    exprs = [sp.sympify(e).xreplace(zero) for e in exprs]
    exprs = [e.xreplace({H: sp.Rational(Fraction(step))}) for e in exprs]
    cache: dict[tuple[float, ...], list[float]] = {}

    def run(values: Sequence[float]) -> list[float]:
        key = tuple(float(v) for v in values)
        got = cache.get(key)
        if got is None:
            sub = {p: sp.Rational(Fraction(v)) for p, v in zip(params, key, strict=True)}
            got = [float(e.xreplace(sub)) for e in exprs]
            cache[key] = got
        return got

    return run


@dataclass(frozen=True)
class ConstantMatrix:
    """``B = dp^-/dq_{k+1}`` of an explicit scheme as sparse entries.

    ``size`` is ``s`` when ``kronecker`` (then ``B = B_s ⊗ I_n`` and the entries are
    those of ``B_s``), else ``s*n`` (agent-major). ``entries[(r, c)]`` in row order.
    """

    size: int
    kronecker: bool
    entries: dict[tuple[int, int], float]

    def dense(self) -> list[list[float]]:
        out = [[0.0] * self.size for _ in range(self.size)]
        for (r, c), v in self.entries.items():
            out[r][c] = v
        return out


def constant_matrix(scheme: Scheme, step: float) -> ConstantMatrix:
    """Assemble B from the ``jacobian`` kernel: agent blocks 'aa' and, per edge (i, j),
    'ii', 'ij', 'ji', 'jj' added at (i,i), (i,j), (j,i), (j,j); summed in a fixed order."""
    system = scheme.system
    sy = system.symbols
    model = system.model
    n = model.dim
    jac = system.jacobian
    state: set[sp.Symbol] = set()
    for t in (sy.agent, sy.edge_i, sy.edge_j):
        for syms in t.values():
            state |= set(syms)
    step = float(step)
    kron = scheme.kronecker
    # With B = B_s ⊗ I_n only the (0, 0) entry of each n x n block is needed.
    pick = [0] if kron else list(range(n * n))
    a_eval = _evaluator([jac.agent_out["aa"][k] for k in pick], sy.agent_params, state, step)
    tags = ("ii", "ij", "ji", "jj")
    e_eval = _evaluator([jac.edge_out[t][k] for t in tags for k in pick], sy.edge_params, state, step)
    acc: dict[tuple[int, int], Fraction] = {}

    def add(bi: int, bj: int, vals: Sequence[float]) -> None:
        for idx, k in enumerate(pick):
            r, c = (bi, bj) if kron else (bi * n + k // n, bj * n + k % n)
            v = vals[idx]
            if v != 0.0:
                acc[(r, c)] = acc.get((r, c), Fraction(0)) + Fraction(v)

    a_values = [tuple(col[i] for col in model.agent.values) for i in range(model.agents)]
    for i in range(model.agents):
        add(i, i, a_eval(a_values[i]))
    width = len(pick)
    for e, (i, j) in enumerate(model.edges):
        vals = e_eval(tuple(col[e] for col in model.edge.values))
        for blk, (bi, bj) in enumerate(((i, i), (i, j), (j, i), (j, j))):
            add(bi, bj, vals[blk * width:(blk + 1) * width])
    size = model.agents if kron else model.agents * n
    entries = {rc: float(v) for rc, v in sorted(acc.items()) if v != 0}
    return ConstantMatrix(size, kron, entries)


def exact_inverse(matrix: list[list[float]]) -> list[list[float]]:
    """Inverse by Gauss-Jordan in exact rationals, each entry rounded once (small sizes only)."""
    size = len(matrix)
    a = [[Fraction(v) for v in row] + [Fraction(int(r == c)) for c in range(size)]
         for r, row in enumerate(matrix)]
    for col in range(size):
        piv = next((r for r in range(col, size) if a[r][col] != 0), None)
        if piv is None:
            raise ZeroDivisionError("the constant matrix B is singular")
        a[col], a[piv] = a[piv], a[col]
        d = a[col][col]
        a[col] = [x / d for x in a[col]]
        for r in range(size):
            if r != col and a[r][col] != 0:
                f = a[r][col]
                a[r] = [x - f * y for x, y in zip(a[r], a[col], strict=True)]
    return [[float(x) for x in row[size:]] for row in a]


# ------------------------------------------------------------------ whole-step SX


def sx_step_function(scheme: Scheme, step: float, name: str = "step_full") -> ca.Function:
    """The whole explicit step ``q_{k+1} = q_k + B^{-1} rhs(q_{k-1}, q_k)`` as one SX function.

    ``rhs = p^+(q_{k-1}, q_k) - p^-(q_k, q_k)`` (the increment form of
    :meth:`vigen.discrete.DiscreteSystem.increment_kernels`).

    Inputs ``q_prev``, ``q`` and output ``q_next``, each ``s*n`` agent-major; every
    parameter, h and the entries of ``B^{-1}`` are numbers inside the expression,
    and the edge kernels are unrolled (meant for small formations).
    """
    if not scheme.explicit:
        raise ValueError("sx_step_function needs an explicit scheme")
    system = scheme.system
    model = system.model
    sy = system.symbols
    n, s = model.dim, model.agents
    step_rhs, _ = system.increment_kernels()
    kf = kernel_functions(step_rhs, sy, step)
    qp = ca.SX.sym("q_prev", s * n)
    qc = ca.SX.sym("q", s * n)

    def rows(x: ca.SX, i: int) -> ca.SX:
        return x[i * n:(i + 1) * n]

    rhs = [ca.SX(n, 1) for _ in range(s)]
    for i in range(s):
        par = ca.DM([col[i] for col in model.agent.values])
        rhs[i] = kf.agent(rows(qp, i), rows(qc, i), par)
    if kf.edge is not None:
        for e, (i, j) in enumerate(model.edges):
            args: list[ca.SX | ca.DM] = [rows(qp, i), rows(qp, j), rows(qc, i), rows(qc, j)]
            if sy.edge_params:
                args.append(ca.DM([col[e] for col in model.edge.values]))
            ci, cj = kf.edge(*args)
            rhs[i] = rhs[i] + ci
            rhs[j] = rhs[j] + cj
    flat = ca.vertcat(*rhs)
    cm = constant_matrix(scheme, step)
    inv = exact_inverse(cm.dense())
    out: list[ca.SX] = []
    for r in range(s * n):
        if cm.kronecker:
            i, a = divmod(r, n)
            terms = [(inv[i][j], flat[j * n + a]) for j in range(s) if inv[i][j] != 0.0]
        else:
            terms = [(inv[r][c], flat[c]) for c in range(s * n) if inv[r][c] != 0.0]
        acc = ca.SX(0.0)
        for k, (coef, x) in enumerate(terms):
            acc = coef * x if k == 0 else acc + coef * x
        out.append(qc[r] + acc)
    return ca.Function(name, [qp, qc], [ca.vertcat(*out)], ["q_prev", "q"], ["q_next"])
