"""The CasADi backend (``vigen.load(folder, backend="casadi")``) and Newton failures.

The CasADi stepper must agree with the generated Python module on the whole API, expose
its ``casadi.Function`` forms (SX increment step for explicit schemes, a Newton
rootfinder for implicit ones, ``mapaccum`` simulation), differentiate correctly, and
report every failure as :class:`vigen.errors.StepFailure`, never a silent wrong answer.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, SPECS
from vigen.backends.casadi.load import load_casadi
from vigen.build import build
from vigen.errors import StepFailure, VigenError
from vigen.runtime import Stepper

SPECS_USED = {
    "paper_triangle": EXAMPLES / "paper_triangle.yaml",                    # explicit-global
    "pentagon_local": SPECS / "pentagon_local.yaml",                       # explicit-local
    "paper_triangle_midpoint": EXAMPLES / "paper_triangle_midpoint.yaml",  # implicit
}
EXPECTED = {"paper_triangle": "explicit-global", "pentagon_local": "explicit-local",
            "paper_triangle_midpoint": "implicit"}

NEWTON_FAIL = (EXAMPLES / "paper_triangle_midpoint.yaml").read_text(encoding="utf-8").replace(
    "name: paper_triangle_midpoint", "name: midpoint_newton_fail").replace(
    "newton: {tolerance: 1.0e-12, max_iterations: 50}", "newton: {tolerance: 1.0e-14, max_iterations: 1}")


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("casadi")
    got = {}
    for name, path in SPECS_USED.items():
        got[name] = out / build(path, out).name
    fail = out / "midpoint_newton_fail.yaml"
    fail.write_text(NEWTON_FAIL, encoding="utf-8")
    got["midpoint_newton_fail"] = out / build(fail, out).name
    return got


def _initial(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    from vigen.spec import load_spec

    spec = load_spec(folder / "spec.yaml")
    assert spec.initial is not None
    return np.array(spec.initial.positions), np.array(spec.initial.velocities)


def _pair(folders: dict[str, Path], name: str) -> tuple[Stepper, Stepper]:
    return vigen.load(folders[name], "python"), vigen.load(folders[name], "casadi")


def test_newton_fail_spec_is_what_it_says() -> None:
    assert "max_iterations: 1}" in NEWTON_FAIL and "name: midpoint_newton_fail" in NEWTON_FAIL


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SPECS_USED))
def test_casadi_matches_python(folders: dict[str, Path], name: str) -> None:
    py, cs = _pair(folders, name)
    assert cs.SCHEME == EXPECTED[name] and cs.backend == "casadi"
    assert (cs.AGENTS, cs.DIM, cs.STEP) == (py.AGENTS, py.DIM, py.STEP)
    q0, v0 = _initial(folders[name])
    traj = py.simulate(q0, v0, 300)
    scale = float(np.max(np.abs(traj)))
    ctraj = cs.simulate(q0, v0, 300)
    assert ctraj.shape == traj.shape
    assert float(np.max(np.abs(ctraj - traj))) / scale <= 1e-9
    assert float(np.max(np.abs(cs.start(q0, v0) - py.start(q0, v0)))) / scale <= 1e-12
    for k in (1, 50, 299):
        a, b, c = traj[k - 1], traj[k], traj[k + 1]
        assert float(np.max(np.abs(cs.step(a, b) - c))) / scale <= 1e-11
        p = py.momentum(a, b)
        np.testing.assert_allclose(cs.momentum(a, b), p, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(p)))))
        e = py.energy(b, c)
        assert cs.energy(b, c).shape == (cs.AGENTS,)
        np.testing.assert_allclose(cs.energy(b, c), e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cs.energy_paper(b, c), py.energy_paper(b, c), rtol=1e-12, atol=1e-12)
        assert float(np.max(np.abs(cs.residual(a, b, c)))) <= 1e-9 * max(1.0, float(np.max(np.abs(p))))


@pytest.mark.parametrize("name", sorted(SPECS_USED))
def test_function_forms(folders: dict[str, Path], name: str) -> None:
    """step_function / start_function / simulate_function are the numbers of step/start/simulate."""
    cs = vigen.load(folders[name], "casadi")
    q0, v0 = _initial(folders[name])
    size = cs.AGENTS * cs.DIM
    implicit = cs.SCHEME == "implicit"
    assert cs.casadi.step_function.is_a("MXFunction" if implicit else "SXFunction")
    assert cs.casadi.step_function.name_in() == ["q_prev", "q"] and cs.casadi.step_function.name_out() == ["q_next"]
    q1 = np.asarray(cs.casadi.start_function(q0.reshape(-1), v0.reshape(-1))).reshape(cs.AGENTS, cs.DIM)
    # The numpy-level start finishes CasADi's Newton with the other backends' stopping rule,
    # so for implicit schemes the symbolic form may differ in the last bits.
    tol = (1e-12 if implicit else 0.0) * float(np.max(np.abs(q1)))
    np.testing.assert_allclose(q1, cs.start(q0, v0), rtol=0, atol=tol)
    q2 = np.asarray(cs.casadi.step_function(q0.reshape(-1), q1.reshape(-1))).reshape(cs.AGENTS, cs.DIM)
    np.testing.assert_allclose(q2, cs.step(q0, q1), rtol=0, atol=1e-12 * float(np.max(np.abs(q2))))
    sim = cs.casadi.simulate_function(20)
    traj = np.asarray(sim(q0.reshape(-1), v0.reshape(-1)))
    assert traj.shape == (size, 21)
    ref = cs.simulate(q0, v0, 20)
    np.testing.assert_allclose(traj.T.reshape(21, cs.AGENTS, cs.DIM), ref, rtol=0,
                               atol=1e-11 * float(np.max(np.abs(ref))))
    for steps in (0, 1):
        assert np.asarray(cs.casadi.simulate_function(steps)(q0.reshape(-1), v0.reshape(-1))).shape == (size, steps + 1)


@pytest.mark.parametrize("name", ["paper_triangle", "paper_triangle_midpoint"])
def test_step_function_derivative(folders: dict[str, Path], name: str) -> None:
    """d q_{k+1} / d q_k by CasADi's AD (through the rootfinder by the implicit function
    theorem for the implicit scheme) against central differences of ``step``."""
    cs = vigen.load(folders[name], "casadi")
    q0, v0 = _initial(folders[name])
    q1 = cs.start(q0, v0)
    size = cs.AGENTS * cs.DIM
    qp, qc = ca.MX.sym("qp", size), ca.MX.sym("qc", size)
    jac = ca.Function("dstep_dq", [qp, qc], [ca.jacobian(cs.casadi.step_function(qp, qc), qc)])
    J = np.asarray(jac(q0.reshape(-1), q1.reshape(-1)))
    eps = 1e-6
    fd = np.empty((size, size))
    for c in range(size):
        d = np.zeros(size)
        d[c] = eps
        up = cs.step(q0, q1 + d.reshape(q1.shape)).reshape(-1)
        dn = cs.step(q0, q1 - d.reshape(q1.shape)).reshape(-1)
        fd[:, c] = (up - dn) / (2 * eps)
    assert float(np.max(np.abs(J - fd))) <= 1e-6 * float(np.max(np.abs(J)))


def test_bad_input_and_nonfinite(folders: dict[str, Path]) -> None:
    cs = vigen.load(folders["paper_triangle"], "casadi")
    q0, v0 = _initial(folders["paper_triangle"])
    with pytest.raises(ValueError, match="shape"):
        cs.step(q0[:2], q0[:2])
    with pytest.raises(ValueError, match="steps"):
        cs.simulate(q0, v0, -1)
    bad = q0.copy()
    bad[1, 0] = np.nan
    with pytest.raises(StepFailure) as info:
        cs.step(q0, bad)
    assert info.value.step == -1
    huge = v0 * 1e200
    with pytest.raises(StepFailure) as info2:
        cs.simulate(q0, huge, 10)
    assert info2.value.step >= 1
    assert info2.value.trajectory.shape[0] == info2.value.step  # type: ignore[attr-defined]


def test_load_casadi_needs_spec(tmp_path: Path, folders: dict[str, Path]) -> None:
    with pytest.raises(VigenError, match="spec.yaml"):
        load_casadi(tmp_path, {"name": "x", "scheme": "implicit"})


@pytest.mark.parametrize("backend", ["python", "c", "casadi"])
def test_newton_failure_is_reported(folders: dict[str, Path], backend: str) -> None:
    """max_iterations: 1 with tolerance 1e-14: every backend raises StepFailure."""
    st = vigen.load(folders["midpoint_newton_fail"], backend)
    assert st.SCHEME == "implicit"
    q0, v0 = _initial(folders["midpoint_newton_fail"])
    with pytest.raises(StepFailure) as info:
        st.start(q0, v0)
    assert info.value.step == 1
    with pytest.raises(StepFailure) as info:
        st.simulate(q0, v0, 10)
    assert info.value.step == 1
    assert info.value.trajectory.shape == (1, 3, 2)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(info.value.trajectory[0], q0)  # type: ignore[attr-defined]
    # A step from a valid state pair (the converged scheme's) fails the same way.
    good = vigen.load(folders["paper_triangle_midpoint"], "python")
    traj = good.simulate(q0, v0, 3)
    with pytest.raises(StepFailure, match="Newton") as info:
        st.step(traj[1], traj[2])
    if backend != "c":  # the C status code carries no iteration count or residual
        assert info.value.iterations == 1
        assert info.value.residual is not None and np.isfinite(info.value.residual)
        assert info.value.residual > 0
