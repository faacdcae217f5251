"""Python backend: the generated module, numpy only at run time, printed from the plan.

Each kernel of the plan becomes two vectorized functions, one over all agents (arrays
of shape ``(s,)`` per component) and one over all edges (``(E,)`` per component), plus
an assembler that gathers the edge states with index arrays and scatters the edge
contributions back with ``np.add.at``. Nothing is unrolled over agents, so the module
stays small for large formations; the constant solve applies the plan's envelope factor
(``numerics.envelope_solve``, pasted verbatim from :mod:`.numerics`), so memory and work
per step are linear in the formation. Small explicit formations also get the whole step
written out on plain floats (the plan's :class:`~vigen.plan.Unrolled`), with the same
factor applied by substitution.
"""

from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import sympy as sp
from sympy.printing.numpy import NumPyPrinter

from ...codeform import Block
from ...plan import Plan
from ...templating import render

TEMPLATE = "python/stepper.py.jinja"
LINE = 96
"""Generated lines are wrapped to stay under about 100 characters."""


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


def assign(target: str, text: str, indent: int = 0) -> list[str]:
    """``target = text`` as lines of at most about :data:`LINE` characters.

    A long right-hand side is put in parentheses and broken at spaces: the printers put
    spaces only between tokens, and a newline inside parentheses is free in Python.
    """
    head = f"{target} = "
    if indent + len(head) + len(text) <= LINE:
        return [head + text]
    pad = " " * 4
    body = textwrap.wrap(text, width=LINE - indent - 4, break_long_words=False, break_on_hyphens=False)
    return [head + "(", *[pad + b for b in body], ")"]


def literal_lines(name: str, values: list[str], kind: str) -> list[str]:
    """``name = np.array([...], dtype=kind)`` with at most about :data:`LINE` characters a line."""
    if not values:
        return [f"{name} = np.zeros(0, dtype={kind})"]
    one = f"{name} = np.array([{', '.join(values)}], dtype={kind})"
    if len(one) <= LINE:
        return [one]
    body = textwrap.wrap(", ".join(values) + ",", width=LINE - 4, break_long_words=False,
                         break_on_hyphens=False)
    return [f"{name} = np.array([", *["    " + b for b in body], f"], dtype={kind})"]


@dataclass(frozen=True)
class PyFunction:
    """A generated function: name, argument names, docstring, body lines (not indented)."""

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
        body += assign(str(sym), py(expr), 4)
    # What varies from row to row: the inputs, the parameter tables (one value per agent or
    # edge) and every temporary built from them. Anything else is one number for all rows.
    varying: set[sp.Basic] = {s for syms in block.inputs.values() for s in syms}
    varying |= {s for s in used if str(s).startswith(("_A", "_E"))}
    for sym, expr in block.temps:
        if expr.free_symbols & varying:
            varying.add(sym)
    results = []
    for k, tag in enumerate(sorted(block.outputs)):
        comps = []
        for e in block.outputs[tag]:
            text = py(e)
            # A component that is the same for every row (often 0, or a constant Hessian
            # entry over h) must still be one value per row.
            if not e.free_symbols & varying:
                text = f"np.full({size_name}, {text}, dtype=np.float64)"
            comps.append(text)
        out = f"out{k}"
        body += assign(out, "np.column_stack((" + ", ".join(comps) + ("," if len(comps) == 1 else "") + "))", 4)
        results.append(out)
    # Agent blocks return one array; edge blocks a tuple in sorted tag order.
    body.append("return " + ", ".join(results) + ("," if len(results) == 1 and len(block.outputs) > 1 else ""))
    return PyFunction(name, args, doc, body)


def _floats(values: tuple[float, ...] | list[float]) -> list[str]:
    return [repr(float(v)) for v in values]


@dataclass(frozen=True)
class Kernels:
    """The printed kernel functions and which kernels have an edge part."""

    functions: list[PyFunction]
    edge: dict[str, bool]


def _kernels(plan: Plan) -> Kernels:
    functions: list[PyFunction] = []
    edge: dict[str, bool] = {}
    for name, kp in plan.kernels.items():
        functions.append(_block_function(f"_agent_{name}", kp.agent, kp.doc + ". Agent part.", "AGENTS"))
        edge[name] = kp.edge is not None
        if kp.edge is not None:
            functions.append(_block_function(
                f"_edge_{name}", kp.edge, kp.doc + ". Edge part: contributions to agents i, j (tags sorted).",
                "EDGES"))
    return Kernels(functions, edge)


def _unrolled_body(plan: Plan) -> list[str]:
    """``_step_flat``: the step of a small explicit formation on plain floats.

    The right-hand side is the plan's :class:`~vigen.plan.Unrolled`; the increment is
    the plan's factor applied by substitution with its numbers written in (forward:
    ``y_k = r_perm[k] - sum_j L_kj y_j``; back: ``z_k = (y_k - sum_{j>k} U_kj z_j) / U_kk``),
    then ``q_{k+1} = q_k + increment``.
    """
    un = plan.unrolled
    assert un is not None and plan.solve.factor is not None
    f = plan.solve.factor
    s, n = plan.agents, plan.dim
    body = [f"({', '.join(str(x) for row in un.qp for x in row)},) = q_prev",
            f"({', '.join(str(x) for row in un.qc for x in row)},) = q"]
    body += [f"{name} = _U{arr}[{idx}]" for name, arr, idx in un.params]
    body += [line for t, ex in un.temps for line in assign(str(t), py(ex), 4)]
    body += [line for k, ex in enumerate(un.rhs) for line in assign(f"r{k}", py(ex), 4)]
    width = plan.solve.width
    # The factor acts on rows of `width` unknowns: agent i's n coordinates (Kronecker) or one unknown.
    cols = range(width)

    def r(row: int, c: int) -> str:
        return f"r{row * width + c}" if width > 1 else f"r{row}"

    upper: dict[int, list[tuple[int, float]]] = {k: [] for k in range(f.size)}
    for k in range(f.size):
        for j in range(f.first[k], k):
            upper[j].append((k, f.u[f.start[k] + j - f.first[k]]))
    for k in range(f.size):
        for c in cols:
            terms = [f" - {f.l[f.start[k] + j - f.first[k]]!r} * y{j}_{c}" for j in range(f.first[k], k)
                     if f.l[f.start[k] + j - f.first[k]] != 0.0]
            body += assign(f"y{k}_{c}", r(f.perm[k], c) + "".join(terms), 4)
    for k in range(f.size - 1, -1, -1):
        for c in cols:
            terms = [f" - {u!r} * z{j}_{c}" for j, u in upper[k] if u != 0.0]
            inner = f"y{k}_{c}" + "".join(terms)
            scaled = f"({inner}) * {f.inv_diag[k]!r}" if terms else f"{inner} * {f.inv_diag[k]!r}"
            body += assign(f"z{k}_{c}", scaled, 4)
    pos = {orig: k for k, orig in enumerate(f.perm)}
    out = []
    for i in range(s):
        for a in range(n):
            row, c = (i, a) if width > 1 else (i * n + a, 0)
            out.append(f"qc{i}_{a} + z{pos[row]}_{c}")
    body += assign("q_next", "(" + ", ".join(out) + ",)", 4)
    body.append("return q_next")
    return body


def _factor_tables(plan: Plan) -> list[str]:
    """The plan's factor as module-level numpy literals (lines)."""
    f = plan.solve.factor
    if f is None:
        return []
    lines = ["# P B P^T = L U of the constant B (vigen.factor.envelope_factor), envelope storage."]
    lines += literal_lines("_LU_PERM", [str(v) for v in f.perm], "np.intp")
    lines += literal_lines("_LU_FIRST", [str(v) for v in f.first], "np.intp")
    lines += literal_lines("_LU_START", [str(v) for v in f.start], "np.intp")
    lines += literal_lines("_LU_L", _floats(f.l), "np.float64")
    lines += literal_lines("_LU_U", _floats(f.u), "np.float64")
    lines += literal_lines("_LU_INV_DIAG", _floats(f.inv_diag), "np.float64")
    return lines


_NOT_PASTED = re.compile(r"\n# >>> not pasted.*?# <<< not pasted\n", re.S)


def numerics_source() -> str:
    """The hand-written numerics pasted into every generated module (without the parts
    between ``# >>> not pasted`` and ``# <<< not pasted``: references kept for the tests)."""
    text = (Path(__file__).with_name("numerics.py")).read_text(encoding="utf-8")
    return _NOT_PASTED.sub("\n", text).rstrip("\n")


def module(plan: Plan, preamble: str, newton_tolerance: float, newton_max_iterations: int) -> str:
    """The text of ``<name>.py`` for ``plan``."""
    kernels = _kernels(plan)
    params = []
    for table in (plan.agent_params, plan.edge_params):
        for code, col in zip(table.code, table.values):
            params += literal_lines(code, _floats(col), "np.float64")
    edges = [str(v) for e in plan.edges for v in e]
    return render(
        TEMPLATE,
        plan=plan,
        preamble=preamble,
        name_literal=repr(plan.name),
        step=repr(float(plan.step)),
        newton_tolerance=repr(float(newton_tolerance)),
        newton_max_iterations=int(newton_max_iterations),
        numerics=numerics_source(),
        functions=kernels.functions,
        has_edge=kernels.edge,
        param_lines=params,
        edge_lines=literal_lines("_EDGE_LIST", edges, "np.intp"),
        factor_lines=_factor_tables(plan),
        unrolled=_unrolled_body(plan) if plan.unrolled is not None else None,
        params_all=[code for t in (plan.agent_params, plan.edge_params) for code in t.code],
    )


def unsupported(plan: Plan) -> str | None:
    """The Python backend runs every plan."""
    return None
