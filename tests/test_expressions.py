"""Expression-valued models, user quadrature rules and hostile expressions.

Each stepper (python, c, casadi) is compared one step at a time with the hand-written
:class:`vigen.reference.ResidualVI`, whose continuous gradients and forces are written
here by hand (not from the parsed expressions):

- a collision barrier on top of the distance potential,
  ``V = (|r|^2 - d^2)^2/4 + k/|r|^2``, ``grad_{q_i} V = (|r|^2 - d^2) r - 2k r/|r|^4``,
  with the nonlinear consensus ``f_ij = -c (v_i - v_j)|v_i - v_j|^2`` (examples/barrier_triangle.yaml);
- a drag ``agent_force: -c*v`` and an agent Lagrangian with gravity,
  ``L_i = m|v|^2/2 - m g q[1]``: the reference (which assumes ``L = 1/2 m|v|^2 - V``) gets
  the equivalent potential ``V_i = m_i g q_{i,1}``;
- user rules given as rational strings (Simpson's 3/8 rule for the Lagrangian, a
  two-node Radau-like rule for the forces);
- an inconsistent rule (weights summing to 2, as in the paper's printed scheme):
  rejected with exit status 2 unless ``allow_inconsistent: true``.

A spec whose expression tries to run code is rejected with exit status 2, and the
code does not run.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, run_vigen
from vigen import reference as ref
from vigen.build import build
from vigen.spec import load_spec
from vigen.spec_model import Spec
from vigen.verify import formation_of, reference_integrator

Array = np.ndarray
BACKENDS = ("python", "c", "casadi")
STEPS = 25
ONE_STEP_TOL = 1e-10

TRIANGLE_HEAD = """
dimension: 2
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
"""

DRAG_GRAVITY = TRIANGLE_HEAD + """
name: drag_gravity
agents: [{mass: 1.0}, {mass: 2.0}, {mass: 0.5}]
potential: {type: distance, distance: 10.0}
force: {type: consensus, gain: 1.0}
agent_force:
  type: expression
  expr: "-c*v"
  parameters: {c: [0.1, 0.2, 0.3]}
lagrangian:
  type: expression
  expr: "m*dot(v, v)/2 - m*g*q[1]"
  parameters: {g: 9.81}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
"""

USER_RULES = TRIANGLE_HEAD + """
name: user_rules
agents: 3
potential: {type: distance, distance: 10.0}
force: {type: consensus, gain: 1.0}
discretization:
  step: 0.005
  lagrangian: {nodes: ["0", "1/3", "2/3", "1"], weights: ["1/8", "3/8", "3/8", "1/8"]}
  force: {nodes: ["0", "2/3"], weights: ["1/4", "3/4"]}
"""

INCONSISTENT = TRIANGLE_HEAD + """
name: inconsistent
agents: 3
potential: {type: distance, distance: 10.0}
force: {type: consensus, gain: 1.0}
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: {nodes: [0, 1], weights: ["1", "1"]}
"""
ALLOWED = INCONSISTENT.replace("name: inconsistent", "name: inconsistent_allowed").replace(
    "  lagrangian: trapezoidal", "  allow_inconsistent: true\n  lagrangian: trapezoidal")


# ----------------------------------------------------------- hand-written models


def _edges(spec: Spec) -> tuple[Array, Array]:
    e = np.array(spec.edges, dtype=np.intp)
    return e[:, 0], e[:, 1]


def barrier_callables(spec: Spec, d: float, k: float, c: float) -> tuple[Callable[..., Array], Callable[..., Array]]:
    I, J = _edges(spec)

    def grad_v(q: Array) -> Array:
        r = q[I] - q[J]
        rr = np.einsum("ea,ea->e", r, r)[:, None]
        g = (rr - d**2) * r - 2.0 * k * r / rr**2
        out = np.zeros_like(q)
        np.add.at(out, I, g)
        np.add.at(out, J, -g)
        return out

    def force(q: Array, v: Array) -> Array:
        dv = v[I] - v[J]
        f = -c * dv * np.einsum("ea,ea->e", dv, dv)[:, None]
        out = np.zeros_like(q)
        np.add.at(out, I, f)
        np.add.at(out, J, -f)
        return out

    return grad_v, force


def drag_gravity_callables(spec: Spec, c: Array, g: float) -> tuple[Callable[..., Array], Callable[..., Array]]:
    formation = formation_of(spec)
    masses = np.asarray(spec.masses)

    def grad_v(q: Array) -> Array:
        out = formation.grad_potential(q).copy()
        out[:, 1] += masses * g  # V_i = m_i g q_{i,1}
        return out

    def force(q: Array, v: Array) -> Array:
        return formation.force(q, v) - c[:, None] * v

    return grad_v, force


# ----------------------------------------------------------------- the cases


@dataclass
class Built:
    spec: Spec
    folder: Path
    manifest: dict[str, object]
    reference: ref.ResidualVI


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Built]:
    out = tmp_path_factory.mktemp("expressions")
    texts = {"drag_gravity": DRAG_GRAVITY, "user_rules": USER_RULES, "inconsistent_allowed": ALLOWED}
    paths = {"barrier_triangle": EXAMPLES / "barrier_triangle.yaml"}
    for name, text in texts.items():
        paths[name] = out / f"{name}.yaml"
        paths[name].write_text(text.lstrip(), encoding="utf-8")
    got = {}
    for name, path in paths.items():
        art = build(path, out / "gen")
        spec = load_spec(path)
        folder = out / "gen" / art.name
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
        d = spec.discretization
        masses = np.asarray(spec.masses, dtype=np.float64)
        if name == "barrier_triangle":
            gv, fo = barrier_callables(spec, 10.0, 50.0, 0.05)
            integ = ref.ResidualVI(masses, gv, fo, d.step, d.lagrangian, d.force)
        elif name == "drag_gravity":
            gv, fo = drag_gravity_callables(spec, np.array([0.1, 0.2, 0.3]), 9.81)
            integ = ref.ResidualVI(masses, gv, fo, d.step, d.lagrangian, d.force)
        else:
            integ = reference_integrator(spec)
        got[name] = Built(spec, folder, manifest, integ)
    return got


CASES = {
    "barrier_triangle": ("implicit", 2),
    "drag_gravity": ("explicit-global", 2),
    "user_rules": ("implicit", 1),
    "inconsistent_allowed": ("explicit-global", 0),
}


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", sorted(CASES))
def test_expression_model_matches_reference(built: dict[str, Built], name: str, backend: str) -> None:
    case = built[name]
    scheme, order = CASES[name]
    assert case.manifest["scheme"] == scheme and case.manifest["order"] == order
    st = vigen.load(case.folder, backend)
    assert case.spec.initial is not None
    q0, v0 = np.array(case.spec.initial.positions), np.array(case.spec.initial.velocities)
    traj = case.reference.run(q0, v0, STEPS)
    scale = float(np.max(np.abs(traj)))
    assert float(np.max(np.abs(st.start(q0, v0) - traj[1]))) / scale <= ONE_STEP_TOL
    for k in range(1, STEPS):
        err = float(np.max(np.abs(st.step(traj[k - 1], traj[k]) - traj[k + 1]))) / scale
        assert err <= ONE_STEP_TOL, f"step {k}: {err:.2e}"


def test_barrier_keeps_momentum(built: dict[str, Built]) -> None:
    """Internal antisymmetric forces (barrier, cubic consensus): sum_i p_i^+ is constant."""
    st = vigen.load(built["barrier_triangle"].folder, "c")
    spec = built["barrier_triangle"].spec
    assert spec.initial is not None
    traj = st.simulate(np.array(spec.initial.positions), np.array(spec.initial.velocities), 400)
    moms = np.array([st.momentum(traj[k - 1], traj[k]) for k in range(1, 401)])
    totals = moms.sum(axis=1)
    assert float(np.max(np.abs(totals - totals[0]))) <= 1e-11 * float(np.max(np.abs(moms)))


def test_user_rules_are_exact_rationals(built: dict[str, Built]) -> None:
    rules = built["user_rules"].manifest["rules"]
    assert isinstance(rules, dict)
    assert rules["lagrangian"]["nodes"] == ["0", "1/3", "2/3", "1"]
    assert rules["lagrangian"]["weights"] == ["1/8", "3/8", "3/8", "1/8"]
    assert rules["lagrangian"]["symmetric"] is True
    assert rules["force"]["nodes"] == ["0", "2/3"] and rules["force"]["symmetric"] is False


@pytest.mark.slow
def test_inconsistent_rule_rejected_unless_allowed(tmp_path: Path) -> None:
    bad = tmp_path / "inconsistent.yaml"
    bad.write_text(INCONSISTENT.lstrip(), encoding="utf-8")
    res = run_vigen("build", str(bad), "-o", str(tmp_path / "gen"))
    assert res.returncode == 2, res.stderr
    assert "weights sum to 2" in res.stderr and "allow_inconsistent" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "gen" / "inconsistent").exists()
    ok = tmp_path / "allowed.yaml"
    ok.write_text(ALLOWED.lstrip(), encoding="utf-8")
    res = run_vigen("build", str(ok), "-o", str(tmp_path / "gen"))
    assert res.returncode == 0, res.stderr
    assert "warning" in res.stderr and "inconsistent" in res.stderr
    manifest = json.loads((tmp_path / "gen" / "inconsistent_allowed" / "manifest.json").read_text())
    assert manifest["order"] == 0


HOSTILE = [
    "__import__('os').system('touch {marker}')",
    "__import__(\"os\").system(\"touch {marker}\")",
    "().__class__.__bases__[0].__subclasses__()",
    "eval('1')",
    "lambda: 0",
    "dot(r, r); import os",
    "open('{marker}', 'w')",
]


@pytest.mark.slow
@pytest.mark.parametrize("expr", HOSTILE)
def test_code_in_expressions_is_rejected(tmp_path: Path, expr: str) -> None:
    marker = tmp_path / "pwned"
    text = expr.format(marker=marker)
    spec = tmp_path / "evil.yaml"
    spec.write_text(TRIANGLE_HEAD.lstrip() + "name: evil\nagents: 3\n"
                    "potential:\n  type: expression\n  expr: " + json.dumps(text) + "\n"
                    "force: {type: none}\ndiscretization: {step: 0.005, lagrangian: trapezoidal, "
                    "force: trapezoidal}\n", encoding="utf-8")
    res = run_vigen("build", str(spec), "-o", str(tmp_path / "gen"))
    assert res.returncode == 2, res.stdout + res.stderr
    assert "potential.expr" in res.stderr and "Traceback" not in res.stderr
    assert not marker.exists()
    assert not (tmp_path / "gen" / "evil").exists()


@pytest.mark.slow
def test_brief_payload_does_not_touch_tmp(tmp_path: Path) -> None:
    """The literal payload ``__import__('os').system('touch /tmp/pwned')``."""
    existed = Path("/tmp/pwned").exists()
    spec = tmp_path / "evil.yaml"
    spec.write_text(TRIANGLE_HEAD.lstrip() + "name: evil\nagents: 3\npotential:\n  type: expression\n"
                    "  expr: \"__import__('os').system('touch /tmp/pwned')\"\nforce: {type: none}\n"
                    "discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}\n",
                    encoding="utf-8")
    res = run_vigen("build", str(spec), "-o", str(tmp_path / "gen"))
    assert res.returncode == 2
    if not existed:
        assert not Path("/tmp/pwned").exists()
