"""The CasADi backend of a Galerkin spec (issue 15, docs/math.md section 13).

A Galerkin folder's CasADi stepper (:class:`vigen.backends.casadi.compose.GalerkinCasadiStepper`,
the composed layer with one stage over the augmented formation) must reproduce the generated
Python module (``templates/python/composed.py.jinja`` with ``galerkin``) to round-off on every
call of the protocol, take and return the nodes (shape (AGENTS, n), flat ``s*n`` forms), expose
differentiable CasADi forms, refuse the section-9 derivatives with the module's reason and fail
as the module fails. Folders are generated without the build's self check (``vigen check`` runs
on one below), so the file stays fast.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
from helpers import EXAMPLES, SPECS

import vigen
from vigen.backends.casadi.compose import GALERKIN_SKIPPED, ComposedCasadiStepper, GalerkinCasadiStepper
from vigen.build import generate
from vigen.check import check_folder
from vigen.errors import StepFailure
from vigen.fsio import write_folder
from vigen.runtime import Stepper
from vigen.spec import load_spec

TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()


def galerkin_text(base: str, family: str, degree: int, name: str, force: str | None = None) -> str:
    """``base`` with a Galerkin Lagrangian (its force rule removed, or ``force``), named ``name``."""
    text = re.sub(r"(?m)^  lagrangian: .*$", f"  lagrangian: {{galerkin: {family}, degree: {degree}}}", base)
    text = re.sub(r"(?m)^  force: .*\n", "" if force is None else f"  force: {force}\n", text)
    return re.sub(r"(?m)^name: .*$", f"name: {name}", text)


def _time_text() -> str:
    base = (SPECS / "time_force_implicit.yaml").read_text()
    text = base.replace("lagrangian: midpoint, force: midpoint}", "lagrangian: {galerkin: lobatto, degree: 2}, "
                        "force: simpson}").replace("name: time_force_implicit", "name: time_l2")
    assert "galerkin" in text and "time_l2" in text
    return text + ("initial:\n  positions: [[0, 0], [2.1, 0], [1, 1.6]]\n"
                   "  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]\n")


SPECS_TEXT = {
    "tri_g2": galerkin_text(TRIANGLE, "gauss", 2, "tri_g2"),
    "tri_l3": galerkin_text(TRIANGLE, "lobatto", 3, "tri_l3"),
    "tri_g2_h": galerkin_text(TRIANGLE.replace("step: 0.005", "step: 0.0025"), "gauss", 2, "tri_g2_h"),
    "tri_l1": galerkin_text(TRIANGLE, "lobatto", 1, "tri_l1"),  # explicit-global: the increment path
    "tetra_g2": galerkin_text((SPECS / "tetra3d.yaml").read_text(), "gauss", 2, "tetra_g2"),
    "time_l2": _time_text(),
}
FAMILY = {"tri_g2": ("gauss", 2), "tri_l3": ("lobatto", 3), "tri_l1": ("lobatto", 1), "tetra_g2": ("gauss", 2),
          "time_l2": ("lobatto", 2)}
TOL = 1e-12


class Folders:
    """Each spec generated (no self check) and written on first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.made: dict[str, Path] = {}
        self.loaded: dict[tuple[str, str], Stepper] = {}

    def __getitem__(self, key: str) -> Path:
        """The folder of ``key``, generated on first use."""
        if key not in self.made:
            spec_path = self.root / f"{key}.yaml"
            spec_path.write_text(SPECS_TEXT[key], encoding="utf-8")
            art = generate(load_spec(spec_path))
            assert f"{art.name}.py" in art.files
            target = self.root / key / art.name
            target.parent.mkdir()
            write_folder(target, art.files)
            self.made[key] = target
        return self.made[key]

    def load(self, key: str, backend: str) -> Stepper:
        """One stepper per folder and backend for the whole file (building the CasADi forms is the
        slow part)."""
        if (key, backend) not in self.loaded:
            self.loaded[key, backend] = vigen.load(self[key], backend)
        return self.loaded[key, backend]


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> Folders:
    return Folders(tmp_path_factory.mktemp("casadi_galerkin"))


def _pair(folders: Folders, key: str) -> tuple[Stepper, Stepper]:
    return folders.load(key, "python"), folders.load(key, "casadi")


def _m(st: Stepper) -> Any:
    return st.module


def _initial(folders: Folders, key: str) -> tuple[np.ndarray, np.ndarray]:
    spec = load_spec(folders[key] / "spec.yaml")
    assert spec.initial is not None
    return np.array(spec.initial.positions), np.array(spec.initial.velocities)


def _gap(got: Any, want: np.ndarray, scale: float) -> float:
    return float(np.max(np.abs(np.asarray(got) - want))) / scale


def _at(st: Stepper, t: float) -> dict[str, float]:
    return {"t": t} if _m(st).TIME_DEPENDENT else {}


def _agreement(folders: Folders, key: str, steps: int) -> dict[str, float]:
    """The largest relative gap of every protocol call, CasADi against the Python module (on the
    trajectory and, for residual and energies, off it)."""
    py, cs = _pair(folders, key)
    q0, v0 = _initial(folders, key)
    t0 = 0.3 if _m(cs).TIME_DEPENDENT else 0.0
    start = {"t0": t0} if _m(cs).TIME_DEPENDENT else {}
    traj = py.simulate(q0, v0, steps, **start)
    scale = float(np.max(np.abs(traj)))
    h = py.STEP
    out = {"simulate": _gap(cs.simulate(q0, v0, steps, **start), traj, scale),
           "start": _gap(cs.start(q0, v0, **_at(cs, t0)), py.start(q0, v0, **_at(py, t0)), scale)}
    for k in (1, steps - 1):
        a, b, c = traj[k - 1], traj[k], traj[k + 1]
        off = c + 1e-3 * np.sin(np.arange(c.size, dtype=np.float64)).reshape(c.shape)  # off the trajectory
        t = t0 + k * h
        pm = py.momentum(a, b, **_at(py, t))
        pscale = 1.0 + float(np.max(np.abs(pm)))
        out["step"] = max(out.get("step", 0.0), _gap(cs.step(a, b, **_at(cs, t)), py.step(a, b, **_at(py, t)), scale))
        out["step_off"] = max(out.get("step_off", 0.0), _gap(cs.step(b, off, **_at(cs, t)),
                                                             py.step(b, off, **_at(py, t)), scale))
        out["momentum"] = max(out.get("momentum", 0.0), _gap(cs.momentum(a, b, **_at(cs, t)), pm, pscale))
        r_py = py.residual(a, b, off, **_at(py, t))
        out["residual"] = max(out.get("residual", 0.0), _gap(cs.residual(a, b, off, **_at(cs, t)), r_py,
                                                             pscale + float(np.max(np.abs(r_py)))))
        for energy in ("energy", "energy_discrete", "energy_paper"):
            e_py = getattr(py, energy)(b, off, **_at(py, t))
            got = getattr(cs, energy)(b, off, **_at(cs, t))
            assert np.asarray(got).shape == (cs.AGENTS,)
            out[energy] = max(out.get(energy, 0.0), _gap(got, e_py, 1.0 + float(np.max(np.abs(e_py)))))
    return out


@pytest.mark.parametrize("key", ["tri_g2", "tri_l3"])
def test_casadi_matches_the_python_module(folders: Folders, key: str) -> None:
    gaps = _agreement(folders, key, steps=20)
    assert max(gaps.values()) <= TOL, gaps


@pytest.mark.slow
@pytest.mark.parametrize("key", ["tetra_g2", "time_l2", "tri_l1"])
def test_casadi_matches_the_python_module_more(folders: Folders, key: str) -> None:
    gaps = _agreement(folders, key, steps=12)
    assert max(gaps.values()) <= TOL, gaps


@pytest.mark.parametrize("key", ["tri_g2", "tri_l3"])
def test_constants_and_the_nodes(folders: Folders, key: str) -> None:
    py, cs = _pair(folders, key)
    m, mp = _m(cs), _m(py)
    family, degree = FAMILY[key]
    assert isinstance(m, GalerkinCasadiStepper) and isinstance(m, ComposedCasadiStepper)  # the composed layer
    assert (m.GALERKIN, m.GALERKIN_DEGREE) == (mp.GALERKIN, mp.GALERKIN_DEGREE) == (family, degree)
    assert m.ORDER == cs.ORDER == py.ORDER == 2 * degree and m.SCHEME == py.SCHEME == "implicit"
    assert m.DIM == mp.DIM == 2 and m.plan.dim == 2 * degree  # public nodes, augmented plan
    assert m.COMPOSITION is None and mp.COMPOSITION is None and not hasattr(m, "COMPOSITION_COEFFICIENTS")
    assert m.DERIVATIVES is False and m.DERIVATIVES_SKIPPED == mp.DERIVATIVES_SKIPPED == GALERKIN_SKIPPED
    assert GALERKIN_SKIPPED == ("a Galerkin stepper: the derivatives of its step are not generated "
                                "(docs/math.md section 13)")
    assert cs.PARAMS == py.PARAMS == ("h",) and cs.params == py.params
    size = m.AGENTS * m.DIM
    assert m.step_function.size1_in(0) == size and m.step_function.size1_out(0) == size
    assert m.simulate_function(3).size_out(0) == (size, 4)
    q0, v0 = _initial(folders, key)
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):  # the nodes, not the augmented states
        cs.step(np.zeros((3, 2 * degree)), np.zeros((3, 2 * degree)))
    assert cs.start(q0, v0).shape == q0.shape


def test_forms_agree_with_the_numpy_methods(folders: Folders) -> None:
    for key in ("tri_g2", "time_l2"):
        cs = folders.load(key, "casadi")
        m: Any = cs.casadi
        q0, v0 = _initial(folders, key)
        timed = m.TIME_DEPENDENT
        t0 = 0.3 if timed else 0.0
        steps = 12
        traj = cs.simulate(q0, v0, steps, **({"t0": t0} if timed else {}))
        scale = float(np.max(np.abs(traj)))
        h = cs.STEP
        flat = [x.reshape(-1) for x in traj]
        tt = [t0] if timed else []
        got = np.asarray(m.simulate_function(steps)(flat[0], v0.reshape(-1), *tt)).T.reshape(traj.shape)
        assert _gap(got, traj, scale) <= 1e-11, key  # the forms' stage solves: polished rootfinders
        assert _gap(np.asarray(m.start_function(flat[0], v0.reshape(-1), *tt)).reshape(q0.shape), traj[1],
                    scale) <= TOL, key
        p0 = np.asarray(m.p_initial_function(flat[0], v0.reshape(-1), *tt)).reshape(-1)
        assert p0.shape == (q0.size,)
        assert _gap(np.asarray(m.p_minus_function(flat[0], flat[1], *tt)).reshape(-1), p0,
                    1 + np.max(np.abs(p0))) <= 1e-11, key
        for k in (1, steps - 1):
            tk = [t0 + k * h] if timed else []
            step = np.asarray(m.step_function(flat[k - 1], flat[k], *tk)).reshape(q0.shape)
            assert _gap(step, cs.step(traj[k - 1], traj[k], **_at(cs, t0 + k * h)), scale) <= TOL, key
            p = cs.momentum(traj[k - 1], traj[k], **_at(cs, t0 + k * h))
            pscale = 1.0 + float(np.max(np.abs(p)))
            assert _gap(np.asarray(m.momentum_function(flat[k - 1], flat[k], *tk)).reshape(p.shape), p,
                        pscale) <= TOL, key
            res = np.asarray(m.residual_function(flat[k - 1], flat[k], flat[k + 1], *tk))
            assert float(np.max(np.abs(res))) / pscale <= 1e-11, key  # zero along the trajectory
            _, pb = m.momenta_function(flat[k - 1], flat[k], *([t0 + k * h] if timed else []))
            assert _gap(np.asarray(pb).reshape(p.shape), p, pscale) <= TOL, key
            e = np.asarray(m.energy_function(flat[k], flat[k + 1], *tk)).reshape(-1)
            assert _gap(e, cs.energy(traj[k], traj[k + 1], **_at(cs, t0 + k * h)), 1.0 + np.max(np.abs(e))) <= TOL


@pytest.mark.parametrize("key", ["tri_g2", "time_l2"])
def test_step_function_derivative_is_the_steps(folders: Folders, key: str) -> None:
    """CasADi's AD through the Galerkin step (its rootfinders) against central differences of the
    numpy step, in q_prev, q and (time-dependent models) t."""
    cs = folders.load(key, "casadi")
    m: Any = cs.casadi
    timed = m.TIME_DEPENDENT
    q0, v0 = _initial(folders, key)
    traj = cs.simulate(q0, v0, 6, **({"t0": 0.0} if timed else {}))
    size = q0.size
    qp, qc = ca.MX.sym("qp", size), ca.MX.sym("qc", size)
    tt = [ca.MX.sym("t")] if timed else []
    jac = ca.Function("J", [qp, qc, *tt], [ca.jacobian(m.step_function(qp, qc, *tt), ca.vertcat(qp, qc, *tt))])
    tk = 5 * cs.STEP
    x = np.concatenate([traj[4].ravel(), traj[5].ravel(), [tk] if timed else []])
    got = np.asarray(jac(traj[4].ravel(), traj[5].ravel(), *([tk] if timed else [])))

    def step(y: np.ndarray) -> np.ndarray:
        return cs.step(y[:size].reshape(q0.shape), y[size:2 * size].reshape(q0.shape),
                       **({"t": float(y[-1])} if timed else {})).ravel()

    eps = 1e-6
    fd = np.empty_like(got)
    for c in range(x.size):
        e = np.zeros_like(x)
        e[c] = eps
        fd[:, c] = (step(x + e) - step(x - e)) / (2 * eps)
    assert got.shape == (size, x.size)
    assert float(np.max(np.abs(got - fd))) <= 1e-7 * float(np.max(np.abs(fd)))
    if timed:  # the time enters (a force in t)
        assert float(np.max(np.abs(got[:, -1]))) > 1e-6


def test_with_params_h_is_a_build_at_that_step(folders: Folders) -> None:
    py_h = folders.load("tri_g2_h", "python")  # the folded build (h = 0.0025 in its tables)
    orig = folders.load("tri_g2", "casadi")
    cs = orig.with_params(h=0.0025)
    assert isinstance(_m(cs), GalerkinCasadiStepper)
    assert cs.STEP == _m(cs).STEP == 0.0025 and cs.params["h"] == 0.0025
    q0, v0 = _initial(folders, "tri_g2")
    want = py_h.simulate(q0, v0, 30)
    scale = float(np.max(np.abs(want)))
    assert _gap(cs.simulate(q0, v0, 30), want, scale) <= TOL
    for k in (1, 20):
        assert _gap(cs.step(want[k - 1], want[k]), py_h.step(want[k - 1], want[k]), scale) <= TOL
        p = py_h.momentum(want[k - 1], want[k])
        assert _gap(cs.momentum(want[k - 1], want[k]), p, 1 + float(np.max(np.abs(p)))) <= TOL
    got = np.asarray(cs.casadi.step_function(want[19].ravel(), want[20].ravel())).reshape(q0.shape)
    assert _gap(got, want[21], scale) <= TOL
    # a batch over h: run b at params["h"][b]
    finals = orig.simulate_batch(np.stack([q0, q0]), np.stack([v0, v0]), 30, params={"h": np.array([0.005, 0.0025])})
    assert _gap(finals[1], want[-1], scale) <= TOL
    assert _gap(finals[0], folders.load("tri_g2", "python").simulate(q0, v0, 30)[-1], scale) <= TOL
    # the original is unchanged, and a refused value changes nothing
    assert orig.STEP == 0.005
    with pytest.raises(ValueError, match="h"):
        orig.with_params(h=-0.001)
    assert orig.STEP == 0.005


def test_momentum_solve_stops_at_round_off(folders: Folders) -> None:
    """The triangle moved by 1e4: the momentum iteration's update cannot go below its floor
    m |q| eps / h (4e-10 here, above tol (1 + |p|)), so it stops on a landing gap within
    tol (1 + |q|) and an update that no longer halves, as the Python module does (the rule
    before it, the update alone, raised StepFailure after NEWTON_MAX_ITERATIONS)."""
    py, cs = _pair(folders, "tri_g2")
    q0, v0 = _initial(folders, "tri_g2")
    traj = py.simulate(q0 + 1e4, v0, 6)
    scale = float(np.max(np.abs(traj)))
    floor = scale * np.finfo(np.float64).eps / py.STEP  # unit masses
    assert _gap(cs.simulate(q0 + 1e4, v0, 6), traj, scale) <= TOL
    assert _gap(cs.step(traj[4], traj[5]), py.step(traj[4], traj[5]), scale) <= TOL
    assert _gap(cs.momentum(traj[4], traj[5]), py.momentum(traj[4], traj[5]), 1.0) <= 10 * floor


def test_derivatives_are_refused_with_the_reason(folders: Folders) -> None:
    cs = folders.load("tri_g2", "casadi")
    q0, v0 = _initial(folders, "tri_g2")
    q1 = cs.start(q0, v0)
    for name, call in (("jacobian", lambda: cs.jacobian(q0, q1)), ("start_jacobian", lambda: cs.start_jacobian(q0, v0)),
                       ("jacobian_params", lambda: cs.jacobian_params(q0, q1)),
                       ("jacobian_terms", lambda: cs.jacobian_terms(q0, q1)),
                       ("module.jacobian_blocks", lambda: _m(cs).jacobian_blocks(q0, q1)),
                       ("module.jacobian", lambda: _m(cs).jacobian(q0, q1)),
                       ("module.agent_step", lambda: _m(cs).agent_step(0, q0[0], q1[0], q0[1:], q1[1:])),
                       ("jacobian_function", lambda: cs.casadi.jacobian_function)):
        with pytest.raises(ValueError, match="a Galerkin stepper: the derivatives of its step are not generated") \
                as info:
            call()
        assert "section 13" in str(info.value), name


def test_failures_are_step_failures(folders: Folders) -> None:
    py, cs = _pair(folders, "tri_g2")
    q0, v0 = _initial(folders, "tri_g2")
    huge = q0 * 1e160  # |q_i - q_j|^2 overflows
    for st in (py, cs):
        with pytest.raises(StepFailure) as info:
            st.step(q0, huge)
        assert info.value.step == -1, st.backend
        with pytest.raises(StepFailure):
            st.momentum(q0, huge)
        with pytest.raises(StepFailure):
            st.residual(q0, q0, huge)
        with pytest.raises(StepFailure) as info:
            st.start(huge, v0)
        assert info.value.step == 1, st.backend
        with pytest.raises(StepFailure) as info:
            st.simulate(huge, v0, 4)
        assert info.value.step == 1 and info.value.trajectory.shape == (1, *q0.shape)  # type: ignore[attr-defined]
    # one Newton iteration cannot solve the stage equations: the first step fails, as the Python
    # module's does (tests/test_galerkin.py, newton: {max_iterations: 1}); the same plan
    one = GalerkinCasadiStepper(_m(cs).plan, _m(cs).NEWTON_TOLERANCE, 1)
    with pytest.raises(StepFailure) as info:
        one.simulate(q0, v0, 3)
    assert info.value.step == 1 and info.value.iterations == 1
    assert info.value.trajectory.shape == (1, *q0.shape)  # type: ignore[attr-defined]
    with pytest.raises(StepFailure, match="did not converge") as info:
        one.step(q0, cs.start(q0, v0))
    assert info.value.step == -1
    with pytest.raises(RuntimeError):  # the forms' rootfinders, with error_on_fail
        one.start_function(q0.ravel(), v0.ravel())


@pytest.mark.slow
def test_vigen_check_casadi(folders: Folders) -> None:
    result = check_folder(folders["tri_g2"], backends=("casadi",), steps=40)
    assert result.ok, (result.diffs, result.failures)
    assert [getattr(r, "backend", None) for r in result.reports] == ["casadi"]  # no derivative report: refused
