"""One runtime protocol: every method of :class:`vigen.runtime.Stepper` on every backend.

Four formations (explicit-global, implicit midpoint, explicit-local, and an implicit 3-D
Simpson scheme with the paper's energy, the Euler start and drag) are built and loaded
on python, c and casadi. Every method of the protocol must

- exist on the backend object (:func:`vigen.runtime.protocol_gaps`), with no fallback;
- give the same numbers on every backend, to 1e-12 relative to the scale of the result;
- refuse the same bad input with the same exception and message on every backend:
  wrong shapes, arrays that are not real numbers, bad ``steps`` (1.9, True, -1,
  2**64 + 200, "3", ...), and non-finite input (``StepFailure``, ``iterations`` and
  ``residual`` None);
- raise ``StepFailure`` for a non-finite result (momentum, energies, residual included).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, SPECS
from vigen.build import build
from vigen.errors import StepFailure
from vigen.manifest import Manifest
from vigen.runtime import (
    BACKENDS,
    DERIVATIVE_METHODS,
    MAX_STEPS,
    PROTOCOL_ATTRIBUTES,
    PROTOCOL_METHODS,
    Stepper,
    protocol_gaps,
)
from vigen.spec import load_spec

TETRA_PAPER = """
name: tetra_paper
dimension: 3
agents: [{mass: 1.0}, {mass: 2.0}, {mass: 0.5}, {mass: 1.5}]
graph:
  edges: [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
potential:
  type: distance
  distance: 4.0
force:
  type: consensus
  gain: [0.7, 0.5, 0.3, 0.9, 1.1, 0.2]
agent_force:
  type: expression
  expr: "-b*v"
  parameters: {b: 0.1}
discretization:
  step: 0.01
  lagrangian: simpson
  force: trapezoidal
  start: euler
  energy: paper
initial:
  positions: [[0.3, -0.2, 0.1], [4.2, 0.5, -0.3], [1.5, 3.9, 0.4], [2.4, 0.8, 3.7]]
  velocities: [[0.5, 0.1, -0.2], [-0.3, 0.4, 0.2], [0.1, -0.6, 0.3], [0.2, 0.3, -0.4]]
"""

FORMATIONS = {
    "paper_triangle": ("explicit-global", EXAMPLES / "paper_triangle.yaml"),
    "paper_triangle_midpoint": ("implicit", EXAMPLES / "paper_triangle_midpoint.yaml"),
    "pentagon_local": ("explicit-local", SPECS / "pentagon_local.yaml"),
    "tetra_paper": ("implicit", None),  # TETRA_PAPER, written into the test folder
}
NAMES = sorted(FORMATIONS)
STEPS = 40
KS = (1, 2, 17, STEPS - 1)
TOL = 1e-12


@dataclass
class Formation:
    """One built formation: its stepper on each backend, initial data and python trajectory."""

    name: str
    folder: Path
    steppers: dict[str, Stepper]
    q0: np.ndarray
    v0: np.ndarray
    traj: np.ndarray  # python backend, q_0 .. q_STEPS

    @property
    def python(self) -> Stepper:
        return self.steppers["python"]

    def batch(self) -> tuple[np.ndarray, np.ndarray]:
        """Three runs around the initial data."""
        shift = np.linspace(-0.05, 0.05, self.q0.size).reshape(self.q0.shape)
        return (np.stack([self.q0, self.q0 + shift, self.q0 - 2 * shift]),
                np.stack([self.v0, self.v0 - shift, 0.5 * self.v0]))


@pytest.fixture(scope="module")
def formations(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Formation]:
    out = tmp_path_factory.mktemp("protocol")
    got = {}
    for name, (scheme, path) in FORMATIONS.items():
        if path is None:
            path = out / f"{name}.yaml"
            path.write_text(TETRA_PAPER.lstrip(), encoding="utf-8")
        art = build(path, out)
        assert art.name == name and art.scheme.scheme_class.value == scheme
        spec = load_spec(path)
        assert spec.initial is not None
        q0, v0 = np.array(spec.initial.positions), np.array(spec.initial.velocities)
        steppers = {b: vigen.load(out / name, backend=b) for b in BACKENDS}
        traj = steppers["python"].simulate(q0, v0, STEPS)
        got[name] = Formation(name, out / name, steppers, q0, v0, traj)
    return got


def _rel(got: np.ndarray, ref: np.ndarray, scale: float | None = None) -> float:
    s = max(1.0, float(np.max(np.abs(ref)))) if scale is None else scale
    return float(np.max(np.abs(np.asarray(got) - ref))) / s


# ------------------------------------------------------------------ the shape of the API


def test_stepper_declares_exactly_the_protocol() -> None:
    """The protocol's methods, plus with_params (run-time parameters: the facade binds them,
    each backend its own way)."""
    public = {n for n, v in vars(Stepper).items() if callable(v) and not n.startswith("_")}
    derivatives = (set(DERIVATIVE_METHODS) - {"jacobian_blocks"}) | {"jacobian_terms", "jacobian_sparse", "agent_step"}
    assert public == set(PROTOCOL_METHODS) | derivatives | {"with_params"}
    assert "__getattr__" not in vars(Stepper)  # no silent forwarding to the backend
    assert set(PROTOCOL_METHODS) == {"start", "step", "simulate", "simulate_batch", "momentum", "energy",
                                     "energy_discrete", "energy_paper", "residual"}


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_backend_object_implements_the_protocol(formations: dict[str, Formation], name: str,
                                                backend: str) -> None:
    """Every backend object provides every method and constant itself: no fallback."""
    st = formations[name].steppers[backend]
    assert protocol_gaps(st.module) == (), f"the {backend} backend lacks {', '.join(protocol_gaps(st.module))}"


@pytest.mark.parametrize("name", NAMES)
def test_attributes(formations: dict[str, Formation], name: str) -> None:
    f = formations[name]
    m = f.python.manifest
    assert isinstance(m, Manifest)
    for backend, st in f.steppers.items():
        assert st.backend == backend and st.folder == f.folder and st.manifest == m
        assert (st.NAME, st.AGENTS, st.DIM, st.STEP, st.EDGES, st.SCHEME, st.ORDER) == (
            m.name, m.agents, m.dimension, m.step, m.edges, m.scheme, m.order)
        assert (st.AGENTS, st.DIM) == f.q0.shape and st.SCHEME == FORMATIONS[name][0]
        for attr in PROTOCOL_ATTRIBUTES:  # what the backend object says agrees (checked at load)
            if hasattr(st.module, attr):
                assert getattr(st.module, attr) == getattr(st, attr)
        with pytest.raises(AttributeError):
            st.step_function  # noqa: B018  (nothing is forwarded)
        if backend == "casadi":
            assert st.casadi is st.module
            assert st.casadi.step_function.name_in() == ["q_prev", "q"]
        else:
            with pytest.raises(AttributeError, match="casadi"):
                st.casadi  # noqa: B018


# ------------------------------------------------------------------ the same numbers

Walk = Callable[[Stepper, Formation], np.ndarray]

WALKS: dict[str, Walk] = {
    "start": lambda st, f: st.start(f.q0, f.v0),
    "step": lambda st, f: np.stack([st.step(f.traj[k - 1], f.traj[k]) for k in KS]),
    "simulate": lambda st, f: st.simulate(f.q0, f.v0, STEPS),
    "simulate_batch": lambda st, f: st.simulate_batch(*f.batch(), STEPS),
    "momentum": lambda st, f: np.stack([st.momentum(f.traj[k - 1], f.traj[k]) for k in KS]),
    "energy": lambda st, f: np.stack([st.energy(f.traj[k], f.traj[k + 1]) for k in KS]),
    "energy_discrete": lambda st, f: np.stack([st.energy_discrete(f.traj[k], f.traj[k + 1]) for k in KS]),
    "energy_paper": lambda st, f: np.stack([st.energy_paper(f.traj[k], f.traj[k + 1]) for k in KS]),
    "residual": lambda st, f: np.stack([st.residual(f.traj[k - 1], f.traj[k], f.traj[k + 1] + d)
                                        for k in KS for d in (0.0, 1e-3)]),
}
"""For each method, the values it gives along the python trajectory."""


def _reference(f: Formation, method: str) -> tuple[np.ndarray, float]:
    """What ``method`` must give, and the scale the comparison is relative to."""
    if method == "simulate_batch":  # each run's final state, by the python backend's simulate
        q0s, v0s = f.batch()
        ref = np.stack([f.python.simulate(a, b, STEPS)[-1] for a, b in zip(q0s, v0s)])
    else:
        ref = WALKS[method](f.python, f)
    if method == "residual":  # zero along the trajectory: relative to the momentum
        scale = max(1.0, float(np.max(np.abs(WALKS["momentum"](f.python, f)))))
    else:
        scale = max(1.0, float(np.max(np.abs(ref))))
    return ref, scale


@pytest.mark.parametrize("method", PROTOCOL_METHODS)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_same_numbers(formations: dict[str, Formation], name: str, backend: str, method: str) -> None:
    f = formations[name]
    got = WALKS[method](f.steppers[backend], f)
    ref, scale = _reference(f, method)
    assert got.shape == ref.shape and got.dtype == np.float64
    assert _rel(got, ref, scale) <= TOL, f"{method} on {backend}: {_rel(got, ref, scale):.2e}"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", NAMES)
def test_semantics(formations: dict[str, Formation], name: str, backend: str) -> None:
    """What the methods mean, the same on every backend."""
    f = formations[name]
    st = f.steppers[backend]
    traj = st.simulate(f.q0, f.v0, STEPS)
    assert traj.shape == (STEPS + 1, st.AGENTS, st.DIM) and traj.flags.c_contiguous
    assert np.array_equal(traj[0], f.q0) and np.array_equal(traj[1], st.start(f.q0, f.v0))
    assert np.array_equal(st.simulate(f.q0, f.v0, 0), f.q0[None])
    assert np.array_equal(st.simulate(f.q0, f.v0, np.int64(1)), traj[:2])
    # the residual vanishes along the trajectory; energy is the one the spec selects
    p = np.max(np.abs(st.momentum(traj[0], traj[1])))
    for k in KS:
        assert np.max(np.abs(st.residual(traj[k - 1], traj[k], traj[k + 1]))) <= 1e-9 * max(1.0, p)
    chosen = st.energy_paper if st.manifest.energy == "paper" else st.energy_discrete
    assert _rel(st.energy(traj[3], traj[4]), chosen(traj[3], traj[4])) <= TOL
    # inputs as lists, ints and float32 are converted, and never modified
    q0, v0 = f.q0.copy(), f.v0.copy()
    assert np.array_equal(st.start(q0.tolist(), v0.tolist()), traj[1])
    ints = np.round(q0).astype(np.int64)
    assert np.array_equal(st.start(ints, v0), st.start(ints.astype(np.float64), v0))
    assert np.array_equal(q0, f.q0) and np.array_equal(v0, f.v0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_simulate_batch_semantics(formations: dict[str, Formation], backend: str) -> None:
    f = formations["paper_triangle"]
    st = f.steppers[backend]
    q0s, v0s = f.batch()
    keep = q0s.copy()
    start = st.simulate_batch(q0s, v0s, 0)
    assert np.array_equal(start, q0s) and start is not q0s
    start[0, 0, 0] += 1.0
    assert np.array_equal(q0s, keep)  # the result does not alias the input
    one = st.simulate_batch(q0s, v0s, 1)
    assert np.array_equal(one, np.stack([st.start(a, b) for a, b in zip(q0s, v0s)]))
    assert st.simulate_batch(q0s[:0], v0s[:0], 3).shape == (0, st.AGENTS, st.DIM)


# ------------------------------------------------------------------ the same errors

BAD_STEPS: list[tuple[object, type[Exception]]] = [
    (1.9, TypeError), (2.0, TypeError), (np.float64(3.0), TypeError), (True, TypeError),
    (np.bool_(True), TypeError), ("3", TypeError), (None, TypeError), (-1, ValueError),
    (np.int64(-1), ValueError), (2**64 + 200, ValueError), (MAX_STEPS + 1, ValueError), (10**400, ValueError),
]


def _outcome(call: Callable[[], Any]) -> tuple[str, str]:
    """(exception type, message) of ``call``; it must raise."""
    try:
        call()
    except Exception as exc:  # noqa: BLE001 - recorded and compared
        if isinstance(exc, StepFailure):
            assert exc.iterations is None and exc.residual is None, str(exc)
        return type(exc).__name__, str(exc)
    raise AssertionError("no exception")


def _bad_calls(st: Stepper) -> dict[str, tuple[type[Exception], Callable[[], Any]]]:
    """Each bad call, by a label: the exception it must raise and the call."""
    s, n = st.AGENTS, st.DIM
    good = np.ones((s, n)) + np.arange(s * n).reshape(s, n)
    nan, inf = good.copy(), good.copy()
    nan[-1, -1] = np.nan
    inf[0, 0] = -np.inf
    shapes = {"wide": np.ones((s, n + 1)), "flat": np.ones(s * n), "tall": np.ones((s + 1, n)),
              "scalar": np.float64(1.0), "ragged": [[1.0] * n] * (s - 1) + [[1.0] * (n + 1)]}
    types = {"strings": np.full((s, n), "1.0"), "complex": good + 0j, "bool": np.ones((s, n), dtype=bool),
             "objects": np.full((s, n), None), "none": None}
    batch = np.stack([good, good])
    calls: dict[str, tuple[type[Exception], Callable[[], Any]]] = {}
    arity = {"start": 2, "step": 2, "simulate": 2, "momentum": 2, "energy": 2, "energy_discrete": 2,
             "energy_paper": 2, "residual": 3}
    for method, count in arity.items():
        fn = getattr(st, method)
        extra = (3,) if method == "simulate" else ()
        for i in range(count):
            def with_arg(x: Any, fn: Any = fn, i: int = i, count: int = count, extra: tuple[int, ...] = extra) -> Any:
                args: list[Any] = [good] * count
                args[i] = x
                return lambda: fn(*args, *extra)
            for label, x in shapes.items():
                calls[f"{method}[{i}] {label}"] = (ValueError, with_arg(x))
            for label, x in types.items():
                calls[f"{method}[{i}] {label}"] = (TypeError, with_arg(x))
            calls[f"{method}[{i}] nan"] = (StepFailure, with_arg(nan))
            calls[f"{method}[{i}] inf"] = (StepFailure, with_arg(inf))
    for steps, exc in BAD_STEPS:
        calls[f"simulate steps={steps!r}"[:60]] = (exc, lambda steps=steps: st.simulate(good, good, steps))
        calls[f"simulate_batch steps={steps!r}"[:60]] = (
            exc, lambda steps=steps: st.simulate_batch(batch, batch, steps))
    calls["simulate steps=0 nan"] = (StepFailure, lambda: st.simulate(good, nan, 0))
    for steps in (0, 5):
        calls[f"simulate_batch count mismatch steps={steps}"] = (
            ValueError, lambda steps=steps: st.simulate_batch(batch, batch[:1], steps))
        calls[f"simulate_batch nan steps={steps}"] = (
            StepFailure, lambda steps=steps: st.simulate_batch(batch, np.stack([good, nan]), steps))
    calls["simulate_batch 2-d"] = (ValueError, lambda: st.simulate_batch(good, good, 1))
    calls["simulate_batch wrong state"] = (ValueError, lambda: st.simulate_batch(batch[:, :, :1], batch, 1))
    calls["simulate_batch strings"] = (TypeError, lambda: st.simulate_batch(batch.astype(str), batch, 1))
    calls["simulate_batch inf q0s"] = (StepFailure, lambda: st.simulate_batch(np.stack([inf, good]), batch, 1))
    return calls


@pytest.mark.parametrize("name", NAMES)
def test_same_errors_for_the_same_bad_input(formations: dict[str, Formation], name: str) -> None:
    f = formations[name]
    outcomes = {}
    for backend, st in f.steppers.items():
        calls = _bad_calls(st)
        outcomes[backend] = {}
        for label, (expected, call) in calls.items():
            kind, message = _outcome(call)
            assert kind == expected.__name__, f"{backend}: {label}: {kind}: {message}"
            outcomes[backend][label] = (kind, message)
    for backend in BACKENDS[1:]:
        for label, got in outcomes[backend].items():
            assert got == outcomes["python"][label], f"{label}: {backend} {got} != python {outcomes['python'][label]}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_nonfinite_input_details(formations: dict[str, Formation], backend: str) -> None:
    """The index of the state that could not be computed, and what was computed before it."""
    f = formations["paper_triangle"]
    st = f.steppers[backend]
    bad = f.v0.copy()
    bad[1, 0] = np.nan
    for steps in (0, 10):
        with pytest.raises(StepFailure) as info:
            st.simulate(f.q0, bad, steps)
        assert info.value.step == 1
        assert np.array_equal(info.value.trajectory, f.q0[None])  # type: ignore[attr-defined]
    with pytest.raises(StepFailure) as info:
        st.start(bad, f.v0)
    assert info.value.step == 1
    with pytest.raises(StepFailure) as info:
        st.step(f.q0, bad)
    assert info.value.step == -1
    q0s, v0s = f.batch()
    v0s[2, 0, 0] = np.inf
    with pytest.raises(StepFailure, match="run 2 of the batch") as info:
        st.simulate_batch(q0s, v0s, 4)
    assert info.value.batch_index == 2  # type: ignore[attr-defined]


# ------------------------------------------------------------------ non-finite results

HUGE = 1e200


@pytest.mark.parametrize("method", PROTOCOL_METHODS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_nonfinite_result_raises(formations: dict[str, Formation], backend: str, method: str) -> None:
    """Finite input whose result overflows: StepFailure on every method, never inf or NaN returned."""
    f = formations["paper_triangle"]
    st = f.steppers[backend]
    q, q1 = f.q0 * HUGE, f.traj[1] * HUGE
    calls: dict[str, Callable[[], Any]] = {
        "start": lambda: st.start(q, f.v0), "step": lambda: st.step(q, q1),
        "simulate": lambda: st.simulate(q, f.v0, 5),
        "simulate_batch": lambda: st.simulate_batch(q[None], f.v0[None], 5),
        "momentum": lambda: st.momentum(q, q1), "energy": lambda: st.energy(q, q1),
        "energy_discrete": lambda: st.energy_discrete(q, q1), "energy_paper": lambda: st.energy_paper(q, q1),
        "residual": lambda: st.residual(q, q1, q),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warnings either
        with pytest.raises(StepFailure) as info:
            calls[method]()
    assert isinstance(info.value.step, int)
    if method == "simulate":
        traj = info.value.trajectory  # type: ignore[attr-defined]
        assert traj.shape[0] == info.value.step and np.all(np.isfinite(traj))

