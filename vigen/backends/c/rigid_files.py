"""C backend of a formation of rigid agents (docs/math.md section 14): ``<name>.c`` and ``<name>.h``.

The kernels of :mod:`vigen.rigid_kernels` become static C functions through CasADi (one
``casadi.Function`` per non-zero kernel, after the canonical CSE the Python backend prints, so both
evaluate the same tree); ``templates/c/rigid.c.jinja`` adds the tables and the integrator, the
algorithm of the hand-written Python one (``vigen/backends/python/rigid.py``) step for step: the
Cayley Newton per agent (3-D) or the arcsin closed form (2-D), the chord velocity in closed form or
by Newton on a dense ``(s n) x (s n)`` matrix, the end torque explicit or by Newton per agent.

Ceiling (:func:`rigid_unsupported`): velocity-dependent position forces couple every agent's chord
velocity through the dense Newton matrix, held in static storage; the C stepper takes
``s * n <=`` :data:`DENSE_MAX_UNKNOWNS` of them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import casadi as ca
import sympy as sp

from ...rigid_kernels import RigidKernel, RigidKernels
from ...templating import render, wrap
from ..casadi.sx import to_sx
from .files import _c_array, _c_double, _comment, casadi_c

DENSE_MAX_UNKNOWNS = 256
"""``s * n`` ceiling of a C stepper whose position forces depend on the velocity: its Newton matrix
is dense, ``(s n)^2`` doubles in static storage (512 KiB at the ceiling) factored every iteration."""

STACK_BUDGET = 65536
"""Bytes of work arrays a step may keep on the stack (the stepper is then reentrant); above it they
are static."""

_SIGNATURES = {
    "pos_agent": (("q", "u", "t", "par"), ("f", "dfdu")),
    "pos_edge": (("qi", "qj", "ui", "uj", "t", "par"), ("fi", "fj", "dii", "dij", "dji", "djj")),
    "att_edge": (("Ri", "Rj", "qi", "qj", "par"), ("Mi", "Mj", "fi", "fj")),
    "torque": (("R", "W", "t", "par"), ("tau", "dtau")),
    "energy_edge": (("qi", "qj", "Ri", "Rj", "par"), ("V",)),
}
"""The inputs and outputs the template calls each kernel with (checked against the kernels)."""


def rigid_unsupported(kernels: RigidKernels, agents: int, dim: int) -> str | None:
    """Why the C stepper of these kernels cannot be built, or None."""
    unknowns = agents * dim
    if kernels.velocity_forces and unknowns > DENSE_MAX_UNKNOWNS:
        return (f"the position forces depend on the velocity, so each step solves for the chord velocities of "
                f"all {agents} agents together by Newton on a dense {unknowns} x {unknowns} matrix, which the C "
                f"stepper keeps in static storage; it supports s * n <= {DENSE_MAX_UNKNOWNS} (here {agents} x "
                f"{dim}); use the python backend")
    return None


def kernel_function(kern: RigidKernel) -> ca.Function:
    """``kern`` as a CasADi function: one column input per kernel input (``t`` width 1, ``par`` the
    parameters), one column output per kernel output, after the Python backend's canonical CSE."""
    ins, names = [], []
    table: dict[sp.Symbol, ca.SX] = {}
    for name, syms in kern.inputs:
        x = ca.SX.sym(name, len(syms))
        ins.append(x)
        names.append(name)
        for a, s in enumerate(syms):
            table[s] = x[a]
    flat = [e for _, out in kern.outputs for e in out]
    temps, reduced = sp.cse(flat, symbols=sp.numbered_symbols("_x"), order="canonical")
    memo: dict[sp.Expr, ca.SX] = {}
    for sym, e in temps:
        table[sym] = to_sx(e, table, memo)
    outs = []
    k = 0
    for _, out in kern.outputs:
        outs.append(ca.vertcat(*[to_sx(e, table, memo) for e in reduced[k:k + len(out)]]))
        k += len(out)
    return ca.Function(kern.name, ins, outs, names, [name for name, _ in kern.outputs])


def _check_signature(kern: RigidKernel) -> None:
    want = _SIGNATURES[kern.name]
    got = (tuple(n for n, _ in kern.inputs), tuple(n for n, _ in kern.outputs))
    if got != want:
        raise RuntimeError(f"the {kern.name} kernel has inputs {got[0]} and outputs {got[1]}; the C template "
                           f"calls it with {want[0]} and {want[1]}")


_LONG_SIG = re.compile(r"^(static void \w+\()(.*)(\) \{)$")


def _wrap_signatures(text: str, width: int = 100) -> str:
    """CasADi's one-line signatures (and their one-line comments) of the kernels, under ``width``
    columns a line."""
    out: list[str] = []
    for line in text.split("\n"):
        if line.startswith("/* ") and line.endswith(" */") and " -> " in line and len(line) > width:
            head, tail = line[:-3].split(" -> ", 1)
            out += [head, f" *  -> {tail} */"]
            continue
        m = _LONG_SIG.match(line)
        if m is None or len(line) <= width:
            out.append(line)
            continue
        head, params, tail = m.groups()
        parts = params.split(", ")
        cur = head
        lines: list[str] = []
        for k, p in enumerate(parts):
            piece = p + ("," if k + 1 < len(parts) else tail)
            if cur != head and len(cur) + 1 + len(piece) > width:
                lines.append(cur.rstrip())
                cur = "        " + piece
            else:
                cur = cur + ("" if cur == head else " ") + piece
        lines.append(cur)
        out += lines
    return "\n".join(out)


def _table(kern: RigidKernel, count: int) -> tuple[int, list[str]]:
    """The kernel's parameter table row-major (count, width) as initializer lines; width 0: ``[0.0]``."""
    width = len(kern.values)
    if width == 0 or count == 0:
        return width, ["0.0"]
    return width, _c_array([float(kern.values[c][r]) for r in range(count) for c in range(width)])


def _comment_lines(text: str, width: int = 100) -> str:
    """``text`` as the lines of a block comment body (`` * ...``)."""
    return wrap(_comment(text), width, " * ")


def generate_rigid_c(kernels: RigidKernels, *, name: str, preamble: str, step: float, masses: Sequence[float],
                     inertias: Sequence[Sequence[float]], edges: Sequence[tuple[int, int]], newton_tolerance: float,
                     newton_max_iterations: int, reason: str) -> dict[str, str]:
    """``{"<name>.c": ..., "<name>.h": ...}`` of the rigid stepper (module docstring)."""
    s, n, mom, rot = len(masses), kernels.dim, kernels.mom, kernels.rot
    if len(inertias) != s or any(len(J) != mom for J in inertias):
        raise ValueError(f"{name}: {len(inertias)} inertias for {s} agents; expected {mom} numbers per agent")
    if rigid_unsupported(kernels, s, n) is not None:
        raise ValueError(rigid_unsupported(kernels, s, n))
    functions = []
    present: dict[str, bool] = {}
    tables = []
    for kern in kernels.kernels:
        _check_signature(kern)
        present[kern.name] = not kern.zero
        count = s if kern.per == "agent" else len(edges)
        width, lines = _table(kern, count)
        tables.append({"name": kern.name, "per": kern.per, "width": width, "size": max(count * width, 1),
                       "lines": lines, "params": ", ".join(map(str, kern.params)) or "none"})
        if not kern.zero:
            functions.append(kernel_function(kern))
    kernel_text = _wrap_signatures(casadi_c(functions, f"{name}_k_")) if functions else ""
    n_edges = len(edges)
    work = _work_doubles(s, n, mom, kernels.velocity_forces)
    up = name.upper()
    ctx: dict[str, object] = {
        "name": name, "NAME": up, "agents": s, "dim": n, "rot": rot, "mom": mom,
        "step": _c_double(float(step)), "edge_count": n_edges,
        "velocity": kernels.velocity_forces, "implicit_torque": kernels.implicit_torque,
        "timed": kernels.time_dependent, "has": present,
        "tolerance": _c_double(float(newton_tolerance)), "max_iterations": int(newton_max_iterations),
        "masses": _c_array([float(m) for m in masses]),
        "inertia": _c_array([float(x) for J in inertias for x in J]),
        "edge_list": _c_array([v for e in edges for v in e] or [0, 0], 12, "int"),
        "edge_list_size": 2 * max(n_edges, 1),
        "tables": tables, "kernels": kernel_text,
        "reason": _comment_lines(reason), "notes": [_comment_lines(t) for t in kernels.description],
        "work_doubles": work, "static_work": 8 * work > STACK_BUDGET,
        "jacobian_doubles": (s * n) ** 2 if kernels.velocity_forces else 0,
    }
    return {
        f"{name}.c": render("c/rigid.c.jinja", preamble=_comment_lines(preamble), **ctx),
        f"{name}.h": render("c/rigid.h.jinja",
                            preamble=_comment_lines(preamble.replace("c/rigid.c.jinja", "c/rigid.h.jinja")), **ctx),
    }


def _work_doubles(s: int, n: int, mom: int, velocity: bool) -> int:
    """Doubles of a step's work arrays (``struct rg_work`` of the template; keep the two in step)."""
    x, m = s * n, s * mom
    return 6 * x + 9 * m + s * 9 + s * mom * mom + ((s * n) ** 2 if velocity else 0)
