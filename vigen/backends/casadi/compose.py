"""The composed stepper on CasADi: symmetric composition of the base scheme (docs/math.md section 12).

A plan with ``plan.composition`` holds the BASE scheme's kernels with the step a run-time
column (``plan.runtime_step``). One composed step from ``(x, p)`` at time t runs the base in
momentum form s times: stage i, at the fraction ``gamma_i`` of the step, solves
``p^-(x, x'; gamma_i h) = p`` with the tables of its fraction at ``t + c_i h`` (explicit: the
increment ``x' = x + B_g^{-1} (p + start_rhs(x))`` with B's factor at ``gamma_i h``, folded
in as numbers; implicit: CasADi's Newton from ``x + gamma_i h v``), then
``p <- p + (p^+ - p^-)(x, x'; gamma_i h)`` (the plan's ``p_jump`` kernel, at ``t + c_i h``;
a plan without it: ``p <- p^+(x, x'; gamma_i h)`` at ``t + c_{i+1} h``). This is what the Python module does
(``templates/python/composed.py.jinja``, ``vigen/backends/python/compose.py``), in the
same order.

The CasADi forms (attributes of :class:`ComposedCasadiStepper`, flat ``s*n`` columns,
agent-major; a time-dependent model's take ``t`` last, as the base forms do):

- ``start_function``: ``(q0, v0[, t]) -> q1``, one composed step from ``(q_0, p_0)``,
  ``p_0 = dL/dv(q_0, v_0)``;
- ``simulate_function(steps)``: ``(q0, v0[, t0]) -> traj`` ``(s*n, steps + 1)``, the
  composed map on ``(q, p)`` repeated by ``Function.mapaccum`` (step k from ``t0 + (k-1) h``);
- ``momenta_function``: ``(q_prev, q[, t]) -> (p_a, p_b)``, t the time of q, the composed map's two
  Legendre transforms (section 12.3): ``Psi_h(q_prev, p_a) = (q, p_b)``. ``p_a`` is found by
  ``casadi.rootfinder('newton')`` on the landing gap ``(x(q_prev, p_a) - q) / (1 + max|q|)``
  with ``p_a = target + (1 + max|target|) y`` from ``y = 0``, ``target = p^-(q_prev, q; h)``
  (the base's p^- over the whole step, the module's first iterate), the Jacobian by AD through
  the composed map; then :data:`POLISH` updates of the module's iteration bring p_a to
  round-off. Built on first use, as are the forms below that need it;
- ``step_function``: ``(q_prev, q[, t]) -> q_next``, the composed step from ``(q, p_b)``;
- ``momentum_function``: ``(q_prev, q[, t]) -> p_b``; ``p_minus_function``: ``(q, q_next[, t])
  -> p_a``, the composed map's p^- (so that ``p_minus_function(q0, q1) = p_0`` is its start);
  ``residual_function``: ``(q_prev, q, q_next[, t]) -> p_b(q_prev, q) - p_a(q, q_next)``;
- ``p_initial_function``, ``energy_function``, ``energy_discrete_function``,
  ``energy_paper_function``: the base's, over the whole step.

All of them are differentiable (``ca.jacobian`` of ``step_function`` is the composed step's
derivative: AD through the stages and, by the implicit function theorem, through the
rootfinders). The numpy-level methods run the module's algorithm (the contracting
iteration for p_a, section 12.3) on the same stage maps, with its failures
(:class:`~vigen.errors.StepFailure` on a non-finite state or a momentum solve that does not
converge). The derivative methods of section 9 (``jacobian``, ``start_jacobian``,
``jacobian_params``, ``jacobian_blocks``, ``agent_step``, ``jacobian_function``) raise
``ValueError`` with :data:`DERIVATIVES_SKIPPED`.

A Galerkin spec (``discretization.lagrangian: {galerkin: ..., degree: r}``, docs/math.md
section 13) loads as :class:`GalerkinCasadiStepper`: the same layer with one stage at h
(``plan.stages``) over the augmented formation, agent i's state ``z = (Q_1, ..., Q_{r-1}, q)``
(``plan.dim = r n`` coordinates, the node last). Every public function and form takes and
returns the nodes (``DIM = n``; flat forms ``s*n``), as the Python module does
(``_node``, ``_embed``, ``_chord``, ``_guess`` of ``templates/python/composed.py.jinja``): the
map carries ``(z, p, v)``, p augmented (its inner rows zero), v the nodes' velocity; the
momentum iteration's ``p^-`` over the whole step is the augmented ``p^-`` on the chord (the
inner points on the straight line between the nodes), its node rows; ``p_initial`` and the
energies are the augmented kernels on embedded nodes (the inner points 0: they read only the
nodes).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NoReturn

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, UserError
from ...plan import Plan, with_values
from .runtime import CasadiStepper, NewtonSolve, _Assembler, _factor_apply, _which
from .sx import KernelFunctions, kernel_functions

Array = NDArray[np.float64]

DERIVATIVES_SKIPPED = ("a composed stepper: the derivatives of the composed map are not generated "
                       "(docs/math.md section 12)")
"""Why a composed stepper has no section-9 derivatives (the Python module's words)."""

GALERKIN_SKIPPED = ("a Galerkin stepper: the derivatives of its step are not generated "
                    "(docs/math.md section 13)")
"""Why a Galerkin stepper has none (the Python module's words)."""


POLISH = 2
"""Updates of the module's iteration after the forms' Newton solve for p_a: Newton stops on
the landing gap, at most the tolerance relative to the positions, which is a momentum error of
up to ``m/h`` times that; each update multiplies it by O(h^2)."""


class _Stage:
    """The base scheme at one fraction of the step: its plan at ``h = g STEP`` (tables and,
    for explicit schemes, B's factor at that step), ``p^-`` and ``p^+`` over the formation,
    and its solve of ``p^-(x, x') = p``."""

    def __init__(self, plan: Plan, kernels: dict[str, KernelFunctions], tolerance: float,
                 max_iterations: int) -> None:
        self.plan = plan
        self.h = float(plan.step)
        self.asm = _Assembler(plan)
        self.kernels = kernels
        self.p_minus = self.asm.function("p_minus", kernels["p_minus"], ("q", "q_next"))
        self.p_plus = self.asm.function("p_plus", kernels["p_plus"], ("q_prev", "q"))
        self.p_jump: ca.Function | None = (self.asm.function("p_jump", kernels["p_jump"], ("q", "q_next"))
                                           if "p_jump" in kernels else None)
        self.newton: NewtonSolve | None = None
        if plan.explicit:
            self.apply = _factor_apply(plan)
        else:
            self.newton = NewtonSolve(plan.name, plan.agents, plan.dim, self.p_minus, plan.time is not None,
                                      tolerance, max_iterations)

    def advance(self, x: Any, x_next: Any, p: Any, t_start: Sequence[Any], t_end: Sequence[Any]) -> Any:
        """The momentum after the stage: ``p + (p^+ - p^-)(x, x')`` with the tables of the stage's
        start where the plan has the ``p_jump`` kernel (no ``(x' - x)/h`` in it, so round-off in
        x' is not amplified by 1/h), else ``p^+(x, x')`` with those of its end (symbolic)."""
        if self.p_jump is not None:
            return p + self.p_jump(x, x_next, *t_start)
        return self.p_plus(x, x_next, *t_end)

    def increment(self, x: ca.SX, p: ca.SX, t: Sequence[ca.SX]) -> ca.SX:
        """x' with p^-(x, x') = p (explicit schemes): ``x + B^{-1} (p + start_rhs(x))``."""
        rhs = ca.vertcat(*self.asm.assemble(self.kernels["start_rhs"], {"q": x}, *t))
        return x + self.apply(p + rhs)


class ComposedCasadiStepper(CasadiStepper):
    """A composed stepper's protocol and CasADi forms (module docstring).

    It shares the base class's parameter handling (``PARAMS``, ``params``, ``with_params``
    rebuilds every fraction's tables at the new values), ``simulate_batch``, the energies and
    the input checks; the stepping methods and forms are the composed map's. It does not run
    the base class's ``__init__`` (whose step functions are the base scheme's): it sets what
    those shared methods read.

    The stepper's own state per agent has ``_width`` coordinates; the public states (``DIM``)
    are its nodes. For a composition the two are the same and the layout hooks below
    (``_node``, ``_embed``, ``_chord``, ``_guess`` and their symbolic ``*_s`` forms, ``_on_nodes``)
    are identities; :class:`GalerkinCasadiStepper` overrides them with the augmented layout.
    """

    _SKIPPED: str = DERIVATIVES_SKIPPED
    """The words of ``DERIVATIVES_SKIPPED`` (the Python module's)."""
    COMPOSITION_COEFFICIENTS: tuple[float, ...]
    """gamma_1 .. gamma_s: stage i advances gamma_i STEP (palindromic, summing to 1); a composition's only."""
    BASE_ORDER: int
    """The base scheme's order, 2 (a composition's only)."""

    def __init__(self, plan: Plan, tolerance: float, max_iterations: int) -> None:
        if not plan.layered:
            raise ValueError(f"{plan.name}: neither a composed nor a Galerkin plan")
        comp = plan.stages  # the composition, or a Galerkin stepper's one stage at h
        self.plan = plan
        self.spec: Any = None
        self.scheme: Any = None
        name = plan.name
        self.NAME = name
        self.AGENTS, self.DIM, self.EDGES = plan.agents, plan.public_dim, len(plan.edges)
        self._width = plan.dim
        """Coordinates per agent of the stepper's own state (a Galerkin stepper's r n; else DIM)."""
        self.STEP = float(plan.step)
        self.SCHEME = plan.scheme_class
        """The class of each stage's solve (the base scheme's)."""
        self.ORDER = plan.order
        """The composed order (a Galerkin stepper's 2r)."""
        self.COMPOSITION: str | None = None
        if plan.composition is not None:
            self.BASE_ORDER = 2
            self.COMPOSITION = comp.name
            self.COMPOSITION_COEFFICIENTS = tuple(comp.gammas)
        self.START, self.ENERGY = plan.start, plan.energy
        self.NEWTON_TOLERANCE = float(tolerance)
        self.NEWTON_MAX_ITERATIONS = int(max_iterations)
        self.TIME_DEPENDENT = plan.time is not None
        self.LEADERS: tuple[int, ...] = tuple(int(i) for i in plan.leaders)
        self.CONTROL: str | None = None
        self.C_MINUS: float | None = None
        self.C_PLUS: float | None = None
        self.DERIVATIVES = False
        self.DERIVATIVES_SKIPPED: str | None = self._SKIPPED
        self.EDGE_LIST: NDArray[np.int64] = np.array(plan.edges, dtype=np.int64).reshape(len(plan.edges), 2)
        self._neighbours: tuple[tuple[int, ...], ...] | None = None
        self._neighbour_edges: tuple[tuple[tuple[int, int], ...], ...] = ()
        if plan.control is not None or plan.leaders:
            raise ValueError(f"{name}: a composed stepper takes no control inputs and no prescribed agents")
        size = self.AGENTS * self._width  # the map's x and p
        nodes = self.AGENTS * self.DIM    # the public states, and the velocity v the map carries
        h = self.STEP
        timed = self.TIME_DEPENDENT

        # The kernels read every value (the step included) from the parameter rows, so one
        # translation serves every fraction; each stage assembles them with its own rows.
        wanted = ["p_minus", "p_plus", "p_initial", "energy", "energy_paper", *(["start_rhs"] if plan.explicit else []),
                  *(["p_jump"] if "p_jump" in plan.kernels else [])]
        kernels = {k: kernel_functions(plan, plan.kernels[k], h, prefix=f"{name}_") for k in wanted}
        self._sizes = tuple(float(g) for g in comp.sizes)
        self._stage_index = tuple(int(j) for j in comp.stage_size)
        self._offsets = tuple(float(c) for c in comp.offsets)
        self._full = int(comp.full)
        stages: list[_Stage] = []
        for g in self._sizes:
            try:
                stage_plan = with_values(plan, {"h": g * h})
            except UserError as exc:
                raise ValueError(f"{name}: B cannot be factored at the stage step {g * h!r}: {exc}") from None
            stages.append(_Stage(stage_plan, kernels, tolerance, max_iterations))
        self._stages = tuple(stages)
        whole = _Assembler(plan)
        self._p_initial: ca.Function = whole.function("p_initial", kernels["p_initial"], ("q", "v0"))
        """p_0 over the stepper's own states (a Galerkin stepper's: augmented, inner rows 0)."""
        self.p_initial_function: ca.Function = self._on_nodes(self._p_initial, ("q", "v0"), nodes_out=True)
        self.energy_discrete_function: ca.Function = self._on_nodes(
            whole.function("energy_discrete", kernels["energy"], ("q", "q_next")), ("q", "q_next"))
        self.energy_paper_function: ca.Function = self._on_nodes(
            whole.function("energy_paper", kernels["energy_paper"], ("q", "q_next")), ("q", "q_next"))
        self.energy_function: ca.Function = (self.energy_paper_function if plan.energy == "paper"
                                             else self.energy_discrete_function)
        self._p_minus_full = self._stages[self._full].p_minus
        """The base's p^- over the whole step (the iteration's target, section 12.3; a Galerkin
        stepper's is read on the chord, :meth:`_target`)."""

        # ---- the composed map (x, p, v[, t]) -> (x', p', v'), and per stage for the checks
        # SX for explicit bases (the increments inline), MX around the stages' rootfinders
        sym: Any = ca.SX.sym if plan.explicit else ca.MX.sym
        x0, p0, v0 = sym("x", size), sym("p", size), sym("v", nodes)
        tt: list[Any] = [sym("t")] if timed else []
        x, p, v = x0, p0, v0
        xs: list[Any] = []
        ps: list[Any] = []
        for i, j in enumerate(self._stage_index):
            stage = self._stages[j]
            g = self._offsets[i + 1] - self._offsets[i]
            ta = [tt[0] + self._offsets[i] * h] if timed else []
            tb = [tt[0] + self._offsets[i + 1] * h] if timed else []
            x_next: Any
            if stage.newton is None:
                x_next = stage.increment(x, p, ta)
            else:
                x_next = stage.newton.symbolic(self._guess_s(x, g * h * v), x, p, ta, polish=True)
            p = stage.advance(x, x_next, p, ta, tb)
            v = (self._node_s(x_next) - self._node_s(x)) / (g * h)
            x = x_next
            xs.append(x)
            ps.append(p)
        t_names = ["t"] if timed else []
        self._map = ca.Function("composed_map", [x0, p0, v0, *tt], [x, p, v],
                                ["x", "p", "v", *t_names], ["x_next", "p_next", "v_next"])
        self._stage_states: ca.Function | None = None
        if plan.explicit:
            # every stage's (x, p) in one call: the numpy methods check them in order
            self._stage_states = ca.Function("composed_stages", [x0, p0, *tt], [ca.horzcat(*xs), ca.horzcat(*ps)],
                                             ["x", "p", *t_names], ["xs", "ps"])

        self._sym: Any = sym
        self._forms: dict[str, ca.Function] | None = None
        """The forms around the momentum solve, built on first use (:meth:`_momentum_forms`)."""

        # ---- the forms that need no momentum solve
        t_q = [ca.MX.sym("t")] if timed else []
        mq0, mv0 = ca.MX.sym("q0", nodes), ca.MX.sym("v0", nodes)
        mz0 = self._embed_s(mq0)
        q1 = self._node_s(self._map(mz0, self._p_initial(mz0, self._embed_s(mv0), *t_q), mv0, *t_q)[0])
        self.start_function: ca.Function = ca.Function("start", [mq0, mv0, *t_q], [q1],
                                                       ["q0", "v0", *t_names], ["q1"])
        # (x; p; v) -> the same after one composed step from time t: simulate's accumulator
        state = ca.MX.sym("state", 2 * size + nodes)
        nxt = self._map(state[:size], state[size:2 * size], state[2 * size:], *t_q)
        self._state_step = ca.Function("composed_state", [state, *t_q], [ca.vertcat(*nxt)],
                                       ["state", *t_names], ["state_next"])

    def at_step(self, step: float, start: str = "legendre") -> CasadiStepper:
        """The same composition planned at another step (the Legendre start only: the composed
        map carries the momentum from p_0 = dL/dv)."""
        if start != "legendre":
            raise ValueError(f"{self.NAME}: a composed stepper starts from the Legendre transform, not {start!r}")
        return super().at_step(step, start)

    # -------------------------------------------------------------- the layout hooks
    # A composition's own state is the public one: identities (the Python module's _node,
    # _embed, _chord, _guess of a composed module). Numpy arrays (AGENTS, width) here, flat
    # agent-major columns (SX or MX) in the symbolic forms.

    def _node(self, x: Array) -> Array:
        """The nodes (public states) of the stepper's own states."""
        return x

    def _embed(self, q: Array) -> Array:
        """A state of the stepper with nodes q."""
        return q

    def _chord(self, q: Array, q_next: Array) -> Array:
        """The state at the end of the whole step from q to q_next that the momentum iteration's
        p^- reads (a composition's: q_next)."""
        return q_next

    def _guess(self, x: Array, dx: Array) -> Array:
        """The initial guess of an implicit stage from x, the nodes moving by dx."""
        return x + dx

    def _node_s(self, x: Any) -> Any:
        return x

    def _embed_s(self, q: Any) -> Any:
        return q

    def _chord_s(self, q: Any, q_next: Any) -> Any:
        return q_next

    def _guess_s(self, x: Any, dx: Any) -> Any:
        return x + dx

    def _on_nodes(self, f: ca.Function, roles: Sequence[str], nodes_out: bool = False) -> ca.Function:
        """The public form of ``f`` (of the stepper's own states ``roles``, then ``t``): the same."""
        return f

    def _target_s(self, q_prev: Any, x: Any, t: Sequence[Any]) -> Any:
        """The base's p^- over the whole step from q_prev to the nodes x, its node rows: the
        momentum iteration's preconditioner (section 12.3), symbolic."""
        return self._node_s(self._p_minus_full(self._embed_s(q_prev), self._chord_s(q_prev, x), *t))

    # -------------------------------------------------------------- CasADi forms

    def _momentum_forms(self) -> dict[str, ca.Function]:
        """The forms around the composed map's momentum solve (section 12.3), built once.

        ``p_a`` solves ``x(q_prev, p_a) = q`` by ``rootfinder('newton')`` on the landing gap
        ``G(y) = (x(q_prev, target + c y) - q) / (1 + max|q|)``, ``c = 1 + max|target|``, from
        ``y = 0``, ``target = p^-(q_prev, q; h)`` (the base's p^- over the whole step, the
        module's first iterate; a Galerkin stepper's on the chord, its node rows); the Jacobian
        is CasADi's AD through the composed map. The landing test is relative to the positions,
        which the map's round-off meets at any size of formation. :data:`POLISH` updates of the
        module's iteration then polish p_a (each contracts by O(h^2); their derivative is the
        root's where the gap vanishes). Every input and output is the nodes' (``DIM``)."""
        if self._forms is not None:
            return self._forms
        sym = self._sym
        nodes = self.AGENTS * self.DIM
        h = self.STEP
        timed = self.TIME_DEPENDENT
        t_names = ["t"] if timed else []
        node, embed = self._node_s, self._embed_s

        def arrive(q_prev: Any, p: Any, v: Any, t: Sequence[Any]) -> tuple[Any, Any]:
            """(the nodes, their momentum) after the composed step from (q_prev, p)."""
            out = self._map(embed(q_prev), embed(p), v, *t)
            return node(out[0]), node(out[1])

        y, qp, qc, target, v = (sym(k, nodes) for k in ("y", "q_prev", "q", "target", "v"))
        tt: list[Any] = [sym("t")] if timed else []
        landed = arrive(qp, target + (1 + ca.mmax(ca.fabs(target))) * y, v, tt)[0]
        gap = (landed - qc) / (1 + ca.mmax(ca.fabs(qc)))
        residual = ca.Function("composed_momentum_residual", [y, qp, qc, target, v, *tt], [gap],
                               ["y", "q_prev", "q", "target", "v", *t_names], ["g"])
        opts = {"abstol": self.NEWTON_TOLERANCE, "abstolStep": self.NEWTON_TOLERANCE,
                "max_iter": self.NEWTON_MAX_ITERATIONS, "error_on_fail": True, "show_eval_warnings": False}
        solver = ca.rootfinder("composed_momentum", "newton", residual, opts)
        mqp, mq = ca.MX.sym("q_prev", nodes), ca.MX.sym("q", nodes)
        mt = [ca.MX.sym("t")] if timed else []
        m_target = self._target_s(mqp, mq, mt)
        m_v = (mq - mqp) / h
        m_y = solver(ca.MX.zeros(nodes), mqp, mq, m_target, m_v, *mt)
        m_pa = m_target + (1 + ca.mmax(ca.fabs(m_target))) * m_y
        for _ in range(POLISH):
            m_pa = m_pa + (m_target - self._target_s(mqp, arrive(mqp, m_pa, m_v, mt)[0], mt))
        m_pb = arrive(mqp, m_pa, m_v, mt)[1]
        momenta = ca.Function("composed_momenta", [mqp, mq, *mt], [m_pa, m_pb], ["q_prev", "q", *t_names],
                              ["p_a", "p_b"])
        qp, qc, qn = ca.MX.sym("q_prev", nodes), ca.MX.sym("q", nodes), ca.MX.sym("q_next", nodes)
        t_q = [ca.MX.sym("t")] if timed else []
        t_prev = [t_q[0] - h] if timed else []
        _, p_b = momenta(qp, qc, *t_prev)
        leave, _ = momenta(qc, qn, *t_q)
        # The public form takes t, the time of q, as every form does (docs/contract.md 3.8).
        pq, pc = ca.MX.sym("q_prev", nodes), ca.MX.sym("q", nodes)
        pt = [ca.MX.sym("t")] if timed else []
        pa_pub, pb_pub = momenta(pq, pc, *([pt[0] - h] if timed else []))
        self._forms = {
            "momenta": ca.Function("momenta", [pq, pc, *pt], [pa_pub, pb_pub], ["q_prev", "q", *t_names],
                                   ["p_a", "p_b"]),
            "step": ca.Function("step", [qp, qc, *t_q], [arrive(qc, p_b, (qc - qp) / h, t_q)[0]],
                                ["q_prev", "q", *t_names], ["q_next"]),
            "momentum": ca.Function("p_plus", [qp, qc, *t_q], [p_b], ["q_prev", "q", *t_names], ["out"]),
            "residual": ca.Function("residual", [qp, qc, qn, *t_q], [p_b - leave],
                                    ["q_prev", "q", "q_next", *t_names], ["out"]),
            "p_minus": ca.Function("p_minus", [qc, qn, *t_q], [leave], ["q", "q_next", *t_names], ["out"]),
        }
        return self._forms

    @property
    def momenta_function(self) -> ca.Function:
        """``(q_prev, q[, t]) -> (p_a, p_b)``: the composed map's two Legendre transforms,
        ``Psi_h(q_prev, p_a) = (q, p_b)``, t the time of q as in every form (built on first use)."""
        return self._momentum_forms()["momenta"]

    @property
    def step_function(self) -> ca.Function:  # type: ignore[override]
        """``(q_prev, q[, t]) -> q_next``: the composed step from (q, p_b(q_prev, q))."""
        return self._momentum_forms()["step"]

    @property
    def momentum_function(self) -> ca.Function:  # type: ignore[override]
        """``(q_prev, q[, t]) -> p_b``: the momentum with which the composed map arrives at q."""
        return self._momentum_forms()["momentum"]

    @property
    def residual_function(self) -> ca.Function:  # type: ignore[override]
        """``(q_prev, q, q_next[, t]) -> p_b(q_prev, q) - p_a(q, q_next)``: zero along a trajectory."""
        return self._momentum_forms()["residual"]

    @property
    def p_minus_function(self) -> ca.Function:  # type: ignore[override]
        """``(q, q_next[, t]) -> p_a``: the composed map's p^- (its start solves ``p_a(q_0, q_1) = p_0``)."""
        return self._momentum_forms()["p_minus"]

    def simulate_function(self, steps: int) -> ca.Function:
        """``(q0, v0) -> traj`` (a time-dependent stepper's ``(q0, v0, t0)``), shape
        ``(s*n, steps + 1)``: columns ``q_0 .. q_steps``, the composed map on (q, p) from
        ``p_0 = dL/dv(q_0, v_0)`` repeated with ``Function.mapaccum``, step k (q_k) from time
        ``t0 + (k-1) h``."""
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        size, nodes = self.AGENTS * self._width, self.AGENTS * self.DIM
        q0, v0 = ca.MX.sym("q0", nodes), ca.MX.sym("v0", nodes)
        t0 = [ca.MX.sym("t0")] if self.TIME_DEPENDENT else []
        cols = [q0]
        if steps >= 1:
            z0 = self._embed_s(q0)
            first = ca.vertcat(z0, self._p_initial(z0, self._embed_s(v0), *t0), v0)
            times = [t0[0] + self.STEP * ca.DM(np.arange(steps, dtype=np.float64)).T] if t0 else []
            states = self._state_step.mapaccum("simulate_steps", steps)(first, *times)
            cols.append(self._node_s(states[:size, :]))
        return ca.Function(f"simulate_{steps}", [q0, v0, *t0], [ca.horzcat(*cols)],
                           ["q0", "v0", *(["t0"] if t0 else [])], ["traj"])

    @property
    def jacobian_function(self) -> ca.Function:
        """Not provided for a composed (or Galerkin) stepper: ``ca.jacobian`` of
        :attr:`step_function` differentiates the step itself."""
        raise ValueError(f"{self.NAME}: jacobian_function: {self._SKIPPED}; differentiate "
                         "step_function with CasADi instead")

    # -------------------------------------------------------------- numpy API

    def _composed(self, x: Array, p: Array, v: Array, t: float, k: int) -> tuple[Array, Array, Array]:
        """(x_{k+1}, p_{k+1}, v) from (x_k, p_k) at time t (the stepper's own states; v the
        nodes' velocity): the stages in order, a non-finite state a StepFailure naming the
        stage (the module's compose_advance)."""
        h = self.STEP
        where = f"{self.NAME}: computing {_which(k)}"
        count = len(self._stage_index)

        def at(c: float) -> list[float]:
            return [t + c * h] if self.TIME_DEPENDENT else []

        if self._stage_states is not None:
            out = self._stage_states(x.reshape(-1), p.reshape(-1), *at(0.0))
            xs, ps = (np.asarray(a, dtype=np.float64) for a in out)
            for i in range(count):
                if not (np.all(np.isfinite(xs[:, i])) and np.all(np.isfinite(ps[:, i]))):
                    raise StepFailure(f"{where}: non-finite state in stage {i + 1} of {count}", step=k)
            g = self._offsets[count] - self._offsets[count - 1]
            shape = (self.AGENTS, self._width)
            last = xs[:, -1].reshape(shape)
            before = (xs[:, count - 2] if count > 1 else x.reshape(-1)).reshape(shape)
            return last, ps[:, -1].reshape(shape), (self._node(last) - self._node(before)) / (g * h)
        for i, j in enumerate(self._stage_index):
            stage = self._stages[j]
            assert stage.newton is not None
            g = self._offsets[i + 1] - self._offsets[i]
            x_next = stage.newton.solve(self._guess(x, g * h * v), x, p, k, at(self._offsets[i]))
            if stage.p_jump is not None:  # as _Stage.advance
                p = p + self._vec(stage.p_jump, x, x_next, t=at(self._offsets[i]))
            else:
                p = self._vec(stage.p_plus, x, x_next, t=at(self._offsets[i + 1]))
            v = (self._node(x_next) - self._node(x)) / (g * h)
            x = x_next
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
                raise StepFailure(f"{where}: non-finite state in stage {i + 1} of {count}", step=k)
        return x, p, v

    def _momenta(self, q_prev: Array, q: Array, t_prev: float, k: int, where: str = "") -> tuple[Array, Array]:
        """(p^-, p^+) of the composed map from the nodes q_prev (time t_prev) to q, the stepper's
        own momenta (a Galerkin stepper's: augmented, inner rows 0): the module's contracting
        iteration (compose_momenta, docs/math.md section 12.3) with its stopping rule. It stops
        when the update is at most tol (1 + max|p + dp|) (the update applied and the step run
        once more), or when the landing gap max|x(p) - q| is at most tol (1 + max|q|) and the
        update no longer halves (round-off), returning p as it is; StepFailure after
        ``NEWTON_MAX_ITERATIONS`` updates; ``where`` starts its messages (default: the state k)."""
        h = self.STEP
        tt = [t_prev] if self.TIME_DEPENDENT else []
        where = where or f"{self.NAME}: computing {_which(k)}"
        start = self._embed(q_prev)

        def p_minus_full(x: Array) -> Array:  # the module's _p_minus_full(q_prev, x)
            return self._embed(self._node(self._vec(self._p_minus_full, start, self._chord(q_prev, x), t=tt)))

        def advance(p: Array) -> tuple[Array, Array]:
            x, p_b, _ = self._composed(start, p, v, t_prev, k)
            return self._node(x), p_b

        target = p_minus_full(q)
        p = target.copy()
        v = (q - q_prev) / h
        scale = 1.0 + float(np.max(np.abs(q)))
        size = gap = previous = float("inf")
        tol, cap = self.NEWTON_TOLERANCE, self.NEWTON_MAX_ITERATIONS
        for _ in range(cap):
            x, p_b = advance(p)
            dp = target - p_minus_full(x)
            size = float(np.max(np.abs(dp)))
            gap = float(np.max(np.abs(x - q)))
            if not (np.isfinite(size) and np.isfinite(gap) and np.all(np.isfinite(p_b))):
                raise StepFailure(f"{where}: non-finite state in the composed step's momentum solve", step=k)
            if size <= tol * (1.0 + float(np.max(np.abs(p + dp)))):
                p = p + dp
                _, p_b = advance(p)
                return p, p_b
            if gap <= tol * scale and size >= 0.5 * previous:
                return p, p_b
            p = p + dp
            previous = size
        raise StepFailure(f"{where}: the composed step's momentum did not converge in {cap} "
                          f"iterations (last update {size:.3e}, landing gap {gap:.3e})", step=k, iterations=cap,
                          residual=size)

    def _time(self, t: float | None, method: str) -> float:
        """The time of a call (0.0 for an autonomous stepper, which ignores it)."""
        tt = self._t(t, method)
        return tt[0] if tt else 0.0

    def _no_inputs(self, method: str, **inputs: ArrayLike | None) -> None:
        given = [k for k, v in inputs.items() if v is not None]
        if given:
            raise TypeError(f"{self.NAME}: {method}() got {', '.join(given)} but this stepper has no control inputs")

    def start(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *, t: float = 0.0) -> Array:
        """q_1: one composed step from (q_0, p_0 = dL/dv(q_0, v_0)), at time ``t``."""
        self._no_inputs("start", u=u)
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        when = self._time(t, "start")
        with np.errstate(all="ignore"):
            z0 = self._embed(a)
            p0 = self._vec(self._p_initial, z0, self._embed(b), t=self._t(t, "start"))
            q1, _, _ = self._composed(z0, p0, b, when, 1)
        return self._finite(self._node(q1), 1)

    def step(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
             u: ArrayLike | None = None, *, t: float | None = None) -> Array:
        """q_{k+1} from (q_{k-1}, q_k): the composed step from q_k with the momentum p_k with
        which the composed map arrives from q_{k-1} (``t`` the time of q)."""
        self._no_inputs("step", u_prev=u_prev, u=u)
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time(t, "step")
        h = self.STEP
        with np.errstate(all="ignore"):
            _, p = self._momenta(a, b, when - h, -1)
            q_next, _, _ = self._composed(self._embed(b), p, (b - a) / h, when, -1)
        return self._finite(self._node(q_next), -1)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, u: ArrayLike | None = None, *,
                 t0: float = 0.0) -> Array:
        """Trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM): the composed map on (q, p)
        from time ``t0``. On failure raises StepFailure naming the step; its ``trajectory``
        attribute holds the states computed before it."""
        self._no_inputs("simulate", u=u)
        steps = int(steps)
        if steps < 0:
            raise ValueError("steps must be >= 0")
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        start = self._time(t0, "simulate")
        h = self.STEP
        traj = np.empty((steps + 1, self.AGENTS, self.DIM))
        traj[0] = a
        k = 1
        try:
            with np.errstate(all="ignore"):
                if steps >= 1:
                    x = self._embed(a)
                    p, v = self._vec(self._p_initial, x, self._embed(b), t=self._t(t0, "simulate")), b
                    for k in range(1, steps + 1):
                        x, p, v = self._composed(x, p, v, start + (k - 1) * h, k)
                        traj[k] = self._node(x)
        except StepFailure as failure:
            failure.trajectory = traj[:k].copy()  # type: ignore[attr-defined]
            raise
        return traj

    def momentum(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None, *,
                 t: float | None = None) -> Array:
        """p_k^+ of the composed map: the momentum with which the composed step from q_{k-1}
        arrives at q_k, shape (AGENTS, DIM); ``t`` the time of q."""
        self._no_inputs("momentum", u_prev=u_prev)
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time(t, "momentum")
        with np.errstate(all="ignore"):
            arrive = self._momenta(a, b, when - self.STEP, -1, f"{self.NAME}: momentum()")[1]
            return self._checked(self._node(arrive), "momentum")

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1}) of the composed map per agent: zero along a
        computed trajectory (to the momentum solve's tolerance); ``t`` the time of q."""
        a, b, c = self._state(q_prev, "q_prev"), self._state(q, "q"), self._state(q_next, "q_next")
        when = self._time(t, "residual")
        with np.errstate(all="ignore"):
            arrive = self._momenta(a, b, when - self.STEP, -1, f"{self.NAME}: residual(), p^+ at q")[1]
            leave = self._momenta(b, c, when, -1, f"{self.NAME}: residual(), p^- at q")[0]
        return self._checked(self._node(arrive - leave), "residual")

    # -------------------------------------------------------------- no section-9 derivatives

    def _no_derivatives(self, method: str) -> NoReturn:
        raise ValueError(f"{self.NAME}: {method}(): {self._SKIPPED}")

    def jacobian(self, *args: Any, **kwargs: Any) -> NoReturn:  # type: ignore[override]
        self._no_derivatives("jacobian")

    def start_jacobian(self, *args: Any, **kwargs: Any) -> NoReturn:  # type: ignore[override]
        self._no_derivatives("start_jacobian")

    def jacobian_params(self, *args: Any, **kwargs: Any) -> NoReturn:  # type: ignore[override]
        self._no_derivatives("jacobian_params")

    def jacobian_blocks(self, *args: Any, **kwargs: Any) -> NoReturn:  # type: ignore[override]
        self._no_derivatives("jacobian_blocks")

    def agent_step(self, *args: Any, **kwargs: Any) -> NoReturn:  # type: ignore[override]
        self._no_derivatives("agent_step")


class GalerkinCasadiStepper(ComposedCasadiStepper):
    """A Galerkin stepper's protocol and CasADi forms (docs/math.md section 13): the composed
    layer with one stage at h over the augmented formation (``plan.dim = r n`` coordinates per
    agent, ``z = (Q_1, ..., Q_{r-1}, q)``, the node last), its public states the nodes
    (``DIM = n``). The layout hooks are the Python module's ``_node``, ``_embed``, ``_chord``
    and ``_guess``: the nodes are each agent's last n coordinates, an embedded node has inner
    points 0 (``p^-`` reads only the node of its first state, ``p_initial`` and the energies
    only the nodes), the chord from q to q_next puts ``Q_nu = q + c_nu (q_next - q)``,
    ``c_nu = nu / r``, and an implicit stage starts from the chord to ``node(z) + g h v``."""

    _SKIPPED = GALERKIN_SKIPPED

    def __init__(self, plan: Plan, tolerance: float, max_iterations: int) -> None:
        g = plan.galerkin
        if g is None:
            raise ValueError(f"{plan.name}: not a Galerkin plan")
        self.GALERKIN: str = g.family
        """``gauss`` or ``lobatto``: the quadrature of the action."""
        self.GALERKIN_DEGREE: int = int(g.degree)
        """r, the polynomial's degree on each step."""
        r, n = int(g.degree), plan.public_dim
        self._points: tuple[float, ...] = tuple(nu / r for nu in range(1, r + 1))
        """c_nu = nu / r, nu = 1..r: where the inner control points and the node sit on the step."""
        self._node_rows: list[int] = [i * plan.dim + plan.dim - n + a for i in range(plan.agents) for a in range(n)]
        """The rows of the nodes in a flat augmented state (agent-major)."""
        super().__init__(plan, tolerance, max_iterations)

    # numpy (AGENTS, r n) <-> (AGENTS, n), as the module's
    def _node(self, x: Array) -> Array:
        return x[:, -self.DIM:]

    def _embed(self, q: Array) -> Array:
        z = np.zeros((q.shape[0], self._width))
        z[:, -self.DIM:] = q
        return z

    def _chord(self, q: Array, q_next: Array) -> Array:
        d = q_next - q
        return np.concatenate([q + c * d for c in self._points], axis=1)

    def _guess(self, x: Array, dx: Array) -> Array:
        q = self._node(x)
        return self._chord(q, q + dx)

    # symbolic: flat agent-major columns, s r n <-> s n
    def _node_s(self, x: Any) -> Any:
        return x[self._node_rows, :]

    def _embed_s(self, q: Any) -> Any:
        s, n = self.AGENTS, self.DIM
        if self._width == n:
            return q
        columns = ca.vertcat(type(q).zeros(self._width - n, s), ca.reshape(q, n, s))
        return ca.reshape(columns, s * self._width, 1)

    def _chord_s(self, q: Any, q_next: Any) -> Any:
        s, n = self.AGENTS, self.DIM
        a = ca.reshape(q, n, s)
        d = ca.reshape(q_next, n, s) - a
        return ca.reshape(ca.vertcat(*[a + c * d for c in self._points]), s * self._width, 1)

    def _guess_s(self, x: Any, dx: Any) -> Any:
        q = self._node_s(x)
        return self._chord_s(q, q + dx)

    def _on_nodes(self, f: ca.Function, roles: Sequence[str], nodes_out: bool = False) -> ca.Function:
        """``f`` of augmented states as a function of the nodes (embedded), its output's node
        rows where ``nodes_out``; the time, if any, passes through."""
        ins = [ca.SX.sym(role, self.AGENTS * self.DIM) for role in roles]
        t = [ca.SX.sym("t")] if self.TIME_DEPENDENT else []
        out = f(*[self._embed_s(x) for x in ins], *t)
        return ca.Function(f.name(), [*ins, *t], [self._node_s(out) if nodes_out else out], f.name_in(),
                           f.name_out())
