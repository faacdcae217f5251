"""Step Jacobians and control inputs on the CasADi backend (issue 13).

The CasADi stepper must give the Python module's numbers (to 1e-12, relative) for the
derivatives (``jacobian``, ``start_jacobian``, ``jacobian_params``, ``jacobian_terms``,
``jacobian_sparse``) and for the controlled ``start``, ``step``, ``simulate`` and
``momentum``, on explicit-global, explicit-local and implicit schemes with and without run-time
parameters; its derivatives must equal central differences of its own CasADi step; its
``jacobian_function`` (an MX function, usable in Opti) must equal the numeric one; and the
CasADi forms of a controlled stepper take the inputs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, SPECS
from vigen.build import build
from vigen.spec import load_spec

CONTROLLED = {
    "control_global": "explicit-global",
    "control_implicit": "implicit",
    "control_local": "explicit-local",
    "control_runtime": "explicit-global",
    "control_runtime_implicit": "implicit",
}
SPEC_PATHS = ({name: SPECS / f"{name}.yaml" for name in CONTROLLED}
              | {"paper_triangle": EXAMPLES / "paper_triangle.yaml"})
TOL = 1e-12


class Pair:
    """One spec built once, on the python and casadi backends, with a controlled trajectory."""

    def __init__(self, folder: Path, seed: int) -> None:
        self.py = vigen.load(folder, "python")
        self.cs = vigen.load(folder, "casadi")
        spec = load_spec(folder / "spec.yaml")
        assert spec.initial is not None
        self.q0 = np.array(spec.initial.positions, dtype=np.float64)
        self.v0 = np.array(spec.initial.velocities, dtype=np.float64) + 0.1
        rng = np.random.default_rng(seed)
        self.u: Any = rng.normal(size=(12, *self.q0.shape)) if self.py.CONTROL else None
        self.traj = self.py.simulate(self.q0, self.v0, 12, u=self.u)

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray, Any, Any]:
        """(q_{k-1}, q_k, u_{k-1}, u_k) along the trajectory."""
        u = self.u
        return self.traj[k - 1], self.traj[k], None if u is None else u[k - 1], None if u is None else u[k]


@pytest.fixture(scope="module")
def pairs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Pair]:
    out = tmp_path_factory.mktemp("casadi_jac")
    got = {}
    for k, (name, path) in enumerate(SPEC_PATHS.items()):
        got[name] = Pair(out / build(path, out).name, seed=k)
    return got


def _rel(got: Any, ref: Any) -> float:
    ref = np.asarray(ref, dtype=np.float64)
    return float(np.max(np.abs(np.asarray(got, dtype=np.float64) - ref))) / max(1.0, float(np.max(np.abs(ref))))


def _inputs(p: Pair, k: int, controlled: bool) -> tuple[Any, ...]:
    a, b, up, uc = p.at(k)
    return (a, b, up, uc) if controlled else (a, b)


@pytest.mark.parametrize("name", sorted(SPEC_PATHS))
def test_step_jacobian_equals_python(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    assert p.cs.SCHEME == CONTROLLED.get(name, "explicit-global")
    for controlled in (False, True) if p.u is not None else (False,):
        for k in (2, 9):
            args = _inputs(p, k, controlled)
            jp, jc = p.py.jacobian(*args), p.cs.jacobian(*args)
            assert _rel(jc[0], jp[0]) <= TOL and _rel(jc[1], jp[1]) <= TOL
            assert _rel(jc.impulse, jp.impulse) <= TOL and _rel(jc.q_next, jp.q_next) <= TOL
            if p.u is not None:
                assert _rel(jc.u_prev, jp.u_prev) <= TOL and _rel(jc.u, jp.u) <= TOL
            else:
                assert jc.u is None and jc.u_prev is None
            tp, tc = p.py.jacobian_terms(*args), p.cs.jacobian_terms(*args)
            for x, y in ((tp.b, tc.b), (tp.a_prev, tc.a_prev), (tp.a_cur, tc.a_cur)):
                assert np.array_equal(x.indices, y.indices) and np.array_equal(x.indptr, y.indptr)
                assert _rel(y.data, x.data) <= TOL
            if p.cs.SCHEME == "explicit-local":
                for x, y in zip(p.py.jacobian_sparse(*args), p.cs.jacobian_sparse(*args), strict=True):
                    assert np.array_equal(x.indices, y.indices) and _rel(y.data, x.data) <= TOL


@pytest.mark.parametrize("name", sorted(SPEC_PATHS))
def test_start_jacobian_and_params_equal_python(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    starts = [(p.q0, p.v0)] + ([(p.q0, p.v0, p.u[0])] if p.u is not None else [])
    for args in starts:
        sp, sc = p.py.start_jacobian(*args), p.cs.start_jacobian(*args)
        assert _rel(sc[0], sp[0]) <= TOL and _rel(sc[1], sp[1]) <= TOL
        assert _rel(sc.impulse, sp.impulse) <= TOL and _rel(sc.q_next, sp.q_next) <= TOL
        if p.u is not None:
            assert _rel(sc.u, sp.u) <= TOL
    for controlled in (False, True) if p.u is not None else (False,):
        args = _inputs(p, 5, controlled)
        jp, jc = p.py.jacobian_params(*args), p.cs.jacobian_params(*args)
        assert list(jc) == list(jp) == list(p.py.PARAMS)
        for key in jp:
            assert jc[key].shape == jp[key].shape and _rel(jc[key], jp[key]) <= TOL, key


@pytest.mark.parametrize("name", sorted(CONTROLLED))
def test_controlled_runs_equal_python(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    assert p.u is not None and p.cs.CONTROL == "force" == p.py.CONTROL
    py_module: Any = p.py.module
    cs_module: Any = p.cs.module
    assert np.array_equal(cs_module.EDGE_LIST, np.array(py_module._EDGE_LIST).reshape(-1, 2))
    assert _rel(p.cs.simulate(p.q0, p.v0, 12, u=p.u), p.traj) <= TOL
    assert _rel(p.cs.start(p.q0, p.v0, p.u[0]), p.traj[1]) <= TOL
    for k in (1, 6, 11):
        a, b, up, uc = p.at(k)
        assert _rel(p.cs.step(a, b, up, uc), p.py.step(a, b, up, uc)) <= TOL
        assert _rel(p.cs.step(a, b, up, None), p.py.step(a, b, up, None)) <= TOL
        assert _rel(p.cs.step(a, b, None, uc), p.py.step(a, b, None, uc)) <= TOL
        assert _rel(p.cs.momentum(a, b, up), p.py.momentum(a, b, up)) <= TOL
    # zero inputs take the uncontrolled path: the same bits
    zero = np.zeros_like(p.u)
    assert np.array_equal(p.cs.simulate(p.q0, p.v0, 12, u=zero), p.cs.simulate(p.q0, p.v0, 12))
    a, b, _, _ = p.at(3)
    assert np.array_equal(p.cs.step(a, b, zero[0], zero[1]), p.cs.step(a, b))
    assert np.array_equal(p.cs.start(p.q0, p.v0, zero[0]), p.cs.start(p.q0, p.v0))


def test_uncontrolled_refuses_inputs(pairs: dict[str, Pair]) -> None:
    p = pairs["paper_triangle"]
    assert p.cs.CONTROL is None and p.cs.casadi.CONTROL is None
    u = np.ones_like(p.q0)
    with pytest.raises(TypeError, match="no control"):
        p.cs.step(p.traj[0], p.traj[1], u, u)
    with pytest.raises(TypeError, match="no control"):
        p.cs.casadi.step(p.traj[0], p.traj[1], u, u)  # the backend object too
    assert p.cs.casadi.step_function.name_in() == ["q_prev", "q"]
    assert p.cs.casadi.jacobian_function.name_in() == ["q_prev", "q"]


@pytest.mark.parametrize("name", ["control_global", "control_implicit", "control_local"])
def test_jacobian_equals_central_differences_of_the_casadi_step(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    assert p.u is not None
    a, b, up, uc = p.at(7)
    j: Any = p.cs.jacobian(a, b, up, uc)
    f = p.cs.casadi.step_function
    x = [a.reshape(-1), b.reshape(-1), up.reshape(-1), uc.reshape(-1)]
    eps = 1e-6
    for slot, ref in ((0, j[0]), (1, j[1]), (2, j.u_prev), (3, j.u)):
        fd = np.zeros_like(ref)
        for c in range(ref.shape[1]):
            hi, lo = [v.copy() for v in x], [v.copy() for v in x]
            hi[slot][c] += eps
            lo[slot][c] -= eps
            fd[:, c] = (np.asarray(f(*hi)) - np.asarray(f(*lo))).reshape(-1) / (2 * eps)
        assert _rel(fd, ref) <= 1e-7, slot


@pytest.mark.parametrize("name", ["control_global", "control_implicit", "control_local", "paper_triangle"])
def test_jacobian_function_equals_the_numbers_and_works_in_opti(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    cs = p.cs.casadi
    args = _inputs(p, 4, p.u is not None)
    flat = [x.reshape(-1) for x in args]
    fn = cs.jacobian_function
    assert isinstance(fn, ca.Function) and fn.name_out() == ["J_prev", "J_cur"]
    assert fn.name_in() == (["q_prev", "q", "u_prev", "u"] if p.u is not None else ["q_prev", "q"])
    j_prev, j_cur = fn(*flat)
    ref: Any = p.cs.jacobian(*args)
    assert _rel(np.asarray(j_prev), ref[0]) <= TOL and _rel(np.asarray(j_cur), ref[1]) <= TOL
    # Inside Opti: find q with dq_{k+1}/dq_k's trace at its value here, from q_k (a root there).
    opti = ca.Opti()
    q = opti.variable(flat[1].size)
    opti.set_initial(q, flat[1])
    target = float(np.trace(ref[1]))
    _, jc = fn(flat[0], q, *flat[2:])
    opti.minimize(ca.sumsqr(q - flat[1]))
    opti.subject_to(ca.trace(jc) == target)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    assert abs(float(sol.value(ca.trace(jc))) - target) <= 1e-8 * max(1.0, abs(target))


@pytest.mark.parametrize("name", ["control_global", "control_implicit"])
def test_controlled_casadi_forms_take_the_inputs(pairs: dict[str, Pair], name: str) -> None:
    p = pairs[name]
    assert p.u is not None
    cs = p.cs.casadi
    assert cs.step_function.name_in() == ["q_prev", "q", "u_prev", "u"]
    assert cs.start_function.name_in() == ["q0", "v0", "u"]
    assert cs.momentum_function.name_in() == ["q_prev", "q", "u_prev"]
    assert cs.residual_function.name_in() == ["q_prev", "q", "q_next", "u_prev", "u"]
    steps = p.u.shape[0]
    sim = cs.simulate_function(steps)
    assert sim.name_in() == ["q0", "v0", "u"]
    traj = np.asarray(sim(p.q0.reshape(-1), p.v0.reshape(-1), p.u.reshape(steps, -1).T)).T.reshape(p.traj.shape)
    assert _rel(traj, p.traj) <= (TOL if p.cs.SCHEME != "implicit" else 1e-9)  # the rootfinder, unpolished
    for k in (1, 8):
        a, b, up, uc = p.at(k)
        r = cs.residual_function(a.reshape(-1), b.reshape(-1), p.traj[k + 1].reshape(-1), up.reshape(-1),
                                 uc.reshape(-1))
        assert float(np.max(np.abs(np.asarray(r)))) <= 1e-10
        m = np.asarray(cs.momentum_function(a.reshape(-1), b.reshape(-1), up.reshape(-1))).reshape(p.q0.shape)
        assert _rel(m, p.py.momentum(a, b, up)) <= TOL


def test_agent_step_equals_python_and_the_whole_step(pairs: dict[str, Pair]) -> None:
    p = pairs["control_local"]
    assert p.cs.NEIGHBOURS == p.py.NEIGHBOURS
    a, b, up, uc = p.at(6)
    whole = p.cs.step(a, b, up, uc)
    j = p.cs.jacobian(a, b, up, uc)
    n = p.cs.DIM
    for i in range(p.cs.AGENTS):
        nb = list(p.cs.NEIGHBOURS[i])
        args = (i, a[i], b[i], a[nb], b[nb], up[i], uc[i])
        mine, ref = p.cs.agent_step(*args), p.py.agent_step(*args)
        for x, y in zip(mine, ref, strict=True):
            assert _rel(x, y) <= TOL
        assert _rel(mine.q_next, whole[i]) <= TOL
        rows = slice(i * n, (i + 1) * n)
        assert _rel(mine.d_q, j[1][rows, rows]) <= TOL
        for k, jn in enumerate(nb):
            assert _rel(mine.d_q_nb[k], j[1][rows, jn * n:(jn + 1) * n]) <= TOL
    with pytest.raises(ValueError, match="explicit-local"):
        pairs["control_global"].cs.agent_step(0, a[0], b[0], a[:2], b[:2])
