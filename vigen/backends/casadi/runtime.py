"""Run a stepper folder on CasADi: the whole formation as ``casadi.Function`` objects.

``load_casadi(folder, manifest)`` reads the folder's ``spec.yaml``, derives the scheme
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
  ``(q, q_next) -> p^-(q_k, q_{k+1})``; ``energy_function``: ``(q, q_next) -> E_k``
  (``s`` values: the energy that ``energy`` reports, per ``discretization.energy``).

The numpy-level API is the one of the generated Python module (docs/contract.md): ``AGENTS,
DIM, STEP, start, step, simulate, momentum, energy`` (plus ``residual``,
``energy_discrete``, ``energy_paper``), arrays of shape ``(AGENTS, DIM)``. A non-finite
state or a Newton solve that fails raises :class:`vigen.errors.StepFailure` with
``step``, ``iterations`` and ``residual`` (``max|p^-(q, x) - p|`` at the last iterate);
after ``simulate`` it also carries the ``trajectory`` computed before the failure.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, UserError, VigenError
from ...plan import Plan, current_values, make_plan, runtime_kinds, with_values
from ..python.numerics import batch_samples, check_params
from .sx import KernelFunctions, apply_factor, kernel_functions

Array = NDArray[np.float64]

def _which(k: int) -> str:
    """The state being computed, as the other backends name it (``k = -1``: one ``step()``)."""
    return f"q_{k}" if k >= 0 else "q_{k+1} in step()"


class _Assembler:
    """Sums the agent and edge blocks of plan kernels over the graph, symbolically (SX)."""

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.s, self.n = plan.agents, plan.dim
        self.edges = plan.edges
        self.agent_par = [ca.DM(list(plan.agent_params.row(i))) for i in range(self.s)]
        self.edge_par = ([ca.DM(list(plan.edge_params.row(e))) for e in range(len(self.edges))]
                         if len(plan.edge_params) else None)

    def rows(self, x: ca.SX, i: int) -> ca.SX:
        return x[i * self.n:(i + 1) * self.n]

    def assemble(self, kf: KernelFunctions, states: dict[str, ca.SX]) -> list[ca.SX]:
        """Per-agent sums ``agent_i + sum over edges touching i`` of a one-tag kernel.

        ``states[role]`` is the flat formation state of that role (``s*n`` values).
        """
        kernel = kf.kernel
        out: list[ca.SX] = []
        for i in range(self.s):
            args = [self.rows(states[r], i) for r in kernel.roles]
            out.append(kf.agent.call([*args, self.agent_par[i]])[0])
        if kf.edge is not None:
            for e, (i, j) in enumerate(self.edges):
                eargs: list[ca.SX | ca.DM] = []
                for r in kernel.edge_roles:
                    eargs += [self.rows(states[r], i), self.rows(states[r], j)]
                if self.edge_par is not None:
                    eargs.append(self.edge_par[e])
                ci, cj = kf.edge.call(eargs)
                out[i] = out[i] + ci
                out[j] = out[j] + cj
        return out

    def function(self, name: str, kf: KernelFunctions, roles: Sequence[str]) -> ca.Function:
        """The assembled kernel as an SX function of the flat states ``roles``."""
        states = {r: ca.SX.sym(r, self.s * self.n) for r in roles}
        parts = self.assemble(kf, states)
        return ca.Function(name, [states[r] for r in roles], [ca.vertcat(*parts)], list(roles), ["out"])


def _factor_apply(plan: Plan) -> Callable[[ca.SX], ca.SX]:
    """``rhs -> B^{-1} rhs`` for the constant B of an explicit plan: the plan's sparse
    factor applied by substitution, its numbers folded into the SX graph."""
    f = plan.solve.factor
    assert f is not None

    def apply(rhs: ca.SX) -> ca.SX:
        return ca.vertcat(*apply_factor(f, [rhs[k] for k in range(rhs.numel())], plan.solve.width))

    return apply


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

        self.p_minus_function = asm.function("p_minus", kfun("p_minus"), ("q", "q_next"))
        self.momentum_function = asm.function("p_plus", kfun("p_plus"), ("q_prev", "q"))
        self.residual_function = asm.function("residual", kfun("residual"), ("q_prev", "q", "q_next"))
        self.p_initial_function = asm.function("p_initial", kfun("p_initial"), ("q", "v0"))
        self.energy_discrete_function = asm.function("energy_discrete", kfun("energy"), ("q", "q_next"))
        self.energy_paper_function = asm.function("energy_paper", kfun("energy_paper"), ("q", "q_next"))
        self.energy_function = (self.energy_paper_function if energy_kind == "paper"
                                else self.energy_discrete_function)

        qp, qc = ca.SX.sym("q_prev", size), ca.SX.sym("q", size)
        q0, v0 = ca.SX.sym("q0", size), ca.SX.sym("v0", size)
        self._rootfinder: ca.Function | None = None
        self._rootfinder_soft: ca.Function | None = None
        self._unknown: ca.Function | None = None
        if plan.explicit:
            solve = _factor_apply(plan)
            rhs = ca.vertcat(*asm.assemble(kfun("step_rhs"), {"q_prev": qp, "q": qc}))
            self.step_function = ca.Function("step", [qp, qc], [qc + solve(rhs)], ["q_prev", "q"], ["q_next"])
            if start == "legendre":
                p0 = self.p_initial_function(q0, v0)
                srhs = ca.vertcat(*asm.assemble(kfun("start_rhs"), {"q": q0}))
                q1 = q0 + solve(p0 + srhs)
            else:
                q1 = q0 + self.STEP * v0
            self.start_function = ca.Function("start", [q0, v0], [q1], ["q0", "v0"], ["q1"])
        else:
            # Unknown: the scaled correction y = (x - guess)/(1 + max|q|) of the initial
            # guess, so that abstolStep on y is the relative test |dx| <= tol (1 + max|q|).
            y, q, p = ca.SX.sym("y", size), ca.SX.sym("q", size), ca.SX.sym("p", size)
            guess_sx = ca.SX.sym("guess", size)
            x = guess_sx + (1 + ca.mmax(ca.fabs(q))) * y
            g = (self.p_minus_function(q, x) - p) / (1 + ca.mmax(ca.fabs(p)))
            residual = ca.Function("newton_residual", [y, q, p, guess_sx], [g], ["y", "q", "p", "guess"], ["g"])
            unknown = ca.Function("newton_unknown", [y, q, guess_sx], [x], ["y", "q", "guess"], ["x"])
            self._unknown = unknown
            xq, xx = ca.SX.sym("q", size), ca.SX.sym("x", size)
            self._p_minus_jacobian = ca.Function("p_minus_jacobian", [xq, xx],
                                                 [ca.jacobian(self.p_minus_function(xq, xx), xx)])
            opts = {"abstol": self.NEWTON_TOLERANCE, "abstolStep": self.NEWTON_TOLERANCE,
                    "max_iter": self.NEWTON_MAX_ITERATIONS}
            self._rootfinder = ca.rootfinder("newton", "newton", residual, opts | {"error_on_fail": True})
            # Same solver without the error, only to report the last iterate after a failure.
            self._rootfinder_soft = ca.rootfinder("newton_soft", "newton", residual,
                                                  opts | {"error_on_fail": False})
            rf = self._rootfinder

            def solve_mx(guess: ca.MX, q_mx: ca.MX, p_mx: ca.MX) -> ca.MX:
                return unknown(rf(ca.MX.zeros(size), q_mx, p_mx, guess), q_mx, guess)

            mqp, mqc = ca.MX.sym("q_prev", size), ca.MX.sym("q", size)
            mp = self.momentum_function(mqp, mqc)
            self.step_function = ca.Function("step", [mqp, mqc], [solve_mx(2 * mqc - mqp, mqc, mp)],
                                             ["q_prev", "q"], ["q_next"])
            mq0, mv0 = ca.MX.sym("q0", size), ca.MX.sym("v0", size)
            guess = mq0 + self.STEP * mv0
            mq1 = (solve_mx(guess, mq0, self.p_initial_function(mq0, mv0)) if start == "legendre"
                   else guess)
            self.start_function = ca.Function("start", [mq0, mv0], [mq1], ["q0", "v0"], ["q1"])
        del qp, qc, q0, v0
        pair = ca.MX.sym("pair", 2 * size)
        mnext = self.step_function(pair[:size], pair[size:])
        self._pair_step = ca.Function("step_pair", [pair], [ca.vertcat(pair[size:], mnext)], ["pair"], ["pair_next"])

    def at_step(self, step: float, start: str = "legendre") -> CasadiStepper:
        """The same scheme planned at another step (and start): for convergence studies."""
        from dataclasses import replace

        from ...spec_model import Start

        if self.spec is None or self.scheme is None:
            raise VigenError("at_step needs a stepper made by load_casadi")
        d = self.spec.discretization
        spec = replace(self.spec, discretization=replace(d, step=float(step), start=Start(start)))
        other = CasadiStepper(make_plan(spec, self.scheme), self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS)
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
        other = CasadiStepper(plan, self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS)
        other.spec, other.scheme = self.spec, self.scheme
        return other

    # -------------------------------------------------------------- CasADi forms

    def simulate_function(self, steps: int) -> ca.Function:
        """``(q0, v0) -> traj``, shape ``(s*n, steps + 1)``: columns ``q_0 .. q_steps``,
        with ``Function.mapaccum`` over the step (``steps >= 0``)."""
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        size = self.AGENTS * self.DIM
        q0, v0 = ca.MX.sym("q0", size), ca.MX.sym("v0", size)
        cols = [q0]
        if steps >= 1:
            q1 = self.start_function(q0, v0)
            cols.append(q1)
        if steps >= 2:
            acc = self._pair_step.mapaccum("simulate_steps", steps - 1)
            pairs = acc(ca.vertcat(q0, q1))
            cols.append(pairs[size:, :])
        return ca.Function(f"simulate_{steps}", [q0, v0], [ca.horzcat(*cols)], ["q0", "v0"], ["traj"])

    # -------------------------------------------------------------- numpy API

    def _state(self, x: ArrayLike, what: str) -> Array:
        a = np.asarray(x, dtype=np.float64)
        if a.shape != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape ({self.AGENTS}, {self.DIM}), got {a.shape}")
        return a

    def _vec(self, f: ca.Function, *args: Array) -> Array:
        out = f(*[a.reshape(-1) for a in args])
        return np.asarray(out, dtype=np.float64).reshape(self.AGENTS, -1)

    def _solve(self, guess: Array, q: Array, p: Array, k: int) -> Array:
        """Newton on ``p^-(q, x) = p`` (implicit schemes), failures as StepFailure."""
        assert self._rootfinder is not None and self._rootfinder_soft is not None and self._unknown is not None
        g0, qf, pf = guess.reshape(-1), q.reshape(-1), p.reshape(-1)
        args = (np.zeros_like(g0), qf, pf, g0)
        try:
            y = self._rootfinder(*args)
        except RuntimeError as exc:
            iterations = int(self._rootfinder.stats().get("iter_count", self.NEWTON_MAX_ITERATIONS))
            residual = float("nan")
            try:
                last = self._unknown(self._rootfinder_soft(*args), qf, g0)
                gap = np.asarray(self.p_minus_function(qf, last), dtype=np.float64).reshape(-1)
                residual = float(np.max(np.abs(gap - pf)))
            except RuntimeError:
                pass
            status = self._rootfinder.stats().get("return_status", "failed")
            raise StepFailure(f"{self.NAME}: Newton did not converge computing {_which(k)} ({status}, "
                              f"{iterations} iterations, residual {residual:.3e})",
                              step=k, iterations=iterations, residual=residual) from exc
        x = np.asarray(self._unknown(y, qf, g0), dtype=np.float64).reshape(-1)
        # CasADi's Newton stops on its step test without taking that last step, and it can
        # stop "converged" on NaN Jacobians (it only warns). Finish with at most three Newton
        # steps under the other backends' stopping rule, and accept x only if it solves the
        # equation: max|p^- - p| <= tol (1 + max|p|), or the last update was below tol.
        tol = self.NEWTON_TOLERANCE
        scale = 1.0 + float(np.max(np.abs(pf))) if pf.size else 1.0
        residual = float("nan")
        small_step = False
        for _ in range(3):
            gap = np.asarray(self.p_minus_function(qf, x), dtype=np.float64).reshape(-1) - pf
            residual = float(np.max(np.abs(gap))) if gap.size else 0.0
            if not np.isfinite(residual) or residual <= tol * scale:
                break
            try:
                dx = np.linalg.solve(np.asarray(self._p_minus_jacobian(qf, x), dtype=np.float64), -gap)
            except np.linalg.LinAlgError:
                break
            x = x + dx
            small_step = float(np.max(np.abs(dx))) <= tol * (1.0 + float(np.max(np.abs(x))))
            if small_step:
                gap = np.asarray(self.p_minus_function(qf, x), dtype=np.float64).reshape(-1) - pf
                residual = float(np.max(np.abs(gap))) if gap.size else 0.0
                break
        converged = residual <= tol * scale or (small_step and residual <= 1e3 * tol * scale)
        if not (np.all(np.isfinite(x)) and converged):
            raise StepFailure(f"{self.NAME}: Newton did not converge computing {_which(k)} "
                              f"(residual {residual:.3e})", step=k, residual=residual)
        return x.reshape(self.AGENTS, self.DIM)

    def _finite(self, x: Array, k: int) -> Array:
        if not np.all(np.isfinite(x)):
            raise StepFailure(f"{self.NAME}: non-finite state at {_which(k)}", step=k)
        return x

    def _begin(self, q0: Array, v0: Array) -> Array:
        if self._rootfinder is None or self.START != "legendre":
            return self._vec(self.start_function, q0, v0)
        p0 = self._vec(self.p_initial_function, q0, v0)
        return self._solve(q0 + self.STEP * v0, q0, p0, 1)

    def _advance(self, q_prev: Array, q: Array, k: int) -> Array:
        if self._rootfinder is None:
            return self._vec(self.step_function, q_prev, q)
        return self._solve(2.0 * q - q_prev, q, self._vec(self.momentum_function, q_prev, q), k)

    def start(self, q0: ArrayLike, v0: ArrayLike) -> Array:
        """q_1 from the initial positions q_0 and velocities v_0."""
        return self._finite(self._begin(self._state(q0, "q0"), self._state(v0, "v0")), 1)

    def step(self, q_prev: ArrayLike, q: ArrayLike) -> Array:
        """q_{k+1} from (q_{k-1}, q_k): one forced discrete Euler-Lagrange step."""
        return self._finite(self._advance(self._state(q_prev, "q_prev"), self._state(q, "q"), -1), -1)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int) -> Array:
        """Trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM).

        On failure raises StepFailure naming the step; its ``trajectory`` attribute holds
        the states computed before it.
        """
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        traj = np.empty((steps + 1, self.AGENTS, self.DIM))
        traj[0] = self._state(q0, "q0")
        k = 1
        try:
            if steps >= 1:
                traj[1] = self._finite(self._begin(traj[0], self._state(v0, "v0")), 1)
            for k in range(2, steps + 1):
                traj[k] = self._finite(self._advance(traj[k - 2], traj[k - 1], k), k)
        except StepFailure as failure:
            failure.trajectory = traj[:k].copy()  # type: ignore[attr-defined]
            raise
        return traj

    def simulate_batch(self, q0s: ArrayLike, v0s: ArrayLike, steps: int,
                       params: dict[str, Any] | None = None) -> Array:
        """q_steps of each run from (q0s[b], v0s[b]), shape (count, AGENTS, DIM); a failure
        raises StepFailure with ``batch_index`` the failing run. ``params`` maps run-time
        names to values with a leading batch axis: run b uses ``params[name][b]``."""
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
                out[k] = runner.simulate(a[k], b[k], steps)[-1]
            except StepFailure as failure:
                failure.args = (f"{failure.args[0]} (run {k} of the batch)",)
                failure.batch_index = k  # type: ignore[attr-defined]
                raise
        return out

    def momentum(self, q_prev: ArrayLike, q: ArrayLike) -> Array:
        """p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k) per agent, shape (AGENTS, DIM)."""
        return self._vec(self.momentum_function, self._state(q_prev, "q_prev"), self._state(q, "q"))

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike) -> Array:
        """The forced DEL residual per agent; zero along a computed trajectory."""
        return self._vec(self.residual_function, self._state(q_prev, "q_prev"), self._state(q, "q"),
                         self._state(q_next, "q_next"))

    def energy_discrete(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """Discrete energy per agent (docs/math.md section 5), shape (AGENTS,)."""
        return self._vec(self.energy_discrete_function, self._state(q, "q"), self._state(q_next, "q_next"))[:, 0]

    def energy_paper(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """The paper's printed discrete energy per agent, h (T_i + sum_j V_ij), shape (AGENTS,)."""
        return self._vec(self.energy_paper_function, self._state(q, "q"), self._state(q_next, "q_next"))[:, 0]

    def energy(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """The energy ``discretization.energy`` selects, per agent, shape (AGENTS,)."""
        return self._vec(self.energy_function, self._state(q, "q"), self._state(q_next, "q_next"))[:, 0]


def load_casadi(folder: str | Path, manifest: dict[str, Any]) -> CasadiStepper:
    """The stepper of ``folder`` on CasADi, planned again from the folder's ``spec.yaml``."""
    from ...scheme import scheme_for
    from ...spec import parse_spec_text

    folder = Path(folder)
    path = folder / "spec.yaml"
    if not path.is_file():
        raise VigenError(f"{folder}: no spec.yaml to derive the CasADi stepper from")
    spec = parse_spec_text(path.read_text(encoding="utf-8"), str(path))
    scheme = scheme_for(spec)
    said = manifest.get("scheme")
    if said is not None and scheme.scheme_class.value != said:
        raise VigenError(f"{folder}: manifest says {said!r} but spec.yaml derives "
                         f"{scheme.scheme_class.value!r}; rebuild the folder")
    d = spec.discretization
    stepper = CasadiStepper(make_plan(spec, scheme), float(d.newton.tolerance), int(d.newton.max_iterations))
    stepper.spec, stepper.scheme = spec, scheme  # to plan the same scheme at another step
    return stepper
