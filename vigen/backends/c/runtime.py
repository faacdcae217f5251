"""Run a compiled C stepper from Python through ctypes (:mod:`.compile` builds it)."""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, VigenError
from .compile import BAD_ARGUMENT, NONFINITE, NOT_CONVERGED, OK, RUNTIME_SYMBOLS, load_library

Array = NDArray[np.float64]
_DP = ctypes.POINTER(ctypes.c_double)
_LP = ctypes.POINTER(ctypes.c_long)


_LONG_MAX = 2 ** (8 * ctypes.sizeof(ctypes.c_long) - 1) - 1


def _count(value: Any, what: str) -> int:
    """An integer that crosses into C as a ``long``: a real integer in ``0 .. LONG_MAX``.

    ctypes would wrap a larger Python int modulo 2**64 (``2**64 + 200`` ran 200 steps);
    a bool or a float such as 1.9 is refused rather than truncated.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{what} must be an integer, got {type(value).__name__} {value!r}")
    v = int(value)
    if v < 0 or v > _LONG_MAX:
        raise ValueError(f"{what} must be in 0 .. {_LONG_MAX}, got {v}")
    return v


class CStepper:
    """ctypes wrapper of one compiled stepper with the API of the generated Python module."""

    def __init__(self, lib: ctypes.CDLL, name: str, facts: dict[str, Any]) -> None:
        """``facts`` are the sizes the library was compiled with (:func:`header_facts`)."""
        self._lib = lib
        self.NAME = name
        self.AGENTS = int(facts["agents"])
        self.DIM = int(facts["dimension"])
        self.STEP = float(facts["step"])
        self.EDGES = int(facts["edges"])
        self.SCHEME = str(facts["scheme"])
        self.ORDER = int(facts["order"])
        self.START = str(facts["start"])
        self.ENERGY = str(facts["energy"])
        self._size = self.AGENTS * self.DIM
        f = self._fn
        self._start = f("start", [_DP, _DP, _DP])
        self._step = f("step", [_DP, _DP, _DP])
        self._simulate = f("simulate_status", [_DP, _DP, ctypes.c_long, _DP, _LP])
        self._batch = f("simulate_batch_status", [ctypes.c_long, _DP, _DP, ctypes.c_long, _DP, _LP, _LP])
        self._momentum = f("momentum", [_DP, _DP, _DP])
        self._residual = f("residual", [_DP, _DP, _DP, _DP])
        self._energy = f("energy", [_DP, _DP, _DP])
        self._energy_discrete = f("energy_discrete", [_DP, _DP, _DP])
        self._energy_paper = f("energy_paper", [_DP, _DP, _DP])

    def _fn(self, suffix: str, argtypes: list[Any]) -> Any:
        fn = getattr(self._lib, f"{self.NAME}_{suffix}")
        fn.argtypes = argtypes
        fn.restype = ctypes.c_int
        return fn

    def _state(self, x: ArrayLike, what: str) -> Array:
        a = np.ascontiguousarray(x, dtype=np.float64)
        if a.shape != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape ({self.AGENTS}, {self.DIM}), got {a.shape}")
        return a

    def _states(self, x: ArrayLike, what: str) -> Array:
        a = np.ascontiguousarray(x, dtype=np.float64)
        if a.ndim != 3 or a.shape[1:] != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape (count, {self.AGENTS}, {self.DIM}), got {a.shape}")
        return a

    @staticmethod
    def _ptr(a: Array) -> Any:
        return a.ctypes.data_as(_DP)

    def _fail(self, status: int, step: int) -> StepFailure:
        """The error of a nonzero C status; ``step`` is k of q_k, or -1 for ``step()``."""
        state = "q_{k+1} in step()" if step < 0 else f"q_{step}"
        if status == NOT_CONVERGED:
            return StepFailure(f"{self.NAME}: Newton did not converge computing {state}", step=step)
        if status == BAD_ARGUMENT:
            return StepFailure(f"{self.NAME}: bad argument (status {status}) computing {state}",
                               step=step)
        if status != NONFINITE:
            return StepFailure(f"{self.NAME}: unknown status {status} computing {state}", step=step)
        return StepFailure(f"{self.NAME}: non-finite state at {state}", step=step)

    def start(self, q0: ArrayLike, v0: ArrayLike) -> Array:
        """q_1 from the initial positions q_0 and velocities v_0."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        out = np.empty((self.AGENTS, self.DIM))
        st = self._start(self._ptr(a), self._ptr(b), self._ptr(out))
        if st != OK:
            raise self._fail(st, 1)
        return out

    def step(self, q_prev: ArrayLike, q: ArrayLike) -> Array:
        """q_{k+1} from (q_{k-1}, q_k)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        out = np.empty((self.AGENTS, self.DIM))
        st = self._step(self._ptr(a), self._ptr(b), self._ptr(out))
        if st != OK:
            raise self._fail(st, -1)
        return out

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int) -> Array:
        """Trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM); on failure the
        StepFailure's ``trajectory`` holds the states before the failing one."""
        steps = _count(steps, "steps")
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        traj = np.empty((steps + 1, self.AGENTS, self.DIM))
        failed = ctypes.c_long(0)
        st = self._simulate(self._ptr(a), self._ptr(b), steps, self._ptr(traj), ctypes.byref(failed))
        if st != OK:
            err = self._fail(st, failed.value)
            err.trajectory = traj[:failed.value].copy()  # type: ignore[attr-defined]
            raise err
        return traj

    def simulate_batch(self, q0s: ArrayLike, v0s: ArrayLike, steps: int) -> Array:
        """q_steps of ``count`` independent runs, shape (count, AGENTS, DIM)."""
        steps = _count(steps, "steps")
        a, b = self._states(q0s, "q0s"), self._states(v0s, "v0s")
        if a.shape != b.shape:
            raise ValueError(f"q0s and v0s must have the same shape, got {a.shape} and {b.shape}")
        out = np.empty_like(a)
        index, failed = ctypes.c_long(-1), ctypes.c_long(0)
        st = self._batch(a.shape[0], self._ptr(a), self._ptr(b), steps, self._ptr(out),
                         ctypes.byref(index), ctypes.byref(failed))
        if st != OK:
            err = self._fail(st, failed.value)
            err.args = (f"{err.args[0]} (run {index.value} of the batch)",)
            err.batch_index = index.value  # type: ignore[attr-defined]
            raise err
        return out

    def _call(self, fn: Any, what: str, out: Array, *inputs: Array) -> Array:
        st = fn(*(self._ptr(a) for a in inputs), self._ptr(out))
        if st != OK:
            raise StepFailure(f"{self.NAME}: non-finite {what} (C status {st})", step=-1)
        return out

    def momentum(self, q_prev: ArrayLike, q: ArrayLike) -> Array:
        """p_k^+ per agent, shape (AGENTS, DIM); StepFailure when not finite."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        return self._call(self._momentum, "momentum", np.empty((self.AGENTS, self.DIM)), a, b)

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike) -> Array:
        """The forced DEL residual per agent, shape (AGENTS, DIM)."""
        a, b, c = self._state(q_prev, "q_prev"), self._state(q, "q"), self._state(q_next, "q_next")
        return self._call(self._residual, "residual", np.empty((self.AGENTS, self.DIM)), a, b, c)

    def energy(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """Discrete energy per agent (the spec's definition), shape (AGENTS,)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        return self._call(self._energy, "energy", np.empty(self.AGENTS), a, b)

    def energy_discrete(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """Discrete energy per agent (docs/math.md section 5), shape (AGENTS,)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        return self._call(self._energy_discrete, "energy", np.empty(self.AGENTS), a, b)

    def energy_paper(self, q: ArrayLike, q_next: ArrayLike) -> Array:
        """The paper's printed discrete energy per agent, shape (AGENTS,)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        return self._call(self._energy_paper, "energy", np.empty(self.AGENTS), a, b)


C_SYMBOLS = (*RUNTIME_SYMBOLS, "residual", "energy_discrete", "energy_paper")
"""Every function of the generated C the wrapper calls (checked after dlopen)."""


def load_c(folder: str | Path, manifest: dict[str, Any]) -> CStepper:
    """Compile (or reuse from the cache) the C stepper in ``folder``, load it and wrap it.

    The library is proven to be this stepper built from these sources, exporting every
    function the wrapper uses (:func:`.compile.load_library`).
    """
    name = str(manifest["name"])
    # The sizes come from the header the library was compiled with, never from what
    # manifest.json says about them: the protocol then refuses a manifest that lies.
    facts = header_facts(Path(folder) / f"{name}.h", name)
    return CStepper(load_library(Path(folder), name, C_SYMBOLS), name, facts)


def header_facts(header: Path, name: str) -> dict[str, Any]:
    """``AGENTS, DIM, EDGES, STEP, SCHEME, ORDER`` as ``#define``d in the stepper's header."""
    import re

    text = header.read_text(encoding="utf-8")
    up = name.upper()
    facts: dict[str, Any] = {}
    for key, field, cast in (("AGENTS", "agents", int), ("DIM", "dimension", int), ("EDGES", "edges", int),
                             ("STEP", "step", float), ("ORDER", "order", int)):
        m = re.search(rf"(?m)^#define {up}_{key} (\S+)$", text)
        if m is None:
            raise VigenError(f"{header}: no {up}_{key}; rebuild the folder")
        facts[field] = cast(m.group(1))
    for key, field in (("SCHEME", "scheme"), ("START", "start"), ("ENERGY", "energy")):
        m = re.search(rf'(?m)^#define {up}_{key} "([a-z-]+)"$', text)
        if m is None:
            raise VigenError(f"{header}: no {up}_{key}; rebuild the folder")
        facts[field] = m.group(1)
    return facts
