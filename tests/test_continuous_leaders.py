"""The continuous comparison models of ``vigen simulate`` with prescribed agents (formation
leaders), forces in time and directed distance mismatch (docs/math.md sections 10, 11).

Euler, RK4 and DOP853 of :func:`vigen.simulate.continuous_model` (with :func:`vigen.simulate.drive`)
keep a leader exactly on its prescription, RK4 and Euler converge to DOP853 at orders 4 and 1,
and the accelerations are the per-end forces written out by hand here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import SPECS
from vigen import reference as ref
from vigen import simulate as sim
from vigen.spec import load_spec
from vigen.spec_model import Initial, Spec

TRIANGLE = """\
name: mismatch_triangle
dimension: 2
agents: [{mass: 1.0}, {mass: 2.0}, {mass: 1.5}]
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: [2.0, 2.5, 3.0], mismatch: {ij: [0.1, 0, -0.05], ji: [0, 0.08, 0.02]}}
force: {type: consensus, gain: [1.0, 0.5, 2.0]}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
"""


def _spec(name: str, tmp_path: Path) -> Spec:
    if name == "mismatch_triangle":
        path = tmp_path / "mismatch_triangle.yaml"
        path.write_text(TRIANGLE)
        return load_spec(path)
    return load_spec(SPECS / f"{name}.yaml")


def _start(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Initial data near each formation (a path leader on its path at t = 0, a velocity leader
    with its velocity)."""
    rng = np.random.default_rng(3)
    q0 = {
        "lead_path": [[4.0, 0.0], [2.0, 2.5], [-1.5, 2.5], [-2.5, -0.5], [1.0, -2.5]],
        "lead_velocity": [[0.0, 0.0], [10.0, 0.3], [5.0, 8.9]],
        "mismatch_local": [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 2.0, 0.3]],
        "mismatch_triangle": [[0.0, 0.0], [2.1, 0.1], [1.2, 2.4]],
    }[name]
    q = np.array(q0, dtype=np.float64)
    v = 0.3 * rng.normal(size=q.shape)
    if name == "lead_velocity":
        v[0] = [1.0, 0.5]
    return q, v


def _prescribed(name: str, q0: np.ndarray, t: np.ndarray) -> np.ndarray | None:
    """The leader's prescribed positions at the times t, (len(t), n), written out here."""
    if name == "lead_path":
        return np.stack([4 * np.cos(t / 2), 4 * np.sin(t / 2)], axis=1)
    if name == "lead_velocity":
        return q0[0][None, :] + t[:, None] * np.array([1.0, 0.5])[None, :]
    return None


def _by_hand(q: np.ndarray, v: np.ndarray, edges: list[tuple[int, int]], a_i: np.ndarray, a_j: np.ndarray,
             w: np.ndarray, masses: np.ndarray) -> np.ndarray:
    """Per edge end: on i ``-(|r|^2 - a_ij^2) r - w (v_i - v_j)``, on j ``(|r|^2 - a_ji^2) r - w (v_j - v_i)``."""
    f = np.zeros_like(q)
    for e, (i, j) in enumerate(edges):
        r = q[i] - q[j]
        sq = float(r @ r)
        f[i] += -(sq - a_i[e] ** 2) * r - w[e] * (v[i] - v[j])
        f[j] += (sq - a_j[e] ** 2) * r - w[e] * (v[j] - v[i])
    out: np.ndarray = f / masses[:, None]
    return out


NAMES = ["lead_path", "lead_velocity", "mismatch_local", "mismatch_triangle"]


@pytest.mark.parametrize("name", NAMES)
def test_exact_keeps_the_leader_and_rk4_euler_converge_at_their_orders(name: str, tmp_path: Path) -> None:
    spec = _spec(name, tmp_path)
    model = sim.continuous_model(spec)
    q0, v0 = _start(name)
    kw = sim.drive(model, q0)
    assert ("leaders" in kw) == bool(spec.leaders)
    T = 0.5 if name == "mismatch_local" else 1.0  # its expression model is the slowest to evaluate
    exact = ref.exact_solution(model, q0, v0, T, **kw)
    tt = np.linspace(0.0, T, 21)
    want = _prescribed(name, q0, tt)
    if want is not None:
        assert kw["leaders"] == (0,)
        assert np.max(np.abs(exact(tt)[:, 0] - want)) <= 1e-10
        # The model's own first-order form (q_l' = P'(t), v_l' = P''(t)) keeps it there too.
        raw = ref.exact_solution(model, q0, v0, T)
        assert np.max(np.abs(raw(tt)[:, 0] - want)) <= 1e-10
    q_T = exact(T)[0]
    for method, steps, order, tol in ((ref.rk4, (0.02, 0.01), 4.0, 0.3), (ref.euler, (0.004, 0.002), 1.0, 0.1)):
        errs = []
        for h in steps:
            n_steps = int(round(T / h))
            q = method(model, h, q0, v0, n_steps, **kw)
            if want is not None:  # on the prescription at every state
                assert np.max(np.abs(q[:, 0] - _prescribed(name, q0, h * np.arange(n_steps + 1)))) <= 1e-12
            errs.append(float(np.max(np.abs(q[-1] - q_T))))
        measured = np.log2(errs[0] / errs[1])
        assert abs(measured - order) <= tol, (method.__name__, errs, measured)
        assert errs[1] > 1e3 * 1e-12  # above DOP853's own error: the order is the method's


def test_mismatch_accelerations_are_the_per_end_forces(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    for name, w in (("mismatch_local", np.zeros(6)), ("mismatch_triangle", np.array([1.0, 0.5, 2.0]))):
        spec = _spec(name, tmp_path)
        model = sim.continuous_model(spec)
        pot = spec.potential
        assert pot.mismatch is not None and pot.directed
        d = np.asarray(pot.distances)
        a_i, a_j = d + np.asarray(pot.mismatch[0]), d + np.asarray(pot.mismatch[1])
        q0, _ = _start(name)
        for _ in range(3):
            q, v = q0 + 0.3 * rng.normal(size=q0.shape), rng.normal(size=q0.shape)
            want = _by_hand(q, v, list(spec.edges), a_i, a_j, w, np.asarray(spec.masses))
            got = model.acceleration(q, v)
            assert np.allclose(got, want, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(want))))
            # and so is the first-order form DOP853 integrates
            y = np.concatenate([q.ravel(), v.ravel()])
            assert np.allclose(model.rhs(0.0, y)[q.size:], want.ravel(), rtol=1e-12, atol=1e-11)


def test_lead_path_acceleration_uses_the_time_and_the_leaders_path(tmp_path: Path) -> None:
    spec = _spec("lead_path", tmp_path)
    model: Any = sim.continuous_model(spec)
    assert model.time_dependent and model.leaders == (0,)
    rng = np.random.default_rng(5)
    q0, _ = _start("lead_path")
    d = np.asarray(spec.potential.distances)
    w = np.full(len(spec.edges), 1.5)
    masses = np.asarray(spec.masses)
    for t in (0.0, 0.4, 1.3):
        q, v = q0 + 0.2 * rng.normal(size=q0.shape), rng.normal(size=q0.shape)
        want = _by_hand(q, v, list(spec.edges), d, d, w, masses)
        want[1] += 0.2 * np.sin(3 * t) * q[1] / (1 + np.linalg.norm(q[1])) / masses[1]  # the gust on agent 1
        want[0] = [-np.cos(t / 2), -np.sin(t / 2)]  # the leader: P''(t)
        got = model.acceleration(q, v, t)
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(want))))
        pos, vel, acc = model.motion(q0)(t)
        assert np.allclose(pos[0], [4 * np.cos(t / 2), 4 * np.sin(t / 2)], rtol=0, atol=1e-15)
        assert np.allclose(vel[0], [-2 * np.sin(t / 2), 2 * np.cos(t / 2)], rtol=0, atol=1e-15)
        assert np.allclose(acc[0], want[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("method", [ref.euler, ref.rk4])
def test_chunked_runs_are_one_run(method: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In chunks the times are computed as in one call (k h, not accumulated): bitwise equal."""
    spec = _spec("lead_path", tmp_path)
    model = sim.continuous_model(spec)
    q0, v0 = _start("lead_path")
    monkeypatch.setattr(sim, "CHUNK", 7)
    h, steps = 0.01, 30
    got = sim._chunked(method, model, h, q0, v0, steps, sim.Progress(steps, True), "m")
    assert np.array_equal(got, method(model, h, q0, v0, steps, **sim.drive(model, q0)))


def test_autonomous_calls_are_unchanged(tmp_path: Path) -> None:
    """Without leaders and time the keyword arguments are empty and the runs those of before."""
    spec = load_spec(SPECS / "pentagon_local.yaml")
    model = sim.continuous_model(spec)
    assert sim.drive(model, np.zeros((spec.agents, spec.dimension))) == {}
    f, q0, v0 = ref.paper_triangle()
    q, v = ref.rk4(f, 0.01, q0, v0, 20, return_velocities=True)
    # the classical formula, written out (bitwise what rk4 did before the time and the leaders)
    x, y = q0.copy(), v0.copy()
    for _ in range(20):
        k1q, k1v = y, f.acceleration(x, y)
        k2q, k2v = y + 0.005 * k1v, f.acceleration(x + 0.005 * k1q, y + 0.005 * k1v)
        k3q, k3v = y + 0.005 * k2v, f.acceleration(x + 0.005 * k2q, y + 0.005 * k2v)
        k4q, k4v = y + 0.01 * k3v, f.acceleration(x + 0.01 * k3q, y + 0.01 * k3v)
        x, y = x + 0.01 / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q), y + 0.01 / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    assert np.array_equal(q[-1], x) and np.array_equal(v[-1], y)


class _TimedStepper:
    """A stand-in for a time-dependent stepper (the protocol of issue 14): the reference VI,
    refusing a call without the time."""

    backend = "python"
    TIME_DEPENDENT = True

    def __init__(self, integ: ref.ResidualVI) -> None:
        self.integ = integ
        self.times: list[float] = []

    def simulate(self, q0: np.ndarray, v0: np.ndarray, steps: int, *, t0: float) -> np.ndarray:
        return self.integ.run(q0, v0, steps, t0=t0)

    def step(self, q_prev: np.ndarray, q: np.ndarray, *, t: float) -> np.ndarray:
        self.times.append(t)
        return self.integ.step(q_prev, q, t=t)

    def momentum(self, q_prev: np.ndarray, q: np.ndarray, *, t: float) -> np.ndarray:
        return self.integ.momentum_plus(q_prev, q, t)


def test_simulate_passes_the_time_and_measures_with_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``_simulate`` on lead_path with a time-dependent stepper: the VI's trajectory beyond a
    chunk is stepped with ``t = (k - 1) h``, the vectorized momentum (the kernels at t_k) equals
    the reference's p^+ at t_k, and every comparison keeps the leader on its path."""
    from vigen.scheme import scheme_for
    from vigen.verify import reference_integrator

    q0, v0 = _start("lead_path")
    base = _spec("lead_path", tmp_path)
    spec = dataclasses.replace(base, initial=Initial(tuple(map(tuple, q0)), tuple(map(tuple, v0))))
    system = scheme_for(spec).system
    stepper = _TimedStepper(reference_integrator(spec))
    monkeypatch.setattr(sim, "CHUNK", 8)
    steps, h = 20, float(spec.discretization.step)
    data = sim._simulate(spec, system, stepper, sim.continuous_model(spec), sim.METHODS, steps, "python", True)
    assert stepper.times == [(k - 1) * h for k in range(9, steps + 1)]
    assert np.array_equal(data["q_vi"], stepper.integ.run(q0, v0, steps, t0=0.0))
    t = data["t"]
    for m in data["methods"]:
        q = data[f"q_{m}"]
        assert np.max(np.abs(q[:, 0] - _prescribed("lead_path", q0, t))) <= 1e-10, m
        mom = np.array([stepper.integ.momentum_plus(q[k - 1], q[k], float(t[k])).sum(axis=0)
                        for k in range(1, steps + 1)])
        assert np.allclose(data[f"momentum_{m}"], mom, rtol=1e-10, atol=1e-10), m
    # the kernels do depend on the time: at t = 0 the gust's share of p^+ is missing
    stale = sim.total_momentum(system, h, data["q_vi"], np.zeros(steps + 1))
    assert np.max(np.abs(stale - data["momentum_vi"])) > 1e-6
