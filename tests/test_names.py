"""User names and generated names live in separate namespaces (issue: silent wrong results).

A parameter named like anything vigen generates (a state component, a temporary, the
step, a parameter table, an unrolled local, a built-in parameter) must give exactly the
trajectory of the same spec with an innocent name, on every backend; and parameters
whose names run together (``k`` of edge 11 vs ``k1`` of edge 1) must stay apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build
from vigen.errors import SpecError, SpecErrors

TRI = """name: {name}
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: expression
  expr: "{expr}"
  parameters: {{{param}: 10.0}}
force:
  type: consensus
  gain: 1.0
discretization:
  step: 0.005
  lagrangian: {rule}
  force: {rule}
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
"""

# Names the generated code, the SymPy kernels or the plan use for something else.
INTERNAL = ["qi0", "qj1", "vi0", "q0", "v0", "qc0", "qp1", "qci0", "qnj0", "t0", "STEP", "h", "w", "d",
            "y0_0", "z0_1", "out0", "pa0_0", "pe0_1", "_E0_kk", "_LU_L", "np", "EDGES", "casadi_sq", "par",
            "ci", "N_"]
NEWTON_NAMES = ["_LU_L", "y0_0", "z0_1", "out0", "par", "h", "STEP"]
"""Names the Newton solve of an implicit stepper also uses."""
STEPS = 300


def _build(tmp_path: Path, tag: str, param: str, rule: str) -> Path | None:
    expr = f"(dot(r, r) - {param}**2)**2/4"
    spec = tmp_path / f"{tag}.yaml"
    spec.write_text(TRI.format(name=tag, expr=expr, param=param, rule=rule), encoding="utf-8")
    try:
        build(spec, tmp_path / "out")
    except (SpecError, SpecErrors):
        return None  # a name the spec reserves: refused with a message, which is fine
    return tmp_path / "out" / tag


def _trajectories(folder: Path) -> dict[str, np.ndarray]:
    q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
    v0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])
    return {b: vigen.load(folder, b).simulate(q0, v0, STEPS) for b in ("python", "c", "casadi")}


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["trapezoidal", pytest.param("midpoint", marks=pytest.mark.slow)])
def test_internal_names_as_parameters(tmp_path: Path, rule: str) -> None:
    base = _build(tmp_path, "base", "kk", rule)
    assert base is not None
    want = _trajectories(base)
    assert np.max(np.abs(want["python"] - want["c"])) < 1e-10
    built = 0
    # The implicit scheme's own names (Newton, its LU and Jacobian) with every other one of the
    # rest: each build costs a second, and the explicit rule takes them all.
    names = INTERNAL if rule == "trapezoidal" else sorted(set(INTERNAL[::2]) | set(NEWTON_NAMES), key=INTERNAL.index)
    for k, name in enumerate(names):
        folder = _build(tmp_path, f"n{k}", name, rule)
        if folder is None:
            continue
        built += 1
        got = _trajectories(folder)
        for backend, traj in got.items():
            err = float(np.max(np.abs(traj - want[backend])))
            assert err == 0.0 or err < 1e-12, f"parameter {name!r} on {backend}: off by {err:.3e}"
    assert built >= len(names) // 2  # most of these names are legal parameter names


def test_potential_parameter_named_like_the_consensus_gain(tmp_path: Path) -> None:
    """A potential parameter ``w`` (2.0) and the consensus gain ``w`` (1.0) are two parameters."""
    def make(tag: str, pname: str) -> Path:
        text = TRI.format(name=tag, expr=f"{pname}*(dot(r, r) - 100)**2/4", param=pname, rule="trapezoidal")
        text = text.replace(f"{{{pname}: 10.0}}", f"{{{pname}: 2.0}}")
        spec = tmp_path / f"{tag}.yaml"
        spec.write_text(text, encoding="utf-8")
        build(spec, tmp_path / "out")
        return tmp_path / "out" / tag

    a, b = _trajectories(make("with_w", "w")), _trajectories(make("with_g", "g"))
    for backend in ("python", "c", "casadi"):
        assert np.max(np.abs(a[backend] - b[backend])) < 1e-12
    eq1 = (tmp_path / "out" / "with_w" / "equations.md").read_bytes()
    build(tmp_path / "with_w.yaml", tmp_path / "again")
    assert (tmp_path / "again" / "with_w" / "equations.md").read_bytes() == eq1


RING = """name: ring12
dimension: 2
agents: [{masses}]
graph:
  edges: [{edges}]
potential:
  type: expression
  expr: "k*(dot(r, r) - k1**2)**2/4"
  parameters:
    k: [{k}]
    k1: [{k1}]
force:
  type: consensus
  gain: 0.5
agent_force:
  type: expression
  expr: "-m1*v"
  parameters:
    m1: [{m1}]
discretization:
  step: 0.01
  lagrangian: trapezoidal
  force: trapezoidal
"""


def test_unrolled_locals_do_not_run_together(tmp_path: Path) -> None:
    """``k`` of edge 11 and ``k1`` of edge 1 (and ``m1`` of agent 1 vs ``m`` of agent 11)."""
    s = 12
    edges = ", ".join(f"[{i}, {(i + 1) % s}]" for i in range(s))
    text = RING.format(masses=", ".join(f"{{mass: {1.0 + 0.1 * i}}}" for i in range(s)), edges=edges,
                       k=", ".join(str(1.0 + 0.05 * e) for e in range(s)),
                       k1=", ".join(str(3.0 + 0.01 * e) for e in range(s)),
                       m1=", ".join(str(0.1 + 0.02 * i) for i in range(s)))
    spec = tmp_path / "ring12.yaml"
    spec.write_text(text, encoding="utf-8")
    build(spec, tmp_path / "out")
    folder = tmp_path / "out" / "ring12"
    angles = np.linspace(0, 2 * np.pi, s, endpoint=False)
    q0 = 3.5 * np.column_stack([np.cos(angles), np.sin(angles)])
    v0 = np.zeros((s, 2))
    v0[0] = [0.3, -0.1]
    py, c = vigen.load(folder, "python"), vigen.load(folder, "c")
    assert hasattr(py.module, "_step_flat")  # small enough to be written out
    a, b = py.simulate(q0, v0, 400), c.simulate(q0, v0, 400)
    assert np.max(np.abs(a - b)) < 1e-10 * np.max(np.abs(a))
    # The vectorized kernels (no unrolled locals at all) agree with the written-out step.
    m = py.module
    for k in (1, 200, 399):
        vec = a[k] + m._solve(m._step_rhs(a[k - 1], a[k]))
        assert np.max(np.abs(vec - a[k + 1])) < 1e-12 * np.max(np.abs(a))
