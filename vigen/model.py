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

import math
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
    ends: tuple[tuple[sp.Symbol, sp.Symbol], ...] = ()
    """Directed parameters (docs/math.md section 10): pairs (value at end i, value at end j);
    swapping i and j swaps them too."""
    force_j_given: Vector | None = None
    """The force on j when it is not ``force_i`` with i and j swapped: a directed potential's
    non-conservative remainder on j is part of it (and the remainder on i of ``force_i``)."""
    raw_potential: sp.Expr | None = None
    """A directed edge's potential as the spec wrote it, with end i's parameters: agent i feels
    ``-dV/dq_i`` with them, agent j ``-dV/dq_j`` with end j's (what the reference checks)."""
    remainder_text: str | None = None
    """The remainder force on i, for messages and equations.md (None: the edge is conservative)."""
    spec_force: tuple[Vector, Vector] | None = None
    """With a remainder: the spec's own edge force on i and on j, without it (for the reference)."""

    def swap(self) -> dict[sp.Basic, sp.Basic]:
        """Exchange the roles of i and j: coordinates, velocities and the two ends' parameters."""
        swap: dict[sp.Basic, sp.Basic] = {}
        for a in range(self.qi.shape[0]):
            swap[self.qi[a]] = self.qj[a]
            swap[self.qj[a]] = self.qi[a]
            swap[self.vi[a]] = self.vj[a]
            swap[self.vj[a]] = self.vi[a]
        for a_end, b_end in self.ends:
            swap[a_end] = b_end
            swap[b_end] = a_end
        return swap

    def force_j(self) -> Vector:
        """The force on agent j: ``force_i`` with the roles of i and j swapped (or :attr:`force_j_given`)."""
        if self.force_j_given is not None:
            return self.force_j_given
        return self.force_i.xreplace(self.swap())


TIME = sp.Symbol("t", real=True)
"""Time in the model's force expressions (``force``, ``agent_force``) and prescribed paths."""


@dataclass(frozen=True)
class Lead:
    """Prescribed agents (formation leaders, docs/math.md section 11), as parameters of the one
    generic agent and edge.

    Per agent: ``pin`` is 1 for a prescribed agent, ``vel`` 1 for one with a prescribed
    velocity ``velocity`` (n parameters, 0 elsewhere), ``selectors[L]`` 1 for the agent of
    path ``paths[L]`` (n expressions in :data:`TIME`). Per edge: ``pin_i``, ``pin_j`` are the
    ``pin`` of its two agents. Agent x's prescribed position at the end of an interval
    ending at time t is ``vel (x + h velocity) + sum_L selectors[L] paths[L](t)``.
    """

    pin: sp.Symbol
    vel: sp.Symbol
    velocity: tuple[sp.Symbol, ...]
    selectors: tuple[sp.Symbol, ...]
    paths: tuple[Vector, ...]
    pin_i: sp.Symbol
    pin_j: sp.Symbol
    agents: tuple[int, ...]


@dataclass(frozen=True)
class Model:
    dim: int
    agents: int
    edges: tuple[tuple[int, int], ...]
    agent: AgentModel
    edge: EdgeModel
    lead: Lead | None = None

    @property
    def time_dependent(self) -> bool:
        """Whether a force or a prescribed path depends on time."""
        exprs = [*self.agent.force, *self.edge.force_i, *self.edge.force_j()]
        if self.lead is not None:
            exprs += [c for p in self.lead.paths for c in p]
        return any(TIME in e.free_symbols for e in exprs)

    @property
    def has_edge_force(self) -> bool:
        return any(c != 0 for c in self.edge.force_i) or any(c != 0 for c in self.edge.force_j())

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
    # A parameter of another term that a variable's name hides (a potential parameter t, in a
    # force where t is the time) is not reachable here; this term's own may not take the name.
    named = {display_name(p): p for p in params if str(p).startswith(USER_PREFIX) and display_name(p) not in variables}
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
        # Forces may depend on time t; the Lagrangian may not (docs/math.md section 11).
        where = agent_vars | {"t": TIME} if section == "agent_force" else agent_vars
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
        syms, vals = _param_symbols(tuple(new), set(where) | set(known))
        agent_params.extend(syms)
        agent_values.extend(vals)
        return _parse(term.expr, spec, where, agent_params, shape)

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

    # Directed parameters (docs/math.md section 10): the value at end i and the one at end j.
    ends: list[tuple[sp.Symbol, sp.Symbol]] = []

    def end_symbol(sym: sp.Symbol, values_ji: tuple[float, ...]) -> sp.Symbol:
        """The symbol of ``sym``'s value at end j (a name no spec can give: ``[ji]``)."""
        other = sp.Symbol(f"{sym.name}[ji]", **sym.assumptions0)
        edge_params.append(other)
        edge_values.append(values_ji)
        ends.append((sym, other))
        return other

    pot = spec.potential
    potential_text: str | None
    raw_potential: sp.Expr | None = None
    remainder: tuple[sp.Matrix, sp.Matrix] | None = None
    remainder_text: str | None = None
    if pot.kind == "distance":
        d = sp.Symbol("d", positive=True)
        edge_params.append(d)
        edge_values.append(pot.distances)
        d_j = d if pot.distances_ji is None else end_symbol(d, pot.distances_ji)
        target_i: sp.Expr = d
        target_j: sp.Expr = d_j
        if pot.mismatch is not None:
            mu = sp.Symbol("mu", real=True)
            edge_params.append(mu)
            edge_values.append(pot.mismatch[0])
            mu_j = mu if pot.mismatch[1] == pot.mismatch[0] else end_symbol(mu, pot.mismatch[1])
            target_i, target_j = d + mu, d_j + mu_j
        if target_i == target_j:
            potential = (dot(r, r) - target_i**2) ** 2 / 4
            potential_text = ("1/4 (|q_i - q_j|^2 - d^2)^2" if pot.mismatch is None
                              else "1/4 (|q_i - q_j|^2 - (d + mu)^2)^2")
        else:
            # Each end's own potential; the edge keeps the one of the mean squared target.
            raw_potential = (dot(r, r) - target_i**2) ** 2 / 4
            mean = (target_i**2 + target_j**2) / 2
            potential = (dot(r, r) - mean) ** 2 / 4
            # (end i's values are d, mu; end j's d[ji], mu[ji] where they differ)
            potential_text = f"1/4 (|q_i - q_j|^2 - (({target_i})^2 + ({target_j})^2)/2)^2"
            remainder = _remainder(raw_potential, raw_potential.xreplace(dict(ends)), potential, qi, qj)
    elif pot.kind == "expression":
        assert pot.expr is not None
        syms, vals = _param_symbols(pot.parameters, set(edge_vars))
        edge_params.extend(syms)
        edge_values.extend(vals)
        potential = _parse(pot.expr, spec, edge_vars, edge_params, "scalar")
        potential_text = pot.expr.text
        for par, sym in zip(pot.parameters, syms, strict=True):
            if par.values_ji is not None:
                end_symbol(sym, par.values_ji)
        if ends:
            raw_potential = potential
            at_j = potential.xreplace(dict(ends))
            potential = (raw_potential + at_j) / 2
            potential_text = f"1/2 (V(ij) + V(ji)), V = {pot.expr.text}"
            remainder = _remainder(raw_potential, at_j, potential, qi, qj)
    else:
        potential = sp.Integer(0)
        potential_text = None
    if remainder is not None:
        remainder_text = ", ".join(str(c) for c in remainder[0])

    frc = spec.force
    force_text: str | None
    if frc.kind == "consensus":
        w = sp.Symbol("w", positive=True)
        edge_params.append(w)
        edge_values.append(frc.gains)
        if frc.gains_ji is not None:
            end_symbol(w, frc.gains_ji)
        force_i = -w * (vi - vj)
        force_text = "-w (v_i - v_j)" if frc.gains_ji is None else "-w (v_i - v_j), w = w_ij on i and w_ji on j"
    elif frc.kind == "expression":
        assert frc.expr is not None
        # A force parameter may reuse a potential (user) parameter of the same name and values.
        user = [(p, v) for p, v in zip(edge_params, edge_values) if str(p).startswith(USER_PREFIX)]
        taken = set(edge_vars) | {"t"} | {display_name(p) for p, _ in user}
        known = {display_name(p): v for p, v in user}
        known_ji = {p.name: p.values_ji for p in pot.parameters}
        new = []
        for p in frc.parameters:
            if p.name not in known:
                new.append(p)
            elif known[p.name] != p.values or known_ji.get(p.name) != p.values_ji:
                raise UserError(f"{spec.source}: force.parameters.{p.name}: also a potential "
                                "parameter with other values; expected one name per meaning")
        syms, vals = _param_symbols(tuple(new), taken)
        edge_params.extend(syms)
        edge_values.extend(vals)
        for par, sym in zip(new, syms, strict=True):
            if par.values_ji is not None:
                end_symbol(sym, par.values_ji)
        force_i = _parse(frc.expr, spec, edge_vars | {"t": TIME}, edge_params, "vector")
        force_text = frc.expr.text
    else:
        force_i = sp.zeros(n, 1)
        force_text = None

    lead = _lead(spec, agent_params, agent_values, edge_params, edge_values) if spec.leaders else None
    force_j_given = None
    spec_force = None
    edge_base = EdgeModel(qi, qj, vi, vj, potential, sp.Matrix(force_i), tuple(edge_params), tuple(edge_values),
                          potential_text, force_text, tuple(ends))
    if remainder is not None:
        # The remainder is part of the edge's force: f_ij + r_i on i, f_ji + r_j on j.
        spec_force = (sp.Matrix(force_i), edge_base.force_j())
        force_j_given = spec_force[1] + remainder[1]
        force_i = sp.Matrix(force_i) + remainder[0]
    return Model(
        dim=n,
        agents=spec.agents,
        edges=spec.edges,
        agent=AgentModel(q, v, lagrangian, sp.Matrix(agent_force), tuple(agent_params),
                         tuple(agent_values), lagrangian_text, agent_force_text),
        edge=EdgeModel(qi, qj, vi, vj, potential, sp.Matrix(force_i), tuple(edge_params),
                       tuple(edge_values), potential_text, force_text, tuple(ends), force_j_given,
                       raw_potential, remainder_text, spec_force),
        lead=lead,
    )


def _lead(spec: Spec, agent_params: list[sp.Symbol], agent_values: list[tuple[float, ...]],
          edge_params: list[sp.Symbol], edge_values: list[tuple[float, ...]]) -> Lead:
    """The prescribed agents' parameters (:class:`Lead`), appended to the agent and edge tables;
    each path is parsed (in t only) and checked against the spec's initial positions."""
    from .errors import SpecError
    from .expr import parse_expression

    s, n = spec.agents, spec.dimension
    by_agent = {x.agent: x for x in spec.leaders}

    def column(name: str, values: list[float], kind: str = "agent", **assume: bool) -> sp.Symbol:
        sym = sp.Symbol(name, **assume)
        (agent_params if kind == "agent" else edge_params).append(sym)
        (agent_values if kind == "agent" else edge_values).append(tuple(values))
        return sym

    pinned = [1.0 if i in by_agent else 0.0 for i in range(s)]
    pin = column("pin", pinned, nonnegative=True)
    vel = column("vel", [1.0 if i in by_agent and by_agent[i].velocity is not None else 0.0 for i in range(s)],
                 nonnegative=True)
    velocity = tuple(column(f"lv{a}", [by_agent[i].velocity[a] if i in by_agent and by_agent[i].velocity  # type: ignore[index]
                                       is not None else 0.0 for i in range(s)], real=True) for a in range(n))
    selectors: list[sp.Symbol] = []
    paths: list[Vector] = []
    for x in spec.leaders:
        if x.path is None:
            continue
        selectors.append(column(f"lp{len(paths)}", [1.0 if i == x.agent else 0.0 for i in range(s)],
                                nonnegative=True))
        comps = [parse_expression(e, {"t": TIME}, {}, shape="scalar", dim=n, file=spec.source) for e in x.path]
        path = sp.Matrix(comps)
        for a, (e, c) in enumerate(zip(x.path, comps, strict=True)):
            value = c.xreplace({TIME: sp.Integer(0)}).evalf(30)
            try:
                at0 = float(value)
            except TypeError:  # complex, or not a number at all (zoo, nan)
                at0 = math.nan
            if not math.isfinite(at0):
                raise SpecError(spec.source, e.line, e.path,
                                f"the path is {value} at t = 0, not a finite real number; expected a path "
                                "defined at t = 0 (the leader's start)")
            if spec.initial is not None:
                want = spec.initial.positions[x.agent][a]
                if not abs(at0 - want) <= 1e-12 * (1.0 + abs(at0)):
                    raise SpecError(spec.source, e.line, e.path,
                                    f"the path starts at {at0!r} (t = 0) but initial.positions[{x.agent}][{a}] "
                                    f"is {want!r}; expected the initial position on the path")
        paths.append(path)
    pin_i = column("pin_i", [pinned[i] for i, _ in spec.edges], "edge", nonnegative=True)
    pin_j = column("pin_j", [pinned[j] for _, j in spec.edges], "edge", nonnegative=True)
    return Lead(pin, vel, velocity, tuple(selectors), tuple(paths), pin_i, pin_j,
                tuple(sorted(by_agent)))


def directed_note(model: Model) -> str | None:
    """What a directed edge does to the model, in words (``vigen build``'s message and
    equations.md), or None when every edge is the same at both ends."""
    ed = model.edge
    if ed.remainder_text is not None:
        return ("the two ends of an edge steer to different targets, so the edge is not the gradient of a "
                f"potential: the conservative part V_c = {ed.potential_text} is kept in the discrete Lagrangian "
                f"and the remainder r_i = ({ed.remainder_text}) on i (the same with i and j swapped on j; a "
                "parameter's [ji] is its value at end j) is a force "
                "discretized by the force rule (docs/math.md section 10); total momentum is not conserved")
    if ed.ends:
        return ("an edge force has values per edge end (agent i uses the ij values, agent j the ji values); "
                "the forces on i and j of one edge do not cancel, so total momentum is not conserved")
    return None


def _remainder(at_i: sp.Expr, at_j: sp.Expr, conservative: sp.Expr, qi: Vector, qj: Vector) -> tuple[Vector, Vector]:
    """The non-conservative remainder of a directed edge (docs/math.md section 10).

    Agent i feels ``-dV_i/dq_i`` (its end's potential ``at_i``), agent j ``-dV_j/dq_j``; the
    edge keeps ``conservative`` in the Lagrangian, so what is left is the force
    ``r_i = -dV_i/dq_i + dV_c/dq_i`` on i and ``r_j = -dV_j/dq_j + dV_c/dq_j`` on j. Each
    component is factored where that is cheap (the built-in potential's is
    ``(a_ij^2 - a_ji^2)/2 (q_i - q_j)``, with no cancelling terms left), else left as derived.
    """
    from .expr import expand_if_small, expansion_size

    def tidy(e: sp.Expr) -> sp.Expr:
        if expansion_size(e, cap=401) <= 400:
            out: sp.Expr = sp.factor(sp.expand(e))
            return out
        return expand_if_small(e)

    on_i = sp.Matrix([tidy(-sp.diff(at_i, x) + sp.diff(conservative, x)) for x in qi])
    on_j = sp.Matrix([tidy(-sp.diff(at_j, x) + sp.diff(conservative, x)) for x in qj])
    return on_i, on_j
