"""The code form of a kernel: the step cancelled where it divides out, parameters renamed
by position, and common subexpressions eliminated in a fixed order (used by :mod:`vigen.plan`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import sympy as sp

from .discrete import H, Kernel, Symbols


@dataclass(frozen=True)
class Block:
    """One kernel block after CSE: ``temps`` then ``outputs`` (tag -> expressions)."""

    inputs: dict[str, tuple[sp.Symbol, ...]]
    temps: list[tuple[sp.Symbol, sp.Expr]]
    outputs: dict[str, list[sp.Expr]]


def cse_block(outputs: Mapping[str, Sequence[sp.Expr]], inputs: dict[str, tuple[sp.Symbol, ...]],
              rename: dict[sp.Symbol, sp.Symbol], prefix: str = "t") -> Block:
    """Common-subexpression elimination over every output of a block, in a fixed order.

    Tags are taken in sorted order and ``sp.cse(order='canonical')`` keeps the result
    independent of hash seeds; ``rename`` maps model symbols (parameters, h) to the
    names the generated code uses.
    """
    tags = sorted(outputs)
    flat: list[sp.Expr] = []
    for t in tags:
        flat.extend(tidy(e).xreplace(rename) for e in outputs[t])
    temps, reduced = sp.cse(flat, symbols=sp.numbered_symbols(prefix), order="canonical")
    out: dict[str, list[sp.Expr]] = {}
    k = 0
    for t in tags:
        size = len(outputs[t])
        out[t] = list(reduced[k:k + size])
        k += size
    return Block(inputs, list(temps), out)


def tidy(expr: sp.Expr) -> sp.Expr:
    """Cancel the step where it divides out, term by term, without expanding anything.

    Velocity terms arrive as ``h w ((x1 - x0)/h - ...)/2``; factoring gives
    ``w (x1 - x0 - ...)/2`` (fewer operations, no 1/h round-off). Other terms (the
    potential gradients) are left as derived, so that products of sums are not
    multiplied out.
    """
    terms = []
    for term in sp.Add.make_args(expr):
        if H in term.free_symbols and any(
                H in f.free_symbols for f in sp.Mul.make_args(term) if isinstance(f, sp.Add)):
            # factor_terms pulls 1/h out of the sum and Mul cancels it; it never expands
            # powers, which would trade (x1 - x0)^3 for cancelling monomials x1^3/h^2.
            term = sp.factor_terms(term)
        terms.append(term)
    return sp.Add(*terms)


def agent_inputs(kernel: Kernel, sy: Symbols) -> dict[str, tuple[sp.Symbol, ...]]:
    return {role: sy.agent[role] for role in kernel.roles}


def edge_inputs(kernel: Kernel, sy: Symbols) -> dict[str, tuple[sp.Symbol, ...]]:
    out: dict[str, tuple[sp.Symbol, ...]] = {}
    for role in kernel.roles:
        if role in sy.edge_i:
            out[role + "_i"] = sy.edge_i[role]
            out[role + "_j"] = sy.edge_j[role]
    return out


def code_name(prefix: str, index: int, sym: sp.Symbol) -> str:
    """The generated-code name of parameter number ``index`` of a table: ``_A0_m``, ``_E2_w``.

    The position makes it unique whatever the user called the parameter (a potential
    parameter ``w`` and the consensus gain ``w`` are ``_E0_w`` and ``_E1_w``); the name
    after it is only for the reader, and only when it is plain ASCII.
    """
    from .model import display_name

    shown = display_name(sym)
    tail = f"_{shown}" if shown.isascii() and shown.isidentifier() else ""
    return f"{prefix}{index}{tail}"


def rename_map(sy: Symbols, agent_prefix: str, edge_prefix: str, step_name: str) -> dict[sp.Symbol, sp.Symbol]:
    """Model symbols -> names safe in generated code (user names cannot collide).

    Parameters are named by their position in the agent or edge table
    (:func:`code_name`), so no two parameters share a name and no parameter can take
    the name of a state, a temporary or the step.
    """
    ren: dict[sp.Symbol, sp.Symbol] = {H: sp.Symbol(step_name)}
    for k, p in enumerate(sy.agent_params):
        ren[p] = sp.Symbol(code_name(agent_prefix, k, p))
    for k, p in enumerate(sy.edge_params):
        ren[p] = sp.Symbol(code_name(edge_prefix, k, p))
    return ren
