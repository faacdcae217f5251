"""The Python module of a formation of rigid agents (docs/math.md section 14), from its kernels.

Each kernel of :mod:`vigen.rigid_kernels` becomes a numpy function over a batch of agents or edges
(one row each), after one canonical CSE; the hand-written integrator
``vigen/backends/python/rigid.py`` is pasted after them, as the point-mass numerics are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import sympy as sp

from ...rigid_kernels import RigidKernel, RigidKernels
from ...templating import render, wrap
from .files import assign, literal_lines, py

TEMPLATE = "python/rigid.py.jinja"
RUNTIME = Path(__file__).with_name("rigid.py")


def runtime_source(text: str | None = None) -> str:
    """The pasted part of ``rigid.py``: without its ``# >>> not pasted`` ... ``# <<< not pasted`` blocks."""
    src = RUNTIME.read_text(encoding="utf-8") if text is None else text
    out: list[str] = []
    skipping = False
    for line in src.splitlines():
        if line.startswith("# >>> not pasted"):
            skipping = True
            continue
        if line.startswith("# <<< not pasted"):
            skipping = False
            continue
        if not skipping:
            out.append(line)
    return "\n".join(out).strip("\n")


def kernel_function(kern: RigidKernel) -> list[str]:
    """``def _k_<name>(inputs..., par)``: the kernel over a batch, outputs stacked as (N, width)."""
    arrays = [name for name, syms in kern.inputs if name != "t"]
    args = [name for name, _ in kern.inputs]
    flat = [e for _, out in kern.outputs for e in out]
    temps, reduced = sp.cse(flat, symbols=sp.numbered_symbols("_x"), order="canonical")
    used: set[sp.Basic] = set()
    for _, e in temps:
        used |= e.free_symbols
    for e in reduced:
        used |= e.free_symbols
    body: list[str] = []
    for name, syms in kern.inputs:
        if name == "t":
            continue
        for k, s in enumerate(syms):
            if s in used:
                body.append(f"{s} = {name}[:, {k}]")
    for sym, e in temps:
        body += assign(str(sym), py(e), 4)
    rows = "_n"
    constant = False
    outs: list[str] = []
    k = 0
    for name, out in kern.outputs:
        cols = []
        for _ in out:
            e = reduced[k]
            k += 1
            text = py(e)
            if e.free_symbols - {sp.Symbol("t", real=True)}:
                cols.append(text)
            else:
                constant = True
                cols.append("_zero" if e == 0 else f"_col({text}, {rows})")
        body += assign(f"_{name}", f"np.stack([{', '.join(cols)}], axis=1)", 4)
        outs.append(f"_{name}")
    body.append(f"return ({', '.join(outs)},)" if len(outs) == 1 else f"return {', '.join(outs)}")
    if constant:
        body = [f"_n = {arrays[0]}.shape[0]", "_zero = np.zeros(_n)", *body]
    ins = ", ".join(f"{n}[{len(s)}]" for n, s in kern.inputs)
    res = ", ".join(f"{n}[{len(o)}]" for n, o in kern.outputs)
    doc = wrap(f'"""{kern.name}, one row per {kern.per}: ({ins}) -> ({res})."""', 92, "    ", "")
    head = [f"def _k_{kern.name}({', '.join(args)}):", doc]
    return head + ["    " + b for b in body]


def _table(name: str, kern: RigidKernel, count: int) -> list[str]:
    """The kernel's parameter table, (count, params)."""
    cols = len(kern.values)
    if cols == 0:
        return [f"{name} = np.zeros(({count}, 0))"]
    flat = [repr(float(kern.values[c][r])) for r in range(count) for c in range(cols)]
    return _reshaped(name, flat, count, cols)


def _reshaped(name: str, flat: list[str], rows: int, cols: int) -> list[str]:
    """``name = np.array([...]).reshape(rows, cols)``, under about 100 characters a line."""
    lines = literal_lines(name, flat, "np.float64")
    if len(lines[-1]) + 20 > 100:
        lines = literal_lines(name, flat, "np.float64")
        if len(lines) == 1:  # one line, too long once reshaped: break it
            lines = [f"{name} = np.array([", *("    " + x + "," for x in flat), "], dtype=np.float64)"]
    return lines[:-1] + [lines[-1] + f".reshape({rows}, {cols})"]


def generate_python(kernels: RigidKernels, *, name: str, preamble: str, step: float, masses: tuple[float, ...],
                    inertias: tuple[tuple[float, ...], ...], edges: tuple[tuple[int, int], ...],
                    newton_tolerance: float, newton_max_iterations: int, reason: str) -> str:
    """The text of ``<name>.py``."""
    s = len(masses)
    functions: list[str] = []
    present: dict[str, bool] = {}
    tables: list[str] = []
    for kern in kernels.kernels:
        present[kern.name] = not kern.zero
        count = s if kern.per == "agent" else len(edges)
        tables += _table(f"_P_{kern.name.upper()}", kern, count)
        if not kern.zero:
            functions.append("\n".join(kernel_function(kern)))
        else:
            functions.append(f"_k_{kern.name} = None  # zero for this spec")
    inertia = [repr(float(x)) for J in inertias for x in J]
    ei = [str(i) for i, _ in edges]
    ej = [str(j) for _, j in edges]
    return render(
        TEMPLATE, preamble=preamble, name=name, name_literal=repr(name), agents=s, dim=kernels.dim,
        rot=kernels.rot, mom=kernels.mom, step=repr(float(step)), edges=len(edges),
        masses="\n".join(literal_lines("MASSES", [repr(float(m)) for m in masses], "np.float64")),
        inertia="\n".join(_reshaped("INERTIA", inertia, s, kernels.mom)),
        edge_i="\n".join(literal_lines("EDGE_I", ei, "np.int64")),
        edge_j="\n".join(literal_lines("EDGE_J", ej, "np.int64")),
        tables="\n".join(tables), functions="\n\n\n".join(functions), runtime=runtime_source(),
        newton_tolerance=repr(float(newton_tolerance)), newton_max_iterations=int(newton_max_iterations),
        velocity=kernels.velocity_forces, implicit_torque=kernels.implicit_torque, timed=kernels.time_dependent,
        reason=reason, notes=kernels.description)


def values_array(kern: RigidKernel, count: int) -> np.ndarray:
    """The kernel's parameter table as numbers, (count, params) (the CasADi and C backends)."""
    if not kern.values:
        return np.zeros((count, 0))
    return np.asarray(kern.values, dtype=np.float64).T.reshape(count, len(kern.values))
