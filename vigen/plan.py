"""The stepper plan: every decision about a stepper, made once, for every backend.

The pipeline runs one way (docs/architecture.md):

    spec -> model -> discrete system -> scheme -> plan -> backends -> files

:func:`make_plan` turns a derived :class:`~vigen.scheme.Scheme` into a frozen
:class:`Plan`: the kernels in one tidied, CSE'd intermediate form with the names the
generated code uses (:class:`KernelPlan`), the parameter tables (:class:`Params`), the
solve (:class:`Solve`: a diagonal scaling or a constant envelope factor of B for
explicit schemes, Newton for implicit ones, its data computed here and nowhere else),
the unrolled step of small explicit formations (:class:`Unrolled`), the sizes and the
facts (class, order, reason). The Python, C and CasADi backends and ``equations.md``
read only the plan, so the numbers they run are the same numbers.

Names. User parameters are SymPy symbols ``@name`` (:data:`vigen.model.USER_PREFIX`);
here every parameter becomes ``_A<k>_<name>`` / ``_E<k>_<name>`` by its position in the
agent or edge table, the step becomes ``STEP``, states are ``qp``/``qc``/``qn`` (+``i``/
``j`` on edges) and temporaries ``t<k>``: no user name can reach generated code as an
identifier, and no two parameters can share a name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import sympy as sp

from .codeform import Block, agent_inputs, code_name, cse_block, edge_inputs, rename_map, tidy
from .discrete import Kernel
from .errors import UserError
from .factor import EnvelopeFactor, constant_matrix, envelope_factor
from .model import display_name
from .scheme import Scheme
from .spec_model import Spec

STEP_NAME = "STEP"
"""The name of the step h in generated code (a number in C and CasADi)."""

UNROLL_MAX_TERMS = 32
"""Explicit formations with agents + edges up to this get the whole step written out."""
UNROLL_MAX_UNKNOWNS = 64
"""... and s * n up to this."""

DOCS = {
    "p_minus": "p^-(q_k, q_{k+1}) = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1})",
    "p_plus": "p^+(q_{k-1}, q_k) = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k): the momentum p_k",
    "jacobian": "blocks of B = d p^-(q_k, q_{k+1}) / d q_{k+1}, row-major",
    "residual": "forced DEL residual D2 L_d(q_{k-1},q_k) + D1 L_d(q_k,q_{k+1}) + F_d^+ + F_d^- = p^+ - p^-",
    "energy": "discrete energy per agent (docs/math.md section 5)",
    "energy_paper": "the paper's printed discrete energy per agent, h (T_i + sum_j V_ij)",
    "p_initial": "p_0 = dL/dv(q_0, v_0)",
    "step_rhs": "p^+(q_{k-1}, q_k) - p^-(q_k, q_k): the right-hand side of B (q_{k+1} - q_k) = ...",
    "start_rhs": "-p^-(q_0, q_0): with p_0 the right-hand side of B (q_1 - q_0) = ...",
}
"""One line per kernel: what it computes (docstrings and comments of every backend)."""


@dataclass(frozen=True)
class Params:
    """One parameter table: per agent (mass first) or per edge.

    ``code[k]`` is the generated-code name of parameter k, ``names[k]`` the name a person
    reads (the spec's), ``values[k]`` one value per agent or edge.
    """

    kind: Literal["agent", "edge"]
    code: tuple[str, ...]
    names: tuple[str, ...]
    values: tuple[tuple[float, ...], ...]

    def row(self, index: int) -> tuple[float, ...]:
        """The parameters of agent (or edge) ``index``, in table order."""
        return tuple(col[index] for col in self.values)

    def __len__(self) -> int:
        return len(self.code)


@dataclass(frozen=True)
class KernelPlan:
    """One kernel in its generated form: an agent block and (maybe) an edge block.

    ``width`` is the number of values per agent of the assembled result (n, 1 for
    energies, n*n for Jacobian blocks). Block inputs are the state symbols per role;
    parameters appear as their code names (``_A0_m``), the step as ``STEP``.
    """

    name: str
    doc: str
    roles: tuple[str, ...]
    width: int
    agent: Block
    edge: Block | None

    @property
    def edge_roles(self) -> tuple[str, ...]:
        """The roles an edge block reads (``v0`` is an agent-only input)."""
        return tuple(r for r in self.roles if r != "v0")


@dataclass(frozen=True)
class Solve:
    """How ``p^-(q_k, q_{k+1}) = p`` is solved for ``q_{k+1}``.

    - ``diagonal``: explicit-local; ``q_{k+1} - q_k = inv_diag * rhs`` per row;
    - ``factor``: explicit-global; ``P B P^T = L U`` (envelope storage), substitution;
    - ``newton``: implicit; Newton with the exact Jacobian, ``tolerance`` and
      ``max_iterations``: converged when ``max|p^- - p| <= tol (1 + max|p|)`` or the
      update is ``max|dx| <= tol (1 + max|x|)``.

    With ``kronecker`` (``B = B_s ⊗ I_n``) the factor is ``s x s`` and acts on the n
    coordinates of each agent at once (``width = n``); otherwise it is ``s n x s n``
    (``width = 1``).
    """

    kind: Literal["diagonal", "factor", "newton"]
    size: int
    width: int
    kronecker: bool
    factor: EnvelopeFactor | None
    tolerance: float
    max_iterations: int


@dataclass(frozen=True)
class Unrolled:
    """The explicit step of a small formation with every agent and edge written out.

    ``rhs[i*n + a]`` is component a of agent i of ``p^+(q_{k-1}, q_k) - p^-(q_k, q_k)``
    after one CSE over the whole formation (``temps`` first); its inputs are
    ``qp[i][a]`` (q_{k-1}) and ``qc[i][a]`` (q_k); ``params`` lists the locals that hold
    parameter values: ``(local, table code name, index)``. The backends then apply the
    plan's factor by substitution and add ``q_k``.
    """

    qp: tuple[tuple[sp.Symbol, ...], ...]
    qc: tuple[tuple[sp.Symbol, ...], ...]
    params: tuple[tuple[str, str, int], ...]
    temps: tuple[tuple[sp.Symbol, sp.Expr], ...]
    rhs: tuple[sp.Expr, ...]


@dataclass(frozen=True)
class Plan:
    """Everything a backend generates from (module docstring)."""

    name: str
    agents: int
    dim: int
    edges: tuple[tuple[int, int], ...]
    step: float
    scheme_class: str
    reason: str
    order: int
    kronecker: bool
    start: str
    energy: str
    agent_params: Params
    edge_params: Params
    kernels: dict[str, KernelPlan]
    solve: Solve
    unrolled: Unrolled | None
    model_text: dict[str, str]

    @property
    def explicit(self) -> bool:
        return self.scheme_class != "implicit"

    @property
    def local(self) -> bool:
        return self.scheme_class == "explicit-local"

    @property
    def legendre(self) -> bool:
        return self.start == "legendre"

    @property
    def energy_kernel(self) -> str:
        """The kernel ``energy()`` reports: ``energy`` or ``energy_paper``."""
        return "energy_paper" if self.energy == "paper" else "energy"


def _width(kernel: Kernel, dim: int) -> int:
    if kernel.name.startswith("energy"):
        return 1
    if kernel.name == "jacobian":
        return dim * dim
    return dim


def _has_edge(kernel: Kernel) -> bool:
    return bool(kernel.edge_out) and any(e != 0 for es in kernel.edge_out.values() for e in es)


def _kernel_plan(kernel: Kernel, name: str, scheme: Scheme, rename: dict[sp.Symbol, sp.Symbol],
                 with_edges: bool) -> KernelPlan:
    sy = scheme.system.symbols
    agent = cse_block(kernel.agent_out, agent_inputs(kernel, sy), rename)
    edge = None
    if with_edges and _has_edge(kernel):
        edge = cse_block(kernel.edge_out, edge_inputs(kernel, sy), rename)
    return KernelPlan(name, DOCS[name], kernel.roles, _width(kernel, sy.dim), agent, edge)


def _params(kind: Literal["agent", "edge"], symbols: tuple[sp.Symbol, ...],
            values: tuple[tuple[float, ...], ...]) -> Params:
    prefix = "_A" if kind == "agent" else "_E"
    return Params(kind, tuple(code_name(prefix, k, p) for k, p in enumerate(symbols)),
                  tuple(display_name(p) for p in symbols), tuple(values))


def _unrolled(scheme: Scheme, step_rhs: Kernel, rename: dict[sp.Symbol, sp.Symbol]) -> Unrolled:
    """The whole-formation right-hand side of the explicit step (see :class:`Unrolled`)."""
    system = scheme.system
    model = system.model
    sy = system.symbols
    s, n, edges = model.agents, model.dim, model.edges
    qp = tuple(tuple(sp.Symbol(f"qp{i}_{a}") for a in range(n)) for i in range(s))
    qc = tuple(tuple(sp.Symbol(f"qc{i}_{a}") for a in range(n)) for i in range(s))
    params: list[tuple[str, str, int]] = []

    def locals_of(symbols: tuple[sp.Symbol, ...], kind: str, index: int) -> dict[sp.Basic, sp.Basic]:
        """Parameter symbols -> locals ``pa0_1`` (agent parameter 0 of agent 1) / ``pe1_2``
        (edge parameter 1 of edge 2): positions only, so no two locals share a name."""
        out: dict[sp.Basic, sp.Basic] = {}
        for k, p in enumerate(symbols):
            local = sp.Symbol(f"p{kind}{k}_{index}")
            params.append((str(local), code_name(f"_{kind.upper()}", k, p), index))
            out[rename[p]] = local
        return out

    rhs: list[list[sp.Expr]] = [[sp.Integer(0)] * n for _ in range(s)]
    for i in range(s):
        sub = {sy.agent["q_prev"][a]: qp[i][a] for a in range(n)} | {sy.agent["q"][a]: qc[i][a] for a in range(n)}
        sub |= locals_of(sy.agent_params, "a", i)
        for a in range(n):
            rhs[i][a] += tidy(step_rhs.agent_out["i"][a]).xreplace(rename).xreplace(sub)
    for e, (i, j) in enumerate(edges):
        sub = {}
        for a in range(n):
            sub |= {sy.edge_i["q_prev"][a]: qp[i][a], sy.edge_i["q"][a]: qc[i][a],
                    sy.edge_j["q_prev"][a]: qp[j][a], sy.edge_j["q"][a]: qc[j][a]}
        sub |= locals_of(sy.edge_params, "e", e)
        for a in range(n):
            rhs[i][a] += tidy(step_rhs.edge_out["i"][a]).xreplace(rename).xreplace(sub)
            rhs[j][a] += tidy(step_rhs.edge_out["j"][a]).xreplace(rename).xreplace(sub)
    flat = [rhs[i][a] for i in range(s) for a in range(n)]
    temps, reduced = sp.cse(flat, symbols=sp.numbered_symbols("t"), order="canonical")
    used: set[sp.Basic] = set()
    for _, ex in temps:
        used |= ex.free_symbols
    for ex in reduced:
        used |= ex.free_symbols
    kept = tuple(p for p in params if sp.Symbol(p[0]) in used)
    return Unrolled(qp, qc, kept, tuple(temps), tuple(reduced))


def _solve(scheme: Scheme, spec: Spec) -> Solve:
    d = spec.discretization
    model = scheme.system.model
    tol, maxit = float(d.newton.tolerance), int(d.newton.max_iterations)
    if not scheme.explicit:
        return Solve("newton", model.agents * model.dim, 1, scheme.kronecker, None, tol, maxit)
    cm = constant_matrix(scheme, float(d.step))
    factor = envelope_factor(cm.size, cm.entries)
    width = model.dim if cm.kronecker else 1
    kind: Literal["diagonal", "factor"] = "diagonal" if not factor.l else "factor"
    return Solve(kind, cm.size, width, cm.kronecker, factor, tol, maxit)


def make_plan(spec: Spec, scheme: Scheme) -> Plan:
    """Decide everything about the stepper of ``spec`` once (module docstring).

    Raises :class:`~vigen.errors.UserError` (exit 2) where the model's numbers make the
    scheme unusable: B singular, or an entry of B that is not a finite double.
    """
    system = scheme.system
    model = system.model
    sy = system.symbols
    d = spec.discretization
    rename = rename_map(sy, "_A", "_E", STEP_NAME)
    with_edges = len(model.edges) > 0
    kernels: dict[str, KernelPlan] = {}
    for k in system.kernels():
        kernels[k.name] = _kernel_plan(k, k.name, scheme, rename, with_edges)
    unrolled = None
    if scheme.explicit:
        step_rhs, start_rhs = system.increment_kernels()
        kernels["step_rhs"] = _kernel_plan(step_rhs, "step_rhs", scheme, rename, with_edges)
        kernels["start_rhs"] = _kernel_plan(start_rhs, "start_rhs", scheme, rename, with_edges)
        s, n = model.agents, model.dim
        if s + len(model.edges) <= UNROLL_MAX_TERMS and s * n <= UNROLL_MAX_UNKNOWNS:
            unrolled = _unrolled(scheme, step_rhs, rename)
    try:
        solve = _solve(scheme, spec)
    except UserError as exc:  # B singular, badly scaled or over a ceiling: say which spec
        raise type(exc)(f"{spec.source}: discretization: {exc}") from None
    step = float(d.step)
    if not (step > 0 and step < float("inf")):
        raise UserError(f"{spec.source}: discretization.step: {step!r} is not a positive finite number")
    text = {
        "lagrangian": model.agent.lagrangian_text,
        "agent_force": model.agent.force_text or "",
        "potential": model.edge.potential_text or "",
        "edge_force": model.edge.force_text or "",
        "lagrangian_rule": d.lagrangian.describe(),
        "potential_rule": d.potential_rule.describe(),
        "force_rule": d.force.describe(),
    }
    return Plan(
        name=spec.name, agents=model.agents, dim=model.dim, edges=tuple(model.edges), step=step,
        scheme_class=scheme.scheme_class.value, reason=scheme.reason, order=scheme.order,
        kronecker=scheme.kronecker, start=d.start.value, energy=d.energy.value,
        agent_params=_params("agent", sy.agent_params, model.agent.values),
        edge_params=_params("edge", sy.edge_params, model.edge.values),
        kernels=kernels, solve=solve, unrolled=unrolled, model_text=text,
    )


def plan_for(spec: Spec) -> Plan:
    """Derive the scheme of ``spec`` and plan it."""
    from .scheme import scheme_for

    return make_plan(spec, scheme_for(spec))
