"""The stepper plan: every decision about a stepper, made once, for every backend.

The pipeline runs one way (docs/architecture.md):

    spec -> model -> discrete system -> scheme -> plan -> backends -> files

:func:`make_plan` turns a derived :class:`~vigen.scheme.Scheme` into a frozen
:class:`Plan`: the kernels in one tidied, CSE'd intermediate form with the names the
generated code uses (:class:`KernelPlan`), the parameter tables (:class:`Params`), the
solve (:class:`Solve`: a diagonal scaling or a constant sparse factor of B for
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
from fractions import Fraction
from typing import Any, Literal

import numpy as np
import sympy as sp

from .codeform import Block, agent_inputs, code_name, cse_block, edge_inputs, rename_map, tidy
from .composition import Composition
from .discrete import TIME_K, H, Kernel
from .errors import UserError
from .factor import (
    Pattern,
    SingularMatrix,
    SparseFactor,
    constant_matrix,
    factor_storage,
    factor_values,
    pattern_for,
)
from .model import USER_PREFIX, directed_note, display_name
from .scheme import Scheme
from .spec_model import Galerkin, Spec

STEP_NAME = "STEP"
"""The name of the step h in generated code (a number in C and CasADi)."""

UNROLL_MAX_TERMS = 32
"""Explicit formations with agents + edges up to this get the whole step written out."""
UNROLL_MAX_UNKNOWNS = 64
"""... and s * n up to this."""
UNROLL_JACOBIAN_MAX_UNKNOWNS = 8
"""The Jacobian's entries are written out for s * n up to this (its CSE grows with (s n)^2) ..."""
UNROLL_JACOBIAN_MAX_OPS = 4000
"""... and derivative kernels of at most this estimated size."""

DOCS = {
    "p_minus": "p^-(q_k, q_{k+1}) = -D1 L_d(q_k, q_{k+1}) - F_d^-(q_k, q_{k+1})",
    "p_plus": "p^+(q_{k-1}, q_k) = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k): the momentum p_k",
    "jacobian": "blocks of B = d p^-(q_k, q_{k+1}) / d q_{k+1}, row-major",
    "residual": "forced DEL residual D2 L_d(q_{k-1},q_k) + D1 L_d(q_k,q_{k+1}) + F_d^+ + F_d^- = p^+ - p^-",
    "energy": "discrete energy per agent (docs/math.md section 5)",
    "energy_paper": "the paper's printed discrete energy per agent, h (T_i + sum_j V_ij)",
    "p_initial": "p_0 = dL/dv(q_0, v_0)",
    "p_target": "p^+(q_{k-1}, q_k) with each prescribed agent's row its prescribed position at t_{k+1}: "
                "what p^-(q_k, q_{k+1}) matches (docs/math.md section 11)",
    "step_rhs": "p^+(q_{k-1}, q_k) - p^-(q_k, q_k): the right-hand side of B (q_{k+1} - q_k) = ...",
    "p_jump": "p^+(q_k, q_{k+1}) - p^-(q_k, q_{k+1}): the interval's impulse h sum_m w_m (dL/dq + F), which "
              "advances the momentum of a stage (docs/math.md section 12.3)",
    "start_rhs": "-p^-(q_0, q_0): with p_0 the right-hand side of B (q_1 - q_0) = ...",
    "dr_dqprev": "blocks of dR/dq_{k-1} = dp^+(q_{k-1}, q_k)/dq_{k-1}, row-major: "
                 "dq_{k+1}/dq_{k-1} = B^{-1} dR/dq_{k-1}",
    "dr_dq": "blocks of dR/dq_k = d(p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1}))/dq_k, row-major: "
             "dq_{k+1}/dq_k = B^{-1} dR/dq_k",
    "dstart_dq": "blocks of d(p_0(q_0, v_0) - p^-(q_0, q_1))/dq_0, row-major: dq_1/dq_0 = B^{-1} (this)",
    "dstart_dv0": "blocks of dp_0(q_0, v_0)/dv_0, row-major: dq_1/dv_0 = B^{-1} (this)",
}
"""One line per kernel: what it computes (docstrings and comments of every backend)."""


Bound = Literal["positive", "nonnegative", "finite"]
"""What a run-time value of a parameter must be: ``m``, ``d``, ``h`` positive, ``w``
nonnegative (0: no consensus, the scheme class does not change), others finite."""


@dataclass(frozen=True)
class Params:
    """One parameter table: per agent (mass first) or per edge.

    ``code[k]`` is the generated-code name of parameter k, ``names[k]`` the name a person
    reads (the spec's), ``values[k]`` one value per agent or edge (the defaults where the
    parameter is a run-time input), ``runtime[k]`` whether it is one, ``bounds[k]`` what
    a run-time value must be. A run-time step ``h`` is the last column of both tables.
    """

    kind: Literal["agent", "edge"]
    code: tuple[str, ...]
    names: tuple[str, ...]
    values: tuple[tuple[float, ...], ...]
    runtime: tuple[bool, ...] = ()
    bounds: tuple[Bound, ...] = ()
    builtin: tuple[bool, ...] = ()
    """Column k is vigen's own parameter (the mass, distance, gain, step), not a user's."""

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
class Assembly:
    """Where the ``jacobian`` kernel's entries go in the factor's storage.

    ``agent_entries`` are the positions (in the flattened ``n x n`` agent block, or
    ``(0,)`` for a Kronecker B) that are not identically zero; ``edge_entries`` the
    ``(tag, position)`` pairs of the edge blocks, tags 0..3 = ii, ij, ji, jj.
    ``agent_slots[i * len(agent_entries) + t]`` is where entry t of agent i's block is
    added in the vector ``[diag (size) | lower (nnz) | upper (nnz)]``
    (:meth:`vigen.factor.Pattern.slots`), ``edge_slots`` likewise per edge; sums in the
    order agents, then edges.
    """

    agent_entries: tuple[int, ...]
    edge_entries: tuple[tuple[int, int], ...]
    agent_slots: tuple[int, ...]
    edge_slots: tuple[int, ...]


@dataclass(frozen=True)
class Solve:
    """How ``p^-(q_k, q_{k+1}) = p`` is solved for ``q_{k+1}``.

    - ``diagonal``: explicit-local; ``q_{k+1} - q_k = inv_diag * rhs`` per row;
    - ``factor``: explicit-global; ``P B P^T = L U`` (sparse, :mod:`vigen.sparse`),
      substitution;
    - ``newton``: implicit; Newton with the exact Jacobian, factored on the same kind of
      pattern each iteration, ``tolerance`` and ``max_iterations``: converged when
      ``max|p^- - p| <= tol (1 + max|p|)`` or the update is ``max|dx| <= tol (1 + max|x|)``.

    With ``kronecker`` (``B = B_s ⊗ I_n``) the factor is ``s x s`` and acts on the n
    coordinates of each agent at once (``width = n``); otherwise it is ``s n x s n``
    (``width = 1``). ``pattern`` and ``assembly`` are fixed at build time; ``factor``
    holds the numbers for the spec's values (explicit schemes), and ``factor_params`` are
    the run-time parameters B's numbers depend on (spec order).
    """

    kind: Literal["diagonal", "factor", "newton"]
    size: int
    width: int
    kronecker: bool
    factor: SparseFactor | None
    tolerance: float
    max_iterations: int
    pattern: Pattern | None = None
    assembly: Assembly | None = None
    factor_params: tuple[str, ...] = ()

    @property
    def runtime_factor(self) -> bool:
        """The generated code factors at run time: Newton's matrix always, B of an explicit
        scheme when it depends on a run-time value."""
        return self.kind == "newton" or bool(self.factor_params)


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
class UnrolledJacobian:
    """``dR/dq_{k-1}`` and ``dR/dq_k`` of a small explicit formation, every entry written out.

    ``entries[t]`` is the value at ``(which, row, col)``: ``which`` 0 for dR/dq_{k-1}, 1 for
    dR/dq_k, rows and columns agent-major (``i*n + a``), after one CSE over both matrices
    (``temps`` first); inputs and parameter locals as in :class:`Unrolled`. Entries that are
    identically zero are left out. The backends solve B X = [these | I] with the plan's factor.
    """

    qp: tuple[tuple[sp.Symbol, ...], ...]
    qc: tuple[tuple[sp.Symbol, ...], ...]
    params: tuple[tuple[str, str, int], ...]
    temps: tuple[tuple[sp.Symbol, sp.Expr], ...]
    entries: tuple[tuple[int, int, int], ...]
    values: tuple[sp.Expr, ...]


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
    runtime: tuple[str, ...] = ()
    runtime_step: bool = False
    control: Control | None = None
    unrolled_jacobian: UnrolledJacobian | None = None
    derivatives_skipped: str | None = None
    """Why the stepper has no derivatives (their kernels are zero placeholders), or None."""
    param_kernels: tuple[tuple[str, str], ...] = ()
    """(run-time name, kernel name) of each ``dR/d theta`` kernel, in ``runtime``'s order."""
    time: tuple[int, int] | None = None
    """For a model that depends on time (forces in t, prescribed paths): the columns of the agent
    and edge tables that hold t_k, the time of q_k (docs/math.md section 11). The steppers write
    it before they evaluate a kernel; None for an autonomous model."""
    leaders: tuple[int, ...] = ()
    """The prescribed agents (their rows of the solve are pinned; docs/math.md section 11)."""
    composition: Composition | None = None
    """A symmetric composition of this (base) scheme, stage i at gamma_i h (docs/math.md section 12):
    the kernels are the base's, the step is a run-time column, and each backend adds the composed
    loop; None for a plain scheme."""

    galerkin: Galerkin | None = None
    """A Galerkin discrete Lagrangian (docs/math.md section 13): ``dim`` is then the augmented
    formation's r n coordinates per agent, :attr:`public_dim` the nodes' n."""

    @property
    def composed(self) -> bool:
        return self.composition is not None

    @property
    def layered(self) -> bool:
        """The public functions are the composed layer's (a composition, or a Galerkin stepper)."""
        return self.composition is not None or self.galerkin is not None

    @property
    def stages(self) -> Composition:
        """The stages the composed layer runs: the composition, or one stage at h."""
        if self.composition is not None:
            return self.composition
        describe = self.galerkin.describe() if self.galerkin is not None else "one step"
        return Composition("galerkin" if self.galerkin is not None else "none", (1.0,), self.order, describe)

    @property
    def public_dim(self) -> int:
        """The dimension of the states the public functions take: ``dim``, or a Galerkin stepper's nodes'."""
        return self.dim if self.galerkin is None else self.dim // self.galerkin.degree

    @property
    def has_runtime(self) -> bool:
        """Some parameter is a run-time input, or the time is (the C API then takes a work struct)."""
        return bool(self.runtime) or self.time is not None

    @property
    def solve_plus(self) -> str:
        """The kernel the solve matches p^- to: ``p_target`` with prescribed agents, else ``p_plus``."""
        return "p_target" if "p_target" in self.kernels else "p_plus"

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


BLOCK_KERNELS = ("jacobian", "dr_dqprev", "dr_dq", "dstart_dq", "dstart_dv0")
"""Kernels of n x n blocks (tags ``aa`` per agent, ``ii ij ji jj`` per edge), not of vectors."""


def _width(kernel: Kernel, dim: int) -> int:
    if kernel.name.startswith("energy"):
        return 1
    if kernel.name in BLOCK_KERNELS:
        return dim * dim
    return dim


def _has_edge(kernel: Kernel) -> bool:
    return bool(kernel.edge_out) and any(e != 0 for es in kernel.edge_out.values() for e in es)


def _kernel_plan(kernel: Kernel, name: str, scheme: Scheme, renames: tuple[dict[sp.Symbol, sp.Symbol],
                 dict[sp.Symbol, sp.Symbol]], with_edges: bool, doc: str | None = None) -> KernelPlan:
    sy = scheme.system.symbols
    agent = cse_block(kernel.agent_out, agent_inputs(kernel, sy), renames[0])
    edge = None
    if with_edges and _has_edge(kernel):
        edge = cse_block(kernel.edge_out, edge_inputs(kernel, sy), renames[1])
    return KernelPlan(name, DOCS[name] if doc is None else doc, kernel.roles, _width(kernel, sy.dim), agent, edge)


@dataclass(frozen=True)
class Control:
    """Control inputs (the spec's ``control:``, docs/math.md section 9).

    ``force``: a per-agent force u_k held constant on [t_k, t_{k+1}]. Through the force rule
    (nodes tau_m, weights w_m) it adds F_d^- = h c_minus u_k and F_d^+ = h c_plus u_k, with
    ``c_minus = sum_m w_m (1 - tau_m)`` and ``c_plus = sum_m w_m tau_m``, so the step solves
    ``p^-(q_k, q_{k+1}) = p^+(q_{k-1}, q_k) + h (c_plus u_{k-1} + c_minus u_k)`` and the Legendre
    start ``p^-(q_0, q_1) = p_0 + h c_minus u_0``.
    """

    kind: str
    c_minus: float
    c_plus: float


def _control(spec: Spec) -> Control | None:
    if spec.control is None:
        return None
    rule = spec.discretization.force
    c_minus = sum((w * (1 - t) for t, w in zip(rule.nodes, rule.weights)), Fraction(0))
    c_plus = sum((w * t for t, w in zip(rule.nodes, rule.weights)), Fraction(0))
    return Control(spec.control, float(c_minus), float(c_plus))


def _without_next(kernel: Kernel, sy: Any) -> Kernel:
    """``kernel`` without its q_{k+1} input, for an explicit scheme: there p^- = g(q_k) + B q_{k+1}
    with B constant, so d p^-/d q_k does not depend on q_{k+1} (set to q_k, any value would do),
    and the derivative at a step needs only (q_{k-1}, q_k), as an agent's own step does."""
    here: dict[sp.Basic, sp.Basic] = {}
    for t in (sy.agent, sy.edge_i, sy.edge_j):
        here |= dict(zip(t["q_next"], t["q"]))
    roles = tuple(r for r in kernel.roles if r != "q_next")
    return Kernel(kernel.name, roles, {t: tuple(e.xreplace(here) for e in es) for t, es in kernel.agent_out.items()},
                  {t: tuple(e.xreplace(here) for e in es) for t, es in kernel.edge_out.items()})


def _param_symbol(scheme: Scheme, name: str) -> sp.Symbol:
    """The model symbol of run-time parameter ``name`` (``h``: the step)."""
    if name == "h":
        return H
    sy = scheme.system.symbols
    for p in (*sy.agent_params, *sy.edge_params):
        if display_name(p) == name:
            return p
    raise ValueError(f"run-time parameter {name!r} is in no table")  # the spec stage checked it


TIME_PARAM = sp.Symbol("t_k", real=True)
"""The table column that holds t_k in a time-dependent stepper (display name ``t_k``)."""
STEP_PARAM = sp.Symbol("h", positive=True)
"""The table column a run-time step becomes (display name ``h``)."""


def _bound(sym: sp.Symbol) -> Bound:
    name = str(sym)
    if name in ("m", "d", "h"):
        return "positive"
    return "nonnegative" if name == "w" else "finite"


def _params(kind: Literal["agent", "edge"], symbols: tuple[sp.Symbol, ...],
            values: tuple[tuple[float, ...], ...], runtime: set[str]) -> Params:
    prefix = "_A" if kind == "agent" else "_E"
    names = tuple(display_name(p) for p in symbols)
    return Params(kind, tuple(code_name(prefix, k, p) for k, p in enumerate(symbols)), names, tuple(values),
                  tuple(n in runtime for n in names), tuple(_bound(p) for p in symbols),
                  tuple(not str(p).startswith(USER_PREFIX) for p in symbols))


class _Written:
    """The whole formation written out: state symbols ``qp{i}_{a}``, ``qc{i}_{a}`` and parameter
    locals ``pa0_1`` (agent parameter 0 of agent 1) / ``pe1_2`` (edge parameter 1 of edge 2),
    named by position so that no two share a name; shared by :func:`_unrolled` and
    :func:`_unrolled_jacobian`."""

    def __init__(self, scheme: Scheme, rename: dict[sp.Symbol, sp.Symbol]) -> None:
        model = scheme.system.model
        self.sy = scheme.system.symbols
        self.rename = rename
        self.n = n = model.dim
        self.qp = tuple(tuple(sp.Symbol(f"qp{i}_{a}") for a in range(n)) for i in range(model.agents))
        self.qc = tuple(tuple(sp.Symbol(f"qc{i}_{a}") for a in range(n)) for i in range(model.agents))
        self.params: dict[str, tuple[str, str, int]] = {}

    def _locals(self, symbols: tuple[sp.Symbol, ...], kind: str, index: int) -> dict[sp.Basic, sp.Basic]:
        out: dict[sp.Basic, sp.Basic] = {}
        for k, p in enumerate(symbols):
            local = sp.Symbol(f"p{kind}{k}_{index}")
            self.params[str(local)] = (str(local), code_name(f"_{kind.upper()}", k, p), index)
            out[self.rename[p]] = local
        return out

    def agent(self, i: int) -> dict[sp.Basic, sp.Basic]:
        """Agent i's kernel symbols (q_prev, q and parameters) -> the formation's."""
        sy, n = self.sy, self.n
        sub: dict[sp.Basic, sp.Basic] = {sy.agent["q_prev"][a]: self.qp[i][a] for a in range(n)}
        sub |= {sy.agent["q"][a]: self.qc[i][a] for a in range(n)}
        return sub | self._locals(sy.agent_params, "a", i)

    def edge(self, e: int, i: int, j: int) -> dict[sp.Basic, sp.Basic]:
        """Edge e = (i, j)'s kernel symbols -> the formation's."""
        sy = self.sy
        sub: dict[sp.Basic, sp.Basic] = {}
        for a in range(self.n):
            sub |= {sy.edge_i["q_prev"][a]: self.qp[i][a], sy.edge_i["q"][a]: self.qc[i][a],
                    sy.edge_j["q_prev"][a]: self.qp[j][a], sy.edge_j["q"][a]: self.qc[j][a]}
        return sub | self._locals(sy.edge_params, "e", e)

    def term(self, expr: sp.Expr, sub: dict[sp.Basic, sp.Basic]) -> sp.Expr:
        return tidy(expr).xreplace(self.rename).xreplace(sub)

    def cse(self, exprs: list[sp.Expr]) -> tuple[tuple[tuple[str, str, int], ...],
                                                 tuple[tuple[sp.Symbol, sp.Expr], ...], tuple[sp.Expr, ...]]:
        """One CSE over ``exprs``: (the parameter locals they use, temporaries, reduced)."""
        temps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("t"), order="canonical")
        used: set[sp.Basic] = set()
        for _, ex in temps:
            used |= ex.free_symbols
        for ex in reduced:
            used |= ex.free_symbols
        kept = tuple(p for name, p in self.params.items() if sp.Symbol(name) in used)
        return kept, tuple(temps), tuple(reduced)


def _unrolled(scheme: Scheme, step_rhs: Kernel, rename: dict[sp.Symbol, sp.Symbol]) -> Unrolled:
    """The whole-formation right-hand side of the explicit step (see :class:`Unrolled`)."""
    model = scheme.system.model
    s, n = model.agents, model.dim
    w = _Written(scheme, rename)
    rhs: list[list[sp.Expr]] = [[sp.Integer(0)] * n for _ in range(s)]
    for i in range(s):
        sub = w.agent(i)
        for a in range(n):
            rhs[i][a] += w.term(step_rhs.agent_out["i"][a], sub)
    for e, (i, j) in enumerate(model.edges):
        sub = w.edge(e, i, j)
        for a in range(n):
            rhs[i][a] += w.term(step_rhs.edge_out["i"][a], sub)
            rhs[j][a] += w.term(step_rhs.edge_out["j"][a], sub)
    kept, temps, reduced = w.cse([rhs[i][a] for i in range(s) for a in range(n)])
    return Unrolled(w.qp, w.qc, kept, temps, reduced)


def _unrolled_jacobian(scheme: Scheme, blocks: tuple[Kernel, Kernel],
                       rename: dict[sp.Symbol, sp.Symbol]) -> UnrolledJacobian:
    """dR/dq_{k-1} and dR/dq_k over the whole formation (see :class:`UnrolledJacobian`),
    from the block kernels ``dr_dqprev`` and ``dr_dq`` of an explicit scheme (no q_{k+1})."""
    model = scheme.system.model
    n = model.dim
    w = _Written(scheme, rename)
    sums: dict[tuple[int, int, int], sp.Expr] = {}

    def add(which: int, bi: int, bj: int, block: tuple[sp.Expr, ...], sub: dict[sp.Basic, sp.Basic]) -> None:
        for k, e in enumerate(block):
            if e != 0:
                key = (which, bi * n + k // n, bj * n + k % n)
                sums[key] = sums.get(key, sp.Integer(0)) + w.term(e, sub)

    for which, kernel in enumerate(blocks):
        for i in range(model.agents):
            add(which, i, i, kernel.agent_out["aa"], w.agent(i))
        for e, (i, j) in enumerate(model.edges):
            sub = w.edge(e, i, j)
            for tag, (bi, bj) in (("ii", (i, i)), ("ij", (i, j)), ("ji", (j, i)), ("jj", (j, j))):
                add(which, bi, bj, kernel.edge_out[tag], sub)
    keys = tuple(k for k in sorted(sums) if sums[k] != 0)
    kept, temps, reduced = w.cse([sums[k] for k in keys])
    return UnrolledJacobian(w.qp, w.qc, kept, temps, keys, reduced)


def _assembly_pattern(scheme: Scheme, kron: bool) -> tuple[Pattern, Assembly]:
    """B's pattern (symbolic: an entry is in it when its kernel expression is not
    identically zero, whatever the values) ordered and factored symbolically, and where
    each kernel entry goes in it."""
    system = scheme.system
    model = system.model
    jac = system.jacobian
    n = model.dim
    s = model.agents
    tags = ("ii", "ij", "ji", "jj")
    if kron:
        agent_entries: tuple[int, ...] = (0,)
        edge_entries = tuple((t, 0) for t, tag in enumerate(tags) if jac.edge_out[tag][0] != 0)
        size = s
    else:
        agent_entries = tuple(k for k, e in enumerate(jac.agent_out["aa"]) if e != 0)
        edge_entries = tuple((t, k) for t, tag in enumerate(tags) for k, e in enumerate(jac.edge_out[tag])
                             if e != 0)
        size = s * n

    def at(bi: int, bj: int, k: int) -> tuple[int, int]:
        return (bi, bj) if kron else (bi * n + k // n, bj * n + k % n)

    blocks = [((i, i), (i, j), (j, i), (j, j)) for i, j in model.edges]
    agent_pairs = [at(i, i, k) for i in range(s) for k in agent_entries]
    edge_pairs = [at(*blk[t], k) for blk in blocks for t, k in edge_entries]
    pattern = pattern_for(size, [(r, r) for r in range(size)] + agent_pairs + edge_pairs)

    def slots_of(entries: list[tuple[int, int]]) -> tuple[int, ...]:
        if not entries:
            return ()
        return tuple(pattern.slot_array([r for r, _ in entries], [c for _, c in entries]).tolist())

    agent_slots = slots_of(agent_pairs)
    edge_slots = slots_of(edge_pairs)
    return pattern, Assembly(agent_entries, edge_entries, agent_slots, edge_slots)


def _factor_params(scheme: Scheme, runtime: tuple[str, ...]) -> tuple[str, ...]:
    """The run-time names B's numbers depend on, in ``runtime``'s order (the generated code
    factors at init when there is one)."""
    jac = scheme.system.jacobian
    free: set[sp.Basic] = set()
    for es in [jac.agent_out["aa"], *jac.edge_out.values()]:
        for e in es:
            free |= e.free_symbols
    used = {"h" if p == H else display_name(p) for p in free if isinstance(p, sp.Symbol)}
    return tuple(name for name in runtime if name in used)


def _solve(scheme: Scheme, spec: Spec) -> Solve:
    d = spec.discretization
    model = scheme.system.model
    tol, maxit = float(d.newton.tolerance), int(d.newton.max_iterations)
    if not scheme.explicit:
        pattern, assembly = _assembly_pattern(scheme, False)
        return Solve("newton", model.agents * model.dim, 1, scheme.kronecker, None, tol, maxit, pattern, assembly,
                     _factor_params(scheme, spec.runtime))
    pattern, assembly = _assembly_pattern(scheme, scheme.kronecker)
    cm = constant_matrix(scheme, float(d.step))
    factor = factor_values(pattern, cm.entries)
    width = model.dim if cm.kronecker else 1
    kind: Literal["diagonal", "factor"] = "diagonal" if not pattern.nnz else "factor"
    return Solve(kind, cm.size, width, cm.kronecker, factor, tol, maxit, pattern, assembly,
                 _factor_params(scheme, spec.runtime))


def make_plan(spec: Spec, scheme: Scheme) -> Plan:
    """Decide everything about the stepper of ``spec`` once (module docstring).

    Raises :class:`~vigen.errors.UserError` (exit 2) where the model's numbers make the
    scheme unusable: B singular, or an entry of B that is not a finite double.
    """
    system = scheme.system
    model = system.model
    sy = system.symbols
    d = spec.discretization
    step = float(d.step)
    if not (step > 0 and step < float("inf")):
        raise UserError(f"{spec.source}: discretization.step: {step!r} is not a positive finite number")
    agent_syms, edge_syms = tuple(sy.agent_params), tuple(sy.edge_params)
    agent_values, edge_values = tuple(model.agent.values), tuple(model.edge.values)
    # spec.runtime names one parameter each (the spec stage checks it, with the line).
    runtime_step = "h" in spec.runtime
    runtime = set(spec.runtime) - {"h"}
    rename = rename_map(sy, "_A", "_E", STEP_NAME)
    agent_rename, edge_rename = dict(rename), dict(rename)
    time_columns = None
    if model.time_dependent:
        # t_k is one more column of each table (before a run-time h), written by the steppers
        # before each evaluation: every backend reads it as it reads a parameter.
        time_columns = (len(agent_syms), len(edge_syms))
        agent_rename[TIME_K] = sp.Symbol(code_name("_A", len(agent_syms), TIME_PARAM))
        edge_rename[TIME_K] = sp.Symbol(code_name("_E", len(edge_syms), TIME_PARAM))
        agent_syms, edge_syms = (*agent_syms, TIME_PARAM), (*edge_syms, TIME_PARAM)
        agent_values = (*agent_values, (0.0,) * model.agents)
        edge_values = (*edge_values, (0.0,) * len(model.edges))
    if runtime_step:
        # A run-time h is one more column of each table, so every backend reads it the way
        # it reads a mass or a gain (C kernels take no extra argument).
        agent_rename[H] = sp.Symbol(code_name("_A", len(agent_syms), STEP_PARAM))
        edge_rename[H] = sp.Symbol(code_name("_E", len(edge_syms), STEP_PARAM))
        agent_syms, edge_syms = (*agent_syms, STEP_PARAM), (*edge_syms, STEP_PARAM)
        agent_values = (*agent_values, (step,) * model.agents)
        edge_values = (*edge_values, (step,) * len(model.edges))
        runtime_names = runtime | {"h"}
    else:
        runtime_names = set(runtime)
    renames = (agent_rename, edge_rename)
    with_edges = len(model.edges) > 0
    kernels: dict[str, KernelPlan] = {}
    for kernel in system.kernels():
        if scheme.explicit and kernel.name in ("dr_dq", "dstart_dq"):
            kernel = _without_next(kernel, system.symbols)
        kernels[kernel.name] = _kernel_plan(kernel, kernel.name, scheme, renames, with_edges)
    if (d.composition is not None or d.galerkin is not None) and system.p_jump is not None:
        kernels["p_jump"] = _kernel_plan(system.p_jump, "p_jump", scheme, renames, with_edges)
    param_kernels: list[tuple[str, str]] = []
    for k, name in enumerate(spec.runtime):
        kname = f"dr_dp{k}"
        kernels[kname] = _kernel_plan(system.residual_derivative(_param_symbol(scheme, name), kname), kname, scheme,
                                      renames, with_edges,
                                      doc=f"dR/d{name} per agent and edge: dq_{{k+1}}/d{name} = B^{{-1}} dR/d{name}")
        param_kernels.append((name, kname))
    unrolled = None
    unrolled_jacobian = None
    if scheme.explicit:
        step_rhs, start_rhs = system.increment_kernels()
        kernels["step_rhs"] = _kernel_plan(step_rhs, "step_rhs", scheme, renames, with_edges)
        kernels["start_rhs"] = _kernel_plan(start_rhs, "start_rhs", scheme, renames, with_edges)
    try:
        solve = _solve(scheme, spec)
    except UserError as exc:  # B singular, badly scaled or over a ceiling: say which spec
        raise type(exc)(f"{spec.source}: discretization: {exc}") from None
    if scheme.explicit:
        s, n = model.agents, model.dim
        # The unrolled step writes the factor's numbers (and h) in: only where they are fixed.
        # Run-time parameters B does not depend on (a distance, a potential's parameter) stay
        # inputs of the unrolled step (Unrolled.params, read from the tables at run time).
        if (s + len(model.edges) <= UNROLL_MAX_TERMS and s * n <= UNROLL_MAX_UNKNOWNS and not runtime_step
                and not solve.factor_params and time_columns is None):
            unrolled = _unrolled(scheme, step_rhs, rename)
            if system.derivatives_skipped is None and s * n <= UNROLL_JACOBIAN_MAX_UNKNOWNS and \
                    system.derivative_ops <= UNROLL_JACOBIAN_MAX_OPS:
                unrolled_jacobian = _unrolled_jacobian(
                    scheme, (system.dr_dqprev, _without_next(system.dr_dq, sy)), rename)
    text = {
        "lagrangian": model.agent.lagrangian_text,
        "agent_force": model.agent.force_text or "",
        "potential": model.edge.potential_text or "",
        "edge_force": model.edge.force_text or "",
        "lagrangian_rule": d.lagrangian.describe(),
        "potential_rule": d.potential_rule.describe(),
        "force_rule": d.force.describe(),
        "split": directed_note(model) or "",
    }
    return Plan(
        name=spec.name, agents=model.agents, dim=model.dim, edges=tuple(model.edges), step=step,
        scheme_class=scheme.scheme_class.value, reason=scheme.reason, order=scheme.order,
        kronecker=scheme.kronecker, start=d.start.value, energy=d.energy.value,
        agent_params=_params("agent", agent_syms, agent_values, runtime_names),
        edge_params=_params("edge", edge_syms, edge_values, runtime_names),
        kernels=kernels, solve=solve, unrolled=unrolled, model_text=text,
        runtime=spec.runtime, runtime_step=runtime_step, control=_control(spec),
        param_kernels=tuple(param_kernels), unrolled_jacobian=unrolled_jacobian,
        derivatives_skipped=system.derivatives_skipped, time=time_columns,
        leaders=() if model.lead is None else model.lead.agents,
        composition=d.composition, galerkin=d.galerkin,
    )


def plan_for(spec: Spec) -> Plan:
    """Derive the scheme of ``spec`` and plan it."""
    from .scheme import scheme_for

    return make_plan(spec, scheme_for(spec))


def runtime_kinds(plan: Plan) -> tuple[dict[str, str], dict[str, str]]:
    """``(kinds, bounds)`` of the run-time parameters: ``"agent"``, ``"edge"`` or ``"step"``,
    and what a value must be (:data:`Bound`); the input of ``numerics.check_params``."""
    kinds: dict[str, str] = {}
    bounds: dict[str, str] = {}
    for table in (plan.agent_params, plan.edge_params):
        for name, rt, bound in zip(table.names, table.runtime, table.bounds, strict=True):
            if rt:
                kinds[name] = "step" if name == "h" and plan.runtime_step else table.kind
                bounds[name] = bound
    return {n: kinds[n] for n in plan.runtime if n in kinds}, {n: bounds[n] for n in plan.runtime if n in bounds}


def current_values(plan: Plan) -> dict[str, float | tuple[float, ...]]:
    """The run-time parameters' values in ``plan``: the step as a float, others per agent/edge."""
    kinds, _ = runtime_kinds(plan)
    out: dict[str, float | tuple[float, ...]] = {}
    for name, kind in kinds.items():
        if kind == "step":
            out[name] = plan.step
            continue
        table = plan.agent_params if kind == "agent" else plan.edge_params
        out[name] = table.values[table.names.index(name)]
    return out


_NUMPY_FUNCTIONS = {"exp": np.exp, "log": np.log, "sin": np.sin, "cos": np.cos, "tan": np.tan, "tanh": np.tanh,
                    "sinh": np.sinh, "cosh": np.cosh, "atan": np.arctan, "Abs": np.abs}


def evaluate(expr: sp.Basic, env: dict[sp.Basic, Any]) -> Any:
    """``expr`` in float64 numpy arithmetic, each leaf from ``env`` (arrays broadcast).

    A tree walk over Add, Mul, Pow, numbers and a few elementary functions, so a block is
    evaluated for every agent or edge at once, with no code generated and nothing
    evaluated from text.
    """
    got = env.get(expr)
    if got is not None:
        return got
    if expr.is_Number or isinstance(expr, sp.NumberSymbol):  # NumberSymbol: pi, and E from exp(1)
        return float(expr)  # type: ignore[arg-type]
    if isinstance(expr, sp.Add):
        out = evaluate(expr.args[0], env)
        for term in expr.args[1:]:
            out = out + evaluate(term, env)
        return out
    if isinstance(expr, sp.Mul):
        out = evaluate(expr.args[0], env)
        for factor in expr.args[1:]:
            out = out * evaluate(factor, env)
        return out
    if isinstance(expr, sp.Pow):
        base, power = expr.args
        if power == sp.Rational(1, 2):
            return np.sqrt(evaluate(base, env))
        if power == -1:
            return 1.0 / evaluate(base, env)
        return np.power(evaluate(base, env), evaluate(power, env))
    fn = _NUMPY_FUNCTIONS.get(type(expr).__name__)
    if fn is not None and len(expr.args) == 1:
        return fn(evaluate(expr.args[0], env))
    raise UserError(f"cannot evaluate {type(expr).__name__} in the matrix B at run-time values")


def _block_values(block: Block, params: Params, step: float, rows: int) -> dict[str, list[Any]]:
    """A state-independent block for all ``rows`` agents (or edges) at once: states 0."""
    env: dict[sp.Basic, Any] = {s: 0.0 for syms in block.inputs.values() for s in syms}
    env[sp.Symbol(STEP_NAME)] = step
    for code, col in zip(params.code, params.values, strict=True):
        env[sp.Symbol(code)] = np.array(col, dtype=np.float64)
    with np.errstate(all="ignore"):
        for t, e in block.temps:
            env[t] = evaluate(e, env)
        return {tag: [np.broadcast_to(np.asarray(evaluate(e, env), dtype=np.float64), (rows,)) for e in es]
                for tag, es in block.outputs.items()}


def jacobian_storage(plan: Plan) -> list[float]:
    """B of an explicit plan at the plan's values, scattered on the pattern's storage
    ``[diag | lower | upper]``, from the plan's own ``jacobian`` kernel (state-independent),
    summed in the assembly's order (agents, then edges) as the generated init code sums
    them."""
    sv = plan.solve
    assert sv.pattern is not None and sv.assembly is not None
    kp = plan.kernels["jacobian"]
    asm = sv.assembly
    s, m = plan.agents, len(plan.edges)
    parts: list[Any] = []
    slots: list[Any] = []
    if s:
        agent = _block_values(kp.agent, plan.agent_params, plan.step, s)
        parts.append(np.stack([agent["aa"][k] for k in asm.agent_entries], axis=1).reshape(-1))
        slots.append(np.array(asm.agent_slots, dtype=np.int64))
    tags = ("ii", "ij", "ji", "jj")
    if kp.edge is not None and m:
        edge = _block_values(kp.edge, plan.edge_params, plan.step, m)
        parts.append(np.stack([edge[tags[t]][k] for t, k in asm.edge_entries], axis=1).reshape(-1))
        slots.append(np.array(asm.edge_slots, dtype=np.int64))
    size, nnz = sv.pattern.size, sv.pattern.nnz
    if not parts:
        return [0.0] * (size + 2 * nnz)
    values = np.concatenate(parts)
    if not np.all(np.isfinite(values)):
        raise SingularMatrix("the matrix B = dp^-/dq_{k+1} has an entry that is not a finite double at these values")
    return [float(x) for x in np.bincount(np.concatenate(slots), weights=values, minlength=size + 2 * nnz)]


def with_values(plan: Plan, values: dict[str, float | tuple[float, ...]]) -> Plan:
    """``plan`` with run-time parameters set to ``values`` (already validated: a float for
    the step, one value per agent or edge otherwise) and, where B depends on them, its
    factor recomputed (:func:`vigen.factor.factor_values`; raises SingularMatrix)."""
    from dataclasses import replace

    kinds, _ = runtime_kinds(plan)
    step = plan.step
    tables = {"agent": plan.agent_params, "edge": plan.edge_params}
    columns = {k: [list(col) for col in t.values] for k, t in tables.items()}
    for name, value in values.items():
        kind = kinds[name]
        if kind == "step":
            step = float(value)  # type: ignore[arg-type]
            for k, t in tables.items():
                if "h" in t.names:
                    columns[k][t.names.index("h")] = [step] * len(columns[k][t.names.index("h")])
            continue
        t = tables[kind]
        columns[kind][t.names.index(name)] = [float(v) for v in value]  # type: ignore[union-attr]
    new = replace(plan, step=step,
                  agent_params=replace(plan.agent_params, values=tuple(tuple(c) for c in columns["agent"])),
                  edge_params=replace(plan.edge_params, values=tuple(tuple(c) for c in columns["edge"])))
    sv = plan.solve
    if sv.runtime_factor and sv.kind != "newton":
        assert sv.pattern is not None
        new = replace(new, solve=replace(sv, factor=factor_storage(sv.pattern, jacobian_storage(new))))
    return new
