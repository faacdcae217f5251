"""Run a stepper folder on CasADi: the whole formation as ``casadi.Function`` objects.

``load_casadi(folder, manifest)`` (:mod:`.load`) reads the folder's ``spec.yaml``, derives the scheme
again (:func:`vigen.build.derive`) and assembles the per-agent and per-edge kernels
(:func:`vigen.backends.casadi.sx.kernel_functions`) over the graph into functions of
the whole formation. States are flat ``s*n`` columns, agent-major (``q[i*n + a]``).

The functions, exposed as attributes of the returned :class:`CasadiStepper`, are the
form to embed in one's own CasADi problems (optimal control, MPC, parameter fitting):
they are differentiable, can be called on ``MX``/``SX`` symbols, mapped, and code
generated.

- ``step_function``: ``(q_prev, q) -> q_next``, one forced DEL step
  ``p^-(q_k, q_{k+1}) = p^+(q_{k-1}, q_k)``.

  * explicit schemes (``explicit-local``, ``explicit-global``): one SX function in the
    increment form ``q_{k+1} = q_k + B^{-1} (p^+(q_{k-1}, q_k) - p^-(q_k, q_k))`` with the
    constant ``B = dp^-/dq_{k+1}`` inverted once, its entries folded in as numbers;
  * implicit schemes: ``casadi.rootfinder('newton')`` on the scaled residual
    ``G(y; q, p, g) = (p^-(q, x) - p) / (1 + max|p|)``, ``p = p^+(q_{k-1}, q_k)``, with the
    unknown ``y = (x - g)/(1 + max|q|)`` relative to the initial guess ``g = 2 q_k - q_{k-1}``
    (so the stopping rule is that of the Python module: ``max|p^- - p| <= tol (1 + max|p|)``
    or ``max|dx| <= tol (1 + max|q|)``), ``abstol`` = ``abstolStep`` =
    ``discretization.newton.tolerance``, ``max_iter`` = ``discretization.newton.max_iterations``
    and ``error_on_fail: True`` (a failed solve raises, never returns a wrong answer).
    The function is an MX function around that rootfinder; its derivatives follow
    from the implicit function theorem.
- ``start_function``: ``(q0, v0) -> q1``; ``legendre`` solves ``p^-(q_0, q_1) = p_0 =
  dL/dv(q_0, v_0)`` the same way (explicit: ``q_1 = q_0 + B^{-1}(p_0 - p^-(q_0, q_0))``;
  implicit: Newton from ``q_0 + h v_0``); ``euler`` is ``q_1 = q_0 + h v_0``.
- ``simulate_function(steps)``: ``(q0, v0) -> traj`` of shape ``(s*n, steps + 1)``,
  columns ``q_0 .. q_steps``, the step repeated with ``Function.mapaccum``.
- ``momentum_function``: ``(q_prev, q) -> p^+(q_{k-1}, q_k)``; ``p_minus_function``:
  ``(q, q_next) -> p^-(q_k, q_{k+1})``; ``residual_function``: ``(q_prev, q, q_next) ->
  R = p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1})``; ``energy_function``: ``(q, q_next) -> E_k``
  (``s`` values: the energy that ``energy`` reports, per ``discretization.energy``).
- ``jacobian_function``: ``(q_prev, q) -> (J_prev, J_cur)``, the step's derivatives
  ``dq_{k+1}/dq_{k-1}``, ``dq_{k+1}/dq_k`` by the implicit function theorem on the plan's
  kernels, ``B J = [dR/dq_{k-1} | dR/dq_k]`` (not by differentiating the Newton loop).

Control inputs (the spec's ``control: {type: force}``, docs/math.md section 9): ``CONTROL`` is
``"force"``, ``C_MINUS``/``C_PLUS`` the force rule's shares, and the forms take the inputs
as the numpy methods do, each ``s*n`` agent-major: ``step_function(q_prev, q, u_prev, u)``
solving ``p^-(q_k, q_{k+1}) = p^+(q_{k-1}, q_k) + h (c_plus u_{k-1} + c_minus u_k)``,
``start_function(q0, v0, u)`` (Legendre: ``p^-(q_0, q_1) = p_0 + h c_minus u_0``; Euler
ignores u), ``simulate_function(steps)(q0, v0, u)`` with ``u`` of shape ``(s*n, steps)``,
``momentum_function(q_prev, q, u_prev)`` (``+ h c_plus u_{k-1}``),
``residual_function(q_prev, q, q_next, u_prev, u)`` (``R`` plus the inputs' impulse: zero
along a controlled trajectory, the dynamics constraint of a transcription) and
``jacobian_function(q_prev, q, u_prev, u)``. Without control they keep the signatures above.

Time-dependent models (a force in ``t``, a prescribed path; ``TIME_DEPENDENT``): the kernels
read t_k, the time of their role ``q``, from one column of each parameter table
(``plan.time``); every form then takes it as one more scalar input ``t``, last, written into
that column of every agent and edge row, so the forms stay differentiable in it:
``step_function(q_prev, q[, u_prev, u], t)``, ``start_function(q0, v0[, u], t0)``,
``simulate_function(steps)(q0, v0[, u], t0)`` (step k, q_{k+1} from q_{k-1}, q_k, at
``t0 + k h``), ``momentum_function(q_prev, q[, u_prev], t)``, ``residual_function(q_prev, q,
q_next[, u_prev, u], t)``, ``p_minus_function(q, q_next, t)``, ``p_initial_function(q, v0, t)``,
``energy_function(q, q_next, t)`` (and ``energy_discrete_function``, ``energy_paper_function``),
``jacobian_function(q_prev, q[, u_prev, u], t)``. Autonomous steppers' forms take no ``t``.
Prescribed agents (formation leaders, ``LEADERS``): their rows of the solve are pinned in the
plan's kernels; the implicit Newton solve matches ``p^-`` to ``plan.solve_plus``
(``p_target``: p^+ with a leader's rows its prescribed position at t_{k+1}) instead of p^+,
while ``momentum_function`` stays p^+ (every agent's physical momentum).

A composed spec (``discretization.composition``, docs/math.md section 12) loads as
:class:`~vigen.backends.casadi.compose.ComposedCasadiStepper`: the same names, for the
composed map of the base scheme (:mod:`.compose`); a Galerkin spec (docs/math.md section 13)
as :class:`~vigen.backends.casadi.compose.GalerkinCasadiStepper`, the same layer with one stage
over the augmented formation, whose public states are the nodes.

The numpy-level API is the one of the generated Python module (docs/contract.md): ``AGENTS,
DIM, STEP, EDGES, EDGE_LIST, CONTROL, start, step, simulate, momentum, energy`` (plus
``residual``, ``energy_discrete``, ``energy_paper``), arrays of shape ``(AGENTS, DIM)``, with
the inputs ``u``/``u_prev`` of a controlled stepper (a zero or absent input takes the
uncontrolled path: the same numbers bit for bit), the keyword ``t`` (``t0`` for ``simulate``
and ``simulate_batch``) of a time-dependent stepper, and the derivatives ``jacobian``,
``start_jacobian``, ``jacobian_params``, ``jacobian_blocks`` (:mod:`.blocks`: the plan's
kernels over the graph, ``B X = dR/dx`` solved densely with numpy at the polished
``q_{k+1}``), which :class:`vigen.runtime.Stepper` wraps. A non-finite
state or a Newton solve that fails raises :class:`vigen.errors.StepFailure` with
``step``, ``iterations`` and ``residual`` (``max|p^-(q, x) - p|`` at the last iterate);
after ``simulate`` it also carries the ``trajectory`` computed before the failure.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, UserError, VigenError
from ...plan import Plan, current_values, make_plan, runtime_kinds, with_values
from ..python.numerics import batch_samples, check_params
from .blocks import BlockKernels
from .sx import KernelFunctions, apply_factor, kernel_functions

Array = NDArray[np.float64]

def _which(k: int) -> str:
    """The state being computed, as the other backends name it (``k = -1``: one ``step()``)."""
    return f"q_{k}" if k >= 0 else "q_{k+1} in step()"


class _Assembler:
    """Sums the agent and edge blocks of plan kernels over the graph, symbolically (SX).

    A time-dependent plan's kernels read t_k from a column of each parameter table: the
    assembled functions take it as one more scalar input ``t`` (last), written into that
    column of every row."""

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.s, self.n = plan.agents, plan.dim
        self.edges = plan.edges
        self.time = plan.time
        self.agent_par = [ca.DM(list(plan.agent_params.row(i))) for i in range(self.s)]
        self.edge_par = ([ca.DM(list(plan.edge_params.row(e))) for e in range(len(self.edges))]
                         if len(plan.edge_params) else None)

    def rows(self, x: ca.SX, i: int) -> ca.SX:
        return x[i * self.n:(i + 1) * self.n]

    @staticmethod
    def _timed(row: ca.DM, col: int, t: ca.SX | None) -> ca.SX | ca.DM:
        if t is None:
            return row
        out = ca.SX(row)
        out[col] = t
        return out

    def assemble(self, kf: KernelFunctions, states: dict[str, ca.SX], t: ca.SX | None = None) -> list[ca.SX]:
        """Per-agent sums ``agent_i + sum over edges touching i`` of a one-tag kernel.

        ``states[role]`` is the flat formation state of that role (``s*n`` values), ``t`` the
        time of ``q`` (time-dependent plans only: then it is required).
        """
        kernel = kf.kernel
        if (t is None) != (self.time is None):
            raise ValueError("t must be given exactly when the plan depends on time")
        a_col, e_col = self.time if self.time is not None else (0, 0)
        out: list[ca.SX] = []
        for i in range(self.s):
            args = [self.rows(states[r], i) for r in kernel.roles]
            out.append(kf.agent.call([*args, self._timed(self.agent_par[i], a_col, t)])[0])
        if kf.edge is not None:
            for e, (i, j) in enumerate(self.edges):
                eargs: list[ca.SX | ca.DM] = []
                for r in kernel.edge_roles:
                    eargs += [self.rows(states[r], i), self.rows(states[r], j)]
                if self.edge_par is not None:
                    eargs.append(self._timed(self.edge_par[e], e_col, t))
                ci, cj = kf.edge.call(eargs)
                out[i] = out[i] + ci
                out[j] = out[j] + cj
        return out

    def function(self, name: str, kf: KernelFunctions, roles: Sequence[str]) -> ca.Function:
        """The assembled kernel as an SX function of the flat states ``roles`` (and of the
        time ``t`` of ``q``, last, for a time-dependent plan)."""
        states = {r: ca.SX.sym(r, self.s * self.n) for r in roles}
        t_in = [] if self.time is None else [ca.SX.sym("t")]
        parts = self.assemble(kf, states, *t_in)
        return ca.Function(name, [*(states[r] for r in roles), *t_in], [ca.vertcat(*parts)],
                           [*roles, *(["t"] if t_in else [])], ["out"])


def _factor_apply(plan: Plan) -> Callable[[ca.SX], ca.SX]:
    """``rhs -> B^{-1} rhs`` for the constant B of an explicit plan: the plan's sparse
    factor applied by substitution, its numbers folded into the SX graph."""
    f = plan.solve.factor
    assert f is not None

    def apply(rhs: ca.SX) -> ca.SX:
        return ca.vertcat(*apply_factor(f, [rhs[k] for k in range(rhs.numel())], plan.solve.width))

    return apply


class NewtonSolve:
    """``p^-(q, x) = p`` for x by ``casadi.rootfinder('newton')`` (implicit schemes).

    The residual is scaled, ``G(y; q, p, g) = (p^-(q, x) - p) / (1 + max|p|)``, with the
    unknown ``y = (x - g)/(1 + max|q|)`` relative to the initial guess ``g``, so that the
    stopping rule is the Python module's (``abstol`` = ``abstolStep`` = the spec's
    tolerance). :meth:`symbolic` is the solve in an MX graph (its derivatives by the
    implicit function theorem); :meth:`solve` the numeric solve, polished and checked
    under the other backends' rule, failures as :class:`StepFailure`.
    ``p_minus`` is ``(q, q_next[, t]) -> p^-``; ``timed`` says whether it takes ``t``.
    """

    def __init__(self, name: str, agents: int, dim: int, p_minus: ca.Function, timed: bool,
                 tolerance: float, max_iterations: int) -> None:
        self.name, self.agents, self.dim = name, agents, dim
        self.p_minus = p_minus
        self.tolerance, self.max_iterations = float(tolerance), int(max_iterations)
        size = agents * dim
        st: list[ca.SX] = [ca.SX.sym("t")] if timed else []
        # Unknown: the scaled correction y = (x - guess)/(1 + max|q|) of the initial
        # guess, so that abstolStep on y is the relative test |dx| <= tol (1 + max|q|).
        y, q, p = ca.SX.sym("y", size), ca.SX.sym("q", size), ca.SX.sym("p", size)
        guess_sx = ca.SX.sym("guess", size)
        x = guess_sx + (1 + ca.mmax(ca.fabs(q))) * y
        g = (p_minus(q, x, *st) - p) / (1 + ca.mmax(ca.fabs(p)))
        residual = ca.Function("newton_residual", [y, q, p, guess_sx, *st], [g],
                               ["y", "q", "p", "guess", *(["t"] if st else [])], ["g"])
        self.unknown = ca.Function("newton_unknown", [y, q, guess_sx], [x], ["y", "q", "guess"], ["x"])
        xq, xx = ca.SX.sym("q", size), ca.SX.sym("x", size)
        self.p_minus_jacobian = ca.Function("p_minus_jacobian", [xq, xx, *st],
                                            [ca.jacobian(p_minus(xq, xx, *st), xx)])
        opts = {"abstol": self.tolerance, "abstolStep": self.tolerance, "max_iter": self.max_iterations}
        # show_eval_warnings off: a NaN at a blow-up is reported as StepFailure, not as timestamped
        # CasADi warning lines on stderr
        opts = opts | {"show_eval_warnings": False}
        self.rootfinder = ca.rootfinder("newton", "newton", residual, opts | {"error_on_fail": True})
        # Same solver without the error, only to report the last iterate after a failure.
        self.rootfinder_soft = ca.rootfinder("newton_soft", "newton", residual, opts | {"error_on_fail": False})

    def symbolic(self, guess: ca.MX, q: ca.MX, p: ca.MX, t: Sequence[ca.MX] = (), polish: bool = False) -> ca.MX:
        """x with p^-(q, x) = p from ``guess``, in an MX graph (``t`` the time of q, if timed).

        ``polish``: one more Newton step after the rootfinder's (which stops on its step test
        without taking that step), so that x is at round-off as the numeric :meth:`solve`'s;
        its derivatives are the rootfinder's where the residual vanishes."""
        x = self.unknown(self.rootfinder(ca.MX.zeros(self.agents * self.dim), q, p, guess, *t), q, guess)
        if polish:
            x = x - ca.solve(self.p_minus_jacobian(q, x, *t), self.p_minus(q, x, *t) - p)
        return x

    def solve(self, guess: Array, q: Array, p: Array, k: int, t: Sequence[float] = ()) -> Array:
        """x with p^-(q, x) = p from ``guess`` (arrays (AGENTS, DIM)); ``k`` names the state in
        failures (:func:`_which`), ``t`` the time of q (``[t]`` or ``[]``)."""
        g0, qf, pf = guess.reshape(-1), q.reshape(-1), p.reshape(-1)
        if not (np.all(np.isfinite(pf)) and np.all(np.isfinite(qf))):
            # (a non-finite p would also make the relative stopping test below pass: inf <= tol * inf)
            raise StepFailure(f"{self.name}: non-finite momentum balance computing {_which(k)}", step=k)
        args: tuple[Any, ...] = (np.zeros_like(g0), qf, pf, g0, *t)
        try:
            y = self.rootfinder(*args)
        except RuntimeError as exc:
            stats = self.rootfinder.stats()
            iterations = int(stats.get("iter_count", self.max_iterations))
            # CasADi keeps return_status "success" when its linear solve fails (a singular Newton
            # matrix) or a value is not finite: say that, not "success"
            status = str(stats.get("return_status", ""))
            if status in ("", "success"):
                status = "stopped: a singular Newton matrix or a non-finite value"
            residual = float("nan")
            try:
                last = self.unknown(self.rootfinder_soft(*args), qf, g0)
                gap = np.asarray(self.p_minus(qf, last, *t), dtype=np.float64).reshape(-1)
                residual = float(np.max(np.abs(gap - pf)))
            except RuntimeError:
                pass
            raise StepFailure(f"{self.name}: Newton did not converge computing {_which(k)} ({status}, "
                              f"{iterations} iterations, residual {residual:.3e})",
                              step=k, iterations=iterations, residual=residual) from exc
        x = np.asarray(self.unknown(y, qf, g0), dtype=np.float64).reshape(-1)
        # CasADi's Newton stops on its step test without taking that last step, and it can
        # stop "converged" on NaN Jacobians (it only warns). Finish with at most three Newton
        # steps under the other backends' stopping rule, and accept x only if it solves the
        # equation: max|p^- - p| <= tol (1 + max|p|), or the last update was below tol.
        tol = self.tolerance
        scale = 1.0 + float(np.max(np.abs(pf))) if pf.size else 1.0
        residual = float("nan")
        small_step = False
        jac = np.zeros((0, 0))
        for _ in range(3):
            gap = np.asarray(self.p_minus(qf, x, *t), dtype=np.float64).reshape(-1) - pf
            residual = float(np.max(np.abs(gap))) if gap.size else 0.0
            if not np.isfinite(residual) or residual <= tol * scale:
                break
            try:
                jac = np.asarray(self.p_minus_jacobian(qf, x, *t), dtype=np.float64)
                dx = np.linalg.solve(jac, -gap)
            except np.linalg.LinAlgError:
                break
            x = x + dx
            small_step = float(np.max(np.abs(dx))) <= tol * (1.0 + float(np.max(np.abs(x))))
            if small_step:
                gap = np.asarray(self.p_minus(qf, x, *t), dtype=np.float64).reshape(-1) - pf
                residual = float(np.max(np.abs(gap))) if gap.size else 0.0
                break
        # A last update below tol converges (the other backends' rule) when the residual is also at
        # most 1e3 tol or at the round-off of p^-'s own terms, |J| |x| eps: far from the origin
        # (x ~ 1e5) that floor, not the tolerance, bounds the residual of any solver.
        floor = 64.0 * np.finfo(np.float64).eps * float(np.abs(jac).sum(axis=1).max(initial=0.0)) * \
            float(np.max(np.abs(x), initial=0.0))
        converged = residual <= tol * scale or (small_step and residual <= max(1e3 * tol * scale, floor))
        if not (np.all(np.isfinite(x)) and converged):
            raise StepFailure(f"{self.name}: Newton did not converge computing {_which(k)} "
                              f"(residual {residual:.3e})", step=k, residual=residual)
        return x.reshape(self.agents, self.dim)


class CasadiStepper:
    """The generated module's API on top of CasADi functions (module docstring)."""

    def __init__(self, plan: Plan, tolerance: float, max_iterations: int) -> None:
        self.plan = plan
        """The plan the functions are built from (:func:`vigen.plan.make_plan`)."""
        self.spec: Any = None
        self.scheme: Any = None
        """Set by :func:`load_casadi`: the spec and derived scheme (h symbolic), so that
        ``CasadiStepper.at_step`` can plan the same scheme at another step."""
        name = plan.name
        start = plan.start
        energy_kind = plan.energy
        self.NAME = name
        self.AGENTS = plan.agents
        self.DIM = plan.dim
        self.EDGES = len(plan.edges)
        self.STEP = float(plan.step)
        self.SCHEME = plan.scheme_class
        self.ORDER = plan.order
        self.START = start
        self.ENERGY = energy_kind
        self.NEWTON_TOLERANCE = float(tolerance)
        self.NEWTON_MAX_ITERATIONS = int(max_iterations)
        s, n = self.AGENTS, self.DIM
        size = s * n
        asm = _Assembler(plan)

        def kfun(kernel: str) -> KernelFunctions:
            return kernel_functions(plan, plan.kernels[kernel], self.STEP, prefix=f"{name}_")

        self.TIME_DEPENDENT = plan.time is not None
        """The model depends on time (forces in t, prescribed paths): every CasADi form takes
        the time ``t`` of its ``q`` (of ``q0`` for the start) as one more scalar input, last."""
        self.LEADERS: tuple[int, ...] = tuple(int(i) for i in plan.leaders)
        """The prescribed agents (formation leaders); their rows of the solve are pinned."""
        timed = self.TIME_DEPENDENT
        self.p_minus_function = asm.function("p_minus", kfun("p_minus"), ("q", "q_next"))
        self._p_plus = asm.function("p_plus", kfun("p_plus"), ("q_prev", "q"))
        # What p^-(q_k, q_{k+1}) matches: p^+ with the leaders' rows their prescribed positions.
        self._p_solve = (self._p_plus if plan.solve_plus == "p_plus"
                         else asm.function(plan.solve_plus, kfun(plan.solve_plus), ("q_prev", "q")))
        self._residual = asm.function("residual", kfun("residual"), ("q_prev", "q", "q_next"))
        self.p_initial_function = asm.function("p_initial", kfun("p_initial"), ("q", "v0"))
        self.energy_discrete_function = asm.function("energy_discrete", kfun("energy"), ("q", "q_next"))
        self.energy_paper_function = asm.function("energy_paper", kfun("energy_paper"), ("q", "q_next"))
        self.energy_function = (self.energy_paper_function if energy_kind == "paper"
                                else self.energy_discrete_function)
        control = plan.control
        self.CONTROL: str | None = None if control is None else control.kind
        self.DERIVATIVES = plan.derivatives_skipped is None
        self.DERIVATIVES_SKIPPED = plan.derivatives_skipped
        """``"force"`` for a stepper with control inputs (the spec's ``control:``), else None."""
        self.C_MINUS: float | None = None if control is None else float(control.c_minus)
        self.C_PLUS: float | None = None if control is None else float(control.c_plus)
        """The input's shares of the momentum balance: an input u_k on [t_k, t_{k+1}] adds
        ``h c_minus u_k`` at t_k and ``h c_plus u_k`` at t_{k+1} (None without control)."""
        self.EDGE_LIST: NDArray[np.int64] = np.array(plan.edges, dtype=np.int64).reshape(len(plan.edges), 2)
        """The graph's edges (i, j), shape (EDGES, 2): the order of the edge blocks."""
        self._kfun = kfun
        self._blocks = BlockKernels(plan, self.STEP, prefix=f"{name}_")
        self._jacobian_function: ca.Function | None = None
        self._neighbours: tuple[tuple[int, ...], ...] | None = None
        self._neighbour_edges: tuple[tuple[tuple[int, int], ...], ...] = ()

        cm = 0.0 if control is None else float(control.c_minus)
        cp = 0.0 if control is None else float(control.c_plus)

        def impulse(u_prev: Any, u: Any) -> Any:
            """h (c_plus u_{k-1} + c_minus u_k), symbolically (control only)."""
            return self.STEP * (cp * u_prev + cm * u)

        def with_t(ins: list[Any], names: list[str], t: list[Any]) -> tuple[list[Any], list[str]]:
            """A form's inputs and their names, with the time last when the plan has one."""
            return [*ins, *t], [*names, *(["t"] if t else [])]

        qp, qc = ca.SX.sym("q_prev", size), ca.SX.sym("q", size)
        q0, v0 = ca.SX.sym("q0", size), ca.SX.sym("v0", size)
        up, uc = ca.SX.sym("u_prev", size), ca.SX.sym("u", size)
        st: list[ca.SX] = [ca.SX.sym("t")] if timed else []  # the time of q (of q0 for the start)
        self._rootfinder: ca.Function | None = None
        self._rootfinder_soft: ca.Function | None = None
        self._unknown: ca.Function | None = None
        self._newton: NewtonSolve | None = None
        self._step_u: ca.Function | None = None
        self._start_u: ca.Function | None = None
        if plan.explicit:
            solve = _factor_apply(plan)
            rhs = ca.vertcat(*asm.assemble(kfun("step_rhs"), {"q_prev": qp, "q": qc}, *st))
            ins, names = with_t([qp, qc], ["q_prev", "q"], st)
            self._step = ca.Function("step", ins, [qc + solve(rhs)], names, ["q_next"])
            if start == "legendre":
                p0 = self.p_initial_function(q0, v0, *st)
                srhs = ca.vertcat(*asm.assemble(kfun("start_rhs"), {"q": q0}, *st))
                q1 = q0 + solve(p0 + srhs)
                q1_u = q0 + solve(p0 + srhs + self.STEP * cm * uc)
            else:
                q1 = q1_u = q0 + self.STEP * v0
            ins, names = with_t([q0, v0], ["q0", "v0"], st)
            self._start = ca.Function("start", ins, [q1], names, ["q1"])
            if control is not None:
                ins, names = with_t([qp, qc, up, uc], ["q_prev", "q", "u_prev", "u"], st)
                self._step_u = ca.Function("step", ins, [qc + solve(rhs + impulse(up, uc))], names, ["q_next"])
                ins, names = with_t([q0, v0, uc], ["q0", "v0", "u"], st)
                self._start_u = ca.Function("start", ins, [q1_u], names, ["q1"])
        else:
            newton = NewtonSolve(name, self.AGENTS, self.DIM, self.p_minus_function, timed,
                                 self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS)
            self._newton = newton
            self._rootfinder, self._rootfinder_soft = newton.rootfinder, newton.rootfinder_soft
            self._unknown = newton.unknown

            def solve_mx(guess: ca.MX, q_mx: ca.MX, p_mx: ca.MX, t_mx: list[ca.MX]) -> ca.MX:
                return newton.symbolic(guess, q_mx, p_mx, t_mx)

            mqp, mqc = ca.MX.sym("q_prev", size), ca.MX.sym("q", size)
            mt: list[ca.MX] = [ca.MX.sym("t")] if timed else []
            mp = self._p_solve(mqp, mqc, *mt)
            ins, names = with_t([mqp, mqc], ["q_prev", "q"], mt)
            self._step = ca.Function("step", ins, [solve_mx(2 * mqc - mqp, mqc, mp, mt)], names, ["q_next"])
            mq0, mv0 = ca.MX.sym("q0", size), ca.MX.sym("v0", size)
            guess = mq0 + self.STEP * mv0
            mp0 = self.p_initial_function(mq0, mv0, *mt)
            mq1 = solve_mx(guess, mq0, mp0, mt) if start == "legendre" else guess
            ins, names = with_t([mq0, mv0], ["q0", "v0"], mt)
            self._start = ca.Function("start", ins, [mq1], names, ["q1"])
            if control is not None:
                mup, muc = ca.MX.sym("u_prev", size), ca.MX.sym("u", size)
                ins, names = with_t([mqp, mqc, mup, muc], ["q_prev", "q", "u_prev", "u"], mt)
                self._step_u = ca.Function("step", ins, [solve_mx(2 * mqc - mqp, mqc, mp + impulse(mup, muc), mt)],
                                           names, ["q_next"])
                mq1_u = (solve_mx(guess, mq0, mp0 + self.STEP * cm * muc, mt) if start == "legendre"
                         else guess)
                ins, names = with_t([mq0, mv0, muc], ["q0", "v0", "u"], mt)
                self._start_u = ca.Function("start", ins, [mq1_u], names, ["q1"])
        # The public CasADi forms take the inputs when the stepper has control.
        if control is None:
            self.step_function: ca.Function = self._step
            self.start_function: ca.Function = self._start
            self.momentum_function: ca.Function = self._p_plus
            self.residual_function: ca.Function = self._residual
        else:
            assert self._step_u is not None and self._start_u is not None
            self.step_function = self._step_u
            self.start_function = self._start_u
            ins, names = with_t([qp, qc, up], ["q_prev", "q", "u_prev"], st)
            self.momentum_function = ca.Function(
                "p_plus", ins, [self._p_plus(qp, qc, *st) + self.STEP * cp * up], names, ["out"])
            qn = ca.SX.sym("q_next", size)
            ins, names = with_t([qp, qc, qn, up, uc], ["q_prev", "q", "q_next", "u_prev", "u"], st)
            self.residual_function = ca.Function(
                "residual", ins, [self._residual(qp, qc, qn, *st) + impulse(up, uc)], names, ["out"])
        del qp, qc, q0, v0
        pair = ca.MX.sym("pair", 2 * size)
        pt: list[ca.MX] = [ca.MX.sym("t")] if timed else []  # the time of q_k = pair[size:]
        mnext = self._step(pair[:size], pair[size:], *pt)
        ins, names = with_t([pair], ["pair"], pt)
        self._pair_step = ca.Function("step_pair", ins, [ca.vertcat(pair[size:], mnext)], names, ["pair_next"])
        self._pair_step_u: ca.Function | None = None
        if self._step_u is not None:
            u_ins = ca.MX.sym("inputs", 2 * size)  # (u_{k-1}; u_k)
            mnext = self._step_u(pair[:size], pair[size:], u_ins[:size], u_ins[size:], *pt)
            ins, names = with_t([pair, u_ins], ["pair", "inputs"], pt)
            self._pair_step_u = ca.Function("step_pair", ins, [ca.vertcat(pair[size:], mnext)],
                                            names, ["pair_next"])

    def at_step(self, step: float, start: str = "legendre") -> CasadiStepper:
        """The same scheme planned at another step (and start): for convergence studies."""
        from dataclasses import replace

        from ...spec_model import Start

        if self.spec is None or self.scheme is None:
            raise VigenError("at_step needs a stepper made by load_casadi")
        d = self.spec.discretization
        spec = replace(self.spec, discretization=replace(d, step=float(step), start=Start(start)))
        other = type(self)(make_plan(spec, self.scheme), self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS)
        other.spec, other.scheme = spec, self.scheme
        return other

    # -------------------------------------------------------------- run-time parameters

    @property
    def PARAMS(self) -> tuple[str, ...]:  # noqa: N802 (the generated modules' name)
        """The run-time parameter names (the spec's ``runtime:``, in its order)."""
        return self.plan.runtime

    def params(self) -> dict[str, Any]:
        """The current values: the step as a float, others as float64 arrays per agent/edge."""
        return {k: (v if isinstance(v, float) else np.array(v, dtype=np.float64))
                for k, v in current_values(self.plan).items()}

    def with_params(self, values: dict[str, Any]) -> CasadiStepper:
        """A new stepper with run-time parameters set to ``values`` (a scalar broadcasts);
        B's factor recomputed where it depends on them. Bad values: ValueError/TypeError."""
        kinds, bounds = runtime_kinds(self.plan)
        checked = check_params(values, kinds, bounds, self.AGENTS, self.EDGES, self.NAME)
        plain = {k: (v if isinstance(v, float) else tuple(float(x) for x in v)) for k, v in checked.items()}
        try:
            plan = with_values(self.plan, plain)
        except UserError as exc:
            raise ValueError(f"{self.NAME}: B cannot be factored for these values: {exc}") from None
        other = type(self)(plan, self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS)
        other.spec, other.scheme = self.spec, self.scheme
        return other

    # -------------------------------------------------------------- CasADi forms

    def simulate_function(self, steps: int) -> ca.Function:
        """``(q0, v0) -> traj``, shape ``(s*n, steps + 1)``: columns ``q_0 .. q_steps``,
        with ``Function.mapaccum`` over the step (``steps >= 0``). A controlled stepper's
        takes the inputs too: ``(q0, v0, u) -> traj``, ``u`` of shape ``(s*n, steps)``,
        column k the input u_k held on [t_k, t_{k+1}]. A time-dependent stepper's takes the
        time of q_0 last, ``(q0, v0[, u], t0)``: step k (q_{k+1} from q_{k-1}, q_k) runs at
        ``t0 + k h``."""
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        size = self.AGENTS * self.DIM
        q0, v0 = ca.MX.sym("q0", size), ca.MX.sym("v0", size)
        controlled = self.CONTROL is not None
        u = ca.MX.sym("u", size, steps)
        t0 = [ca.MX.sym("t0")] if self.TIME_DEPENDENT else []
        cols = [q0]
        if steps >= 1:
            q1 = self.start_function(q0, v0, u[:, 0], *t0) if controlled else self.start_function(q0, v0, *t0)
            cols.append(q1)
        if steps >= 2:
            # the time of q_k for k = 1 .. steps-1, each t0 + k h (not accumulated)
            times = [t0[0] + self.STEP * ca.DM(np.arange(1, steps, dtype=np.float64)).T] if t0 else []
            if controlled:
                assert self._pair_step_u is not None
                acc = self._pair_step_u.mapaccum("simulate_steps", steps - 1)
                pairs = acc(ca.vertcat(q0, q1), ca.vertcat(u[:, :steps - 1], u[:, 1:]), *times)
            else:
                acc = self._pair_step.mapaccum("simulate_steps", steps - 1)
                pairs = acc(ca.vertcat(q0, q1), *times)
            cols.append(pairs[size:, :])
        ins, names = ([q0, v0, u], ["q0", "v0", "u"]) if controlled else ([q0, v0], ["q0", "v0"])
        return ca.Function(f"simulate_{steps}", [*ins, *t0], [ca.horzcat(*cols)],
                           [*names, *(["t0"] if t0 else [])], ["traj"])

    @property
    def jacobian_function(self) -> ca.Function:
        """``(q_prev, q) -> (J_prev, J_cur)`` (a controlled stepper's: ``(q_prev, q, u_prev,
        u)``; a time-dependent stepper's takes ``t`` last), the step's derivatives
        ``dq_{k+1}/dq_{k-1}`` and ``dq_{k+1}/dq_k``, each ``(s*n, s*n)``, by the implicit
        function theorem ``B J = [dR/dq_{k-1} | dR/dq_k]`` on the plan's kernels (not by
        differentiating a Newton loop). Explicit schemes: B is constant, its inverse folded in
        as numbers; implicit: B at ``(q_k, q_{k+1})`` with ``q_{k+1}`` from
        :attr:`step_function`, solved by ``casadi.solve``. An MX function, callable on symbols
        (Opti, ``nlpsol``); built on first use."""
        if self._jacobian_function is None:
            self._jacobian_function = self._make_jacobian_function()
        return self._jacobian_function

    def _make_jacobian_function(self) -> ca.Function:
        size = self.AGENTS * self.DIM
        qp, qc = ca.MX.sym("q_prev", size), ca.MX.sym("q", size)
        up, uc = ca.MX.sym("u_prev", size), ca.MX.sym("u", size)
        controlled = self.CONTROL is not None
        ins, names = ([qp, qc, up, uc], ["q_prev", "q", "u_prev", "u"]) if controlled else ([qp, qc], ["q_prev", "q"])
        tt = [ca.MX.sym("t")] if self.TIME_DEPENDENT else []
        ins, names = [*ins, *tt], [*names, *(["t"] if tt else [])]
        blk = self._blocks
        f_prev, f_cur, f_b = (blk.dense_function(k) for k in ("dr_dqprev", "dr_dq", "jacobian"))
        if self.plan.explicit:
            # B is constant (the pinned B of the plan's factor: a leader's rows are identity)
            zero = np.zeros((self.AGENTS, self.DIM))
            b_inv = ca.DM(np.linalg.inv(blk.dense("jacobian", {"q": zero, "q_next": zero})))
            j_prev = ca.mtimes(b_inv, f_prev(qp, qc, *tt))
            j_cur = ca.mtimes(b_inv, f_cur(qp, qc, *tt))
        else:
            qn = self.step_function(*ins)
            states = {"q_prev": qp, "q": qc, "q_next": qn}
            b = f_b(qc, qn, *tt)
            a_cur = f_cur(*(states[r] for r in self.plan.kernels["dr_dq"].roles), *tt)
            x = ca.solve(b, ca.horzcat(f_prev(qp, qc, *tt), a_cur))
            j_prev, j_cur = x[:, :size], x[:, size:]
        return ca.Function("jacobian", ins, [j_prev, j_cur], names, ["J_prev", "J_cur"])

    # -------------------------------------------------------------- numpy API
    # The time of a call (t of its q, t0 of q0): an argument of every form of a
    # time-dependent stepper, ignored by an autonomous one (whose forms take none).

    def _t(self, t: float | None, method: str) -> list[float]:
        """The trailing time argument of a form: ``[t]`` (time-dependent) or ``[]``; a
        time-dependent stepper needs the time of ``q`` for ``method``."""
        if not self.TIME_DEPENDENT:
            return []
        if t is None:
            raise ValueError(f"{self.NAME}: {method}() needs t, the time of q (the model depends on time)")
        return [float(t)]

    def _state(self, x: ArrayLike, what: str) -> Array:
        a = np.asarray(x, dtype=np.float64)
        if a.shape != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape ({self.AGENTS}, {self.DIM}), got {a.shape}")
        return a

    def _vec(self, f: ca.Function, *args: Array, t: Sequence[float] = ()) -> Array:
        out = f(*[a.reshape(-1) for a in args], *t)
        return np.asarray(out, dtype=np.float64).reshape(self.AGENTS, -1)

    def _solve(self, guess: Array, q: Array, p: Array, k: int, t: Sequence[float] = ()) -> Array:
        """Newton on ``p^-(q, x) = p`` (implicit schemes), failures as StepFailure."""
        assert self._newton is not None
        return self._newton.solve(guess, q, p, k, t)

    def _finite(self, x: Array, k: int) -> Array:
        if not np.all(np.isfinite(x)):
            raise StepFailure(f"{self.NAME}: non-finite state at {_which(k)}", step=k)
        return x

    def _begin(self, q0: Array, v0: Array, t: Sequence[float]) -> Array:
        if self._rootfinder is None or self.START != "legendre":
            return self._vec(self._start, q0, v0, t=t)
        p0 = self._vec(self.p_initial_function, q0, v0, t=t)
        return self._solve(q0 + self.STEP * v0, q0, p0, 1, t)

    def _advance(self, q_prev: Array, q: Array, k: int, t: Sequence[float]) -> Array:
        if self._rootfinder is None:
            return self._vec(self._step, q_prev, q, t=t)
        # Newton matches p^- to plan.solve_plus: p^+ with the leaders' rows pinned
        return self._solve(2.0 * q - q_prev, q, self._vec(self._p_solve, q_prev, q, t=t), k, t)

    # Control inputs: a zero (or absent) input takes the uncontrolled path above, so it gives
    # exactly the uncontrolled numbers (as the Python module does).

    def _control(self, method: str, **inputs: ArrayLike | None) -> dict[str, Array] | None:
        """The inputs as (AGENTS, DIM) arrays (absent ones zero) if some is given and not all
        zero, else None; a stepper without control refuses any with a TypeError."""
        given = {k: v for k, v in inputs.items() if v is not None}
        if given and self.CONTROL is None:
            raise TypeError(f"{self.NAME}: {method}() got {', '.join(given)} but this stepper has no control "
                            "inputs; add `control: {type: force}` to the spec and rebuild")
        arrays = {k: self._state(v, k) for k, v in given.items()}
        if not any(np.any(a != 0.0) for a in arrays.values()):
            return None
        zero = np.zeros((self.AGENTS, self.DIM))
        return {k: arrays.get(k, zero) for k in inputs}

    def _impulse(self, u_prev: Array, u: Array) -> Array:
        """h (c_plus u_{k-1} + c_minus u_k), added to the momentum balance at t_k."""
        assert self.C_PLUS is not None and self.C_MINUS is not None
        return self.STEP * (self.C_PLUS * u_prev + self.C_MINUS * u)

    def _begin_u(self, q0: Array, v0: Array, u: Array, t: Sequence[float]) -> Array:
        if self._rootfinder is None or self.START != "legendre":
            assert self._start_u is not None
            return self._vec(self._start_u, q0, v0, u, t=t)
        assert self.C_MINUS is not None
        p0 = self._vec(self.p_initial_function, q0, v0, t=t) + self.STEP * self.C_MINUS * u
        return self._solve(q0 + self.STEP * v0, q0, p0, 1, t)

    def _advance_u(self, q_prev: Array, q: Array, u_prev: Array, u: Array, k: int, t: Sequence[float]) -> Array:
        if self._rootfinder is None:
            assert self._step_u is not None
            return self._vec(self._step_u, q_prev, q, u_prev, u, t=t)
        p = self._vec(self._p_solve, q_prev, q, t=t) + self._impulse(u_prev, u)
        return self._solve(2.0 * q - q_prev, q, p, k, t)

    def start(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *, t: float = 0.0) -> Array:
        """q_1 from the initial positions q_0 and velocities v_0 (and, controlled, the input
        u_0 on [t_0, t_1]); ``t`` the time of q_0 (time-dependent steppers)."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        tt = self._t(t, "start")
        given = self._control("start", u=u)
        if given is not None:
            return self._finite(self._begin_u(a, b, given["u"], tt), 1)
        return self._finite(self._begin(a, b, tt), 1)

    def step(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
             u: ArrayLike | None = None, *, t: float | None = None) -> Array:
        """q_{k+1} from (q_{k-1}, q_k): one forced discrete Euler-Lagrange step (controlled:
        with the inputs u_{k-1} on [t_{k-1}, t_k] and u_k on [t_k, t_{k+1}]); ``t`` = t_k,
        the time of q (time-dependent steppers)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        tt = self._t(t, "step")
        given = self._control("step", u_prev=u_prev, u=u)
        if given is not None:
            return self._finite(self._advance_u(a, b, given["u_prev"], given["u"], -1, tt), -1)
        return self._finite(self._advance(a, b, -1, tt), -1)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, u: ArrayLike | None = None, *,
                 t0: float = 0.0) -> Array:
        """Trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM); ``u`` (controlled
        steppers) the inputs, shape (steps, AGENTS, DIM), u[k] held on [t_k, t_{k+1}];
        ``t0`` the time of q_0 (time-dependent steppers: t_k = t0 + k h).

        On failure raises StepFailure naming the step; its ``trajectory`` attribute holds
        the states computed before it.
        """
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        t_0 = float(t0)
        h = self.STEP

        def at(k: int) -> list[float]:  # the time of q_k, as t0 + k h (never accumulated)
            return [t_0 + k * h] if self.TIME_DEPENDENT else []

        inputs: Array | None = None
        if u is not None:
            if self.CONTROL is None:
                self._control("simulate", u=np.zeros((self.AGENTS, self.DIM)))  # the TypeError
            inputs = np.asarray(u, dtype=np.float64)
            if inputs.shape != (steps, self.AGENTS, self.DIM):
                raise ValueError(f"u must have shape ({steps}, {self.AGENTS}, {self.DIM}) (one input per "
                                 f"interval), got {inputs.shape}")
            if not np.any(inputs != 0.0):
                inputs = None
        traj = np.empty((steps + 1, self.AGENTS, self.DIM))
        traj[0] = self._state(q0, "q0")
        k = 1
        try:
            if inputs is None:
                if steps >= 1:
                    traj[1] = self._finite(self._begin(traj[0], self._state(v0, "v0"), at(0)), 1)
                for k in range(2, steps + 1):
                    traj[k] = self._finite(self._advance(traj[k - 2], traj[k - 1], k, at(k - 1)), k)
            else:
                if steps >= 1:
                    traj[1] = self._finite(self._begin_u(traj[0], self._state(v0, "v0"), inputs[0], at(0)), 1)
                for k in range(2, steps + 1):
                    traj[k] = self._finite(self._advance_u(traj[k - 2], traj[k - 1], inputs[k - 2],
                                                           inputs[k - 1], k, at(k - 1)), k)
        except StepFailure as failure:
            failure.trajectory = traj[:k].copy()  # type: ignore[attr-defined]
            raise
        return traj

    def simulate_batch(self, q0s: ArrayLike, v0s: ArrayLike, steps: int,
                       params: dict[str, Any] | None = None, *, t0: float = 0.0) -> Array:
        """q_steps of each run from (q0s[b], v0s[b]), shape (count, AGENTS, DIM); a failure
        raises StepFailure with ``batch_index`` the failing run. ``params`` maps run-time
        names to values with a leading batch axis: run b uses ``params[name][b]``; every run
        starts at time ``t0`` (time-dependent steppers)."""
        a, b = np.asarray(q0s, dtype=np.float64), np.asarray(v0s, dtype=np.float64)
        out = np.empty_like(a)
        samples = batch_samples(params, a.shape[0], self.NAME)
        if samples is not None:  # every run's values first, as the other backends check them
            kinds, bounds = runtime_kinds(self.plan)
            for k, sample in enumerate(samples):
                check_params(sample, kinds, bounds, self.AGENTS, self.EDGES, f"{self.NAME}: simulate_batch (run {k})")
        for k in range(a.shape[0]):
            runner = self if samples is None else self.with_params(samples[k])
            try:
                out[k] = runner.simulate(a[k], b[k], steps, t0=t0)[-1]
            except StepFailure as failure:
                failure.args = (f"{failure.args[0]} (run {k} of the batch)",)
                failure.batch_index = k  # type: ignore[attr-defined]
                raise
        return out

    def momentum(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None, *,
                 t: float | None = None) -> Array:
        """p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k) per agent, shape (AGENTS, DIM)
        (with ``u_prev``, the input on [t_{k-1}, t_k], adding h c_plus u_{k-1}); every agent's
        physical momentum, a leader's too; ``t`` the time of q."""
        tt = self._t(t, "momentum")
        p = self._vec(self._p_plus, self._state(q_prev, "q_prev"), self._state(q, "q"), t=tt)
        given = self._control("momentum", u_prev=u_prev)
        if given is not None:
            assert self.C_PLUS is not None
            p = p + self.STEP * self.C_PLUS * given["u_prev"]
        return p

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The forced DEL residual per agent (without inputs); zero along a computed trajectory
        (``t`` the time of q)."""
        tt = self._t(t, "residual")
        return self._vec(self._residual, self._state(q_prev, "q_prev"), self._state(q, "q"),
                         self._state(q_next, "q_next"), t=tt)

    def _energy(self, f: ca.Function, q: ArrayLike, q_next: ArrayLike, t: float | None) -> Array:
        tt = self._t(0.0 if t is None else t, "energy")
        return self._vec(f, self._state(q, "q"), self._state(q_next, "q_next"), t=tt)[:, 0]

    def energy_discrete(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """Discrete energy per agent (docs/math.md section 5), shape (AGENTS,)."""
        return self._energy(self.energy_discrete_function, q, q_next, t)

    def energy_paper(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The paper's printed discrete energy per agent, h (T_i + sum_j V_ij), shape (AGENTS,)."""
        return self._energy(self.energy_paper_function, q, q_next, t)

    def energy(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The energy ``discretization.energy`` selects, per agent, shape (AGENTS,)."""
        return self._energy(self.energy_function, q, q_next, t)


    # -------------------------------------------------------------- derivatives
    # The implicit function theorem on the plan's kernels (docs/math.md section 9):
    # B X = dR/dx with B = dp^-/dq_{k+1} at (q_k, q_{k+1}), as the Python module solves it.

    def _checked(self, x: Array, what: str) -> Array:
        if not np.all(np.isfinite(x)):
            raise StepFailure(f"{self.NAME}: non-finite {what}", step=-1)
        return x

    def _solve_columns(self, b: Array, x: Array, what: str) -> Array:
        """B^{-1} x; a singular or non-finite B is a StepFailure."""
        try:
            if not np.all(np.isfinite(b)):
                raise np.linalg.LinAlgError("non-finite entries")
            return self._checked(np.asarray(np.linalg.solve(b, x), dtype=np.float64), what)
        except np.linalg.LinAlgError as exc:
            raise StepFailure(f"{self.NAME}: B = dp^-/dq_(k+1) cannot be factored at this state ({exc})",
                              step=-1) from None

    def _at_step(self, method: str, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None,
                 u: ArrayLike | None, t: float | None) -> tuple[dict[str, Array], dict[str, Array] | None, float]:
        """The states of a step's derivatives (q_prev, q, q_next), the inputs (None: zero) and
        the time of q (0.0 for an autonomous stepper)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        tk = self._t(t, method)
        for what, x in (("q_prev", a), ("q", b)):
            if not np.all(np.isfinite(x)):
                raise StepFailure(f"{self.NAME}: non-finite input {what}", step=-1)
        given = self._control(method, u_prev=u_prev, u=u)
        q_next = self._finite(self._advance(a, b, -1, tk) if given is None else
                              self._advance_u(a, b, given["u_prev"], given["u"], -1, tk), -1)
        return {"q_prev": a, "q": b, "q_next": q_next}, given, (tk[0] if tk else 0.0)

    def jacobian(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                 u: ArrayLike | None = None, *, t: float | None = None) -> tuple[Array, Array, Array, Array]:
        """(dq_{k+1}/dq_{k-1}, dq_{k+1}/dq_k, B^{-1}, q_{k+1}), the matrices (AGENTS*DIM)^2,
        rows and columns agent-major; B^{-1} = dq_{k+1}/dp is the response to an impulse in
        the momentum balance at t_k (controlled: dq_{k+1}/du_{k-1} = h c_plus B^{-1},
        dq_{k+1}/du_k = h c_minus B^{-1}); ``t`` the time of q."""
        st, _, tk = self._at_step("jacobian", q_prev, q, u_prev, u, t)
        size = self.AGENTS * self.DIM
        blk = self._blocks
        roles = self.plan.kernels["dr_dq"].roles
        a_prev = blk.dense("dr_dqprev", st, tk)
        a_cur = blk.dense("dr_dq", {r: st[r] for r in roles}, tk)
        b = blk.dense("jacobian", st, tk)
        x = self._solve_columns(b, np.concatenate((a_prev, a_cur, np.eye(size)), axis=1), "jacobian")
        return x[:, :size], x[:, size:2 * size], x[:, 2 * size:], st["q_next"]

    def start_jacobian(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *,
                       t: float = 0.0) -> tuple[Array, Array, Array, Array]:
        """(dq_1/dq_0, dq_1/dv_0, dq_1/dp_0, q_1): the start's derivatives, (AGENTS*DIM)^2 each
        (the Euler start q_1 = q_0 + h v_0: I, h I, 0); ``t`` the time of q_0."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        for what, x in (("q0", a), ("v0", b)):
            if not np.all(np.isfinite(x)):
                raise StepFailure(f"{self.NAME}: non-finite input {what}", step=-1)
        tt = self._t(t, "start_jacobian")
        tk = tt[0] if tt else 0.0
        q1 = self.start(a, b, u, t=tk)
        size = self.AGENTS * self.DIM
        if self.START != "legendre":
            eye = np.eye(size)
            return eye, self.STEP * eye, np.zeros((size, size)), q1
        blk = self._blocks
        st = {"q": a, "q_next": q1, "v0": b}
        a_q = blk.dense("dstart_dq", {r: st[r] for r in self.plan.kernels["dstart_dq"].roles}, tk)
        a_v = blk.dense("dstart_dv0", {"q": a, "v0": b}, tk)
        bm = blk.dense("jacobian", {"q": a, "q_next": q1}, tk)
        x = self._solve_columns(bm, np.concatenate((a_q, a_v, np.eye(size)), axis=1), "start_jacobian")
        return x[:, :size], x[:, size:2 * size], x[:, 2 * size:], q1

    def jacobian_params(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> dict[str, Array]:
        """dq_{k+1}/d theta for each run-time parameter: name -> (AGENTS*DIM,) for the step h,
        (AGENTS*DIM, AGENTS) for a per-agent one, (AGENTS*DIM, EDGES) for a per-edge one."""
        st, given, tk = self._at_step("jacobian_params", q_prev, q, u_prev, u, t)
        if not self.plan.param_kernels:
            return {}
        kinds, _ = runtime_kinds(self.plan)
        blk = self._blocks
        parts: list[Array] = []
        for name, kernel in self.plan.param_kernels:
            col = blk.vector_columns(kernel, kinds[name], {r: st[r] for r in self.plan.kernels[kernel].roles}, tk)
            if kinds[name] == "step" and given is not None:
                # d/dh of the inputs' impulse h (c_plus u_{k-1} + c_minus u_k)
                assert self.C_PLUS is not None and self.C_MINUS is not None
                col = col + (self.C_PLUS * given["u_prev"] + self.C_MINUS * given["u"]).reshape(-1, 1)
            parts.append(col)
        x = self._solve_columns(blk.dense("jacobian", st, tk), np.concatenate(parts, axis=1), "jacobian_params")
        out: dict[str, Array] = {}
        k = 0
        for (name, _), col in zip(self.plan.param_kernels, parts, strict=True):
            width = col.shape[1]
            out[name] = x[:, k] if kinds[name] == "step" else x[:, k:k + width]
            k += width
        return out

    def jacobian_blocks(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> tuple[Any, Any, Any, Array]:
        """The blocks of B = dp^-/dq_{k+1}, dR/dq_{k-1} and dR/dq_k on the graph, and q_{k+1}:
        each a pair (agent blocks (AGENTS, DIM, DIM), edge blocks (EDGES, 4, DIM, DIM) in the
        order ii, ij, ji, jj, or None). No dense matrix: the form for large formations."""
        st, _, tk = self._at_step("jacobian_blocks", q_prev, q, u_prev, u, t)
        blk = self._blocks

        def pair(name: str) -> tuple[Array, Array | None]:
            a, e = blk.blocks(name, {r: st[r] for r in self.plan.kernels[name].roles}, tk)
            return (self._checked(np.asarray(a, dtype=np.float64), "jacobian_blocks"),
                    None if e is None else self._checked(np.asarray(e, dtype=np.float64), "jacobian_blocks"))

        return pair("jacobian"), pair("dr_dqprev"), pair("dr_dq"), st["q_next"]

    @property
    def NEIGHBOURS(self) -> tuple[tuple[int, ...], ...]:  # noqa: N802 (the generated modules' name)
        """Each agent's neighbours, sorted: the order ``agent_step`` takes their states in."""
        if self._neighbours is None:
            rows: list[list[tuple[int, int, int]]] = [[] for _ in range(self.AGENTS)]
            for e, (a, b) in enumerate(self.EDGE_LIST.tolist()):
                rows[a].append((b, e, 0))
                rows[b].append((a, e, 1))
            self._neighbour_edges = tuple(tuple((e, side) for _, e, side in sorted(r)) for r in rows)
            self._neighbours = tuple(tuple(j for j, _, _ in sorted(r)) for r in rows)
        return self._neighbours

    def agent_step(self, i: int, q_prev_i: ArrayLike, q_i: ArrayLike, q_prev_nb: ArrayLike, q_nb: ArrayLike,
                   u_prev_i: ArrayLike | None = None,
                   u_i: ArrayLike | None = None, *, t: float | None = None) -> tuple[Array, Array, Array, Array, Array]:
        """Agent i's own step (explicit-local schemes): ``q_{k+1,i} = q_{k,i} + B_ii^{-1} (rhs_i
        [+ h (c_plus u_{k-1,i} + c_minus u_{k,i})])`` from its (q_{k-1,i}, q_{k,i}) (DIM,) and its
        neighbours' (len(NEIGHBOURS[i]), DIM), in NEIGHBOURS[i]'s order; returns (q_next,
        dq_{k+1,i}/dq_{k-1,i}, dq_{k+1,i}/dq_{k,i}, per neighbour dq_{k+1,i}/dq_{k-1,j} and
        dq_{k+1,i}/dq_{k,j} (k, DIM, DIM)); ``t`` the time of q."""
        if self.SCHEME != "explicit-local":
            raise ValueError(f"{self.NAME}: agent_step() needs an explicit-local scheme (here {self.SCHEME})")
        if (u_prev_i is not None or u_i is not None) and self.CONTROL is None:
            raise TypeError(f"{self.NAME}: agent_step() got inputs but this stepper has no control inputs")
        tt = self._t(t, "agent_step")
        tk = tt[0] if tt else 0.0
        nbrs = self.NEIGHBOURS[i]
        n, k_nb = self.DIM, len(nbrs)
        qp, qc = np.asarray(q_prev_i, dtype=np.float64).reshape(n), np.asarray(q_i, dtype=np.float64).reshape(n)
        qp_nb = np.asarray(q_prev_nb, dtype=np.float64).reshape(k_nb, n)
        qc_nb = np.asarray(q_nb, dtype=np.float64).reshape(k_nb, n)
        blk = self._blocks
        own_states = {"q_prev": qp, "q": qc, "q_next": qc}
        rhs = blk.agent_kernel("step_rhs", i, own_states, tk)[0]
        b = blk.agent_kernel("jacobian", i, own_states, tk)[0].reshape(n, n)
        d_prev = blk.agent_kernel("dr_dqprev", i, own_states, tk)[0].reshape(n, n)
        d_cur = blk.agent_kernel("dr_dq", i, own_states, tk)[0].reshape(n, n)
        d_prev_nb, d_nb = np.zeros((k_nb, n, n)), np.zeros((k_nb, n, n))
        for k, (e, side) in enumerate(self._neighbour_edges[i]):
            # the edge's ends in its own order: (this agent, neighbour) or the reverse
            ends_p = (qp, qp_nb[k]) if side == 0 else (qp_nb[k], qp)
            ends_c = (qc, qc_nb[k]) if side == 0 else (qc_nb[k], qc)
            ends = {"q_prev": ends_p, "q": ends_c, "q_next": ends_c}
            own, other = (0, 1) if side == 0 else (3, 2)  # blocks ii, ij or jj, ji
            part = blk.edge_kernel("step_rhs", e, ends, tk)
            if part is not None:
                rhs = rhs + part[side]
            part = blk.edge_kernel("jacobian", e, ends, tk)
            if part is not None:
                b = b + part[own].reshape(n, n)
            part = blk.edge_kernel("dr_dqprev", e, ends, tk)
            if part is not None:
                d_prev = d_prev + part[own].reshape(n, n)
                d_prev_nb[k] = part[other].reshape(n, n)
            part = blk.edge_kernel("dr_dq", e, ends, tk)
            if part is not None:
                d_cur = d_cur + part[own].reshape(n, n)
                d_nb[k] = part[other].reshape(n, n)
        if u_prev_i is not None or u_i is not None:
            assert self.C_PLUS is not None and self.C_MINUS is not None
            zero = np.zeros(n)
            up = zero if u_prev_i is None else np.asarray(u_prev_i, dtype=np.float64).reshape(n)
            uc = zero if u_i is None else np.asarray(u_i, dtype=np.float64).reshape(n)
            rhs = rhs + self.STEP * (self.C_PLUS * up + self.C_MINUS * uc)
        inv = np.linalg.inv(b)
        out = (qc + inv @ rhs, inv @ d_prev, inv @ d_cur, inv @ d_prev_nb, inv @ d_nb)
        return tuple(self._checked(np.asarray(x, dtype=np.float64), "agent_step") for x in out)  # type: ignore[return-value]
