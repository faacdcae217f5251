"""The plan's derivative kernels on CasADi: per-agent and per-edge blocks over the graph.

The step's derivatives come from the implicit function theorem (docs/math.md section 9):
with the forced DEL residual ``R(q_{k-1}, q_k, q_{k+1})`` and ``B = dp^-/dq_{k+1}``,
``dq_{k+1}/dx = B^{-1} dR/dx``. The plan carries the blocks of ``B`` (kernel ``jacobian``),
``dR/dq_{k-1}`` (``dr_dqprev``), ``dR/dq_k`` (``dr_dq``), the Legendre start's
``dS/dq_0`` (``dstart_dq``) and ``dp_0/dv_0`` (``dstart_dv0``): tag ``aa`` per agent and
``ii ij ji jj`` per edge, each an n x n block row-major; and for each run-time parameter
a vector kernel ``dr_dp<k>`` (tag ``i`` per agent, ``i j`` per edge).

:class:`BlockKernels` evaluates them for the whole formation at once (the agent block
mapped over the agents, the edge block over the edges) as ``casadi.Function`` objects,
built on first use, and lays the blocks out as dense matrices, numerically (numpy) or
symbolically (SX, for :attr:`~vigen.backends.casadi.runtime.CasadiStepper.jacobian_function`).

A time-dependent plan (``plan.time``) reads t_k, the time of the role ``q``, from one column
of each parameter table: every function over the formation then takes one more scalar input
``t`` (last), written into that column of every agent and edge row; the numeric methods take
it as the keyword ``t`` (ignored by an autonomous plan).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ...plan import BLOCK_KERNELS, KernelPlan, Plan
from .sx import KernelFunctions, kernel_functions

Array = NDArray[np.float64]

EDGE_TAGS = ("ii", "ij", "ji", "jj")
"""The edge blocks of a block kernel, in the order of ``jacobian_blocks``' edge axis."""


@dataclass(frozen=True)
class Parts:
    """One kernel over the formation: ``function(*flat states of roles)`` returns the agent
    outputs (one ``w x s`` matrix per agent tag, column i agent i), then the edge outputs
    (one ``w x E`` matrix per edge tag, column e edge e)."""

    kernel: KernelPlan
    function: ca.Function
    agent_tags: tuple[str, ...]
    edge_tags: tuple[str, ...]


class BlockKernels:
    """The plan's kernels evaluated over the whole graph (module docstring)."""

    def __init__(self, plan: Plan, step: float, prefix: str = "") -> None:
        self.plan = plan
        self.step = float(step)
        self.prefix = prefix
        self.s, self.n = plan.agents, plan.dim
        self.edges = plan.edges
        self.ei = [int(i) for i, _ in plan.edges]
        self.ej = [int(j) for _, j in plan.edges]
        s, m = self.s, len(plan.edges)
        apar = ca.DM.zeros(len(plan.agent_params), s)
        for i in range(s):
            for k, x in enumerate(plan.agent_params.row(i)):
                apar[k, i] = float(x)
        self.agent_par = apar
        self.edge_par: ca.DM | None = None
        if len(plan.edge_params):
            epar = ca.DM.zeros(len(plan.edge_params), m)
            for e in range(m):
                for k, x in enumerate(plan.edge_params.row(e)):
                    epar[k, e] = float(x)
            self.edge_par = epar
        self.time = plan.time
        """(agent column, edge column) of t_k, or None (an autonomous plan)."""
        self._parts: dict[str, Parts] = {}
        self._dense: dict[str, ca.Function] = {}
        self._functions: dict[str, KernelFunctions] = {}

    def functions(self, name: str) -> KernelFunctions:
        """The agent and edge functions of kernel ``name`` (built once)."""
        hit = self._functions.get(name)
        if hit is None:
            hit = kernel_functions(self.plan, self.plan.kernels[name], self.step, prefix=self.prefix)
            self._functions[name] = hit
        return hit

    # ------------------------------------------------------------------ time

    def _tables(self, t: ca.SX | float) -> tuple[ca.SX | ca.DM, ca.SX | ca.DM | None]:
        """The agent and edge tables (one column per agent/edge) with t_k = ``t`` in the time
        row; the constant tables for an autonomous plan."""
        if self.time is None:
            return self.agent_par, self.edge_par
        a_col, e_col = self.time
        apar = ca.SX(self.agent_par) if isinstance(t, ca.SX) else ca.DM(self.agent_par)
        apar[a_col, :] = t
        epar: ca.SX | ca.DM | None = None
        if self.edge_par is not None:
            epar = ca.SX(self.edge_par) if isinstance(t, ca.SX) else ca.DM(self.edge_par)
            epar[e_col, :] = t
        return apar, epar

    def _time_in(self, t: float) -> list[ca.DM]:
        """The trailing ``t`` argument of a formation function (none when autonomous)."""
        return [] if self.time is None else [ca.DM(float(t))]

    # ------------------------------------------------------------------ construction

    def parts(self, name: str) -> Parts:
        """The kernel ``name`` over the formation (built once)."""
        hit = self._parts.get(name)
        if hit is not None:
            return hit
        kernel = self.plan.kernels[name]
        kf = self.functions(name)
        s, n = self.s, self.n
        flat = {r: ca.SX.sym(r, s * n) for r in kernel.roles}
        t_in = [] if self.time is None else [ca.SX.sym("t")]
        apar, epar = self._tables(t_in[0] if t_in else 0.0)
        cols = {r: ca.reshape(x, n, s) for r, x in flat.items()}  # column i: agent i
        a_out = kf.agent.map(s).call([*(cols[r] for r in kernel.agent.inputs), apar])
        agent_tags = tuple(kf.agent.name_out())
        outputs = list(a_out)
        edge_tags: tuple[str, ...] = ()
        if kf.edge is not None and self.edges:
            args: list[ca.SX | ca.DM] = []
            for r in kernel.edge_roles:
                args += [cols[r][:, self.ei], cols[r][:, self.ej]]
            if epar is not None:
                args.append(epar)
            outputs += list(kf.edge.map(len(self.edges)).call(args))
            edge_tags = tuple(kf.edge.name_out())
        names = [f"agent_{t}" for t in agent_tags] + [f"edge_{t}" for t in edge_tags]
        fn = ca.Function(f"{self.prefix}{name}_parts", [*(flat[r] for r in kernel.roles), *t_in], outputs,
                         [*kernel.roles, *(["t"] if t_in else [])], names)
        got = Parts(kernel, fn, agent_tags, edge_tags)
        self._parts[name] = got
        return got

    def dense_function(self, name: str) -> ca.Function:
        """The (s n) x (s n) matrix of block kernel ``name`` as an SX function of its roles:
        agent i's block at (i, i), edge (i, j)'s blocks ii, ij, ji, jj at (i, i), (i, j),
        (j, i), (j, j)); a time-dependent plan's takes ``t`` last."""
        hit = self._dense.get(name)
        if hit is not None:
            return hit
        if name not in BLOCK_KERNELS:
            raise ValueError(f"{name} is not a block kernel")
        parts = self.parts(name)
        kernel = parts.kernel
        s, n = self.s, self.n
        flat = [ca.SX.sym(r, s * n) for r in kernel.roles]
        t_in = [] if self.time is None else [ca.SX.sym("t")]
        out = parts.function.call([*flat, *t_in])
        agent = dict(zip(parts.agent_tags, out[:len(parts.agent_tags)], strict=True))
        edge = dict(zip(parts.edge_tags, out[len(parts.agent_tags):], strict=True))
        m = ca.SX(s * n, s * n)

        def add(r: int, c: int, v: ca.SX) -> None:
            blk = ca.reshape(v, n, n).T  # row-major n x n
            m[r * n:(r + 1) * n, c * n:(c + 1) * n] = m[r * n:(r + 1) * n, c * n:(c + 1) * n] + blk

        for i in range(s):
            add(i, i, agent["aa"][:, i])
        if edge:
            for e, (i, j) in enumerate(zip(self.ei, self.ej, strict=True)):
                for tag, (r, c) in zip(EDGE_TAGS, ((i, i), (i, j), (j, i), (j, j)), strict=True):
                    add(r, c, edge[tag][:, e])
        fn = ca.Function(f"{self.prefix}{name}_dense", [*flat, *t_in], [m],
                         [*kernel.roles, *(["t"] if t_in else [])], ["out"])
        self._dense[name] = fn
        return fn

    # ------------------------------------------------------------------ numbers

    def evaluate(self, name: str, states: dict[str, Array],
                 t: float = 0.0) -> tuple[dict[str, Array], dict[str, Array]]:
        """The kernel's outputs at ``states`` (role -> (s, n)) and time ``t`` of ``q``: agent
        tag -> (s, w), edge tag -> (E, w) (no edge tags when the kernel has no edge part)."""
        parts = self.parts(name)
        out = parts.function.call([*(ca.DM(np.ascontiguousarray(states[r], dtype=np.float64).reshape(-1))
                                     for r in parts.kernel.roles), *self._time_in(t)])
        vals = [np.array(v, dtype=np.float64).T for v in out]
        k = len(parts.agent_tags)
        return dict(zip(parts.agent_tags, vals[:k], strict=True)), dict(zip(parts.edge_tags, vals[k:], strict=True))

    def blocks(self, name: str, states: dict[str, Array], t: float = 0.0) -> tuple[Array, Array | None]:
        """A block kernel as (agent blocks (s, n, n), edge blocks (E, 4, n, n) or None)."""
        agent, edge = self.evaluate(name, states, t)
        s, n, m = self.s, self.n, len(self.edges)
        a = agent["aa"].reshape(s, n, n)
        if not edge:
            return a, None
        return a, np.stack([edge[t].reshape(m, n, n) for t in EDGE_TAGS], axis=1)

    def dense(self, name: str, states: dict[str, Array], t: float = 0.0) -> Array:
        """A block kernel's (s n) x (s n) matrix at ``states`` (as :meth:`dense_function`)."""
        a, e = self.blocks(name, states, t)
        s, n = self.s, self.n
        out = np.zeros((s, n, s, n))
        own = np.arange(s)
        out[own, :, own, :] = a
        if e is not None:
            ei, ej = np.array(self.ei, dtype=np.int64), np.array(self.ej, dtype=np.int64)
            for k, (r, c) in enumerate(((ei, ei), (ei, ej), (ej, ei), (ej, ej))):
                np.add.at(out, (r, slice(None), c, slice(None)), e[:, k])  # type: ignore[arg-type]
        return out.reshape(s * n, s * n)

    def vector_columns(self, name: str, kind: str, states: dict[str, Array], t: float = 0.0) -> Array:
        """``dR/d theta`` of run-time parameter kernel ``name``: kind ``step`` -> (s n, 1) (the
        assembled sum), ``agent`` -> (s n, s) (agent i's part in column i), ``edge`` ->
        (s n, E) (edge e's parts on its two agents' rows, column e)."""
        agent, edge = self.evaluate(name, states, t)
        s, n, m = self.s, self.n, len(self.edges)
        ei, ej = np.array(self.ei, dtype=np.int64), np.array(self.ej, dtype=np.int64)
        if kind == "step":
            col = np.array(agent["i"], dtype=np.float64).copy()
            if edge:
                np.add.at(col, ei, edge["i"])
                np.add.at(col, ej, edge["j"])
            return col.reshape(s * n, 1)
        if kind == "agent":
            out = np.zeros((s, n, s))
            out[np.arange(s), :, np.arange(s)] = agent["i"]
            return out.reshape(s * n, s)
        out = np.zeros((s, n, m))
        if edge:
            cols = np.arange(m, dtype=np.int64)
            np.add.at(out, (ei, slice(None), cols), edge["i"])  # type: ignore[arg-type]
            np.add.at(out, (ej, slice(None), cols), edge["j"])  # type: ignore[arg-type]
        return out.reshape(s * n, m)

    # ------------------------------------------------------------------ one agent

    def agent_kernel(self, name: str, i: int, states: dict[str, Array], t: float = 0.0) -> list[Array]:
        """Agent ``i``'s block of kernel ``name`` at its own states (role -> (n,)) and time ``t``
        of ``q``: the outputs in tag order."""
        kf = self.functions(name)
        args = [ca.DM(np.asarray(states[r], dtype=np.float64)) for r in kf.kernel.agent.inputs]
        apar, _ = self._tables(float(t))
        return [np.array(v, dtype=np.float64).reshape(-1) for v in kf.agent.call([*args, apar[:, i]])]

    def edge_kernel(self, name: str, e: int, ends: dict[str, tuple[Array, Array]],
                    t: float = 0.0) -> list[Array] | None:
        """Edge ``e``'s block of kernel ``name`` with ``ends[role]`` = (state of its first agent,
        of its second) (n,) each: the outputs in tag order, None without an edge part."""
        kf = self.functions(name)
        if kf.edge is None:
            return None
        args: list[ca.DM | ca.SX] = []
        for r in kf.kernel.edge_roles:
            args += [ca.DM(np.asarray(ends[r][0], dtype=np.float64)), ca.DM(np.asarray(ends[r][1], dtype=np.float64))]
        _, epar = self._tables(float(t))
        if epar is not None:
            args.append(epar[:, e])
        return [np.array(v, dtype=np.float64).reshape(-1) for v in kf.edge.call(args)]
