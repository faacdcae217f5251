"""Step Jacobians, control inputs and one agent's own step on the Python backend (issue 13).

The derivatives are checked against central differences of the stepper's own step, the
controlled trajectories against the hand-written reference (:class:`vigen.reference.ResidualVI`,
whose held inputs go through its own force-rule sums), the sparse forms against the dense
ones, and the agent's own step against the whole step. The C and CasADi backends are checked
against these numbers in their own test files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vigen
import vigen.runtime as runtime_module
from vigen.build import build
from vigen.errors import StepFailure
from vigen.reference import ResidualVI
from vigen.simulate import continuous_model
from vigen.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "tests" / "specs"
CONTROLLED = ("control_global", "control_implicit", "control_local", "control_runtime", "control_runtime_implicit")
UNCONTROLLED = {"paper_triangle": ROOT / "examples" / "paper_triangle.yaml", "tetra3d": SPECS / "tetra3d.yaml",
                "readme_expr": SPECS / "readme_expr.yaml"}


@pytest.fixture(scope="module")
def steppers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("jac")
    got = {}
    for name in CONTROLLED:
        build(SPECS / f"{name}.yaml", out)
        got[name] = vigen.load(out / name)
    for name, path in UNCONTROLLED.items():
        build(path, out)
        got[name] = vigen.load(out / name)
    return got


def _state(st: Any, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A state off the trajectory (q0, q1 = start(q0, v0)) and inputs, all seeded."""
    rng = np.random.default_rng(seed)
    spec_scale = 5.0 if st.AGENTS == 5 else 1.0
    q0 = spec_scale * rng.normal(size=(st.AGENTS, st.DIM))
    v0 = 0.3 * rng.normal(size=(st.AGENTS, st.DIM))
    return q0, v0, rng.normal(size=q0.shape), rng.normal(size=q0.shape)


def _fd(f: Any, x: np.ndarray, eps: float) -> np.ndarray:
    """Central differences of f at x, one column per entry of x (flattened agent-major)."""
    cols = []
    for k in range(x.size):
        d = np.zeros(x.size)
        d[k] = eps
        plus = f((x.ravel() + d).reshape(x.shape))
        minus = f((x.ravel() - d).reshape(x.shape))
        cols.append(((plus - minus) / (2 * eps)).ravel())
    return np.array(cols).T


def _rel(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(got - ref)) / max(1e-300, float(np.max(np.abs(ref)))))


@pytest.mark.parametrize("name", [*CONTROLLED, *UNCONTROLLED])
def test_jacobian_equals_central_differences(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, up, u = _state(st, 1)
    if st.CONTROL is None:
        up = u = None
    q1 = st.start(q0, v0, u=up) if st.CONTROL else st.start(q0, v0)
    jac = st.jacobian(q0, q1, up, u)
    assert len(jac) == 2 and jac[0].shape == (st.AGENTS * st.DIM,) * 2
    assert np.array_equal(jac.q_next, st.step(q0, q1, up, u))
    assert _rel(jac[0], _fd(lambda x: st.step(x, q1, up, u), q0, 1e-6)) < 1e-7
    assert _rel(jac[1], _fd(lambda x: st.step(q0, x, up, u), q1, 1e-6)) < 1e-7
    start = st.start_jacobian(q0, v0, up)
    assert _rel(start[0], _fd(lambda x: st.start(x, v0, up), q0, 1e-6)) < 1e-7
    assert _rel(start[1], _fd(lambda x: st.start(q0, x, up), v0, 1e-6)) < 1e-7
    if st.CONTROL is None:
        assert jac.u is None and jac.u_prev is None and start.u is None
        return
    # The inputs enter linearly: a large difference is exact up to round-off. A force rule
    # with all its weight at tau = 1 (right: c_minus = 0) gives u_k no share in q_{k+1}, one
    # with all of it at tau = 0 (left: c_plus = 0) gives u_{k-1} none.
    for got, f, x in ((jac.u, lambda x: st.step(q0, q1, up, x), u), (jac.u_prev, lambda x: st.step(q0, q1, x, u), up),
                      (start.u, lambda x: st.start(q0, v0, x), up)):
        if np.any(got):
            assert _rel(got, _fd(f, x, 1e-2)) < 1e-7
        else:
            assert np.array_equal(f(x), f(0 * x))
    c_minus, c_plus = st.manifest.rules.force.control_factors()
    assert bool(np.any(jac.u)) == (c_minus != 0) and bool(np.any(jac.u_prev)) == (c_plus != 0)


@pytest.mark.parametrize("name", ["control_runtime", "control_runtime_implicit", "control_local"])
def test_parameter_jacobian_equals_central_differences(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, up, u = _state(st, 2)
    q1 = st.start(q0, v0)
    got = st.jacobian_params(q0, q1, up, u)
    assert list(got) == list(st.PARAMS)
    for pname, value in st.params.items():
        base = np.atleast_1d(np.asarray(value, dtype=np.float64))
        eps = 1e-5 * float(np.max(np.abs(base)))

        def moved(x: np.ndarray, pname: str = pname, scalar: bool = np.ndim(value) == 0) -> np.ndarray:
            bound = st.with_params(**{pname: float(x[0]) if scalar else x})
            return np.asarray(bound.step(q0, q1, up, u))

        ref = _fd(moved, base, eps)
        assert _rel(got[pname].reshape(ref.shape), ref) < 1e-6, pname


@pytest.mark.parametrize("name", ["control_global", "control_implicit"])
def test_controlled_trajectory_equals_the_reference(steppers: dict[str, Any], name: str) -> None:
    """Held inputs against the hand-written forced scheme (its own force-rule sums)."""
    st = steppers[name]
    spec = load_spec(SPECS / f"{name}.yaml")
    d = spec.discretization
    ref = ResidualVI.from_formation(continuous_model(spec), d.step, d.lagrangian, d.force)
    assert spec.initial is not None
    q0, v0 = np.array(spec.initial.positions), np.array(spec.initial.velocities)
    inputs = np.random.default_rng(3).normal(size=(40, st.AGENTS, st.DIM))
    got = st.simulate(q0, v0, 40, u=inputs)
    want = ref.run(q0, v0, 40, d.start.value, u=inputs)
    assert _rel(got, want) < 1e-11
    # and not the uncontrolled trajectory
    assert _rel(st.simulate(q0, v0, 40), want) > 1e-6


@pytest.mark.parametrize("name", CONTROLLED)
def test_zero_input_is_exactly_the_uncontrolled_stepper(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, up, u = _state(st, 4)
    zero = np.zeros_like(q0)
    q1 = st.start(q0, v0)
    assert np.array_equal(st.start(q0, v0, u=zero), q1)
    assert np.array_equal(st.step(q0, q1, zero, zero), st.step(q0, q1))
    assert np.array_equal(st.simulate(q0, v0, 30, u=np.zeros((30, *q0.shape))), st.simulate(q0, v0, 30))
    assert np.array_equal(st.momentum(q0, q1, u_prev=zero), st.momentum(q0, q1))


@pytest.mark.parametrize("name", CONTROLLED)
def test_simulate_with_inputs_is_the_chain_of_steps(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, _, _ = _state(st, 5)
    inputs = np.random.default_rng(5).normal(size=(12, st.AGENTS, st.DIM))
    traj = st.simulate(q0, v0, 12, u=inputs)
    assert np.array_equal(traj[1], st.start(q0, v0, u=inputs[0]))
    for k in range(1, 12):
        assert _rel(traj[k + 1], st.step(traj[k - 1], traj[k], inputs[k - 1], inputs[k])) < 1e-14


@pytest.mark.parametrize("name", ["control_global", "control_local"])
def test_inputs_that_sum_to_zero_keep_the_total_momentum(steppers: dict[str, Any], name: str) -> None:
    """Internal forces and inputs with sum_i u_i = 0 leave sum_i p_i unchanged (docs/math.md 5.1, 9)."""
    st = steppers[name]
    q0, v0, _, _ = _state(st, 6)
    inputs = np.random.default_rng(6).normal(size=(50, st.AGENTS, st.DIM))
    inputs -= inputs.mean(axis=1, keepdims=True)
    traj = st.simulate(q0, v0, 50, u=inputs)
    totals = [st.momentum(traj[k - 1], traj[k], u_prev=inputs[k - 1]).sum(axis=0) for k in range(1, 51)]
    assert np.max(np.abs(np.array(totals) - totals[0])) < 1e-11 * max(1.0, float(np.max(np.abs(totals[0]))))


@pytest.mark.parametrize("name", ["control_global", "control_implicit", "control_local", "tetra3d"])
def test_sparse_terms_give_the_dense_jacobian(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, up, u = _state(st, 7)
    if st.CONTROL is None:
        up = u = None
    q1 = st.start(q0, v0)
    jac = st.jacobian(q0, q1, up, u)
    terms = st.jacobian_terms(q0, q1, up, u)
    b = terms.b.toarray()
    assert np.array_equal(terms.q_next, jac.q_next)
    assert _rel(np.linalg.solve(b, terms.a_prev.toarray()), jac[0]) < 1e-12
    assert _rel(np.linalg.solve(b, terms.a_cur.toarray()), jac[1]) < 1e-12
    assert _rel(np.linalg.inv(b), jac.impulse) < 1e-12
    # the pattern is the graph's: block row i has block columns {i} and its neighbours
    rows = np.repeat(np.arange(b.shape[0]), np.diff(terms.a_prev.indptr))
    pairs = {(int(r) // st.DIM, int(c) // st.DIM) for r, c in zip(rows, terms.a_prev.indices)}
    edges = {tuple(e) for e in st.module._EDGE_LIST.tolist()}
    assert pairs == {(i, i) for i in range(st.AGENTS)} | edges | {(j, i) for i, j in edges}
    if st.SCHEME == "explicit-local":
        sparse = st.jacobian_sparse(q0, q1, up, u)
        assert _rel(sparse[0].toarray(), jac[0]) < 1e-14 and _rel(sparse[1].toarray(), jac[1]) < 1e-14
    else:
        with pytest.raises(ValueError, match="explicit-local"):
            st.jacobian_sparse(q0, q1)


def test_agent_step_for_every_agent_is_the_whole_step(steppers: dict[str, Any]) -> None:
    st = steppers["control_local"]
    q0, v0, up, u = _state(st, 8)
    q1 = st.start(q0, v0)
    whole = st.step(q0, q1, up, u)
    jac = st.jacobian(q0, q1, up, u)
    s, n = st.AGENTS, st.DIM
    j_prev, j_cur = jac[0].reshape(s, n, s, n), jac[1].reshape(s, n, s, n)
    for i in range(s):
        nb = list(st.NEIGHBOURS[i])
        own = st.agent_step(i, q0[i], q1[i], q0[nb], q1[nb], up[i], u[i])
        assert np.max(np.abs(own.q_next - whole[i])) <= 1e-14 * max(1.0, float(np.max(np.abs(whole))))
        assert np.allclose(own.d_q_prev, j_prev[i, :, i, :], rtol=0, atol=1e-14)
        assert np.allclose(own.d_q, j_cur[i, :, i, :], rtol=0, atol=1e-14)
        for k, j in enumerate(nb):
            assert np.allclose(own.d_q_prev_nb[k], j_prev[i, :, j, :], rtol=0, atol=1e-14)
            assert np.allclose(own.d_q_nb[k], j_cur[i, :, j, :], rtol=0, atol=1e-14)
        others = [j for j in range(s) if j != i and j not in nb]
        assert not np.any(j_prev[i][:, others]) and not np.any(j_cur[i][:, others])


def test_refusals(steppers: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    plain, ctl, local = steppers["paper_triangle"], steppers["control_global"], steppers["control_local"]
    q = np.zeros((3, 2)) + np.arange(6).reshape(3, 2)
    with pytest.raises(TypeError, match="no control inputs"):
        plain.step(q, q, u=q)
    with pytest.raises(TypeError, match="no control inputs"):
        plain.simulate(q, q, 3, u=np.zeros((3, 3, 2)))
    with pytest.raises(TypeError, match="no control inputs"):
        plain.jacobian(q, q, u=q)
    with pytest.raises(ValueError, match="shape"):
        ctl.simulate(q, q, 3, u=np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="shape"):
        ctl.step(q, q, u=np.zeros(6))
    bad = np.zeros((3, 2))
    bad[1, 0] = np.nan
    with pytest.raises(StepFailure, match="non-finite input u"):
        ctl.step(q, q, u=bad)
    with pytest.raises(StepFailure, match=r"u\[2\]") as failure:
        ctl.simulate(q, q, 4, u=np.stack([np.zeros((3, 2))] * 2 + [bad] * 2))
    # u[2] is needed for q_3: q_0 .. q_2 were computed, as after a failing step (an outside try)
    assert failure.value.step == 3
    assert np.array_equal(failure.value.trajectory, ctl.simulate(q, q, 2))  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="explicit-local"):
        ctl.agent_step(0, q[0], q[0], q[[1, 2]], q[[1, 2]])
    with pytest.raises(ValueError, match="agent index"):
        local.agent_step(5, np.zeros(2), np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"shape \(4, 2\)"):
        local.agent_step(0, np.zeros(2), np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)))
    assert plain.jacobian_params(q, q) == {}
    monkeypatch.setattr(runtime_module, "DENSE_MAX", 4)
    with pytest.raises(ValueError, match="jacobian_terms"):
        plain.jacobian(q, q)
    assert plain.jacobian_terms(q, q).b.shape == (6, 6)  # the sparse form has no such limit


def test_the_check_of_vigen_check_catches_a_wrong_derivative(steppers: dict[str, Any]) -> None:
    """derivative_report passes the real stepper and fails one whose blocks are off by 1e-4."""
    from dataclasses import replace

    from vigen.derivative_verify import derivative_report

    st = steppers["control_global"]
    spec = load_spec(SPECS / "control_global.yaml")
    good = derivative_report(st, spec)
    assert good is not None and good.ok() and good.checks == 2 * 3 * 5

    class Off:
        """The stepper with dR/dq_k scaled by 1 + 1e-4."""

        def __getattr__(self, name: str) -> Any:
            return getattr(st, name)

        def jacobian_terms(self, *args: Any) -> Any:
            t = st.jacobian_terms(*args)
            return replace(t, a_cur=replace(t.a_cur, data=t.a_cur.data * (1 + 1e-4)))

        def jacobian(self, *args: Any) -> Any:
            return st.jacobian(*args)

    bad = derivative_report(Off(), spec)
    assert bad is not None and not bad.ok() and bad.worst > 1e-5


def test_generated_lines_of_the_new_code_stay_under_100_characters(steppers: dict[str, Any]) -> None:
    """Controlled, local, implicit and run-time modules are read by reviewers too."""
    long = [f"{st.NAME}.py:{n}" for st in steppers.values()
            for n, line in enumerate((st.folder / f"{st.NAME}.py").read_text(encoding="utf-8").splitlines(), 1)
            if len(line) > 100]
    assert not long, long


def test_the_derivative_check_runs_without_initial_data(tmp_path: Path) -> None:
    """A spec without `initial:` is checked at vigen.verify's fixed configuration (an outside try
    found the check silently skipped there)."""
    from vigen.derivative_verify import derivative_report

    text = (SPECS / "control_implicit.yaml").read_text(encoding="utf-8")
    spec_path = tmp_path / "noinit.yaml"
    spec_path.write_text("\n".join(line for line in text.splitlines() if not line.startswith("initial:"))
                         .replace("name: control_implicit", "name: noinit") + "\n", encoding="utf-8")
    spec = load_spec(spec_path)
    assert spec.initial is None
    build(spec_path, tmp_path)
    report = derivative_report(vigen.load(tmp_path / "noinit"), spec)
    assert report is not None and report.ok() and report.checks == 2 * 3 * 5


@pytest.mark.parametrize("name", ["control_global", "control_implicit", "control_local"])
def test_residual_with_inputs_vanishes_along_a_controlled_trajectory(steppers: dict[str, Any], name: str) -> None:
    st = steppers[name]
    q0, v0, _, _ = _state(st, 9)
    inputs = np.random.default_rng(9).normal(size=(6, st.AGENTS, st.DIM))
    traj = st.simulate(q0, v0, 6, u=inputs)
    for k in range(1, 6):
        r = st.residual(traj[k - 1], traj[k], traj[k + 1], u_prev=inputs[k - 1], u=inputs[k])
        scale = float(np.max(np.abs(st.momentum(traj[k - 1], traj[k]))))
        assert float(np.max(np.abs(r))) <= 1e-9 * scale
    assert np.max(np.abs(st.residual(traj[0], traj[1], traj[2]))) > 1e-6   # without the inputs it is not zero
    c_minus, c_plus = st.manifest.rules.force.control_factors()
    assert (st.C_MINUS, st.C_PLUS) == (c_minus, c_plus)
    assert np.array_equal(st.EDGE_LIST, np.array(load_spec(SPECS / f"{name}.yaml").edges))
    assert steppers["paper_triangle"].C_MINUS is None and steppers["paper_triangle"].EDGE_LIST.shape == (3, 2)


def test_a_stepper_built_without_derivatives_refuses_them_on_every_backend(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Over VIGEN_MAX_DERIVATIVE_OPS the derivative kernels are zero placeholders (a product of
    40 sums took a minute of SymPy per build): every backend refuses the calls, saying why, and
    everything else works."""
    import ctypes

    monkeypatch.setenv("VIGEN_MAX_DERIVATIVE_OPS", "10")
    build(SPECS / "control_local.yaml", tmp_path)
    folder = tmp_path / "control_local"
    assert "CONTROL_LOCAL_DERIVATIVES 0" in (folder / "control_local.h").read_text(encoding="utf-8")
    q = np.arange(10.0).reshape(5, 2)
    for backend in ("python", "c", "casadi"):
        st = vigen.load(folder, backend)
        assert st.step(q, q + 0.01).shape == (5, 2)
        calls: list[tuple[str, tuple[Any, ...]]] = [
            ("jacobian", (q, q)), ("start_jacobian", (q, q)), ("jacobian_params", (q, q)),
            ("jacobian_terms", (q, q)), ("jacobian_sparse", (q, q)),
            ("agent_step", (0, q[0], q[0], q[[1, 2, 3, 4]], q[[1, 2, 3, 4]]))]
        for method, args in calls:
            with pytest.raises(ValueError, match="operations|too large"):
                getattr(st, method)(*args)
        if backend == "c":  # the C function itself says so too
            lib = st.module._lib  # type: ignore[attr-defined]
            out = (ctypes.c_double * 100)()
            work = st.module._work  # type: ignore[attr-defined]
            arr = (ctypes.c_double * 10)(*q.ravel())
            status = lib.control_local_jacobian(work, arr, arr, None, None, out, out, out, out)
            assert status == 3  # CONTROL_LOCAL_BAD_ARGUMENT
