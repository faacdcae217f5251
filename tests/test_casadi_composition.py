"""The CasADi backend of a composed spec (issue 15, docs/math.md section 12).

A composed folder's CasADi stepper (:class:`vigen.backends.casadi.compose.ComposedCasadiStepper`)
must reproduce the generated Python module (the composed map of
``templates/python/composed.py.jinja``) to round-off on every call of the protocol, expose
differentiable CasADi forms of the composed map, refuse the section-9 derivatives with the
module's reason, and fail as the module fails. Folders are generated without the build's self
check (``vigen check`` runs on some of them below), so the file stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

import vigen
from vigen.backends.casadi.compose import DERIVATIVES_SKIPPED, ComposedCasadiStepper
from vigen.build import generate
from vigen.check import check_folder
from vigen.errors import StepFailure
from vigen.fsio import write_folder
from vigen.runtime import Stepper
from vigen.spec import load_spec

TRIANGLE = """\
name: {name}
dimension: 2
agents: 3
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {{type: distance, distance: 10.0}}
force: {{type: consensus, gain: 1.0}}
discretization:
  step: {step}
  lagrangian: {rule}
  force: {rule}
  composition: {composition}
  newton: {{tolerance: 1.0e-12, max_iterations: {cap}}}
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
{extra}"""

TETRA = """\
name: tetra_y6
dimension: 3
agents: 4
graph: {edges: [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]}
potential:
  type: distance
  target: [[0, 0, 0], [4, 0, 0], [2, 3.4641016151377544, 0], [2, 1.1547005383792515, 3.265986323710904]]
force: {type: consensus, gain: 0.7}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal, composition: yoshida6}
initial:
  positions: [[0.3, -0.2, 0.1], [4.2, 0.5, -0.3], [1.5, 3.9, 0.4], [2.4, 0.8, 3.7]]
  velocities: [[0.5, 0.1, -0.2], [-0.3, 0.4, 0.2], [0.1, -0.6, 0.3], [0.2, 0.3, -0.4]]
"""

TIME_IMPLICIT = """\
name: time_force_y4
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2}
force: {type: expression, expr: "-(v_i - v_j) + a*sin(t)*r", parameters: {a: 0.3}}
discretization: {step: 0.01, lagrangian: midpoint, force: midpoint, composition: yoshida4}
"""

TIME_LOCAL = """\
name: time_agent_y4
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2}
force: {type: none}
agent_force: {type: expression, expr: "0.2*cos(2*t)*q/(1 + norm(q)) - 0.1*v"}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal, composition: suzuki4}
"""


def _triangle(name: str, rule: str = "trapezoidal", composition: str = "yoshida4", step: float = 0.005,
              cap: int = 50, extra: str = "") -> str:
    return TRIANGLE.format(name=name, rule=rule, composition=composition, step=step, cap=cap, extra=extra)


SPECS = {
    "tri_y4": _triangle("tri_y4"),                                           # explicit-global
    "tri_mid_y4": _triangle("tri_mid_y4", rule="midpoint"),                  # implicit
    "tri_kl8": _triangle("tri_kl8", composition="kahan-li8"),                # 15 stages, order 8
    "tri_w_s4": _triangle("tri_w_s4", composition="suzuki4", extra="runtime: [w]\n"),
    "tri_y4_h4": _triangle("tri_y4_h4", step=0.004),                         # tri_y4 built at h = 0.004
    "tri_w2_s4": _triangle("tri_w_s4", composition="suzuki4").replace("gain: 1.0", "gain: 2.0"),
    "tri_cap1": _triangle("tri_cap1", cap=1),                                # the momentum solve cannot converge
    "tri_list": _triangle("tri_list", composition="{coefficients: [1.3512071919596578, -1.7024143839193155, "
                                                  "1.3512071919596578]}"),  # a palindromic list, order measured
    "tetra_y6": TETRA,                                                       # 3-D
    "time_force_y4": TIME_IMPLICIT,                                          # time-dependent, implicit
    "time_agent_y4": TIME_LOCAL,                                             # time-dependent, explicit-local
}
CLASSES = {"tri_y4": "explicit-global", "tri_mid_y4": "implicit", "tri_kl8": "explicit-global",
           "tetra_y6": "explicit-global", "time_force_y4": "implicit", "time_agent_y4": "explicit-local"}
ORDERS = {"tri_y4": 4, "tri_mid_y4": 4, "tri_kl8": 8, "tetra_y6": 6, "time_force_y4": 4, "time_agent_y4": 4}
TOL = 1e-12


class Folders:
    """Each spec generated (no self check) and written on first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.made: dict[str, Path] = {}

    def __getitem__(self, key: str) -> Path:
        if key not in self.made:
            spec_path = self.root / f"{key}.yaml"
            spec_path.write_text(SPECS[key], encoding="utf-8")
            art = generate(load_spec(spec_path))
            target = self.root / key / art.name
            target.parent.mkdir()
            write_folder(target, art.files)
            self.made[key] = target
        return self.made[key]


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> Folders:
    return Folders(tmp_path_factory.mktemp("casadi_composition"))


def _m(st: Stepper) -> Any:
    """The backend object (a generated module or a CasADi stepper), untyped."""
    return st.module


def _pair(folders: Folders, key: str) -> tuple[Stepper, Stepper]:
    return vigen.load(folders[key], "python"), vigen.load(folders[key], "casadi")


def _initial(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    spec = load_spec(folder / "spec.yaml")
    if spec.initial is None:
        rng = np.random.default_rng(3)
        base = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.7320508075688772]])
        return base + 0.05 * rng.standard_normal(base.shape), 0.3 * rng.standard_normal(base.shape)
    return np.array(spec.initial.positions), np.array(spec.initial.velocities)


def _gap(got: np.ndarray, want: np.ndarray, scale: float) -> float:
    return float(np.max(np.abs(np.asarray(got) - want))) / scale


def _at(st: Stepper, t: float) -> dict[str, float]:
    return {"t": t} if _m(st).TIME_DEPENDENT else {}


def _agreement(folders: Folders, key: str, steps: int = 40) -> dict[str, float]:
    """The largest relative gap of every protocol call, CasADi against the Python module."""
    py, cs = _pair(folders, key)
    q0, v0 = _initial(folders[key])
    t0 = 0.3 if _m(cs).TIME_DEPENDENT else 0.0
    start = {"t0": t0} if _m(cs).TIME_DEPENDENT else {}
    traj = py.simulate(q0, v0, steps, **start)
    scale = float(np.max(np.abs(traj)))
    h = py.STEP
    out = {"simulate": _gap(cs.simulate(q0, v0, steps, **start), traj, scale),
           "start": _gap(cs.start(q0, v0, **_at(cs, t0)), py.start(q0, v0, **_at(py, t0)), scale)}
    for k in (1, steps // 2, steps - 1):
        a, b, c = traj[k - 1], traj[k], traj[k + 1]
        off = c + 1e-3 * np.sin(np.arange(c.size, dtype=np.float64)).reshape(c.shape)  # off the trajectory
        t = t0 + k * h
        pm = py.momentum(a, b, **_at(py, t))
        pscale = 1.0 + float(np.max(np.abs(pm)))
        out["step"] = max(out.get("step", 0.0), _gap(cs.step(a, b, **_at(cs, t)), py.step(a, b, **_at(py, t)), scale))
        out["momentum"] = max(out.get("momentum", 0.0), _gap(cs.momentum(a, b, **_at(cs, t)), pm, pscale))
        r_py = py.residual(a, b, off, **_at(py, t))
        out["residual"] = max(out.get("residual", 0.0), _gap(cs.residual(a, b, off, **_at(cs, t)), r_py,
                                                             pscale + float(np.max(np.abs(r_py)))))
        for energy in ("energy", "energy_discrete", "energy_paper"):
            e_py = getattr(py, energy)(b, off)
            got = getattr(cs, energy)(b, off)
            out[energy] = max(out.get(energy, 0.0), _gap(got, e_py, 1.0 + float(np.max(np.abs(e_py)))))
    return out


@pytest.mark.parametrize("key", ["tri_y4", "tri_mid_y4", "time_force_y4"])
def test_casadi_matches_the_python_module(folders: Folders, key: str) -> None:
    gaps = _agreement(folders, key)
    assert max(gaps.values()) <= TOL, gaps


@pytest.mark.slow
@pytest.mark.parametrize("key", ["tri_kl8", "tetra_y6", "time_agent_y4"])
def test_casadi_matches_the_python_module_more(folders: Folders, key: str) -> None:
    gaps = _agreement(folders, key, steps=30)
    # kahan-li8: a 15-stage map whose p_b is ~10 times as sensitive to p_a as the base's
    assert max(gaps.values()) <= (1e-11 if key == "tri_kl8" else TOL), gaps


@pytest.mark.parametrize("key", ["tri_y4", "tri_mid_y4"])
def test_constants(folders: Folders, key: str) -> None:
    py, cs = _pair(folders, key)
    m = _m(cs)
    assert isinstance(m, ComposedCasadiStepper)
    assert (cs.SCHEME, cs.ORDER) == (CLASSES[key], ORDERS[key]) == (py.SCHEME, py.ORDER)
    assert (m.SCHEME, m.ORDER, m.BASE_ORDER, m.COMPOSITION) == (CLASSES[key], 4, 2, "yoshida4")
    assert m.COMPOSITION == _m(py).COMPOSITION
    assert m.COMPOSITION_COEFFICIENTS == tuple(_m(py).COMPOSITION_COEFFICIENTS)
    assert m.DERIVATIVES is False and m.DERIVATIVES_SKIPPED == _m(py).DERIVATIVES_SKIPPED == DERIVATIVES_SKIPPED
    assert cs.PARAMS == py.PARAMS == ("h",) and cs.params == py.params


def test_a_coefficient_list(folders: Folders) -> None:
    py, cs = _pair(folders, "tri_list")
    assert _m(cs).COMPOSITION == _m(py).COMPOSITION and cs.ORDER == py.ORDER == 4
    assert _m(cs).COMPOSITION_COEFFICIENTS == tuple(_m(py).COMPOSITION_COEFFICIENTS)
    q0, v0 = _initial(folders["tri_list"])
    want = py.simulate(q0, v0, 20)
    assert _gap(cs.simulate(q0, v0, 20), want, float(np.max(np.abs(want)))) <= TOL
    assert _gap(cs.step(want[9], want[10]), py.step(want[9], want[10]), float(np.max(np.abs(want)))) <= TOL


def test_not_the_base_scheme(folders: Folders) -> None:
    """The composed numbers, not the base's at the whole step (what the backend gave before)."""
    from vigen.backends.casadi.runtime import CasadiStepper

    cs = vigen.load(folders["tri_y4"], "casadi")
    base = CasadiStepper(_m(cs).plan, 1e-12, 50)
    q0, v0 = _initial(folders["tri_y4"])
    gap = _gap(cs.simulate(q0, v0, 20), base.simulate(q0, v0, 20), 1.0)
    assert gap > 1e-7


@pytest.mark.parametrize("key", ["tri_y4", "tri_mid_y4", "time_force_y4"])
def test_forms_agree_with_the_numpy_methods(folders: Folders, key: str) -> None:
    cs = vigen.load(folders[key], "casadi")
    m: Any = cs.casadi
    q0, v0 = _initial(folders[key])
    timed = m.TIME_DEPENDENT
    t0 = 0.3 if timed else 0.0
    steps = 30
    traj = cs.simulate(q0, v0, steps, **({"t0": t0} if timed else {}))
    scale = float(np.max(np.abs(traj)))
    h = cs.STEP
    flat = [x.reshape(-1) for x in traj]
    tt = [t0] if timed else []
    got = np.asarray(m.simulate_function(steps)(flat[0], v0.reshape(-1), *tt)).T.reshape(traj.shape)
    assert _gap(got, traj, scale) <= 1e-11  # implicit stages: polished Newton, to the tolerance
    assert _gap(np.asarray(m.start_function(flat[0], v0.reshape(-1), *tt)).reshape(q0.shape), traj[1], scale) <= TOL
    p0 = np.asarray(m.p_initial_function(flat[0], v0.reshape(-1), *tt)).reshape(-1)
    assert _gap(np.asarray(m.p_minus_function(flat[0], flat[1], *tt)).reshape(-1), p0, 1 + np.max(np.abs(p0))) <= 1e-11
    for k in (1, 15, steps - 1):
        tk = [t0 + k * h] if timed else []
        step = np.asarray(m.step_function(flat[k - 1], flat[k], *tk)).reshape(q0.shape)
        assert _gap(step, cs.step(traj[k - 1], traj[k], **_at(cs, t0 + k * h)), scale) <= TOL
        p = cs.momentum(traj[k - 1], traj[k], **_at(cs, t0 + k * h))
        pscale = 1.0 + float(np.max(np.abs(p)))
        assert _gap(np.asarray(m.momentum_function(flat[k - 1], flat[k], *tk)).reshape(p.shape), p, pscale) <= TOL
        res = np.asarray(m.residual_function(flat[k - 1], flat[k], flat[k + 1], *tk))
        assert float(np.max(np.abs(res))) / pscale <= 1e-11  # zero along the trajectory
        pa, pb = m.momenta_function(flat[k - 1], flat[k], *([t0 + k * h] if timed else []))
        assert _gap(np.asarray(pb).reshape(p.shape), p, pscale) <= TOL
        landed = np.asarray(m.start_function(flat[k - 1], np.zeros_like(flat[k]), *tk))  # a form, callable
        assert landed.shape == (flat[k].size, 1)
        del pa


@pytest.mark.parametrize("key", ["tri_y4", "tri_mid_y4", "time_force_y4"])
def test_step_function_derivative_is_the_steps(folders: Folders, key: str) -> None:
    """CasADi's AD through the composed map (and its rootfinders) against central differences
    of the numpy step, in q_prev, q and (time-dependent models) t."""
    cs = vigen.load(folders[key], "casadi")
    m: Any = cs.casadi
    timed = m.TIME_DEPENDENT
    q0, v0 = _initial(folders[key])
    traj = cs.simulate(q0, v0, 12, **({"t0": 0.0} if timed else {}))
    size = q0.size
    qp, qc = ca.MX.sym("qp", size), ca.MX.sym("qc", size)
    tt = [ca.MX.sym("t")] if timed else []
    jac = ca.Function("J", [qp, qc, *tt], [ca.jacobian(m.step_function(qp, qc, *tt), ca.vertcat(qp, qc, *tt))])
    tk = 10 * cs.STEP
    x = np.concatenate([traj[9].ravel(), traj[10].ravel(), [tk] if timed else []])
    got = np.asarray(jac(traj[9].ravel(), traj[10].ravel(), *([tk] if timed else [])))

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


def test_with_params_h_is_a_build_at_that_step(folders: Folders) -> None:
    py4, cs4 = _pair(folders, "tri_y4_h4")
    cs = vigen.load(folders["tri_y4"], "casadi").with_params(h=0.004)
    assert cs.STEP == _m(cs).STEP == 0.004 and cs.params["h"] == 0.004
    q0, v0 = _initial(folders["tri_y4"])
    want = py4.simulate(q0, v0, 40)
    scale = float(np.max(np.abs(want)))
    assert _gap(cs.simulate(q0, v0, 40), want, scale) <= TOL
    assert _gap(cs4.simulate(q0, v0, 40), want, scale) <= TOL
    for k in (1, 20):
        assert _gap(cs.step(want[k - 1], want[k]), py4.step(want[k - 1], want[k]), scale) <= TOL
        p = py4.momentum(want[k - 1], want[k])
        assert _gap(cs.momentum(want[k - 1], want[k]), p, 1 + float(np.max(np.abs(p)))) <= TOL
    got = np.asarray(cs.casadi.step_function(want[19].ravel(), want[20].ravel())).reshape(q0.shape)
    assert _gap(got, want[21], scale) <= TOL
    # the original is unchanged, and a refused value changes nothing
    orig = vigen.load(folders["tri_y4"], "casadi")
    assert orig.STEP == 0.005
    with pytest.raises(ValueError, match="h"):
        orig.with_params(h=-0.001)
    assert orig.STEP == 0.005


def test_runtime_w_and_batch(folders: Folders) -> None:
    cs = vigen.load(folders["tri_w_s4"], "casadi")
    py2 = vigen.load(folders["tri_w2_s4"], "python")
    assert cs.PARAMS == ("w", "h") and _m(cs).COMPOSITION == "suzuki4"
    q0, v0 = _initial(folders["tri_w_s4"])
    want = py2.simulate(q0, v0, 30)
    scale = float(np.max(np.abs(want)))
    assert _gap(cs.with_params(w=2.0).simulate(q0, v0, 30), want, scale) <= TOL
    q0s, v0s = np.stack([q0, q0]), np.stack([v0, v0])
    finals = cs.simulate_batch(q0s, v0s, 30, params={"w": np.array([1.0, 2.0]), "h": np.array([0.005, 0.005])})
    assert _gap(finals[1], want[-1], scale) <= TOL
    assert _gap(finals[0], cs.simulate(q0, v0, 30)[-1], scale) <= TOL
    assert _gap(finals[0], finals[1], scale) > 1e-6


def test_momentum_solve_stops_at_round_off(folders: Folders) -> None:
    """The triangle moved by 1e4: the momentum iteration's update cannot go below its floor
    m |q| eps / h (4e-10 here, above tol (1 + |p|)), so it stops on a landing gap within
    tol (1 + |q|) and an update that no longer halves, as the Python module does (the rule
    before it, the update alone, raised StepFailure after NEWTON_MAX_ITERATIONS)."""
    py, cs = _pair(folders, "tri_y4")
    q0, v0 = _initial(folders["tri_y4"])
    traj = py.simulate(q0 + 1e4, v0, 6)
    scale = float(np.max(np.abs(traj)))
    floor = scale * np.finfo(np.float64).eps / py.STEP  # unit masses
    for k in (1, 5):
        assert _gap(cs.step(traj[k - 1], traj[k]), py.step(traj[k - 1], traj[k]), scale) <= TOL
        assert _gap(cs.momentum(traj[k - 1], traj[k]), py.momentum(traj[k - 1], traj[k]), 1.0) <= 10 * floor


def test_time_dependent_takes_t(folders: Folders) -> None:
    py, cs = _pair(folders, "time_force_y4")
    m: Any = cs.casadi
    assert m.TIME_DEPENDENT
    assert m.step_function.n_in() == 3 and m.start_function.n_in() == 3 and m.momenta_function.n_in() == 3
    assert m.simulate_function(3).name_in() == ["q0", "v0", "t0"]
    q0, v0 = _initial(folders["time_force_y4"])
    traj = py.simulate(q0, v0, 5, t0=1.0)
    a, b = traj[1], traj[2]
    # t matters (a wrong time in one stage would show), and both backends read it the same way
    assert _gap(cs.step(a, b, t=1.02), cs.step(a, b, t=2.5), 1.0) > 1e-9
    for t in (1.02, 2.5):
        assert _gap(cs.step(a, b, t=t), py.step(a, b, t=t), 1.0) <= TOL
        assert _gap(cs.momentum(a, b, t=t), py.momentum(a, b, t=t), 1.0) <= TOL
    assert _gap(cs.simulate(q0, v0, 5, t0=1.0), traj, 1.0) <= TOL
    with pytest.raises(ValueError, match="needs t"):
        _m(cs).step(a, b)


def test_derivatives_are_refused_with_the_reason(folders: Folders) -> None:
    cs = vigen.load(folders["tri_y4"], "casadi")
    q0, v0 = _initial(folders["tri_y4"])
    q1 = cs.start(q0, v0)
    for name, call in (("jacobian", lambda: cs.jacobian(q0, q1)), ("start_jacobian", lambda: cs.start_jacobian(q0, v0)),
                       ("jacobian_params", lambda: cs.jacobian_params(q0, q1)),
                       ("jacobian_terms", lambda: cs.jacobian_terms(q0, q1)),
                       ("module.jacobian_blocks", lambda: _m(cs).jacobian_blocks(q0, q1)),
                       ("module.jacobian", lambda: _m(cs).jacobian(q0, q1)),
                       ("module.agent_step", lambda: _m(cs).agent_step(0, q0[0], q1[0], q0[1:], q1[1:])),
                       ("jacobian_function", lambda: cs.casadi.jacobian_function)):
        with pytest.raises(ValueError, match="derivatives of the composed map are not generated") as info:
            call()
        assert "section 12" in str(info.value), name


@pytest.mark.parametrize("key", ["tri_y4", "tri_mid_y4"])
def test_non_finite_is_step_failure(folders: Folders, key: str) -> None:
    py, cs = _pair(folders, key)
    q0, v0 = _initial(folders[key])
    huge = q0 * 1e160  # |q_i - q_j|^2 overflows
    for st in (py, cs):
        with pytest.raises(StepFailure) as info:
            st.step(q0, huge)
        assert info.value.step == -1
        with pytest.raises(StepFailure):
            st.momentum(q0, huge)
        with pytest.raises(StepFailure):
            st.residual(q0, q0, huge)
        with pytest.raises(StepFailure) as info:
            st.start(huge, v0)
        assert info.value.step == 1
        with pytest.raises(StepFailure) as info:
            st.simulate(huge, v0, 4)
        assert info.value.step == 1 and info.value.trajectory.shape == (1, *q0.shape)  # type: ignore[attr-defined]


def test_momentum_solve_not_converged(folders: Folders) -> None:
    py, cs = _pair(folders, "tri_cap1")
    q0, v0 = _initial(folders["tri_cap1"])
    traj = cs.simulate(q0, v0, 3)  # the momentum form needs no solve
    assert _gap(traj, py.simulate(q0, v0, 3), 1.0) <= TOL
    for st in (py, cs):
        with pytest.raises(StepFailure, match="did not converge in 1 iterations") as info:
            st.step(traj[0], traj[1])
        assert info.value.iterations == 1 and info.value.step == -1
        with pytest.raises(StepFailure, match=r": momentum\(\): the composed step's momentum did not converge"):
            st.momentum(traj[0], traj[1])
        with pytest.raises(StepFailure, match=r": residual\(\), p\^\+ at q: the composed step's momentum"):
            st.residual(traj[0], traj[1], traj[2])
    with pytest.raises(RuntimeError):  # the form's Newton, with error_on_fail
        cs.casadi.step_function(traj[0].ravel(), traj[1].ravel())


@pytest.mark.parametrize("key", ["tri_y4", pytest.param("tri_mid_y4", marks=pytest.mark.slow)])
def test_vigen_check_casadi(folders: Folders, key: str) -> None:
    result = check_folder(folders[key], backends=("casadi",))
    assert result.ok, (result.diffs, result.failures)
    assert [getattr(r, "backend", None) for r in result.reports] == ["casadi"]  # no derivative report: refused
