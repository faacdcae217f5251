"""The CasADi backend with time-dependent models and prescribed agents (formation leaders).

A time-dependent stepper's CasADi forms take the time ``t`` of their ``q`` (``t0`` of ``q0``)
as one more scalar input, last, so they stay differentiable in it; the numpy-level object
takes ``t=`` / ``t0=``. Implicit steps match ``p^-`` to ``plan.solve_plus`` (``p_target``
with leaders, whose rows are pinned to the prescribed motion). Everything is checked against
the hand-written reference :class:`vigen.reference.ResidualVI` step by step.

The folders hold only the normalized ``spec.yaml`` (what :func:`load_casadi` reads), so the
tests do not depend on the other backends' generated files.
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from tests.helpers import SPECS
from vigen.backends.casadi.load import load_casadi
from vigen.backends.casadi.runtime import CasadiStepper
from vigen.reference import ResidualVI
from vigen.spec import normalized_spec, parse_spec_text
from vigen.verify import reference_integrator

MIDPOINT = ("lagrangian: trapezoidal, force: trapezoidal", "lagrangian: midpoint, force: midpoint")

SOURCES: dict[str, tuple[str, tuple[str, str] | None]] = {
    "lead_velocity": ("lead_velocity", None),              # explicit-global, velocity leader
    "lead_path": ("lead_path", None),                      # explicit-global, path leader in t, force in t
    "time_force_implicit": ("time_force_implicit", None),  # implicit, edge force in sin(t)
    "mismatch_local": ("mismatch_local", None),            # explicit-local, autonomous
    "lead_path_mid": ("lead_path", MIDPOINT),              # implicit with a path leader and time
    "lead_velocity_mid": ("lead_velocity", MIDPOINT),      # implicit with a velocity leader
}
EXPECTED = {"lead_velocity": ("explicit-global", False, (0,)), "lead_path": ("explicit-global", True, (0,)),
            "time_force_implicit": ("implicit", True, ()), "mismatch_local": ("explicit-local", False, ()),
            "lead_path_mid": ("implicit", True, (0,)), "lead_velocity_mid": ("implicit", False, (0,))}
T0 = 0.37
"""A nonzero initial time (time-dependent steppers)."""


@dataclass
class Case:
    stepper: CasadiStepper
    ref: ResidualVI
    q0: np.ndarray
    v0: np.ndarray
    t0: float
    tol: float  # per-step relative agreement with the reference


def _path(t: float) -> np.ndarray:
    """lead_path's prescribed leader position."""
    return np.array([4.0 * np.cos(t / 2.0), 4.0 * np.sin(t / 2.0)])


def _initial(name: str, s: int, n: int, t0: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    ang = 2.0 * np.pi * np.arange(s) / s
    q0 = np.zeros((s, n))
    q0[:, 0], q0[:, 1] = 3.0 * np.cos(ang), 3.0 * np.sin(ang)
    if n == 3:
        q0[:, 2] = rng.normal(size=s)
    q0 += 0.1 * rng.normal(size=(s, n))
    v0 = 0.2 * rng.normal(size=(s, n))
    if name.startswith("lead_velocity"):
        v0[0] = [1.0, 0.5]
    if name.startswith("lead_path"):
        q0[0] = _path(t0)
        v0[0] = [-2.0 * np.sin(t0 / 2.0), 2.0 * np.cos(t0 / 2.0)]
    return q0, v0


@pytest.fixture(scope="module")
def _with_derivatives() -> Iterator[None]:
    """The steppers are planned with their derivative kernels (tests/conftest.py skips them by
    default, with VIGEN_MAX_DERIVATIVE_OPS=1): the jacobian tests here need them."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("VIGEN_MAX_DERIVATIVE_OPS", raising=False)
        yield


@pytest.fixture(scope="module")
def cases(tmp_path_factory: pytest.TempPathFactory, _with_derivatives: None) -> dict[str, Case]:
    root = tmp_path_factory.mktemp("casadi_time")
    out: dict[str, Case] = {}
    for name, (source, swap) in SOURCES.items():
        text = (SPECS / f"{source}.yaml").read_text(encoding="utf-8")
        if swap is not None:
            assert swap[0] in text
            text = text.replace(swap[0], swap[1]).replace(f"name: {source}", f"name: {name}")
        spec = parse_spec_text(text, f"{name}.yaml")
        folder = root / name
        folder.mkdir()
        spec_text, data = normalized_spec(spec)
        assert not data
        (folder / "spec.yaml").write_text(spec_text, encoding="utf-8")
        stepper = load_casadi(folder, {})
        t0 = T0 if stepper.TIME_DEPENDENT else 0.0
        q0, v0 = _initial(name, stepper.AGENTS, stepper.DIM, t0)
        tol = 1e-12 if stepper.plan.explicit else 1e-10
        out[name] = Case(stepper, reference_integrator(spec), q0, v0, t0, tol)
    return out


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


def _targs(c: Case, t: float) -> list[float]:
    return [t] if c.stepper.TIME_DEPENDENT else []


# ------------------------------------------------------------------ constants and signatures


@pytest.mark.parametrize("name", list(SOURCES))
def test_constants(cases: dict[str, Case], name: str) -> None:
    st = cases[name].stepper
    scheme, timed, leaders = EXPECTED[name]
    assert (st.SCHEME, st.TIME_DEPENDENT, st.LEADERS) == (scheme, timed, leaders)
    assert st.plan.solve_plus == ("p_target" if leaders else "p_plus")


@pytest.mark.parametrize("name", list(SOURCES))
def test_form_signatures(cases: dict[str, Case], name: str) -> None:
    """A time-dependent stepper's forms take ``t`` (``t0``) last; autonomous ones keep today's."""
    st = cases[name].stepper
    extra = ["t"] if st.TIME_DEPENDENT else []
    forms = {
        "step_function": ["q_prev", "q"], "start_function": ["q0", "v0"],
        "momentum_function": ["q_prev", "q"], "residual_function": ["q_prev", "q", "q_next"],
        "p_minus_function": ["q", "q_next"], "energy_function": ["q", "q_next"],
        "p_initial_function": ["q", "v0"], "jacobian_function": ["q_prev", "q"],
    }
    for attr, names in forms.items():
        assert getattr(st, attr).name_in() == names + extra, attr
    assert st.simulate_function(3).name_in() == ["q0", "v0"] + (["t0"] if st.TIME_DEPENDENT else [])
    assert st.jacobian_function.name_out() == ["J_prev", "J_cur"]


# ------------------------------------------------------------------ against the reference


@pytest.mark.parametrize("name", list(SOURCES))
def test_matches_reference_per_step(cases: dict[str, Case], name: str) -> None:
    """start and every step from the reference's own states, at t_k = t0 + k h."""
    c = cases[name]
    st, h, steps = c.stepper, c.stepper.STEP, 12
    traj = c.ref.run(c.q0, c.v0, steps, t0=c.t0)
    q1 = st.start(c.q0, c.v0, t=c.t0)
    assert _rel(q1, traj[1]) <= c.tol
    for k in range(1, steps):
        t = c.t0 + k * h
        got = st.step(traj[k - 1], traj[k], t=t)
        want = c.ref.step(traj[k - 1], traj[k], t=t)
        assert _rel(got, want) <= c.tol, (k, _rel(got, want))
        assert _rel(st.momentum(traj[k - 1], traj[k], t=t), c.ref.momentum_plus(traj[k - 1], traj[k], t)) <= 1e-12
        res = st.residual(traj[k - 1], traj[k], traj[k + 1], t=t)
        want_res = c.ref.residual(traj[k - 1], traj[k], traj[k + 1], t)
        assert np.max(np.abs(res - want_res)) <= 1e-12 * (1.0 + np.max(np.abs(c.ref.momentum_plus(
            traj[k - 1], traj[k], t))))
    whole = st.simulate(c.q0, c.v0, steps, t0=c.t0)
    assert _rel(whole, traj) <= 10 * c.tol


def test_time_matters(cases: dict[str, Case]) -> None:
    """A time-dependent step at another t gives another state (the t argument is used)."""
    for name in ("lead_path", "time_force_implicit", "lead_path_mid"):
        c = cases[name]
        traj = c.ref.run(c.q0, c.v0, 2, t0=c.t0)
        a = c.stepper.step(traj[0], traj[1], t=c.t0 + c.stepper.STEP)
        b = c.stepper.step(traj[0], traj[1], t=c.t0 + 1.0)
        assert np.max(np.abs(a - b)) > 1e-6, name


def test_leaders_follow_their_prescription(cases: dict[str, Case]) -> None:
    steps = 40
    for name in ("lead_path", "lead_path_mid"):
        c = cases[name]
        traj = c.stepper.simulate(c.q0, c.v0, steps, t0=c.t0)
        want = np.array([_path(c.t0 + k * c.stepper.STEP) for k in range(steps + 1)])
        assert np.max(np.abs(traj[:, 0] - want)) <= 1e-14, name
    for name in ("lead_velocity", "lead_velocity_mid"):
        c = cases[name]
        traj = c.stepper.simulate(c.q0, c.v0, steps)
        want = c.q0[0] + np.arange(steps + 1)[:, None] * c.stepper.STEP * np.array([1.0, 0.5])
        assert np.max(np.abs(traj[:, 0] - want)) <= 1e-13, name
        # the followers move (the pinned row does not freeze the formation)
        assert np.max(np.abs(traj[-1, 1:] - c.q0[1:])) > 1e-3


def test_momentum_is_physical_for_leaders(cases: dict[str, Case]) -> None:
    """momentum() is p^+ for every agent (a leader's too), not the solve's pinned target."""
    c = cases["lead_path_mid"]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 2, t0=c.t0)
    t = c.t0 + st.STEP
    p = st.momentum(traj[0], traj[1], t=t)
    target = st._vec(st._p_solve, traj[0], traj[1], t=[t])
    assert np.max(np.abs(p[1:] - target[1:])) <= 1e-14
    assert np.max(np.abs(target[0] - _path(t + st.STEP))) <= 1e-14
    assert np.max(np.abs(p[0] - target[0])) > 1e-3


# ------------------------------------------------------------------ CasADi forms


@pytest.mark.parametrize("name", ["lead_path", "time_force_implicit", "lead_path_mid"])
def test_simulate_function_from_nonzero_t0(cases: dict[str, Case], name: str) -> None:
    c = cases[name]
    st, steps = c.stepper, 15
    f = st.simulate_function(steps)
    traj = np.array(f(c.q0.reshape(-1), c.v0.reshape(-1), c.t0)).T.reshape(steps + 1, st.AGENTS, st.DIM)
    assert _rel(traj, st.simulate(c.q0, c.v0, steps, t0=c.t0)) <= 1e-12
    assert _rel(traj, c.ref.run(c.q0, c.v0, steps, t0=c.t0)) <= 10 * c.tol
    # the short forms too (no mapaccum for steps < 2)
    for short in (0, 1, 2):
        got = np.array(st.simulate_function(short)(c.q0.reshape(-1), c.v0.reshape(-1), c.t0))
        assert _rel(got.T.reshape(short + 1, st.AGENTS, st.DIM), traj[:short + 1]) <= 1e-12


@pytest.mark.parametrize("name", ["lead_path", "time_force_implicit", "lead_path_mid"])
def test_step_function_derivative_in_t(cases: dict[str, Case], name: str) -> None:
    """d q_{k+1}/d t by CasADi equals a central difference of the step in t."""
    c = cases[name]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 2, t0=c.t0)
    qp, qc = traj[0].reshape(-1), traj[1].reshape(-1)
    t = c.t0 + st.STEP
    ts = ca.MX.sym("t")
    dfdt = ca.Function("dstep_dt", [ts], [ca.jacobian(st.step_function(ca.DM(qp), ca.DM(qc), ts), ts)])
    got = np.array(dfdt(t)).reshape(-1)
    eps = 1e-5
    plus = np.array(st.step_function(qp, qc, t + eps)).reshape(-1)
    minus = np.array(st.step_function(qp, qc, t - eps)).reshape(-1)
    fd = (plus - minus) / (2 * eps)
    assert np.max(np.abs(got)) > 1e-8  # the step depends on t
    assert np.max(np.abs(got - fd)) <= 1e-7 * (1.0 + np.max(np.abs(fd)))
    # and the numpy step at t agrees with the function form
    assert np.max(np.abs(np.array(st.step_function(qp, qc, t)).reshape(-1)
                         - st.step(traj[0], traj[1], t=t).reshape(-1))) <= 1e-12 * (1 + np.max(np.abs(qc)))


def test_simulate_function_derivative_in_t0(cases: dict[str, Case]) -> None:
    c = cases["lead_path"]
    st, steps = c.stepper, 6
    f = st.simulate_function(steps)
    t0 = ca.MX.sym("t0")
    q0, v0 = ca.DM(c.q0.reshape(-1)), ca.DM(c.v0.reshape(-1))
    d = ca.Function("d", [t0], [ca.jacobian(ca.vec(f(q0, v0, t0)), t0)])
    got = np.array(d(c.t0)).reshape(-1)
    eps = 1e-5
    fd = (np.array(f(q0, v0, c.t0 + eps)) - np.array(f(q0, v0, c.t0 - eps))).T.reshape(-1) / (2 * eps)
    # ca.vec is column-major: the same order as the transposed trajectory flattened
    assert np.max(np.abs(got - fd)) <= 1e-7 * (1.0 + np.max(np.abs(fd)))


@pytest.mark.parametrize("name", ["lead_path", "time_force_implicit", "lead_velocity_mid", "lead_path_mid"])
def test_forms_match_numpy(cases: dict[str, Case], name: str) -> None:
    """start/momentum/residual/p_minus/energy/jacobian forms at t equal the numpy methods."""
    c = cases[name]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 3, t0=c.t0)
    t = c.t0 + st.STEP
    ta = _targs(c, t)
    qp, qc, qn = (x.reshape(-1) for x in traj[:3])

    def num(x: Any) -> np.ndarray:
        return np.array(x, dtype=np.float64).reshape(-1)

    assert np.max(np.abs(num(st.start_function(c.q0.reshape(-1), c.v0.reshape(-1), *_targs(c, c.t0)))
                         - st.start(c.q0, c.v0, t=c.t0).reshape(-1))) <= 1e-12 * 10
    assert np.max(np.abs(num(st.momentum_function(qp, qc, *ta)) - st.momentum(traj[0], traj[1], t=t).reshape(-1))) == 0
    assert np.max(np.abs(num(st.residual_function(qp, qc, qn, *ta))
                         - st.residual(traj[0], traj[1], traj[2], t=t).reshape(-1))) == 0
    assert np.max(np.abs(num(st.energy_function(qc, qn, *ta)) - st.energy(traj[1], traj[2], t=t))) == 0
    jp, jc = st.jacobian_function(qp, qc, *ta)
    j_prev, j_cur, _, q_next = st.jacobian(traj[0], traj[1], t=t)
    assert np.max(np.abs(np.array(jp) - j_prev)) <= 1e-9
    assert np.max(np.abs(np.array(jc) - j_cur)) <= 1e-9
    assert _rel(q_next, st.step(traj[0], traj[1], t=t)) == 0.0


@pytest.mark.parametrize("name", ["lead_velocity", "lead_path", "time_force_implicit", "lead_path_mid",
                                  "mismatch_local"])
def test_jacobian_against_differences(cases: dict[str, Case], name: str) -> None:
    """jacobian(t=) equals central differences of step(t=); with leaders B^{-1}'s rows of a
    leader are identity rows (its pinned rows of B are)."""
    c = cases[name]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 2, t0=c.t0)
    t = c.t0 + st.STEP
    kw = {"t": t} if st.TIME_DEPENDENT else {}
    j_prev, j_cur, b_inv, _ = st.jacobian(traj[0], traj[1], **kw)
    size, eps = st.AGENTS * st.DIM, 1e-6
    fd_prev, fd_cur = np.zeros((size, size)), np.zeros((size, size))
    for col in range(size):
        d = np.zeros(size)
        d[col] = eps
        d = d.reshape(st.AGENTS, st.DIM)
        fd_prev[:, col] = ((st.step(traj[0] + d, traj[1], **kw) - st.step(traj[0] - d, traj[1], **kw))
                           / (2 * eps)).reshape(-1)
        fd_cur[:, col] = ((st.step(traj[0], traj[1] + d, **kw) - st.step(traj[0], traj[1] - d, **kw))
                          / (2 * eps)).reshape(-1)
    assert np.max(np.abs(j_prev - fd_prev)) <= 1e-6
    assert np.max(np.abs(j_cur - fd_cur)) <= 1e-6
    n = st.DIM
    for i in st.LEADERS:
        rows = slice(i * n, (i + 1) * n)
        assert np.max(np.abs(b_inv[rows] - np.eye(size)[rows])) <= 1e-15  # round-off of the dense solve


def test_explicit_factor_is_pinned(cases: dict[str, Case]) -> None:
    """jacobian_function's folded B^{-1} of an explicit scheme is that of the pinned B: a path
    leader's next position depends on neither state, a velocity leader's on its own q_k only."""
    for name, own in (("lead_path", False), ("lead_velocity", True)):
        c = cases[name]
        st = c.stepper
        n, size = st.DIM, st.AGENTS * st.DIM
        traj = c.ref.run(c.q0, c.v0, 2, t0=c.t0)
        jp, jc = (np.array(x) for x in st.jacobian_function(traj[0].reshape(-1), traj[1].reshape(-1),
                                                            *_targs(c, c.t0 + st.STEP)))
        assert np.max(np.abs(jp[:n])) <= 1e-15, name
        want = np.eye(size)[:n] if own else np.zeros((n, size))
        assert np.max(np.abs(jc[:n] - want)) <= 1e-15, name


# ------------------------------------------------------------------ the numpy object's keywords


def test_numpy_keywords(cases: dict[str, Case]) -> None:
    """t= / t0= on every method; a time-dependent object needs t for step-like methods;
    an autonomous one accepts and ignores it."""
    c = cases["time_force_implicit"]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 3, t0=c.t0)
    t = c.t0 + st.STEP
    for method in ("step", "momentum", "jacobian", "jacobian_params", "jacobian_blocks"):
        with pytest.raises(ValueError, match="needs t"):
            getattr(st, method)(traj[0], traj[1])
    with pytest.raises(ValueError, match="needs t"):
        st.residual(traj[0], traj[1], traj[2])
    for method in ("energy", "energy_discrete", "energy_paper"):
        e = getattr(st, method)(traj[1], traj[2], t=t)
        assert e.shape == (st.AGENTS,) and np.all(np.isfinite(e))
    assert st.jacobian_params(traj[0], traj[1], t=t) == {}
    (a, e), _, _, q_next = st.jacobian_blocks(traj[0], traj[1], t=t)
    assert a.shape == (st.AGENTS, st.DIM, st.DIM) and e is not None
    assert _rel(q_next, c.ref.step(traj[0], traj[1], t=t)) <= c.tol
    dq0, dv0, dp0, q1 = st.start_jacobian(c.q0, c.v0, t=c.t0)
    assert _rel(q1, traj[1]) <= c.tol and np.all(np.isfinite(dq0 + dv0 + dp0))
    batch = st.simulate_batch(np.stack([c.q0, c.q0]), np.stack([c.v0, c.v0]), 5, t0=c.t0)
    assert _rel(batch[0], st.simulate(c.q0, c.v0, 5, t0=c.t0)[-1]) == 0.0
    assert _rel(batch[1], batch[0]) == 0.0
    # autonomous: t is accepted and changes nothing
    a = cases["mismatch_local"]
    traj = a.ref.run(a.q0, a.v0, 2)
    assert np.array_equal(a.stepper.step(traj[0], traj[1], t=5.0), a.stepper.step(traj[0], traj[1]))
    assert np.array_equal(a.stepper.simulate(a.q0, a.v0, 3, t0=5.0), a.stepper.simulate(a.q0, a.v0, 3))
    for method in ("start", "step", "simulate", "momentum", "residual", "energy", "energy_discrete",
                   "energy_paper", "jacobian", "start_jacobian", "jacobian_params", "jacobian_blocks",
                   "agent_step", "simulate_batch"):
        params = inspect.signature(getattr(st, method)).parameters
        key = "t0" if method in ("simulate", "simulate_batch") else "t"
        assert params[key].kind is inspect.Parameter.KEYWORD_ONLY, method


def test_agent_step_with_time(cases: dict[str, Case]) -> None:
    """agent_step of an explicit-local scheme (autonomous here) accepts t and matches step."""
    c = cases["mismatch_local"]
    st = c.stepper
    traj = c.ref.run(c.q0, c.v0, 2)
    full = st.step(traj[0], traj[1])
    for i in range(st.AGENTS):
        nb = list(st.NEIGHBOURS[i])
        got = st.agent_step(i, traj[0][i], traj[1][i], traj[0][nb], traj[1][nb], t=1.0)[0]
        assert np.max(np.abs(got - full[i])) <= 1e-13


def test_with_params_keeps_time(tmp_path: Path, _with_derivatives: None) -> None:
    """A run-time parameter on a time-dependent model: with_params keeps the time input."""
    text = (SPECS / "time_force_implicit.yaml").read_text(encoding="utf-8")
    spec = parse_spec_text(text + "runtime: [a]\n", "time_rt.yaml")
    (tmp_path / "spec.yaml").write_text(normalized_spec(spec)[0], encoding="utf-8")
    st = load_casadi(tmp_path, json.loads('{"scheme": "implicit"}'))
    assert st.TIME_DEPENDENT and st.PARAMS == ("a",)
    other = st.with_params({"a": 0.6})
    assert other.TIME_DEPENDENT and other.step_function.name_in()[-1] == "t"
    q0, v0 = _initial("x", st.AGENTS, st.DIM, 0.0)
    a = st.simulate(q0, v0, 4, t0=T0)
    b = other.simulate(q0, v0, 4, t0=T0)
    assert np.max(np.abs(a - b)) > 1e-9
    assert np.all(np.isfinite(other.jacobian_params(a[1], a[2], t=T0 + st.STEP)["a"]))


# ------------------------------------------------------------------ through vigen.load


def test_facade_against_the_python_module(tmp_path: Path) -> None:
    """vigen.load(folder, "casadi") of a raw generated folder (no self-check) passes t through
    and agrees with the generated Python module."""
    import vigen
    from vigen.build import generate
    from vigen.spec import load_spec

    arts = generate(load_spec(SPECS / "lead_path.yaml"))
    for name, data in arts.files.items():
        (tmp_path / name).write_bytes(data)
    cas, py = vigen.load(tmp_path, backend="casadi"), vigen.load(tmp_path, backend="python")
    assert (cas.TIME_DEPENDENT, cas.LEADERS) == (py.TIME_DEPENDENT, py.LEADERS) == (True, (0,))
    q0, v0 = _initial("lead_path", cas.AGENTS, cas.DIM, T0)
    a, b = cas.simulate(q0, v0, 10, t0=T0), py.simulate(q0, v0, 10, t0=T0)
    assert _rel(a, b) <= 1e-12
    t = T0 + 5 * cas.STEP
    assert _rel(cas.step(a[4], a[5], t=t), py.step(a[4], a[5], t=t)) <= 1e-12
    assert np.max(np.abs(cas.momentum(a[4], a[5], t=t) - py.momentum(a[4], a[5], t=t))) <= 1e-12
    assert np.max(np.abs(cas.residual(a[4], a[5], a[6], t=t) - py.residual(a[4], a[5], a[6], t=t))) <= 1e-10
    assert np.max(np.abs(cas.energy(a[5], a[6], t=t) - py.energy(a[5], a[6], t=t))) <= 1e-12
    with pytest.raises(ValueError):
        cas.step(a[4], a[5])
