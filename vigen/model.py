"""Continuous model: one agent kernel and one edge kernel, in SymPy.

The Lagrangian of the formation is a sum of per-agent and per-edge terms,

    L(q, qdot) = sum_i L_i(q_i, v_i)  -  sum_{(i,j) in E} V_ij(q_i, q_j),

and the non-conservative forces are per agent, ``F_i^a(q_i, v_i)``, and per edge:
edge (i, j) pushes agent i with ``f(q_i, q_j, v_i, v_j)`` and agent j with
``f(q_j, q_i, v_j, v_i)`` (the same parameters). Only *one* symbolic agent and one
symbolic edge exist here, whatever the number of agents: their parameters (masses,
distances, gains, ...) are symbols whose numeric values are arrays in the generated code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import sympy as sp
from sympy.matrices.dense import MutableDenseMatrix as Vector  # noqa: E402  (sp.Matrix is an alias mypy cannot use as a type)

from .errors import UserError
from .spec_model import AgentTerm, Expression, Parameter, Spec


def vector_symbols(prefix: str, dim: int) -> Vector:
    """Column vector of real symbols ``prefix0 .. prefix{dim-1}``."""
    return sp.Matrix([sp.Symbol(f"{prefix}{a}", real=True) for a in range(dim)])


def dot(a: Vector, b: Vector) -> sp.Expr:
    return sum((a[k] * b[k] for k in range(a.shape[0])), sp.Integer(0))


@dataclass(frozen=True)
class AgentModel:
    """``L_i(q, v)`` and ``F_i(q, v)`` for one generic agent.

    ``params`` are the per-agent parameter symbols, the mass ``m`` first; ``values``
    their numbers, one tuple per parameter with one value per agent.
    """

    q: Vector
    v: Vector
    lagrangian: sp.Expr
    force: Vector
    params: tuple[sp.Symbol, ...]
    values: tuple[tuple[float, ...], ...]
    lagrangian_text: str
    force_text: str | None


@dataclass(frozen=True)
class EdgeModel:
    """``V(q_i, q_j)`` and ``f(q_i, q_j, v_i, v_j)`` for one generic edge (i, j).

    ``params`` are per-edge parameter symbols and ``values`` one tuple per parameter
    with one value per edge. ``potential_text``/``force_text`` describe the terms
    (for messages and equations.md); ``None`` when the term is absent.
    """

    qi: Vector
    qj: Vector
    vi: Vector
    vj: Vector
    potential: sp.Expr
    force_i: Vector
    params: tuple[sp.Symbol, ...]
    values: tuple[tuple[float, ...], ...]
    potential_text: str | None
    force_text: str | None

    def force_j(self) -> Vector:
        """The force on agent j: ``f`` with the roles of i and j swapped."""
        swap = {}
        for a in range(self.qi.shape[0]):
            swap[self.qi[a]] = self.qj[a]
            swap[self.qj[a]] = self.qi[a]
            swap[self.vi[a]] = self.vj[a]
            swap[self.vj[a]] = self.vi[a]
        return self.force_i.xreplace(swap)


@dataclass(frozen=True)
class Model:
    dim: int
    agents: int
    edges: tuple[tuple[int, int], ...]
    agent: AgentModel
    edge: EdgeModel

    @property
    def has_edge_force(self) -> bool:
        return any(c != 0 for c in self.edge.force_i)

    @property
    def has_agent_force(self) -> bool:
        return any(c != 0 for c in self.agent.force)


USER_PREFIX = "@"
"""Prefix of the SymPy names of user parameters.

User names and vigen's own names live in separate namespaces: a parameter the spec
calls ``qi0`` or ``w`` is ``Symbol("@qi0")`` / ``Symbol("@w")`` here, never the edge
coordinate ``qi0`` or the consensus gain ``w``. ``@`` is not valid in Python, C or
LaTeX identifiers, so a user symbol that reached generated code without being renamed
by the plan (:mod:`vigen.plan`) would fail to compile instead of binding to a wrong name.
"""


def user_symbol(name: str) -> sp.Symbol:
    """The SymPy symbol of the user parameter ``name`` (see :data:`USER_PREFIX`)."""
    return sp.Symbol(USER_PREFIX + name, real=True)


def display_name(sym: sp.Symbol) -> str:
    """The name a person reads: the spec's name for a user parameter, else the symbol's."""
    text = str(sym)
    return text[len(USER_PREFIX):] if text.startswith(USER_PREFIX) else text


def _param_symbols(params: tuple[Parameter, ...], taken: set[str]) -> tuple[list[sp.Symbol], list[tuple[float, ...]]]:
    symbols, values = [], []
    for p in params:
        if p.name in taken:
            raise UserError(f"parameter {p.name!r} clashes with a model variable")
        symbols.append(user_symbol(p.name))
        values.append(p.values)
    return symbols, values


def _parse(expr: Expression, spec: Spec, variables: dict[str, object], params: list[sp.Symbol],
           shape: Literal["scalar", "vector"]) -> sp.Expr | sp.Matrix:
    from .expr import parse_expression  # the whitelist parser: no eval, no sympify

    # Only user parameters are reachable by name; the built-in m is a variable already,
    # and the built-in d and w are not names an expression can use.
    named = {display_name(p): p for p in params if str(p).startswith(USER_PREFIX)}
    return parse_expression(expr, variables, named,  # type: ignore[arg-type]
                            shape=shape, dim=spec.dimension, file=spec.source)


def build_model(spec: Spec) -> Model:
    """The continuous agent and edge kernels of ``spec`` (docs/math.md section 1, or the
    user's expressions)."""
    n = spec.dimension
    q, v = vector_symbols("q", n), vector_symbols("v", n)
    m = sp.Symbol("m", positive=True)

    agent_params = [m]
    agent_values: list[tuple[float, ...]] = [spec.masses]
    agent_vars: dict[str, object] = {"q": q, "v": v, "m": m}

    def agent_term(term: AgentTerm, shape: Literal["scalar", "vector"], section: str) -> sp.Expr | sp.Matrix:
        # A parameter of agent_force and lagrangian with one name is one parameter when
        # its values agree (as for potential and force parameters), else an error.
        known = {display_name(p): v for p, v in zip(agent_params[1:], agent_values[1:], strict=True)}
        edge_names = {par.name: where for where, t in (("potential", spec.potential), ("force", spec.force))
                      for par in t.parameters}
        new = []
        for par in term.parameters:
            if par.name in edge_names:
                # One symbol cannot be a per-agent value and a per-edge value at once.
                raise UserError(f"{spec.source}: {section}.parameters.{par.name}: also a {edge_names[par.name]} "
                                "parameter; expected distinct names for an agent's and an edge's parameters")
            if par.name not in known:
                new.append(par)
            elif known[par.name] != par.values:
                other = "lagrangian" if section == "agent_force" else "agent_force"
                raise UserError(f"{spec.source}: {section}.parameters.{par.name}: also a {other} parameter "
                                "with other values; expected one name per meaning (or the same values)")
        syms, vals = _param_symbols(tuple(new), set(agent_vars) | set(known))
        agent_params.extend(syms)
        agent_values.extend(vals)
        return _parse(term.expr, spec, agent_vars, agent_params, shape)

    if spec.lagrangian is not None:
        lagrangian = agent_term(spec.lagrangian, "scalar", "lagrangian")
        lagrangian_text = spec.lagrangian.expr.text
    else:
        lagrangian = m * dot(v, v) / 2
        lagrangian_text = "m/2 |v|^2"
    if spec.agent_force is not None:
        agent_force = agent_term(spec.agent_force, "vector", "agent_force")
        agent_force_text: str | None = spec.agent_force.expr.text
    else:
        agent_force = sp.zeros(n, 1)
        agent_force_text = None

    qi, qj = vector_symbols("qi", n), vector_symbols("qj", n)
    vi, vj = vector_symbols("vi", n), vector_symbols("vj", n)
    r = qi - qj
    edge_vars: dict[str, object] = {"q_i": qi, "q_j": qj, "v_i": vi, "v_j": vj, "r": r}
    edge_params: list[sp.Symbol] = []
    edge_values: list[tuple[float, ...]] = []

    pot = spec.potential
    potential_text: str | None
    if pot.kind == "distance":
        d = sp.Symbol("d", positive=True)
        edge_params.append(d)
        edge_values.append(pot.distances)
        potential = (dot(r, r) - d**2) ** 2 / 4
        potential_text = "1/4 (|q_i - q_j|^2 - d^2)^2"
    elif pot.kind == "expression":
        assert pot.expr is not None
        syms, vals = _param_symbols(pot.parameters, set(edge_vars))
        edge_params.extend(syms)
        edge_values.extend(vals)
        potential = _parse(pot.expr, spec, edge_vars, edge_params, "scalar")
        potential_text = pot.expr.text
    else:
        potential = sp.Integer(0)
        potential_text = None

    frc = spec.force
    force_text: str | None
    if frc.kind == "consensus":
        w = sp.Symbol("w", positive=True)
        edge_params.append(w)
        edge_values.append(frc.gains)
        force_i = -w * (vi - vj)
        force_text = "-w (v_i - v_j)"
    elif frc.kind == "expression":
        assert frc.expr is not None
        # A force parameter may reuse a potential (user) parameter of the same name and values.
        user = [(p, v) for p, v in zip(edge_params, edge_values) if str(p).startswith(USER_PREFIX)]
        taken = set(edge_vars) | {display_name(p) for p, _ in user}
        known = {display_name(p): v for p, v in user}
        new = []
        for p in frc.parameters:
            if p.name not in known:
                new.append(p)
            elif known[p.name] != p.values:
                raise UserError(f"{spec.source}: force.parameters.{p.name}: also a potential "
                                "parameter with other values; expected one name per meaning")
        syms, vals = _param_symbols(tuple(new), taken)
        edge_params.extend(syms)
        edge_values.extend(vals)
        force_i = _parse(frc.expr, spec, edge_vars, edge_params, "vector")
        force_text = frc.expr.text
    else:
        force_i = sp.zeros(n, 1)
        force_text = None

    return Model(
        dim=n,
        agents=spec.agents,
        edges=spec.edges,
        agent=AgentModel(q, v, lagrangian, sp.Matrix(agent_force), tuple(agent_params),
                         tuple(agent_values), lagrangian_text, agent_force_text),
        edge=EdgeModel(qi, qj, vi, vj, potential, sp.Matrix(force_i), tuple(edge_params),
                       tuple(edge_values), potential_text, force_text),
    )
