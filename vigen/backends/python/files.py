"""Python backend: the generated module, numpy only at run time.

Each kernel becomes two vectorized functions, one over all agents (arrays of shape
``(s,)`` per component) and one over all edges (``(E,)`` per component), plus an
assembler that gathers the edge states with index arrays and scatters the edge
contributions back with ``np.add.at``. Nothing is unrolled over agents, so the module
stays small for large formations.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp
from sympy.printing.numpy import NumPyPrinter

from ...discrete import Kernel, Symbols
from ...scheme import Scheme
from ..printing import Block, agent_inputs, cse_block, edge_inputs, rename_map, tidy


class _Printer(NumPyPrinter):
    """NumPy printer that writes ``np.`` instead of ``numpy.``."""

    def __init__(self) -> None:
        super().__init__({"fully_qualified_modules": True})

    def doprint(self, expr: sp.Expr, assign_to: object = None) -> str:  # type: ignore[override]
        return str(super().doprint(expr)).replace("numpy.", "np.")


_PRINTER = _Printer()


def py(expr: sp.Expr) -> str:
    """Python/numpy source of one scalar expression."""
    return _PRINTER.doprint(expr)


@dataclass(frozen=True)
class PyFunction:
    """A generated function: name, argument names, body lines (already indented by 4)."""

    name: str
    args: list[str]
    doc: str
    body: list[str]


def _block_function(name: str, block: Block, doc: str, size_name: str) -> PyFunction:
    args = list(block.inputs)
    body: list[str] = []
    used: set[sp.Basic] = set()
    for _, expr in block.temps:
        used |= expr.free_symbols
    for es in block.outputs.values():
        for e in es:
            used |= e.free_symbols
    for role, syms in block.inputs.items():
        for a, s in enumerate(syms):
            if s in used:  # unpack only the components the block reads
                body.append(f"{s} = {role}[:, {a}]")
    for sym, expr in block.temps:
        body.append(f"{sym} = {py(expr)}")
    results = []
    for tag in sorted(block.outputs):
        comps = []
        for e in block.outputs[tag]:
            text = py(e)
            # A component that is a constant (often 0) must still be one value per row.
            if not e.free_symbols or all(str(s).startswith("STEP") for s in e.free_symbols):
                text = f"np.full({size_name}, {text}, dtype=np.float64)"
            comps.append(text)
        results.append("np.column_stack((" + ", ".join(comps) + ("," if len(comps) == 1 else "") + "))")
    # Agent blocks return one array; edge blocks a tuple in sorted tag order.
    body.append("return " + ", ".join(results) + ("," if len(results) == 1 and len(block.outputs) > 1 else ""))
    return PyFunction(name, args, doc, body)


def kernel_functions(kernel: Kernel, sy: Symbols, doc: str) -> list[PyFunction]:
    """The agent and edge functions of one kernel (the edge one only if it has outputs)."""
    ren = rename_map(sy, "_A_", "_E_", "STEP")
    funcs = [_block_function(f"_agent_{kernel.name}", cse_block(kernel.agent_out, agent_inputs(kernel, sy), ren),
                             doc + " Agent part.", "AGENTS")]
    if kernel.edge_out and any(e != 0 for es in kernel.edge_out.values() for e in es):
        funcs.append(_block_function(f"_edge_{kernel.name}", cse_block(kernel.edge_out, edge_inputs(kernel, sy), ren),
                                     doc + " Edge part: contributions to agents i, j (tags in sorted order).",
                                     "EDGES"))
    return funcs


def _floats(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def render_context(scheme: Scheme) -> dict[str, object]:
    """Everything the Python template needs, decided here (the template only lays it out)."""
    system = scheme.system
    sy = system.symbols
    model = system.model
    docs = {
        "p_minus": "p^-(q_k, q_{k+1}) = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1}).",
        "p_plus": "p^+(q_{k-1}, q_k) = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k).",
        "jacobian": "Blocks of B = d p^-(q_k, q_{k+1}) / d q_{k+1}, row-major.",
        "residual": "DEL residual D2 L_d(q_{k-1},q_k) + D1 L_d(q_k,q_{k+1}) + F_d^+ + F_d^-.",
        "energy": "Discrete energy per agent (MATH.md section 5).",
        "energy_paper": "The paper's printed discrete energy per agent, h (T_i + sum_j V_ij).",
        "p_initial": "p_0 = dL/dv(q_0, v_0).",
        "step_increment_rhs": "p^+(q_{k-1}, q_k) - p^-(q_k, q_k): the right-hand side of B (q_{k+1} - q_k) = ...",
        "start_increment_rhs": "-p^-(q_0, q_0): with p_0 the right-hand side of B (q_1 - q_0) = ...",
    }
    kernels = list(system.kernels())
    if scheme.explicit:
        kernels.extend(system.increment_kernels())
    functions: list[PyFunction] = []
    has_edge: dict[str, bool] = {}
    for k in kernels:
        fs = kernel_functions(k, sy, docs[k.name])
        functions.extend(fs)
        has_edge[k.name] = len(fs) > 1
    vector_kernels = []
    for k in kernels:
        if k.name == "jacobian":
            continue
        edge_roles = [r for r in k.roles if r != "v0"]
        vector_kernels.append({"name": k.name, "args": list(k.roles), "agent_args": list(k.roles),
                               "edge": has_edge[k.name], "edge_args": edge_roles})
    unrolled = unrolled_step(scheme)
    return {
        "unrolled": unrolled,
        "vector_kernels": vector_kernels,
        "agents": model.agents,
        "dim": model.dim,
        "edges": [list(e) for e in model.edges],
        "edge_count": len(model.edges),
        "agent_params": [(f"_A_{p}", _floats(v)) for p, v in zip(sy.agent_params, model.agent.values)],
        "edge_params": [(f"_E_{p}", _floats(v)) for p, v in zip(sy.edge_params, model.edge.values)],
        "functions": functions,
        "has_edge": has_edge,
        "kronecker": scheme.kronecker,
        "scheme_class": scheme.scheme_class.value,
        "explicit": scheme.explicit,
        "local": scheme.scheme_class.value == "explicit-local",
        "order": scheme.order,
        "start": scheme.start.value,
    }


# ------------------------------------------------------------ unrolled small formations

UNROLL_MAX_TERMS = 32
"""Explicit formations with agents + edges up to this get a scalar step (as in C)."""
UNROLL_MAX_UNKNOWNS = 64


@dataclass(frozen=True)
class Unrolled:
    """The explicit step of a small formation on plain Python floats.

    ``rhs`` computes ``p^+(q_{k-1}, q_k) - p^-(q_k, q_k)`` component by component with
    every agent and edge written out (one CSE over the whole formation); the template
    then applies the factored ``B^{-1}`` and adds ``q_k``. numpy's per-call overhead is
    what dominates a vectorized step of a 3-agent formation; floats avoid it.
    """

    body: list[str]
    params: list[tuple[str, str, int]]  # (local name, module array, index)


def unrolled_step(scheme: Scheme) -> Unrolled | None:
    """The scalar step, or None when the formation is large or the scheme implicit."""
    system = scheme.system
    model = system.model
    s, n, edges = model.agents, model.dim, model.edges
    if not scheme.explicit or s + len(edges) > UNROLL_MAX_TERMS or s * n > UNROLL_MAX_UNKNOWNS:
        return None
    sy = system.symbols
    kernel, _ = system.increment_kernels()
    qp = [[sp.Symbol(f"qp{i}_{a}") for a in range(n)] for i in range(s)]
    qc = [[sp.Symbol(f"qc{i}_{a}") for a in range(n)] for i in range(s)]
    ren = rename_map(sy, "_A_", "_E_", "STEP")
    params: list[tuple[str, str, int]] = []

    def locals_of(symbols: tuple[sp.Symbol, ...], kind: str, index: int) -> dict[sp.Basic, sp.Basic]:
        """Parameter symbols -> locals ``a_m0`` (agent 0) / ``e_d2`` (edge 2), read from ``_U_A_m[0]``..."""
        out: dict[sp.Basic, sp.Basic] = {}
        for p in symbols:
            local = sp.Symbol(f"{kind.lower()}_{p}{index}")
            params.append((str(local), f"_{kind}_{p}", index))
            out[ren[p]] = local
        return out

    rhs: list[list[sp.Expr]] = [[sp.Integer(0)] * n for _ in range(s)]
    for i in range(s):
        sub = {sy.agent["q_prev"][a]: qp[i][a] for a in range(n)} | {sy.agent["q"][a]: qc[i][a] for a in range(n)}
        sub |= locals_of(sy.agent_params, "A", i)
        for a in range(n):
            rhs[i][a] += tidy(kernel.agent_out["i"][a]).xreplace(ren).xreplace(sub)
    for e, (i, j) in enumerate(edges):
        sub = {}
        for a in range(n):
            sub |= {sy.edge_i["q_prev"][a]: qp[i][a], sy.edge_i["q"][a]: qc[i][a],
                    sy.edge_j["q_prev"][a]: qp[j][a], sy.edge_j["q"][a]: qc[j][a]}
        sub |= locals_of(sy.edge_params, "E", e)
        for a in range(n):
            rhs[i][a] += tidy(kernel.edge_out["i"][a]).xreplace(ren).xreplace(sub)
            rhs[j][a] += tidy(kernel.edge_out["j"][a]).xreplace(ren).xreplace(sub)
    flat = [rhs[i][a] for i in range(s) for a in range(n)]
    temps, reduced = sp.cse(flat, symbols=sp.numbered_symbols("t"), order="canonical")
    used: set[sp.Basic] = set()
    for _, ex in temps:
        used |= ex.free_symbols
    for ex in reduced:
        used |= ex.free_symbols
    body = [f"({', '.join(str(x) for row in qp for x in row)},) = q_prev",
            f"({', '.join(str(x) for row in qc for x in row)},) = q"]
    body += [f"{name} = _U{arr}[{idx}]" for name, arr, idx in params if sp.Symbol(name) in used]
    body += [f"{t} = {py(ex)}" for t, ex in temps]
    body += [f"r{k} = {py(ex)}" for k, ex in enumerate(reduced)]
    # q_{k+1} = q_k + B^{-1} r, with B^{-1} from _factor() as nested lists of floats.
    out = []
    for i in range(s):
        for a in range(n):
            if scheme.kronecker and scheme.scheme_class.value == "explicit-local":
                inc = f"_UB[{i}] * r{i * n + a}"
            elif scheme.kronecker:
                inc = " + ".join(f"_UB[{i}][{j}] * r{j * n + a}" for j in range(s))
            else:
                inc = " + ".join(f"_UB[{i * n + a}][{c}] * r{c}" for c in range(s * n))
            out.append(f"qc{i}_{a} + ({inc})")
    body.append("return (" + ", ".join(out) + ",)")
    return Unrolled(body, params)
