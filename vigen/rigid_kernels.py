r"""The kernels of a formation of rigid agents, derived by SymPy (docs/math.md section 14).

One symbolic agent and one symbolic edge, whatever the number of agents, as for point masses
(:mod:`vigen.model`). The Lie group variational integrator (the trapezoidal split of Lee, Leok
and McClamroch) needs, per agent and per edge:

- ``pos_agent(q, u, t, par) -> f, dfdu``: the agent's own force ``F_i(q, u)`` at a node of the
  force rule, with the chord velocity ``u = (q_{k+1} - q_k)/h``, and its Jacobian in ``u``;
- ``pos_edge(qi, qj, ui, uj, t, par) -> fi, fj, dii, dij, dji, djj``: the edge's forces on i and j,
  ``-dV/dq_i + F_ij`` and ``-dV/dq_j + F_ji`` (the position potential and force of the spec), and
  their four Jacobian blocks in ``u_i``, ``u_j``;
- ``att_edge(Ri, Rj, qi, qj, par) -> Mi, Mj, fi, fj``: the attitude potential ``U(R_i, R_j, r)``'s
  body moments on i and j and its forces ``-dU/dq_i``, ``-dU/dq_j``. With ``G = dU/dR`` (Euclidean)
  and ``A = G^T R``, 3-D ``M = vee(A - A^T)``; 2-D ``M = -dU/dtheta`` (``R = rot(theta)``);
- ``torque(R, W, t, par) -> tau, dtau``: the body torque ``-c Omega`` or the spec's expression,
  and its Jacobian in ``Omega`` (the end torque is implicit in ``Pi_{k+1}``);
- ``energy_edge(qi, qj, Ri, Rj, par) -> V``: ``V_ij + U_ij``, for the energy diagnostic.

Attitudes are inputs as 9 numbers (``R`` row-major) in 3-D and one angle in 2-D. Every kernel
reads its own parameter table ``par`` (one row per agent or edge). The kernels are printed by
the Python, C and CasADi backends in the same way: nothing numeric is decided here.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .errors import SpecError, UserError
from .expr import parse_expression
from .model import TIME, build_model
from .spec_model import Parameter, Spec


@dataclass(frozen=True)
class RigidKernel:
    """One kernel: ordered ``inputs`` (name -> symbols), ordered ``outputs`` (name -> expressions),
    and its parameter table: ``params`` (symbols, the input ``par``) with ``values`` (one tuple per
    parameter, one value per agent or edge). ``per`` is ``agent`` or ``edge``."""

    name: str
    per: str
    inputs: tuple[tuple[str, tuple[sp.Symbol, ...]], ...]
    outputs: tuple[tuple[str, tuple[sp.Expr, ...]], ...]
    params: tuple[sp.Symbol, ...]
    values: tuple[tuple[float, ...], ...]

    def output(self, name: str) -> tuple[sp.Expr, ...]:
        return dict(self.outputs)[name]

    @property
    def zero(self) -> bool:
        """Whether every output is identically zero (the backends then skip the kernel)."""
        return all(e == 0 for _, out in self.outputs for e in out)


@dataclass(frozen=True)
class RigidKernels:
    """Every kernel of a rigid formation, with what the steppers decide from them:
    ``velocity_forces`` (the position step solves for ``u`` by Newton), ``implicit_torque``
    (the end torque depends on ``Omega``: Newton on ``Pi_{k+1}``), ``time_dependent``."""

    dim: int
    rot: int
    """Numbers per attitude: 9 in 3-D (R row-major), 1 in 2-D (the angle)."""
    mom: int
    """Components of an angular momentum or moment: 3 in 3-D, 1 in 2-D."""
    pos_agent: RigidKernel
    pos_edge: RigidKernel
    att_edge: RigidKernel
    torque: RigidKernel
    energy_edge: RigidKernel
    velocity_forces: bool
    implicit_torque: bool
    time_dependent: bool
    description: tuple[str, ...]

    @property
    def kernels(self) -> tuple[RigidKernel, ...]:
        return (self.pos_agent, self.pos_edge, self.att_edge, self.torque, self.energy_edge)


def _syms(prefix: str, count: int) -> tuple[sp.Symbol, ...]:
    return tuple(sp.Symbol(f"{prefix}{k}", real=True) for k in range(count))


def rot2(theta: sp.Symbol) -> sp.Matrix:
    """``[[cos, -sin], [sin, cos]]`` of an angle."""
    return sp.Matrix([[sp.cos(theta), -sp.sin(theta)], [sp.sin(theta), sp.cos(theta)]])


def rotation_of(dim: int, state: tuple[sp.Symbol, ...]) -> sp.Matrix:
    """The rotation matrix of an attitude input: 3-D the 9 numbers row-major, 2-D ``rot2(angle)``."""
    if dim == 3:
        return sp.Matrix(3, 3, list(state))
    return rot2(state[0])


def moments(dim: int, U: sp.Expr, state: tuple[sp.Symbol, ...]) -> tuple[sp.Expr, ...]:
    """Body moment of ``U`` on an attitude: 3-D ``vee(A - A^T)``, ``A = (dU/dR)^T R``; 2-D ``-dU/dtheta``."""
    if dim == 2:
        return (-sp.diff(U, state[0]),)
    R = rotation_of(3, state)
    G = sp.Matrix(3, 3, [sp.diff(U, x) for x in state])
    A = G.T * R
    return (A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])


def _expr(x: object) -> sp.Expr:
    """A model term as a SymPy expression (the model's zeros may be plain ints)."""
    if isinstance(x, sp.Expr):
        return x
    if isinstance(x, int):
        return sp.Integer(x)
    raise TypeError(f"not a SymPy expression: {type(x).__name__}")


def _jac(f: tuple[sp.Expr, ...], xs: tuple[sp.Symbol, ...]) -> tuple[sp.Expr, ...]:
    """Row-major Jacobian ``df_a/dx_b``."""
    return tuple(sp.diff(fa, x) for fa in f for x in xs)


def _sized_jac(where: tuple[object, str], f: tuple[sp.Expr, ...], xs: tuple[sp.Symbol, ...],
               source: str) -> tuple[sp.Expr, ...]:
    """:func:`_jac` after :func:`_check_size`."""
    _check_size(where, f, xs, source)
    return _jac(f, xs)


def _values(params: tuple[Parameter, ...]) -> tuple[tuple[float, ...], ...]:
    return tuple(p.values for p in params)


def _check_size(where: tuple[object, str], exprs: tuple[sp.Expr, ...], xs: tuple[sp.Symbol, ...],
                source: str) -> None:
    """Refuse derivatives whose estimated size exceeds the ``jacobian_ops`` ceiling before SymPy builds
    them (as :func:`vigen.discrete._check_jacobian_size` does for point masses): the product rule
    squares the size of a product of sums. ``where`` is the spec's expression (or None) and its path."""
    from .expr import derivative_size
    from .limits import limits_from_env

    limit = limits_from_env().jacobian_ops
    cap = 100 * limit
    ops = 0
    for e in exprs:
        for x in xs:
            ops = min(cap, ops + derivative_size(e, x, cap=cap))
    if ops > limit:
        expr, path = where
        raise SpecError(source, getattr(expr, "line", None), path,
                        f"the derivatives of the expression would have about {ops} operations; expected at most "
                        f"{limit} (limit VIGEN_MAX_JACOBIAN_OPS): a smaller expression")


def derive_rigid(spec: Spec) -> RigidKernels:
    """The kernels of ``spec`` (which has rigid agents)."""
    rigid = spec.rigid
    assert rigid is not None
    n = spec.dimension
    rot, mom = (9, 3) if n == 3 else (1, 1)
    model = build_model(spec)
    am, em = model.agent, model.edge
    t = TIME
    notes: list[str] = []

    # -- positions: the spec's model, at the chord velocity u
    q, u = tuple(am.q), tuple(am.v)
    apar = _syms("pa", len(am.params))
    f_agent = tuple(_expr(c).xreplace(dict(zip(am.params, apar, strict=True))) for c in am.force)
    pos_agent = RigidKernel(
        "pos_agent", "agent",
        (("q", q), ("u", u), ("t", (t,)), ("par", apar)),
        (("f", f_agent), ("dfdu", _sized_jac((spec.agent_force.expr if spec.agent_force else None,
                                                       "agent_force.expr"), f_agent, u, spec.source))),
        apar, am.values)
    qi, qj, vi, vj = tuple(em.qi), tuple(em.qj), tuple(em.vi), tuple(em.vj)
    V = em.potential
    fi = tuple(-sp.diff(V, x) + c for x, c in zip(qi, em.force_i, strict=True))
    fj = tuple(-sp.diff(V, x) + c for x, c in zip(qj, em.force_j(), strict=True))
    epar = _syms("pe", len(em.params))
    sub = dict(zip(em.params, epar, strict=True))
    fi = tuple(_expr(e).xreplace(sub) for e in fi)
    fj = tuple(_expr(e).xreplace(sub) for e in fj)
    pos_edge = RigidKernel(
        "pos_edge", "edge",
        (("qi", qi), ("qj", qj), ("ui", vi), ("uj", vj), ("t", (t,)), ("par", epar)),
        (("fi", fi), ("fj", fj), ("dii", _sized_jac((spec.force.expr, "force.expr"), fi, vi, spec.source)),
         ("dij", _jac(fi, vj)), ("dji", _jac(fj, vi)), ("djj", _jac(fj, vj))),
        epar, em.values)

    # -- attitudes: the edge potential U(R_i, R_j, r) and the body torque
    att = rigid.attitude
    Ri_s, Rj_s = _syms("Ri", rot), _syms("Rj", rot)
    Ri, Rj = rotation_of(n, Ri_s), rotation_of(n, Rj_s)
    aqi, aqj = _syms("aqi", n), _syms("aqj", n)
    if att.potential == "alignment":
        k = sp.Symbol("ka", real=True)
        U: sp.Expr = k * (n - sum((Ri[a, b] * Rj[a, b] for a in range(n) for b in range(n)), sp.Integer(0)))
        upar: tuple[sp.Symbol, ...] = (k,)
        uvals: tuple[tuple[float, ...], ...] = (att.alignment_gains,)
        notes.append("attitude potential: alignment k tr(I - R_i^T R_j)")
    elif att.potential == "expression":
        assert att.potential_expr is not None
        upar = _syms("pu", len(att.potential_parameters))
        names = {p.name: s for p, s in zip(att.potential_parameters, upar, strict=True)}
        qiv, qjv = sp.Matrix(aqi), sp.Matrix(aqj)
        U = _parse(att.potential_expr, {"R_i": Ri, "R_j": Rj, "r": qiv - qjv}, names, "scalar", n, spec.source)
        uvals = _values(att.potential_parameters)
        notes.append(f"attitude potential: {att.potential_expr.text}")
    else:
        U, upar, uvals = sp.Integer(0), (), ()
    _check_size((att.potential_expr, "attitude.potential.expr"), (U,), Ri_s + Rj_s + aqi + aqj, spec.source)
    Mi, Mj = moments(n, U, Ri_s), moments(n, U, Rj_s)
    att_edge = RigidKernel(
        "att_edge", "edge",
        (("Ri", Ri_s), ("Rj", Rj_s), ("qi", aqi), ("qj", aqj), ("par", upar)),
        (("Mi", Mi), ("Mj", Mj), ("fi", tuple(-sp.diff(U, x) for x in aqi)),
         ("fj", tuple(-sp.diff(U, x) for x in aqj))),
        upar, uvals)
    R_s, W_s = _syms("R", rot), _syms("W", mom)
    if att.force == "damping":
        c = sp.Symbol("c", real=True)
        tau: tuple[sp.Expr, ...] = tuple(-c * w for w in W_s)
        tpar: tuple[sp.Symbol, ...] = (c,)
        tvals: tuple[tuple[float, ...], ...] = (att.damping,)
        notes.append("body torque: damping -c Omega")
    elif att.force == "expression":
        assert att.force_expr is not None
        tpar = _syms("pt", len(att.force_parameters))
        names = {p.name: s for p, s in zip(att.force_parameters, tpar, strict=True)}
        variables: dict[str, sp.Expr | sp.Matrix] = {"R": rotation_of(n, R_s), "t": t}
        if n == 3:
            variables["Omega"] = sp.Matrix(W_s)
            value = _parse(att.force_expr, variables, names, "vector", 3, spec.source)
            tau = tuple(value)
        else:
            variables["omega"] = W_s[0]
            tau = (_parse(att.force_expr, variables, names, "scalar", 2, spec.source),)
        tvals = _values(att.force_parameters)
        notes.append(f"body torque: {att.force_expr.text}")
    else:
        tau, tpar, tvals = tuple(sp.Integer(0) for _ in W_s), (), ()
    _check_size((att.force_expr, "attitude.force.expr"), tau, W_s, spec.source)
    torque = RigidKernel(
        "torque", "agent",
        (("R", R_s), ("W", W_s), ("t", (t,)), ("par", tpar)),
        (("tau", tau), ("dtau", _jac(tau, W_s))),
        tpar, tvals)

    # -- energy: V_ij(q_i, q_j) + U_ij(R_i, R_j, r) per edge
    eqsub = {**sub, **dict(zip(aqi, qi, strict=True)), **dict(zip(aqj, qj, strict=True))}
    Ve = _expr(V).xreplace(eqsub) + U.xreplace(eqsub)
    energy_edge = RigidKernel(
        "energy_edge", "edge",
        (("qi", qi), ("qj", qj), ("Ri", Ri_s), ("Rj", Rj_s), ("par", epar + upar)),
        (("V", (Ve,)),),
        epar + upar, em.values + uvals)

    velocity = any(e != 0 for e in pos_agent.output("dfdu")) or any(
        e != 0 for k in ("dii", "dij", "dji", "djj") for e in pos_edge.output(k))
    implicit_torque = any(e != 0 for e in torque.output("dtau"))
    timed = any(t in e.free_symbols for kern in (pos_agent, pos_edge, torque)
                for _, out in kern.outputs for e in out)
    return RigidKernels(n, rot, mom, pos_agent, pos_edge, att_edge, torque, energy_edge,
                        velocity, implicit_torque, timed, tuple(notes))


def _parse(expr: object, variables: dict[str, sp.Expr | sp.Matrix], params: dict[str, sp.Symbol],
           shape: str, dim: int, source: str) -> sp.Expr:
    from .spec_model import Expression

    assert isinstance(expr, Expression)
    try:
        out = parse_expression(expr, variables, params, shape=shape, dim=dim, file=source)  # type: ignore[arg-type]
    except ValueError as exc:  # a variable the parser cannot take: vigen's own bug
        raise UserError(f"{source}: {expr.path}: {exc}") from None
    return out  # type: ignore[return-value]
