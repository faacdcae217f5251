"""Time-dependent models and prescribed agents in the generated C (issue 14, /docs/math.md section 11).

The C stepper must give the generated Python module's numbers (1e-12 relative) step by step at a
given time t, for simulate from a nonzero t0 (q_k at t0 + k h) and for momentum, residual and the
energies; agree with the hand-written reference (vigen.reference.ResidualVI); move its prescribed
agents exactly along their prescription (an implicit stepper through Newton's target p_target);
give the same bytes when a simulation is repeated (``<name>_simulate*`` restore the work's time);
run the sweep one run at a time from t = 0; and compile under the strict flags. Each spec is built
once (lazily, module scope), without the derivative kernels except the one spec whose Jacobians
are checked.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from vigen.backends.c.runtime import CStepper, load_c
from vigen.backends.c.sweep import sweep_kernel
from vigen.build import generate, write_folder
from vigen.plan import Plan, plan_for
from vigen.spec import load_spec
from vigen.verify import reference_integrator

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "tests" / "specs"
REL = 1e-12
GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
T0 = 0.37

# An implicit stepper with a prescribed path (Newton matches p^- to p_target), run-time masses.
IMPLICIT_LEAD = """name: tl_implicit_lead
dimension: 2
agents:
  - {mass: 1.0, prescribed: {path: ["2*cos(t)", "2*sin(t)"]}}
  - {mass: 1.0}
  - {mass: 1.5}
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2}
force: {type: expression, expr: "-(v_i - v_j) + a*sin(t)*r", parameters: {a: 0.3}}
discretization: {step: 0.01, lagrangian: midpoint, force: midpoint}
runtime: [m]
"""
# Explicit-local, a force in t, control inputs, a run-time mass and step; built with derivatives.
LOCAL_TIME = """name: tl_local_time
dimension: 2
agents: 4
graph: {edges: [[0, 1], [1, 2], [2, 3], [3, 0]]}
potential: {type: distance, distance: 2.0}
force: {type: none}
agent_force: {type: expression, expr: "g*sin(3*t)*q/(1 + norm(q))", parameters: {g: [0.0, 0.2, 0.1, 0.0]}}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
control: {type: force}
runtime: [m, h]
"""
INLINE = {"tl_implicit_lead": IMPLICIT_LEAD, "tl_local_time": LOCAL_TIME}
WITH_DERIVATIVES = {"tl_local_time"}
FOUR = ("lead_velocity", "lead_path", "time_force_implicit", "mismatch_local")
TIMED = ("lead_path", "time_force_implicit", "tl_implicit_lead", "tl_local_time")


class Built:
    """One spec's generated folder, its plan, its Python module and its C stepper."""

    def __init__(self, name: str, folder: Path, plan: Plan, spec: Any) -> None:
        self.name, self.folder, self.plan, self.spec = name, folder, plan, spec
        where = importlib.util.spec_from_file_location(f"_tl_{name}", folder / f"{name}.py")
        assert where is not None and where.loader is not None
        self.py: ModuleType = importlib.util.module_from_spec(where)
        where.loader.exec_module(self.py)
        self.c: CStepper = load_c(folder, {"name": name})

    def kw(self, t: float, key: str = "t") -> dict[str, float]:
        """The time keyword of the Python module (none for an autonomous one)."""
        return {key: t} if self.py.TIME_DEPENDENT else {}


@pytest.fixture(scope="module")
def get(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Built]:
    """name -> Built, generated (without the build's self-check) on first use."""
    out = tmp_path_factory.mktemp("ctime")
    cache: dict[str, Built] = {}

    def build(name: str) -> Built:
        if name not in cache:
            if name in INLINE:
                path = out / f"{name}.yaml"
                path.write_text(INLINE[name], encoding="utf-8")
            else:
                path = SPECS / f"{name}.yaml"
            spec = load_spec(path)
            with pytest.MonkeyPatch.context() as mp:
                if name in WITH_DERIVATIVES:
                    mp.delenv("VIGEN_MAX_DERIVATIVE_OPS", raising=False)
                art = generate(spec)
                plan = plan_for(spec)
            write_folder(out / name, art.files)
            cache[name] = Built(name, out / name, plan, spec)
        return cache[name]

    return build


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(float(np.max(np.abs(b))), 1e-300))


def path_of(name: str, t: float) -> np.ndarray | None:
    """The prescribed path of agent 0 at time t (None: no path)."""
    if name == "lead_path":
        return np.array([4 * np.cos(t / 2), 4 * np.sin(t / 2)])
    if name == "tl_implicit_lead":
        return np.array([2 * np.cos(t), 2 * np.sin(t)])
    return None


def initial(b: Built, t0: float = T0, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A perturbed regular polygon (radius ~ the edge length), the leader on its path at t0."""
    s, n = b.c.AGENTS, b.c.DIM
    rng = np.random.default_rng(seed)
    angle = 2 * np.pi * np.arange(s) / s
    q0 = np.zeros((s, n))
    q0[:, 0], q0[:, 1] = 2.0 * np.cos(angle), 2.0 * np.sin(angle)
    if n > 2:
        q0[:, 2] = np.linspace(-1.0, 1.0, s)
    q0 += 0.1 * rng.normal(size=(s, n))
    v0 = 0.2 * rng.normal(size=(s, n))
    lead = path_of(b.name, t0)
    if lead is not None:
        q0[0] = lead
    return q0, v0


# ------------------------------------------------------------------ the Python module, per step


@pytest.mark.parametrize("name", FOUR + ("tl_implicit_lead",))
def test_c_steps_match_python_from_t0(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    c, py, h = b.c, b.py, b.c.STEP
    assert c.TIME_DEPENDENT == (b.plan.time is not None) == bool(py.TIME_DEPENDENT)
    assert c.LEADERS == tuple(b.plan.leaders) == tuple(py.LEADERS)
    q0, v0 = initial(b)
    steps = 40
    traj = c.simulate(q0, v0, steps, t0=T0)
    assert rel(traj[1], py.start(q0, v0, **b.kw(T0))) <= REL
    assert np.array_equal(traj[1], c.start(q0, v0, t=T0))
    for k in range(1, steps):
        t = T0 + k * h
        got = c.step(traj[k - 1], traj[k], t=t)
        assert np.array_equal(got, traj[k + 1]), f"simulate's step {k} is not step(t = t0 + k h)"
        assert rel(got, py.step(traj[k - 1], traj[k], **b.kw(t))) <= REL, k
    want = py.simulate(q0, v0, steps, **b.kw(T0, "t0"))
    assert max(rel(traj[k], want[k]) for k in range(steps + 1)) <= REL


@pytest.mark.parametrize("name", FOUR)
def test_c_calls_at_a_given_t_match_python(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    c, py, t = b.c, b.py, 2.3
    q0, v0 = initial(b, t - b.c.STEP, seed=2)
    q_prev, q = q0, c.start(q0, v0, t=t - c.STEP)
    q_next = c.step(q_prev, q, t=t)
    assert rel(q_next, py.step(q_prev, q, **b.kw(t))) <= REL
    assert rel(c.momentum(q_prev, q, t=t), py.momentum(q_prev, q, **b.kw(t))) <= REL
    r, scale = c.residual(q_prev, q, q_next, t=t), float(np.max(np.abs(c.momentum(q_prev, q, t=t))))
    assert float(np.max(np.abs(r - py.residual(q_prev, q, q_next, **b.kw(t))))) <= REL * scale
    assert float(np.max(np.abs(r))) <= 1e-10 * scale  # zero along the step
    for fn in ("energy", "energy_discrete", "energy_paper"):
        assert rel(getattr(c, fn)(q, q_next, t=t), getattr(py, fn)(q, q_next, **b.kw(t))) <= REL, fn
    other = c.step(q_prev, q, t=0.0)
    if c.TIME_DEPENDENT:
        assert not np.allclose(other, q_next, rtol=0, atol=1e-14), "the step does not depend on t"
        with pytest.raises(ValueError, match="needs t"):
            c.step(q_prev, q)
    else:
        assert np.array_equal(other, q_next)  # t is accepted and ignored
        assert np.array_equal(c.step(q_prev, q), q_next)


@pytest.mark.parametrize("name", FOUR + ("tl_implicit_lead",))
def test_c_matches_the_reference_from_t0(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    q0, v0 = initial(b)
    steps = 30
    want = reference_integrator(b.spec).run(q0, v0, steps, t0=T0)
    got = b.c.simulate(q0, v0, steps, t0=T0)
    assert rel(got, want) <= 1e-9


# ------------------------------------------------------------------------ prescribed agents


@pytest.mark.parametrize("name", ("lead_path", "tl_implicit_lead"))
def test_path_leader_follows_its_path(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    q0, v0 = initial(b)
    steps = 60
    traj = b.c.simulate(q0, v0, steps, t0=T0)
    assert b.c.LEADERS == (0,)
    for k in range(steps + 1):
        want = path_of(name, T0 + k * b.c.STEP)
        assert want is not None
        assert np.max(np.abs(traj[k, 0] - want)) <= 1e-14 * 4, k
    # the followers move (the formation is not pinned with its leader)
    assert np.max(np.abs(traj[-1, 1:] - traj[0, 1:])) > 1e-3


def test_velocity_leader_moves_at_its_velocity(get: Callable[[str], Built]) -> None:
    b = get("lead_velocity")
    q0, v0 = initial(b)
    traj = b.c.simulate(q0, v0, 60)
    steps = np.diff(traj[:, 0], axis=0) / b.c.STEP
    assert np.max(np.abs(steps - np.array([1.0, 0.5]))) <= 1e-9
    assert np.max(np.abs(traj[:, 0] - (q0[0] + np.outer(np.arange(61) * b.c.STEP, [1.0, 0.5])))) <= 1e-12


# ------------------------------------------------------------------- the work's time in C


@pytest.mark.parametrize("name", ("lead_path", "time_force_implicit"))
def test_simulate_is_repeatable_and_restores_the_time(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    c = b.c
    q0, v0 = initial(b)
    one = c.simulate(q0, v0, 25, t0=T0)
    two = c.simulate(q0, v0, 25, t0=T0)
    assert one.tobytes() == two.tobytes()
    # After simulate the work holds t0 again: the raw C momentum (no set_time) is that at t0.
    raw = np.empty_like(q0)
    assert c._momentum(*c._pre, c._ptr(one[4]), c._ptr(one[5]), c._ptr(raw)) == 0
    assert np.array_equal(raw, c.momentum(one[4], one[5], t=T0))
    assert not np.array_equal(raw, c.momentum(one[4], one[5], t=0.0))
    q0s = np.stack([q0, initial(b, seed=5)[0]])
    v0s = np.stack([v0, v0[::-1].copy()])
    batch = c.simulate_batch(q0s, v0s, 25, t0=T0)
    assert batch.tobytes() == c.simulate_batch(q0s, v0s, 25, t0=T0).tobytes()
    assert np.array_equal(batch[0], one[-1])
    assert np.array_equal(batch[1], c.simulate(q0s[1], v0s[1], 25, t0=T0)[-1])


@pytest.mark.parametrize("name", ("lead_path", "time_force_implicit"))
def test_sweep_runs_one_at_a_time_from_t0_zero(get: Callable[[str], Built], name: str) -> None:
    b = get(name)
    kernel = sweep_kernel(b.folder, name)  # the embedded library's flags: the same numbers as simulate
    assert kernel.lanes == 1
    q0, v0 = initial(b, 0.0)
    q0s = np.stack([q0, initial(b, 0.0, seed=3)[0]])
    v0s = np.stack([v0, 0.5 * v0])
    targets = np.full((1, b.c.EDGES), 2.0)
    steps = 20
    got = kernel.run(q0s, v0s, None, targets, 0, steps=steps, check_every=5, early_exit=False, threads=1,
                     shape_tol=0.0, speed_tol=0.0, bound=1e6)
    assert list(got.steps_run) == [steps, steps]
    for r in range(2):
        traj = b.c.simulate(q0s[r], v0s[r], steps, t0=0.0)
        assert np.array_equal(got.q_final[r], traj[-1])
        assert np.array_equal(got.v_final[r], (traj[-1] - traj[-2]) / b.c.STEP)


# ---------------------------------------------- run-time parameters, control, derivatives at t


def test_batch_with_params_from_t0(get: Callable[[str], Built]) -> None:
    b = get("tl_local_time")
    c = b.c
    assert c.TIME_DEPENDENT and c.PARAMS == ("m", "h")
    q0, v0 = initial(b)
    q0s, v0s = np.stack([q0, q0 + 0.05]), np.stack([v0, -v0])
    masses = np.array([[1.0, 1.2, 0.9, 1.1], [2.0, 1.0, 1.0, 1.0]])
    for t0 in (0.0, 0.5):
        got = c.simulate_batch(q0s, v0s, 15, params={"m": masses, "h": np.array([0.01, 0.02])}, t0=t0)
        for r, h in enumerate((0.01, 0.02)):
            one = c.with_params({"m": masses[r], "h": h})
            assert np.array_equal(got[r], one.simulate(q0s[r], v0s[r], 15, t0=t0)[-1]), (t0, r)
    assert np.array_equal(c.simulate_batch(q0s, v0s, 15, t0=0.5)[0], c.simulate(q0, v0, 15, t0=0.5)[-1])


def test_controlled_simulate_from_t0_matches_python(get: Callable[[str], Built]) -> None:
    b = get("tl_local_time")
    c, py = b.c, b.py
    q0, v0 = initial(b)
    u = 0.3 * np.random.default_rng(4).normal(size=(20, c.AGENTS, c.DIM))
    got = c.simulate(q0, v0, 20, u, t0=T0)
    assert got.tobytes() == c.simulate(q0, v0, 20, u, t0=T0).tobytes()
    want = py.simulate(q0, v0, 20, u, t0=T0)
    assert max(rel(got[k], want[k]) for k in range(21)) <= REL
    t = T0 + 7 * c.STEP
    assert np.array_equal(c.step(got[6], got[7], u[6], u[7], t=t), got[8])


def test_jacobian_and_agent_step_at_t(get: Callable[[str], Built]) -> None:
    b = get("tl_local_time")
    c, py = b.c, b.py
    q0, v0 = initial(b)
    traj = c.simulate(q0, v0, 5, t0=T0)
    t = T0 + 4 * c.STEP
    got = c.jacobian(traj[3], traj[4], t=t)
    want = py.jacobian(traj[3], traj[4], t=t)
    for g, w in zip(got, want, strict=True):
        assert rel(g, w) <= REL
    assert np.array_equal(got[3], traj[5])
    assert not np.array_equal(c.jacobian(traj[3], traj[4], t=0.0)[3], traj[5])
    nb = c.NEIGHBOURS
    assert nb is not None
    for i in range(c.AGENTS):
        out = c.agent_step(i, traj[3, i], traj[4, i], traj[3, list(nb[i])], traj[4, list(nb[i])], t=t)
        assert rel(out[0], traj[5, i]) <= 1e-14


# ------------------------------------------------------------------------------ the C itself


@pytest.mark.parametrize("name", FOUR + ("tl_implicit_lead", "tl_local_time"))
def test_generated_c_is_strict_c99(get: Callable[[str], Built], name: str, tmp_path: Path) -> None:
    b = get(name)
    source = b.folder / f"{name}.c"
    header = (b.folder / f"{name}.h").read_text(encoding="utf-8")
    up = name.upper()
    if b.plan.time is not None or b.plan.leaders:
        assert f"#define {up}_TIME_DEPENDENT {1 if b.plan.time is not None else 0}\n" in header
        assert f"#define {up}_LEADERS {len(b.plan.leaders)}\n" in header
    else:  # an autonomous stepper without leaders: the header of before issue 14
        assert "TIME_DEPENDENT" not in header and "set_time" not in header
    assert ("set_time" in header) == (b.plan.time is not None)
    assert (f"{name}_leaders[" in header) == bool(b.plan.leaders)
    text = source.read_text(encoding="utf-8")
    assert "malloc" not in text and "calloc" not in text
    if not b.plan.explicit:
        assert (f"{name}_sum_p_target(w, q_prev, q, s->p)" in text) == bool(b.plan.leaders)
    subprocess.run([GCC, *STRICT, "-c", str(source), "-o", str(tmp_path / "x.o")], check=True, capture_output=True)


def test_leader_table_is_exported(get: Callable[[str], Built]) -> None:
    b = get("lead_path")
    table = (ctypes.c_int * 1).in_dll(b.c.library, "lead_path_leaders")
    assert list(table) == [0]
