"""Optimal control of the paper's triangle, discrete-mechanics style, against RK4.

Run it from the repository root (it builds the stepper into a temporary folder)::

    python examples/optimal_control.py            # prints the comparison table
    python examples/optimal_control.py --steps 100 --horizon 2.0

The problem. Steer the three agents of the paper's example (``examples/paper_triangle.yaml``:
unit masses, complete graph, ``m q'' = -grad V(q) - Lbar q' + u`` with the distance
potential ``V = 1/4 sum_e (|q_i - q_j|^2 - d^2)^2``, d = 10, and velocity consensus, gain 1)
from the paper's initial positions and velocities to the target shape *at rest* in the
time T, with minimum control effort. The control is a force ``u_i`` per agent, held
constant on each interval ``[t_k, t_{k+1}]`` (``control: {type: force}``,
``examples/paper_triangle_control.yaml``, docs/math.md section 9.2). Precisely:

* cost ``J = h sum_{k=0}^{N-1} |u_k|^2`` (the integral of ``|u|^2`` for the held force);
* the target shape: ``|q_i(T) - q_j(T)| = d`` on every edge (free in translation and
  rotation);
* at rest: every velocity is zero at T (translation and rotation stopped too: the paper's
  initial data carry a total momentum ``sum_i m_i v_i = (2.32, 0.84)`` that the consensus
  force, being internal, cannot remove; only the inputs can).

Transcription 1, the variational integrator (discrete mechanics and optimal control,
DMOC). The unknowns are the positions ``q_1 .. q_N`` (``q_0`` fixed) and the inputs
``u_0 .. u_{N-1}``. The dynamics are the stepper's own equations, posed as equality
constraints in *residual form* (CasADi ``residual_function`` of the stepper, one mapped
call for all steps):

* the Legendre start ``p_0(q_0, v_0) + h c_- u_0 - p^-(q_0, q_1) = 0``;
* the forced DEL equations ``p^+(q_{k-1}, q_k) - p^-(q_k, q_{k+1}) + h (c_+ u_{k-1} + c_- u_k) = 0``,
  k = 1 .. N-1;
* at rest: the discrete momentum at T, ``p_N^+ = p^+(q_{N-1}, q_N) + h c_+ u_{N-1} = 0``
  (DMOC's boundary condition ``p_N^+ = dL/dv(q_N, v_N)`` with ``v_N = 0``); the shape
  condition on ``q_N``.

The residual form rather than ``q_{k+1} = step(q_{k-1}, q_k, u_{k-1}, u_k)``: the residual
is local on the graph (agent i's equation reads its neighbours only), so the constraint
Jacobian is as sparse as the graph, while the explicit-global step applies the dense
``B^{-1}``; and the same code serves implicit schemes, whose step is a Newton solve: in
residual form IPOPT's own Newton iteration does that work, with no inner solver. The
stepper's ``simulate`` reproduces the optimal trajectory from the optimal inputs, which the
example checks (``rollout defect``).

Transcription 2, RK4 (multiple shooting). States ``x_k = (q_k, v_k)``, ``x_0`` fixed; the
constraint ``x_{k+1} = RK4(x_k, u_k; h)`` (one classical RK4 step of the ODE with the input
held); at rest ``v_N = 0``; the same shape condition, horizon, N, h and cost.

Both are solved by IPOPT (exact Hessians from CasADi, MUMPS) from their own uncontrolled
rollouts (u = 0) as initial guesses. The table reports IPOPT's iterations, the solve
time (IPOPT's wall time, CasADi's ``t_wall_total``), the largest constraint violation at the
solution (in each transcription's own units: momentum for the VI residual, state for RK4),
the optimal cost, the terminal conditions of each solution in its own discrete model, and of
the *continuous* system driven by the optimal held inputs (DOP853, rtol = atol = 1e-11): how
well each transcription's controls do the job on the real dynamics.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

Array = NDArray[np.float64]

HERE = Path(__file__).resolve().parent
SPEC = HERE / "paper_triangle_control.yaml"
"""The spec: examples/paper_triangle.yaml with ``control: {type: force}`` and h = 0.02."""

EXPAND = False
"""Opti's ``expand`` (the MX graph to SX before IPOPT): False. The mapped step functions keep
the derivative graphs small; expanding 300 RK4 steps costs seconds of set-up."""


@dataclass(frozen=True)
class Problem:
    """The optimal-control problem (module docstring): the formation, the initial data,
    the horizon ``N h``."""

    masses: Array          # (s,)
    edges: NDArray[np.int64]  # (E, 2)
    distances: Array       # (E,)
    gains: Array           # (E,)
    q0: Array              # (s, n)
    v0: Array              # (s, n)
    h: float
    steps: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.q0.shape[0], self.q0.shape[1]

    @property
    def horizon(self) -> float:
        return self.h * self.steps


@dataclass
class Solution:
    """One transcription's optimum: positions (N+1, s, n), velocities (RK4 only), inputs
    (N, s, n) and IPOPT's account of it."""

    name: str
    q: Array
    v: Array | None
    u: Array
    cost: float
    iterations: int
    solve_time: float
    violation: float
    status: str
    success: bool
    total_time: float = float("nan")
    """Wall time of the whole transcription: the Opti problem, its derivatives and IPOPT."""
    terminal_rest: float = float("nan")
    """The at-rest condition in the transcription's own model: max|p_N^+| (VI), max|v_N| (RK4)."""


def problem_from_spec(spec_path: Path = SPEC, steps: int | None = None, horizon: float | None = None) -> Problem:
    """The problem of the spec (its step, horizon and initial data); ``steps`` or ``horizon``
    override the spec's horizon (h stays the spec's step)."""
    from vigen.spec import load_spec

    spec = load_spec(spec_path)
    if spec.initial is None or spec.potential.kind != "distance" or spec.force.kind != "consensus":
        raise ValueError(f"{spec_path}: the example needs the built-in distance potential and consensus force")
    h = float(spec.discretization.step)
    if steps is None:
        t = float(horizon if horizon is not None else spec.horizon or 3.0)
        steps = int(round(t / h))
    return Problem(masses=np.array(spec.masses, dtype=np.float64), edges=np.array(spec.edges, dtype=np.int64),
                   distances=np.array(spec.potential.distances, dtype=np.float64),
                   gains=np.array(spec.force.gains, dtype=np.float64),
                   q0=np.array(spec.initial.positions, dtype=np.float64),
                   v0=np.array(spec.initial.velocities, dtype=np.float64), h=h, steps=int(steps))


def edge_lengths(problem: Problem, q: Any) -> Any:
    """|q_i - q_j| per edge, for q flat (s n) agent-major: numbers or CasADi symbols."""
    s, n = problem.shape
    out: list[Any] = []
    for i, j in problem.edges:
        r = q[int(i) * n:(int(i) + 1) * n] - q[int(j) * n:(int(j) + 1) * n]
        out.append(ca.sqrt(ca.sumsqr(r)) if isinstance(r, (ca.MX, ca.SX)) else float(np.linalg.norm(r)))
    return ca.vertcat(*out) if isinstance(out[0], (ca.MX, ca.SX)) else np.array(out)


def _ipopt(opti: ca.Opti, quiet: bool) -> None:
    opti.solver("ipopt", {"print_time": False, "record_time": True, "expand": EXPAND},
                {"print_level": 0 if quiet else 5, "sb": "yes", "tol": 1e-10, "constr_viol_tol": 1e-10,
                 "max_iter": 500, "mu_strategy": "adaptive"})


def _finish(opti: ca.Opti, name: str, quiet: bool) -> tuple[Any, dict[str, Any], bool]:
    sol: Any
    try:
        sol = opti.solve()
        ok = True
    except RuntimeError:
        sol = opti.debug
        ok = False
    stats = opti.stats()
    return sol, stats, ok and bool(stats.get("success", False))


def _violation(stats: dict[str, Any]) -> float:
    it = stats.get("iterations") or {}
    pr = it.get("inf_pr") or [float("nan")]
    return float(pr[-1])


# ------------------------------------------------------------------ the VI transcription


def solve_vi(stepper: Any, problem: Problem, quiet: bool = True) -> Solution:
    """DMOC: the forced DEL equations of ``stepper`` (a CasADi stepper with control, the
    ``stepper.casadi`` object of ``vigen.load(folder, "casadi")``) in residual form."""
    s, n = problem.shape
    size, N, h = s * n, problem.steps, problem.h
    if stepper.CONTROL != "force" or abs(stepper.STEP - h) > 1e-15 * h:
        raise ValueError("the stepper must have control inputs and the problem's step")
    if stepper.START != "legendre":
        raise ValueError("the VI transcription uses the Legendre start")
    c_minus = float(stepper.C_MINUS)
    q0, v0 = problem.q0.reshape(-1), problem.v0.reshape(-1)
    start = time.perf_counter()
    opti = ca.Opti()
    Q = opti.variable(size, N)         # q_1 .. q_N
    U = opti.variable(size, N)         # u_0 .. u_{N-1}
    Qall = ca.horzcat(ca.DM(q0), Q)    # q_0 .. q_N
    # Legendre start: p_0(q_0, v_0) + h c_- u_0 - p^-(q_0, q_1) = 0
    p0 = stepper.p_initial_function(q0, v0)
    opti.subject_to(p0 + h * c_minus * U[:, 0] - stepper.p_minus_function(q0, Q[:, 0]) == 0)
    # the forced DEL equations, k = 1 .. N-1, one mapped call
    if N >= 2:
        res = stepper.residual_function.map(N - 1)
        opti.subject_to(ca.vec(res(Qall[:, :N - 1], Qall[:, 1:N], Qall[:, 2:], U[:, :N - 1], U[:, 1:])) == 0)
    # at rest at T: p_N^+ = p^+(q_{N-1}, q_N) + h c_+ u_{N-1} = 0; the target shape at q_N
    p_end = stepper.momentum_function(Qall[:, N - 1], Qall[:, N], U[:, N - 1])
    opti.subject_to(p_end == 0)
    opti.subject_to(edge_lengths(problem, Qall[:, N]) == ca.DM(problem.distances))
    opti.minimize(h * ca.sumsqr(U))
    # initial guess: the uncontrolled rollout
    guess = np.asarray(stepper.simulate(problem.q0, problem.v0, N), dtype=np.float64)
    opti.set_initial(Q, guess[1:].reshape(N, size).T)
    opti.set_initial(U, 0.0)
    _ipopt(opti, quiet)
    sol, stats, ok = _finish(opti, "vi", quiet)
    q = np.vstack([q0[None], np.asarray(sol.value(Q)).reshape(size, N).T]).reshape(N + 1, s, n)
    u = np.asarray(sol.value(U)).reshape(size, N).T.reshape(N, s, n)
    rest = float(np.max(np.abs(np.asarray(sol.value(p_end)))))
    return Solution("variational (DMOC)", q, None, u, float(sol.value(opti.f)), int(stats.get("iter_count", -1)),
                    float(stats.get("t_wall_total", float("nan"))), _violation(stats),
                    str(stats.get("return_status", "")), ok, time.perf_counter() - start, rest)


# ------------------------------------------------------------------ the RK4 transcription


def ode(problem: Problem) -> ca.Function:
    """``(x, u) -> x'`` with x = (q, v) flat: ``q' = v``, ``m v' = -grad V(q) - Lbar v + u``."""
    s, n = problem.shape
    size = s * n
    x, u = ca.SX.sym("x", 2 * size), ca.SX.sym("u", size)
    q, v = x[:size], x[size:]
    force = [ca.SX.zeros(n) for _ in range(s)]
    for (i, j), d, w in zip(problem.edges, problem.distances, problem.gains, strict=True):
        i, j = int(i), int(j)
        r = q[i * n:(i + 1) * n] - q[j * n:(j + 1) * n]
        dv = v[i * n:(i + 1) * n] - v[j * n:(j + 1) * n]
        f = -(ca.sumsqr(r) - d * d) * r - w * dv
        force[i] = force[i] + f
        force[j] = force[j] - f
    acc = ca.vertcat(*[(force[i] + u[i * n:(i + 1) * n]) / problem.masses[i] for i in range(s)])
    return ca.Function("ode", [x, u], [ca.vertcat(v, acc)], ["x", "u"], ["xdot"])


def rk4_step(problem: Problem) -> ca.Function:
    """One classical RK4 step of :func:`ode` with the input held: ``(x_k, u_k) -> x_{k+1}``."""
    f = ode(problem)
    size = problem.shape[0] * problem.shape[1]
    x, u = ca.SX.sym("x", 2 * size), ca.SX.sym("u", size)
    h = problem.h
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return ca.Function("rk4", [x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "u"], ["x_next"])


def rk4_rollout(problem: Problem, u: Array | None = None) -> Array:
    """x_0 .. x_N of the RK4 transcription under the inputs u (N, s, n) (zero: None)."""
    step = rk4_step(problem)
    s, n = problem.shape
    x = np.concatenate([problem.q0.reshape(-1), problem.v0.reshape(-1)])
    out = [x]
    for k in range(problem.steps):
        uk = np.zeros(s * n) if u is None else u[k].reshape(-1)
        x = np.asarray(step(x, uk), dtype=np.float64).reshape(-1)
        out.append(x)
    return np.array(out)


def solve_rk4(problem: Problem, quiet: bool = True) -> Solution:
    """Multiple shooting with RK4: x_{k+1} = RK4(x_k, u_k), v_N = 0, the shape at q_N."""
    s, n = problem.shape
    size, N, h = s * n, problem.steps, problem.h
    step = rk4_step(problem).map(N)
    x0 = np.concatenate([problem.q0.reshape(-1), problem.v0.reshape(-1)])
    start = time.perf_counter()
    opti = ca.Opti()
    X = opti.variable(2 * size, N)     # x_1 .. x_N
    U = opti.variable(size, N)         # u_0 .. u_{N-1}
    Xall = ca.horzcat(ca.DM(x0), X)
    opti.subject_to(ca.vec(step(Xall[:, :N], U) - X) == 0)
    opti.subject_to(X[size:, N - 1] == 0)
    opti.subject_to(edge_lengths(problem, X[:size, N - 1]) == ca.DM(problem.distances))
    opti.minimize(h * ca.sumsqr(U))
    guess = rk4_rollout(problem)
    opti.set_initial(X, guess[1:].T)
    opti.set_initial(U, 0.0)
    _ipopt(opti, quiet)
    sol, stats, ok = _finish(opti, "rk4", quiet)
    xs = np.vstack([x0[None], np.asarray(sol.value(X)).reshape(2 * size, N).T])
    u = np.asarray(sol.value(U)).reshape(size, N).T.reshape(N, s, n)
    q, v = xs[:, :size].reshape(N + 1, s, n), xs[:, size:].reshape(N + 1, s, n)
    return Solution("RK4 (multiple shooting)", q, v, u, float(sol.value(opti.f)), int(stats.get("iter_count", -1)),
                    float(stats.get("t_wall_total", float("nan"))), _violation(stats),
                    str(stats.get("return_status", "")), ok, time.perf_counter() - start, float(np.max(np.abs(v[-1]))))


# ------------------------------------------------------------------ checks


def exact_rollout(problem: Problem, u: Array, rtol: float = 1e-11) -> tuple[Array, Array]:
    """(q(T), v(T)) of the continuous system under the held inputs u (N, s, n), DOP853."""
    f = ode(problem)
    s, n = problem.shape
    x = np.concatenate([problem.q0.reshape(-1), problem.v0.reshape(-1)])
    for k in range(problem.steps):
        uk = u[k].reshape(-1)
        run = solve_ivp(lambda t, y, uk=uk: np.asarray(f(y, uk), dtype=np.float64).reshape(-1),
                        (0.0, problem.h), x, method="DOP853", rtol=rtol, atol=rtol)
        x = run.y[:, -1]
    return x[:s * n].reshape(s, n), x[s * n:].reshape(s, n)


def shape_error(problem: Problem, q: Array) -> float:
    """max_e | |q_i - q_j| - d_e | at the state q (s, n)."""
    return float(np.max(np.abs(edge_lengths(problem, q.reshape(-1)) - problem.distances)))


def with_step(spec_path: Path, step: float, folder: Path) -> Path:
    """A copy of the spec in ``folder`` with ``discretization.step`` = ``step``."""
    import re

    text, count = re.subn(r"(?m)^(\s+step:)\s*\S+", lambda m: f"{m.group(1)} {step!r}",
                          spec_path.read_text(encoding="utf-8"), count=1)
    if count != 1:
        raise ValueError(f"{spec_path}: no discretization step to replace")
    out = folder / spec_path.name
    out.write_text(text, encoding="utf-8")
    return out


def build_stepper(spec_path: Path = SPEC, out: Path | None = None) -> tuple[Any, Any]:
    """(python stepper, casadi stepper) of the spec, built into ``out`` (a temporary folder)."""
    import vigen
    from vigen.build import build

    out = Path(tempfile.mkdtemp(prefix="vigen-ocp-")) if out is None else out
    folder = out / build(spec_path, out).name
    return vigen.load(folder, "python"), vigen.load(folder, "casadi")


def compare(problem: Problem, python_stepper: Any, casadi_stepper: Any, quiet: bool = True,
            exact: bool = True) -> dict[str, Any]:
    """Both transcriptions and their checks (``exact``: also drive the continuous system
    with each solution's inputs)."""
    vi = solve_vi(casadi_stepper.casadi, problem, quiet)
    rk = solve_rk4(problem, quiet)
    N, h = problem.steps, problem.h
    # the VI's optimal inputs re-simulated by the generated Python module
    traj = python_stepper.simulate(problem.q0, problem.v0, N, u=vi.u)
    p_end = python_stepper.momentum(traj[-2], traj[-1], u_prev=vi.u[-1])
    vi_check = {"rollout defect": float(np.max(np.abs(traj - vi.q))),
                "shape error": shape_error(problem, traj[-1]),
                "rest: max|p_N^+|": float(np.max(np.abs(p_end))),
                "max|q_N - q_{N-1}|/h": float(np.max(np.abs(traj[-1] - traj[-2]))) / h}
    xs = rk4_rollout(problem, rk.u)
    size = problem.shape[0] * problem.shape[1]
    rk_check = {"rollout defect": float(np.max(np.abs(xs[:, :size].reshape(vi.q.shape) - rk.q))),
                "shape error": shape_error(problem, xs[-1, :size]),
                "rest: max|v_N|": float(np.max(np.abs(xs[-1, size:])))}
    continuous = {}
    for sol in (vi, rk) if exact else ():
        qT, vT = exact_rollout(problem, sol.u)
        continuous[sol.name] = {"shape error": shape_error(problem, qT), "max|v(T)|": float(np.max(np.abs(vT)))}
    return {"vi": vi, "rk4": rk, "vi_check": vi_check, "rk4_check": rk_check, "exact": continuous,
            "cost_gap": abs(vi.cost - rk.cost) / max(abs(rk.cost), 1e-300)}


def table(problem: Problem, result: dict[str, Any]) -> str:
    """The comparison as a Markdown table."""
    vi, rk = result["vi"], result["rk4"]
    ex = result["exact"]
    rows = [
        ("IPOPT status", vi.status, rk.status),
        ("IPOPT iterations", str(vi.iterations), str(rk.iterations)),
        ("solve time (IPOPT wall) [s]", f"{vi.solve_time:.3f}", f"{rk.solve_time:.3f}"),
        ("set-up + solve (wall) [s]", f"{vi.total_time:.2f}", f"{rk.total_time:.2f}"),
        ("max constraint violation", f"{vi.violation:.1e}", f"{rk.violation:.1e}"),
        ("optimal cost h Σ ‖u_k‖²", f"{vi.cost:.6f}", f"{rk.cost:.6f}"),
        ("unknowns", str(vi.u.size + vi.q[1:].size), str(rk.u.size + rk.q[1:].size * 2)),
        ("own model: at rest (VI: max abs p_N^+, RK4: max abs v_N)", f"{result['vi_check']['rest: max|p_N^+|']:.1e}",
         f"{result['rk4_check']['rest: max|v_N|']:.1e}"),
        ("own model: shape error, max abs(‖q_i - q_j‖ - d)", f"{result['vi_check']['shape error']:.1e}",
         f"{result['rk4_check']['shape error']:.1e}"),
        ("own model: rollout defect, max abs(q_sim - q_opt)", f"{result['vi_check']['rollout defect']:.1e}",
         f"{result['rk4_check']['rollout defect']:.1e}"),
    ]
    if ex:
        rows += [("continuous system: shape error", f"{ex[vi.name]['shape error']:.1e}",
                  f"{ex[rk.name]['shape error']:.1e}"),
                 ("continuous system: max abs v(T)", f"{ex[vi.name]['max|v(T)|']:.1e}",
                  f"{ex[rk.name]['max|v(T)|']:.1e}")]
    head = (f"T = {problem.horizon:g} s, h = {problem.h:g}, N = {problem.steps}; "
            f"relative cost difference abs(J_VI - J_RK4) / J_RK4 = {result['cost_gap']:.2%}")
    lines = [head, "", f"| | {vi.name} | {rk.name} |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", type=Path, default=SPEC)
    ap.add_argument("--steps", type=int, default=None, help="N (default: the spec's horizon / step)")
    ap.add_argument("--horizon", type=float, default=None, help="T (default: the spec's horizon)")
    ap.add_argument("--step", type=float, default=None, help="h (default: the spec's; builds a copy of the spec)")
    ap.add_argument("--verbose", action="store_true", help="IPOPT's own output")
    args = ap.parse_args(argv)
    if args.steps is not None and args.horizon is not None:
        ap.error("give --steps or --horizon, not both (N = T / h)")
    if args.steps is not None and args.steps < 2:
        ap.error(f"--steps must be at least 2 (the start and one step), got {args.steps}")
    for name, value in (("--horizon", args.horizon), ("--step", args.step)):
        if value is not None and not (math.isfinite(value) and value > 0):
            ap.error(f"{name} must be a positive finite number, got {value}")
    from vigen.errors import VigenError

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vigen-ocp-") as tmp:
        spec = args.spec
        if args.step is not None:
            spec = with_step(spec, args.step, Path(tmp))
        try:
            py, cs = build_stepper(spec, Path(tmp) / "out")
            problem = problem_from_spec(spec, args.steps, args.horizon)
            if problem.steps < 2:
                ap.error(f"the horizon gives N = {problem.steps} steps of h = {problem.h}; expected at least 2")
            t1 = time.perf_counter()
            result = compare(problem, py, cs, quiet=not args.verbose)
        except (VigenError, ValueError) as exc:  # a bad spec, or a rollout that blows up at this step
            print(f"optimal_control: {exc}", file=sys.stderr)
            return 1
    print(table(problem, result))
    print(f"\n(build and load {t1 - t0:.1f} s, both solves and the checks {time.perf_counter() - t1:.1f} s)")
    return 0 if result["vi"].success and result["rk4"].success else 1

if __name__ == "__main__":
    raise SystemExit(main())
