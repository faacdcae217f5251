r"""A formation of rigid agents on CasADi (docs/math.md section 14): the generated Python module's
API and the step as a differentiable ``casadi.Function``.

``CasadiRigidStepper.from_spec(spec)`` derives the kernels (:func:`vigen.rigid_kernels.derive_rigid`),
translates every non-zero one to SX (:func:`vigen.backends.casadi.sx.to_sx`) and writes it out for
every agent and edge, its parameter row folded in as numbers (``kernel.values``). The step is the
trapezoidal-split Lie group variational integrator of the hand-written Python integrator
(``vigen/backends/python/rigid.py``), in the same order: with ``g = h Pi_k + h^2/2 M_k``,

1. 3-D: ``f`` with ``phi(f) = g + g x f + f (g . f) - 2 J f = 0`` per agent (Cayley coordinates),
   ``F_k = I + 2/(1 + f.f) (hat f + hat f^2)``, ``R_{k+1} = R_k F_k``; 2-D: ``theta_{k+1} =
   theta_k + arcsin(g/J)``;
2. ``m u = p_k + h/2 (f_k + F(q_k, u, t_k))`` (closed form unless the position forces depend on
   the velocity), ``q_{k+1} = q_k + h u``, ``p_{k+1} = m u + h/2 (f_{k+1} + F(q_{k+1}, u, t_{k+1}))``;
3. ``Pi_{k+1} = F_k^T (Pi_k + h/2 M_k) + h/2 M_{k+1}``, the end torque at ``Omega_{k+1} = J^-1
   Pi_{k+1}`` (implicit when the torque depends on Omega).

Every equation that is not closed form (the Cayley equation, the chord velocity, the implicit
end momentum) is solved by ``casadi.rootfinder('newton')`` with the exact Jacobian (CasADi's AD):
the unknown scaled as ``y = (x - x0) / (1 + max|x0|)`` from the Python module's first iterate
``x0`` (``f = g/(2J)``, ``u = p/m``, ``Pi = b``), the residual divided by a scale that depends on
the parameters only (the Cayley one per agent, ``|g| (1 + |f0| + |f0|^2) + |2 J f0|``, the others
``1 + |p|`` or ``1 + |b|`` plus their forcing terms), ``abstol = abstolStep =`` :data:`TOLERANCE`;
then one more Newton update (``x - (dr/dx)^-1 r``, which CasADi's Newton does not take after its
step test), so that the solution is at round-off. The derivatives of that update are the
rootfinder's where the residual vanishes, so ``ca.jacobian`` of :attr:`step_function` is the
step's derivative by the implicit function theorem.

Forms (flat column vectors, agent-major; ``R`` row-major 9 per agent in 3-D, one angle in 2-D):

- ``step_function``: ``(t, q, p, R, Pi) -> (q1, p1, R1, Pi1)``; a rootfinder that fails raises
  RuntimeError (``error_on_fail``); the 2-D arcsin of ``|g/J| >= 1`` is NaN;
- ``energy_function``: ``(q, p, R, Pi) -> E``.

The numpy-level methods (``start``, ``step``, ``trajectory``, ``simulate``, ``momentum``,
``angular_momentum``, ``energy``, ``orthogonality_error``) take and return what the generated
module's do; they run the same stages one by one and raise :class:`vigen.errors.StepFailure`
naming the solve and the step when a rootfinder fails, its solution does not solve the equation,
the 2-D step has no solution or the state is not finite.
"""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure
from ...rigid_inputs import RigidInputs
from ...rigid_kernels import RigidKernel, RigidKernels, derive_rigid
from ...spec_model import Spec
from ..python.rigid_files import values_array
from .sx import to_sx

Array = NDArray[np.float64]

TOLERANCE = 1e-14
"""``abstol`` and ``abstolStep`` of every rootfinder, on the scaled residual and unknown."""

CHECK = 1e3 * TOLERANCE
"""A numeric solve is accepted when its scaled residual after the final update is at most this."""

FLOOR = 1e-100
"""Added to the Cayley residual's scale, so that ``g = 0`` (a body at rest) divides by no zero."""

State = namedtuple("State", ["t", "q", "p", "R", "Pi"])
State.__doc__ = """One state at time ``t``: positions ``q`` and momenta ``p`` (AGENTS, DIM); attitudes
``R`` (AGENTS, 3, 3) in 3-D, angles (AGENTS,) in 2-D; body angular momenta ``Pi = J Omega``
(AGENTS, 3) in 3-D, (AGENTS,) in 2-D (the generated module's ``State``)."""


def _expr(e: object) -> sp.Expr:
    """A kernel output as a SymPy expression (the kernels' zeros may be plain ints)."""
    if isinstance(e, sp.Expr):
        return e
    if isinstance(e, int):
        return sp.Integer(e)
    raise TypeError(f"not a SymPy expression: {type(e).__name__}")


def _kernel_function(kern: RigidKernel) -> ca.Function:
    """The kernel as an SX function of one agent or edge: one input per kernel input, one output
    per kernel output, in the kernel's order."""
    table: dict[sp.Symbol, ca.SX] = {}
    ins: list[ca.SX] = []
    for name, syms in kern.inputs:
        x = ca.SX.sym(name, len(syms))
        ins.append(x)
        for a, s in enumerate(syms):
            table[s] = x[a]
    memo: dict[sp.Expr, ca.SX] = {}
    outs = [ca.vertcat(*[to_sx(_expr(e), table, memo) for e in out]) if out else ca.SX(0, 1)
            for _, out in kern.outputs]
    return ca.Function(kern.name, ins, outs, [n for n, _ in kern.inputs], [n for n, _ in kern.outputs])


def _hat(x: Any) -> Any:
    return ca.vertcat(ca.horzcat(0, -x[2], x[1]), ca.horzcat(x[2], 0, -x[0]), ca.horzcat(-x[1], x[0], 0))


def _mmax(x: Any) -> Any:
    return ca.mmax(ca.fabs(x))


class _Solve:
    """``r(x; params) = 0`` for x by ``casadi.rootfinder('newton')`` on the scaled form
    ``G(y) = r(x0 + ys y) / rs`` (``x0``, ``ys``, ``rs`` functions of the parameters only), then
    one Newton update on ``r``. ``what`` names the solve in failures."""

    def __init__(self, name: str, what: str, x: ca.SX, params: Sequence[ca.SX], r: ca.SX, x0: ca.SX,
                 ys: ca.SX, rs: ca.SX, max_iterations: int) -> None:
        self.name, self.what = name, what
        self.size = int(x.numel())
        self.raw = ca.Function(f"{name}_r", [x, *params], [r])
        self.jac = ca.Function(f"{name}_drdx", [x, *params], [ca.jacobian(r, x)])
        y = ca.SX.sym("y", self.size)
        xs = x0 + ys * y
        g = self.raw(xs, *params) / rs
        residual = ca.Function(f"{name}_residual", [y, *params], [g])
        self.unknown = ca.Function(f"{name}_unknown", [y, *params], [xs])
        self.scaled = ca.Function(f"{name}_scaled", [x, *params], [r / rs])
        opts = {"abstol": TOLERANCE, "abstolStep": TOLERANCE, "max_iter": int(max_iterations),
                "show_eval_warnings": False}
        self.rootfinder = ca.rootfinder(name, "newton", residual, opts | {"error_on_fail": True})
        self.rootfinder_soft = ca.rootfinder(f"{name}_soft", "newton", residual, opts | {"error_on_fail": False})
        xm = ca.MX.sym("x", self.size)
        pm = [ca.MX.sym(f"p{i}", p.sparsity()) for i, p in enumerate(params)]
        self.polish = ca.Function(f"{name}_polish", [xm, *pm],
                                  [xm - ca.solve(self.jac(xm, *pm), self.raw(xm, *pm))])
        self.max_iterations = int(max_iterations)

    def symbolic(self, *params: Any) -> Any:
        """x in an MX graph (a failed rootfinder raises when the graph is evaluated)."""
        y = self.rootfinder(ca.MX.zeros(self.size), *params)
        return self.polish(self.unknown(y, *params), *params)

    def numeric(self, where: str, k: int, *params: Any, agent: int | None = None) -> Array:
        """x as numbers; StepFailure naming the solve (and ``agent``) and the step unless it solves
        ``r = 0``."""
        y = self.rootfinder_soft(np.zeros(self.size), *params)
        stats = self.rootfinder_soft.stats()
        iterations = int(stats.get("iter_count", self.max_iterations))
        ok = bool(stats.get("success", False))
        status = str(stats.get("return_status", ""))
        try:
            x = np.asarray(self.polish(self.unknown(y, *params), *params), dtype=np.float64).reshape(-1)
            res = np.asarray(self.scaled(x, *params), dtype=np.float64).reshape(-1)
        except RuntimeError:  # the final update's linear solve
            x = res = np.full(self.size, np.nan)
        worst = float(np.max(np.abs(res))) if res.size else 0.0
        if ok and np.all(np.isfinite(x)) and worst <= CHECK:
            return x
        if ok:
            status = f"its solution leaves a scaled residual above {CHECK:.0e}"
        elif status in ("", "success"):
            # CasADi's Newton keeps "success" (or says nothing) when it stops on a singular Newton
            # matrix or a non-finite value
            status = "stopped on a singular Newton matrix or a non-finite value"
        what = self.what if agent is None else f"{self.what} of agent {agent}"
        raise StepFailure(f"{where}: {what} did not converge ({status}, {iterations} iterations, scaled "
                          f"residual {worst:.3e}); take a smaller step", step=k + 1 if k >= 0 else -1,
                          iterations=iterations,
                          residual=worst)


class CasadiRigidStepper(RigidInputs):
    """The generated rigid module's API on CasADi, plus :attr:`step_function` (module docstring)."""

    SCHEME = "implicit"
    ORDER = 2
    RIGID = True
    TOLERANCE = TOLERANCE

    @classmethod
    def from_spec(cls, spec: Spec) -> CasadiRigidStepper:
        """The stepper of ``spec`` (a spec with rigid agents)."""
        if spec.rigid is None:
            raise ValueError(f"{spec.name}: not a spec with rigid agents")
        return cls(derive_rigid(spec), name=spec.name, step=float(spec.discretization.step),
                   masses=spec.masses, inertias=spec.rigid.inertias, edges=spec.edges,
                   max_iterations=spec.discretization.newton.max_iterations)

    def __init__(self, kernels: RigidKernels, *, name: str, step: float, masses: Sequence[float],
                 inertias: Sequence[Sequence[float]], edges: Sequence[tuple[int, int]],
                 max_iterations: int = 50) -> None:
        self.kernels = kernels
        self.NAME = name
        self.AGENTS = s = len(masses)
        self.DIM = n = kernels.dim
        self.ROT, self.MOM = kernels.rot, kernels.mom
        self.STEP = h = float(step)
        self.EDGES = len(edges)
        self.EDGE_LIST: NDArray[np.int64] = np.array(edges, dtype=np.int64).reshape(len(edges), 2)
        self.MASSES: Array = np.asarray(masses, dtype=np.float64).reshape(s)
        self.INERTIA: Array = np.asarray(inertias, dtype=np.float64).reshape(s, self.MOM)
        self.VELOCITY_FORCES = kernels.velocity_forces
        self.IMPLICIT_TORQUE = kernels.implicit_torque
        self.TIME_DEPENDENT = kernels.time_dependent
        self.NEWTON_MAX_ITERATIONS = int(max_iterations)
        self._fn: dict[str, ca.Function | None] = {}
        self._par: dict[str, Array] = {}
        for kern in kernels.kernels:
            count = s if kern.per == "agent" else len(edges)
            self._fn[kern.name] = None if kern.zero else _kernel_function(kern)
            self._par[kern.name] = values_array(kern, count)
        rot, mom = self.ROT, self.MOM
        mvec = ca.DM(np.repeat(self.MASSES, n))
        Jvec = ca.DM(self.INERTIA.reshape(-1))

        t = ca.SX.sym("t")
        q, p = ca.SX.sym("q", s * n), ca.SX.sym("p", s * n)
        R, Pi = ca.SX.sym("R", s * rot), ca.SX.sym("Pi", s * mom)
        f0, M0 = self._forcing(t, q, R, Pi)
        # stage 1: the forcing at a state, (t, q, R, Pi) -> (f, M)
        self._forcing_fn = ca.Function("forcing", [t, q, R, Pi], [f0, M0], ["t", "q", "R", "Pi"], ["f", "M"])
        M = ca.SX.sym("M", s * mom)
        g = h * Pi + 0.5 * h * h * M
        self._cayley: _Solve | None = None
        if n == 3:
            # stage 2 (3-D): the Cayley equation of one agent (its inertia a parameter), then
            # R1 = R F and F^T (Pi + h/2 M)
            gi, fi, Ji = ca.SX.sym("g", 3), ca.SX.sym("f", 3), ca.SX.sym("J", 3)
            phi = gi + ca.cross(gi, fi) + fi * ca.dot(gi, fi) - 2.0 * Ji * fi
            fa = gi / (2.0 * Ji)
            fm = _mmax(fa)
            yscale = ca.repmat(1.0 + fm, 3, 1)
            rscale = ca.repmat(_mmax(gi) * (1.0 + fm + fm * fm) + _mmax(2.0 * Ji * fa) + FLOOR, 3, 1)
            self._cayley = _Solve("cayley", "the attitude step (Cayley Newton)", fi, [gi, Ji], phi, fa, yscale,
                                  rscale, max_iterations)
            fs = ca.SX.sym("f", 3 * s)
            R1s, rot_s = [], []
            for i in range(s):
                fi = fs[3 * i:3 * i + 3]
                fh = _hat(fi)
                F = ca.DM.eye(3) + (2.0 / (1.0 + ca.dot(fi, fi))) * (fh + ca.mtimes(fh, fh))
                Ri = ca.reshape(R[9 * i:9 * i + 9], 3, 3).T  # row-major
                R1s.append(ca.reshape(ca.mtimes(Ri, F).T, 9, 1))
                rot_s.append(ca.mtimes(F.T, Pi[3 * i:3 * i + 3] + 0.5 * h * M[3 * i:3 * i + 3]))
            self._g_fn = ca.Function("g", [Pi, M], [g], ["Pi", "M"], ["g"])
            self._rotate_fn = ca.Function("rotate", [R, Pi, M, fs], [ca.vertcat(*R1s), ca.vertcat(*rot_s)],
                                          ["R", "Pi", "M", "f"], ["R1", "rotated"])
        else:
            # stage 2 (2-D): closed form
            x = g / Jvec
            self._g_fn = ca.Function("g", [Pi, M], [x], ["Pi", "M"], ["x"])
            self._rotate_fn = ca.Function("rotate", [R, Pi, M], [R + ca.asin(x), Pi + 0.5 * h * M],
                                          ["R", "Pi", "M"], ["R1", "rotated"])
        # stage 3: the chord velocity u of m u = p + h/2 (f0 + F(q, u, t))
        fa = ca.SX.sym("fatt", s * n)
        u0 = p / mvec
        self._positions: _Solve | None = None
        if self.VELOCITY_FORCES:
            u = ca.SX.sym("u", s * n)
            r = mvec * u - p - 0.5 * h * (fa + self._position_forces(q, u, t))
            rs = 1.0 + _mmax(p) + 0.5 * h * _mmax(fa + self._position_forces(q, u0, t))
            self._positions = _Solve("positions", "the position step's Newton solve", u, [q, p, fa, t], r, u0,
                                     ca.repmat(1.0 + _mmax(u0), s * n, 1), ca.repmat(rs, s * n, 1),
                                     max_iterations)
        else:
            self._chord_fn = ca.Function(
                "chord", [q, p, fa, t], [(p + 0.5 * h * (fa + self._position_forces(q, ca.SX.zeros(s * n), t))) / mvec],
                ["q", "p", "fatt", "t"], ["u"])
        # stage 4: q1, p1 and the potential's moments at the new state
        u = ca.SX.sym("u", s * n)
        R1 = ca.SX.sym("R1", s * rot)
        t1 = t + h
        q1 = q + h * u
        f1, Mp1 = self._moments_and_forces(q1, R1)
        p1 = mvec * u + 0.5 * h * (f1 + self._position_forces(q1, u, t1))
        self._finish_fn = ca.Function("finish", [t, q, u, R1], [q1, p1, Mp1], ["t", "q", "u", "R1"],
                                      ["q1", "p1", "Mp1"])
        # stage 5: Pi1 = b + h/2 tau(R1, J^-1 Pi1, t1), b = rotated + h/2 Mp1
        b = ca.SX.sym("b", s * mom)
        self._end: _Solve | None = None
        if self.IMPLICIT_TORQUE:
            P1 = ca.SX.sym("Pi1", s * mom)
            r = P1 - b - 0.5 * h * self._torque(R1, P1 / Jvec, t1)
            rs = 1.0 + _mmax(b) + 0.5 * h * _mmax(self._torque(R1, b / Jvec, t1))
            self._end = _Solve("end_momentum", "the end torque's Newton solve", P1, [b, R1, t], r, b,
                               ca.repmat(1.0 + _mmax(b), s * mom, 1), ca.repmat(rs, s * mom, 1), max_iterations)
        else:
            self._end_fn = ca.Function("end", [b, R1, t], [b + 0.5 * h * self._torque(R1, b / Jvec, t1)],
                                       ["b", "R1", "t"], ["Pi1"])
        # energy: kinetic + sum over edges of V_e + U_e
        kin = ca.sum1(p * p / (2.0 * mvec)) + ca.sum1(0.5 * Pi * Pi / Jvec)
        pot: Any = ca.SX(0.0)
        fe = self._fn["energy_edge"]
        if fe is not None:
            for e, (i, j) in enumerate(self.EDGE_LIST):
                pot = pot + fe(self._row(q, i, n), self._row(q, j, n), self._row(R, i, rot), self._row(R, j, rot),
                               ca.DM(list(self._par["energy_edge"][e])))
        self.energy_function = ca.Function(f"{name}_energy", [q, p, R, Pi], [kin + pot], ["q", "p", "R", "Pi"], ["E"])
        """``(q, p, R, Pi) -> E``: the energy that :meth:`energy` reports."""
        self.step_function = self._step_function()
        """``(t, q, p, R, Pi) -> (q1, p1, R1, Pi1)``, one step as an MX function (module docstring)."""

    # ------------------------------------------------------------------ SX over the formation

    @staticmethod
    def _row(x: Any, i: int, w: int) -> Any:
        return x[i * w:(i + 1) * w]

    def _rowpar(self, kern: str, r: int) -> ca.DM:
        return ca.DM(list(self._par[kern][r]))

    def _moments_and_forces(self, q: Any, R: Any) -> tuple[Any, Any]:
        """The attitude potential's forces on the positions (s*n) and body moments (s*mom)."""
        s, n, rot, mom = self.AGENTS, self.DIM, self.ROT, self.MOM
        f: list[Any] = [ca.SX.zeros(n) for _ in range(s)]
        M: list[Any] = [ca.SX.zeros(mom) for _ in range(s)]
        fn = self._fn["att_edge"]
        if fn is not None:
            for e, (i, j) in enumerate(self.EDGE_LIST):
                Mi, Mj, fi, fj = fn(self._row(R, i, rot), self._row(R, j, rot), self._row(q, i, n),
                                    self._row(q, j, n), self._rowpar("att_edge", e))
                M[i], M[j], f[i], f[j] = M[i] + Mi, M[j] + Mj, f[i] + fi, f[j] + fj
        return ca.vertcat(*f), ca.vertcat(*M)

    def _position_forces(self, q: Any, u: Any, t: Any) -> Any:
        """The spec's position forces at ``(q, u, t)``, agent and edge terms (s*n)."""
        s, n = self.AGENTS, self.DIM
        f: list[Any] = [ca.SX.zeros(n) for _ in range(s)]
        fa = self._fn["pos_agent"]
        if fa is not None:
            for i in range(s):
                f[i] = f[i] + fa(self._row(q, i, n), self._row(u, i, n), t, self._rowpar("pos_agent", i))[0]
        fe = self._fn["pos_edge"]
        if fe is not None:
            for e, (i, j) in enumerate(self.EDGE_LIST):
                out = fe(self._row(q, i, n), self._row(q, j, n), self._row(u, i, n), self._row(u, j, n), t,
                         self._rowpar("pos_edge", e))
                f[i], f[j] = f[i] + out[0], f[j] + out[1]
        return ca.vertcat(*f)

    def _torque(self, R: Any, W: Any, t: Any) -> Any:
        """The body torque at ``(R, Omega = W, t)`` (s*mom)."""
        s, rot, mom = self.AGENTS, self.ROT, self.MOM
        fn = self._fn["torque"]
        if fn is None:
            return ca.SX.zeros(s * mom)
        return ca.vertcat(*[fn(self._row(R, i, rot), self._row(W, i, mom), t, self._rowpar("torque", i))[0]
                            for i in range(s)])

    def _forcing(self, t: Any, q: Any, R: Any, Pi: Any) -> tuple[Any, Any]:
        """``(f_k, M_k)``: the potential's forces on the positions; its moments plus the torque at
        ``Omega_k = J^-1 Pi_k``."""
        f, M = self._moments_and_forces(q, R)
        return f, M + self._torque(R, Pi / ca.DM(self.INERTIA.reshape(-1)), t)

    # ------------------------------------------------------------------ the step, symbolic

    def _step_function(self) -> ca.Function:
        s, n, rot, mom, h = self.AGENTS, self.DIM, self.ROT, self.MOM, self.STEP
        t, q, p = ca.MX.sym("t"), ca.MX.sym("q", s * n), ca.MX.sym("p", s * n)
        R, Pi = ca.MX.sym("R", s * rot), ca.MX.sym("Pi", s * mom)
        f0, M0 = self._forcing_fn(t, q, R, Pi)
        if self._cayley is not None:
            g = self._g_fn(Pi, M0)
            f = ca.vertcat(*[self._cayley.symbolic(g[3 * i:3 * i + 3], ca.DM(list(self.INERTIA[i])))
                             for i in range(s)])
            R1, rotated = self._rotate_fn(R, Pi, M0, f)
        else:
            R1, rotated = self._rotate_fn(R, Pi, M0)
        u = self._positions.symbolic(q, p, f0, t) if self._positions is not None else self._chord_fn(q, p, f0, t)
        q1, p1, Mp1 = self._finish_fn(t, q, u, R1)
        b = rotated + 0.5 * h * Mp1
        Pi1 = self._end.symbolic(b, R1, t) if self._end is not None else self._end_fn(b, R1, t)
        return ca.Function(f"{self.NAME}_step", [t, q, p, R, Pi], [q1, p1, R1, Pi1],
                           ["t", "q", "p", "R", "Pi"], ["q1", "p1", "R1", "Pi1"])

    # ------------------------------------------------------------------ the step, numeric

    def _advance(self, k: int, st: State) -> State:
        """One step from the internal state ``st`` (R (s, rot), Pi (s, mom)); ``k`` names it in failures."""
        s, n, rot, mom, h = self.AGENTS, self.DIM, self.ROT, self.MOM, self.STEP
        where = f"{self.NAME}: at step {k}" if k >= 0 else f"{self.NAME}: in step()"
        t, q, p, R, Pi = st.t, st.q.reshape(-1), st.p.reshape(-1), st.R.reshape(-1), st.Pi.reshape(-1)
        f0, M0 = self._forcing_fn(t, q, R, Pi)
        if self._cayley is not None:
            g = np.asarray(self._g_fn(Pi, M0), dtype=np.float64).reshape(s, 3)
            f = np.concatenate([self._cayley.numeric(where, k, g[i], self.INERTIA[i], agent=i) for i in range(s)])
            R1, rotated = self._rotate_fn(R, Pi, M0, f)
        else:
            x = np.asarray(self._g_fn(Pi, M0), dtype=np.float64).reshape(-1)
            if not np.all(np.abs(x) < 1.0):
                bad = int(np.flatnonzero(~(np.abs(x) < 1.0))[0])
                raise StepFailure(f"{where}: the attitude step of agent {bad} has no solution: "
                                  f"|h pi + h^2/2 M| / J = {abs(float(x[bad])):.3e} >= 1; take a smaller step",
                                  step=k + 1 if k >= 0 else -1)
            R1, rotated = self._rotate_fn(R, Pi, M0)
        u = (self._positions.numeric(where, k, q, p, f0, t) if self._positions is not None
             else self._chord_fn(q, p, f0, t))
        q1, p1, Mp1 = self._finish_fn(t, q, u, R1)
        b = rotated + 0.5 * h * Mp1
        Pi1 = self._end.numeric(where, k, b, R1, t) if self._end is not None else self._end_fn(b, R1, t)
        arr = [np.asarray(x, dtype=np.float64).reshape(-1) for x in (q1, p1, R1, Pi1)]
        if not all(np.all(np.isfinite(x)) for x in arr):
            raise StepFailure(f"{self.NAME}: non-finite state at step {k + 1}", step=k + 1 if k >= 0 else -1)
        return State(t + h, arr[0].reshape(s, n), arr[1].reshape(s, n), arr[2].reshape(s, rot),
                     arr[3].reshape(s, mom))

    # ------------------------------------------------------------------ the module's API

    def _public(self, st: State) -> State:
        if self.DIM == 3:
            return State(st.t, st.q, st.p, st.R.reshape(st.R.shape[:-1] + (3, 3)) if st.R.shape[-1] == 9 else st.R,
                         st.Pi)
        return State(st.t, st.q, st.p, st.R.reshape(st.R.shape[:-1]), st.Pi.reshape(st.Pi.shape[:-1]))

    def _inner(self, st: Any) -> State:
        if not isinstance(st, State):
            st = State(*st)
        s, n = self.AGENTS, self.DIM
        t = float(st.t)
        if not np.isfinite(t):
            raise ValueError(f"{self.NAME}: t = {t!r} is not finite")
        R = (self._rotations(self._array(st.R, (s, 3, 3), "R")).reshape(s, 9) if n == 3
             else self._array(st.R, (s, 1), "R"))
        return State(t, self._array(st.q, (s, n), "q"), self._array(st.p, (s, n), "p"),
                     R, self._array(st.Pi, (s, self.MOM), "Pi"))

    def start(self, q0: ArrayLike, v0: ArrayLike, attitudes: ArrayLike | None = None,
              angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> State:
        """The initial state: ``p_0 = m v_0``, ``Pi_0 = J Omega_0`` (body frame), ``R_0`` from matrices
        or unit quaternions ``[w, x, y, z]`` (angles in 2-D); None: the identity and zero."""
        s, n, mom = self.AGENTS, self.DIM, self.MOM
        q = self._array(q0, (s, n), "q0")
        v = self._array(v0, (s, n), "v0")
        W = (np.zeros((s, mom)) if angular_velocities is None
             else self._array(angular_velocities, (s, mom), "angular_velocities"))
        R = self._attitudes(attitudes).reshape(s, self.ROT)
        if not np.isfinite(float(t0)):
            raise ValueError(f"{self.NAME}: t0 = {t0!r} is not finite")
        return self._public(State(float(t0), q, self.MASSES[:, None] * v, R, self.INERTIA * W))

    def step(self, state: Any) -> State:
        """The state one step ``STEP`` later: a ``State(t, q, p, R, Pi)``."""
        return self._public(self._advance(-1, self._inner(state)))

    def trajectory(self, q0: ArrayLike, v0: ArrayLike, steps: int, attitudes: ArrayLike | None = None,
                   angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> State:
        """Every state ``k = 0..steps``, stacked: a ``State`` of arrays with a leading axis ``steps + 1``."""
        steps = self._steps(steps)
        st = self._inner(self.start(q0, v0, attitudes, angular_velocities, t0))
        out = [st]
        for k in range(steps):
            st = self._advance(k, st)
            out.append(st)
        stacked = State(np.array([x.t for x in out]), *(np.stack([x[m] for x in out]) for m in range(1, 5)))
        return self._public(stacked)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, attitudes: ArrayLike | None = None,
                 angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> tuple[Array, Array]:
        """``(positions, attitudes)``: positions (steps + 1, AGENTS, DIM); attitudes (steps + 1, AGENTS,
        3, 3) in 3-D, angles (steps + 1, AGENTS) in 2-D."""
        tr = self.trajectory(q0, v0, steps, attitudes, angular_velocities, t0)
        return tr.q, tr.R

    def _rows(self, st: Any) -> tuple[bool, list[Array]]:
        """``(q, p, R, Pi)`` with a leading batch axis: (B, s, n), (B, s, n), (B, s, rot), (B, s, mom)."""
        s, n = self.AGENTS, self.DIM
        single = np.asarray(st.q, dtype=np.float64).ndim == 2
        parts = [np.asarray(x, dtype=np.float64).reshape((-1, s, w))
                 for x, w in ((st.q, n), (st.p, n), (st.R, self.ROT), (st.Pi, self.MOM))]
        return single, parts

    def momentum(self, state: Any) -> Array:
        """Total linear momentum ``sum_i p_i`` (DIM,); with a leading time axis, one row per state."""
        single, (q, p, R, Pi) = self._rows(state)
        out: Array = p.sum(axis=1)
        return out[0] if single else out

    def angular_momentum(self, state: Any) -> Array:
        """Total spatial angular momentum: 3-D ``sum_i (q_i x p_i + R_i Pi_i)`` (3,); 2-D the scalar
        ``sum_i (q_i x p_i) + pi_i`` as (1,); with a leading time axis, one row per state."""
        single, (q, p, R, Pi) = self._rows(state)
        if self.DIM == 3:
            Rm = R.reshape(R.shape[0], self.AGENTS, 3, 3)
            out: Array = np.cross(q, p).sum(axis=1) + np.einsum("bsac,bsc->ba", Rm, Pi)
        else:
            out = (q[..., 0] * p[..., 1] - q[..., 1] * p[..., 0] + Pi[..., 0]).sum(axis=1)[:, None]
        return out[0] if single else out

    def energy(self, state: Any) -> Any:
        """``sum |p_i|^2/(2 m_i) + sum 1/2 Omega_i . J_i Omega_i + sum_e (V_e + U_e)``; a float, or one
        per state with a leading time axis."""
        single, (q, p, R, Pi) = self._rows(state)
        B = q.shape[0]
        fn = self.energy_function.map(B) if B > 1 else self.energy_function
        out = np.asarray(fn(q.reshape(B, -1).T, p.reshape(B, -1).T, R.reshape(B, -1).T, Pi.reshape(B, -1).T),
                         dtype=np.float64).reshape(B)
        return float(out[0]) if single else out

