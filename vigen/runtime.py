"""Load a generated stepper folder behind one interface, whichever backend runs it.

``vigen.load(folder, backend)`` reads the folder's manifest (:func:`vigen.manifest.read_manifest`
validates every field), reads every file the manifest lists and refuses any whose sha256
differs, and hands the backend only those verified bytes: the Python module is compiled
from them, the C and CasADi loaders get a private copy of the folder (so nothing can
change between the check and the use). The backend object it gets back must follow
:class:`Backend`; :class:`Stepper` wraps it.

:class:`Stepper` is the facade: the same methods, the same checks and the same errors
on every backend. Before a backend sees anything:

- every state is converted to a fresh C-contiguous float64 array of shape
  ``(AGENTS, DIM)`` (``(count, AGENTS, DIM)`` for ``simulate_batch``, ``q0s`` and ``v0s``
  of the same shape); a wrong shape is a ``ValueError``, a value that is not an array of
  real numbers (strings, booleans, complex, objects) a ``TypeError``;
- ``steps`` must be an ``int`` or a numpy integer (not a bool, a float or a string:
  ``TypeError``) in ``0 <= steps <= 2**62`` (``ValueError``);
- a non-finite input raises :class:`vigen.errors.StepFailure` (``iterations`` and
  ``residual`` None).

After the backend: a non-finite result of any method raises ``StepFailure``, and a
result of the wrong shape is an internal :class:`vigen.errors.VigenError`.

``StepFailure.step`` is the index k of the state q_k that could not be computed: 1 for
``start`` and for ``simulate``/``simulate_batch`` given a non-finite q_0 or v_0 (after
``simulate`` its ``trajectory`` holds the states before q_k), and -1 where the call has
no step index of its own (``step``, ``momentum``, the energies, ``residual``).
``simulate_batch`` failures also carry ``batch_index``, the run that failed.

The backend object stays reachable as ``stepper.module``; on the CasADi backend
``stepper.casadi`` is the same object, whose ``step_function``, ``start_function``,
``simulate_function(steps)``, ``momentum_function``, ... are the ``casadi.Function``
forms to embed in one's own CasADi problems.
"""

from __future__ import annotations

import hashlib
import importlib.util
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import StepFailure, UserError, VigenError
from .jacobians import AgentStep, BlockPattern, Csr, StartJacobian, StepJacobian, StepTerms
from .manifest import BACKENDS, Manifest, read_files, read_manifest

if TYPE_CHECKING:  # typing only: the CasADi runtime is imported when a casadi stepper is loaded
    from .backends.casadi.runtime import CasadiStepper

__all__ = ["BACKENDS", "DENSE_MAX", "DERIVATIVE_METHODS", "MAX_STEPS", "PROTOCOL_ATTRIBUTES", "PROTOCOL_METHODS",
           "Backend", "Stepper", "load", "load_python_module", "protocol_gaps", "read_manifest"]

Array = NDArray[np.float64]

MAX_STEPS = 2**62
DENSE_MAX = 4096
"""Largest AGENTS * DIM of the dense Jacobians (``jacobian``, ``start_jacobian``)."""
"""Largest ``steps`` accepted (a C ``long`` holds it; larger counts would wrap)."""

PROTOCOL_METHODS = ("start", "step", "simulate", "simulate_batch", "momentum", "energy",
                    "energy_discrete", "energy_paper", "residual")
"""The methods every backend object provides, called with validated arrays."""

DERIVATIVE_METHODS = ("jacobian", "start_jacobian", "jacobian_params", "jacobian_blocks")
"""The backends' derivatives of the step (docs/math.md section 9), called like the methods above;
the facade's ``jacobian_terms`` and ``jacobian_sparse`` are built on ``jacobian_blocks``."""

PROTOCOL_ATTRIBUTES = ("NAME", "AGENTS", "DIM", "STEP", "EDGES", "SCHEME", "ORDER")
"""The constants every backend object provides; they must equal the manifest's."""


class Backend(Protocol):
    """What a backend runtime object provides (the generated module, ``CStepper``, ``CasadiStepper``).

    The facade calls each method only with fresh, finite, C-contiguous float64 arrays of
    the documented shapes and a validated ``int`` ``steps``. Results are float64 arrays;
    ``start``, ``step``, ``simulate`` and ``simulate_batch`` raise
    :class:`vigen.errors.StepFailure` on a non-finite state or a failed Newton solve.
    """

    NAME: str
    AGENTS: int
    DIM: int
    STEP: float
    EDGES: int
    SCHEME: str
    ORDER: int

    def start(self, q0: Array, v0: Array) -> Array:
        """q_1 from (q_0, v_0), shape (AGENTS, DIM)."""
        ...

    def step(self, q_prev: Array, q: Array) -> Array:
        """q_{k+1} from (q_{k-1}, q_k), shape (AGENTS, DIM)."""
        ...

    def simulate(self, q0: Array, v0: Array, steps: int) -> Array:
        """q_0 .. q_steps, shape (steps + 1, AGENTS, DIM)."""
        ...

    def simulate_batch(self, q0s: Array, v0s: Array, steps: int) -> Array:
        """q_steps of each of ``count`` runs, inputs and result of shape (count, AGENTS, DIM)."""
        ...

    def momentum(self, q_prev: Array, q: Array) -> Array:
        """p_k^+ per agent, shape (AGENTS, DIM)."""
        ...

    def energy(self, q: Array, q_next: Array) -> Array:
        """The energy ``discretization.energy`` selects, per agent, shape (AGENTS,)."""
        ...

    def energy_discrete(self, q: Array, q_next: Array) -> Array:
        """The discrete energy of docs/math.md section 5 per agent, shape (AGENTS,)."""
        ...

    def energy_paper(self, q: Array, q_next: Array) -> Array:
        """The paper's printed energy per agent, shape (AGENTS,)."""
        ...

    def residual(self, q_prev: Array, q: Array, q_next: Array) -> Array:
        """The forced DEL residual per agent, shape (AGENTS, DIM)."""
        ...


def protocol_gaps(obj: object) -> tuple[str, ...]:
    """The members of :class:`Backend` that ``obj`` lacks (methods must be callable)."""
    missing = [n for n in PROTOCOL_ATTRIBUTES if not hasattr(obj, n)]
    missing += [n for n in PROTOCOL_METHODS if not callable(getattr(obj, n, None))]
    return tuple(missing)


def _steps(steps: object) -> int:
    """``steps`` as an int in 0..MAX_STEPS, or TypeError / ValueError."""
    if isinstance(steps, (bool, np.bool_)):
        raise TypeError("steps must be an integer, got a bool")
    if not isinstance(steps, (int, np.integer)):
        raise TypeError(f"steps must be an integer (int or numpy integer), got {type(steps).__name__}")
    n = int(steps)
    if not 0 <= n <= MAX_STEPS:
        shown = str(n) if n.bit_length() <= 128 else f"a {n.bit_length()}-bit integer"
        raise ValueError(f"steps must be in 0..2**62, got {shown}")
    return n


def _real_array(x: ArrayLike, what: str) -> NDArray[Any]:
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:  # ragged nesting, unconvertible objects
        raise ValueError(f"{what} must be an array of real numbers: {exc}") from None
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{what} must be an array of real numbers, got dtype {a.dtype}")
    return a


@contextmanager
def _quiet() -> Iterator[None]:
    """No numpy overflow warnings: a blow-up is reported as StepFailure instead."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
        yield


class Stepper:
    """One generated stepper on one backend: the same methods and errors everywhere.

    Attributes ``AGENTS, DIM, STEP, EDGES, SCHEME, ORDER, NAME`` come from the validated
    manifest (the backend's own constants must agree); ``backend`` is ``"python"``,
    ``"c"`` or ``"casadi"``, ``folder`` the stepper folder, ``manifest`` its
    :class:`vigen.manifest.Manifest`, ``module`` the backend object (:class:`Backend`).
    See the module docstring for the input checks and the errors.
    """

    def __init__(self, module: Backend, backend: str, folder: Path, manifest: Manifest,
                 source: tuple[bytes, bytes | None] | None = None) -> None:
        self.module = module
        self.backend = backend
        self.folder = folder
        self.manifest = manifest
        self._source = source
        self.NAME: str = manifest.name
        self.AGENTS: int = manifest.agents
        self.DIM: int = manifest.dimension
        self.EDGES: int = manifest.edges
        self.SCHEME: str = manifest.scheme
        self.ORDER: int = manifest.order
        expected = {"NAME": self.NAME, "AGENTS": self.AGENTS, "DIM": self.DIM, "STEP": self.STEP,
                    "EDGES": self.EDGES, "SCHEME": self.SCHEME, "ORDER": self.ORDER}
        # What the stepper itself says about its start and energy must match as well.
        expected |= {"START": manifest.start, "ENERGY": manifest.energy}
        for attr, value in expected.items():
            if hasattr(module, attr) and getattr(module, attr) != value:
                raise VigenError(f"{folder}: the {backend} stepper has {attr} = {getattr(module, attr)!r} "
                                 f"but manifest.json says {value!r}; rebuild the folder")

    @property
    def STEP(self) -> float:  # noqa: N802 (the protocol's constant-style name)
        """h: the manifest's, or the bound value of a run-time step (read from the backend,
        so it cannot go stale)."""
        if "h" in self.PARAMS:
            return float(self.module.STEP)  # the backend's bound step, no copy of the tables
        return float(self.manifest.step)

    # ---------------------------------------------------------------- run-time parameters

    @property
    def PARAMS(self) -> tuple[str, ...]:  # noqa: N802 (the protocol's constant-style name)
        """The run-time parameters (the spec's ``runtime:``, in its order); () if none."""
        return tuple(getattr(self.module, "PARAMS", ()))

    def _params(self) -> dict[str, Any]:
        fn = getattr(self.module, "params", None)
        return dict(fn()) if callable(fn) else {}

    @property
    def params(self) -> dict[str, Any]:
        """The current run-time values: ``h`` a float, per-agent/per-edge values float64
        arrays of shape (AGENTS,) / (EDGES,) (copies: changing them changes nothing)."""
        return {k: (np.array(v, dtype=np.float64) if not isinstance(v, float) else v)
                for k, v in self._params().items()}

    def with_params(self, **values: Any) -> Stepper:
        """A stepper bound to these run-time values (the others stay as they are here).

        A scalar broadcasts to every agent or edge; an array must have shape (AGENTS,) or
        (EDGES,). An unknown name is a TypeError; a wrong shape, a value that is not a
        finite number, ``m <= 0``, ``d <= 0``, ``h <= 0`` or ``w < 0`` a ValueError, and so
        is a B that cannot be factored at these values. This stepper is not changed.
        """
        if self.backend == "python":
            path = self.folder / f"{self.NAME}.py"
            source, data = (None, None) if self._source is None else self._source
            module = load_python_module(path, source, data)
            setter = getattr(module, "set_params", None)
            if not callable(setter):
                raise VigenError(f"{self.NAME}: the python stepper has no set_params(); rebuild the folder")
            setter(**(self._params() | values))
            obj: object = module
        else:
            obj = self._call("with_params")(values)
        return Stepper(cast(Backend, obj), self.backend, self.folder, self.manifest, self._source)

    def _batch_params(self, params: Any, count: int) -> None:
        """The checks of ``simulate_batch(..., params=...)`` that need no run, the same on
        every backend and for every count (0 included): a dict of run-time names, real
        values, a leading axis of ``count``, then nothing or one value per agent or edge."""
        if not isinstance(params, dict):
            raise TypeError(f"{self.NAME}: params must be a dict of run-time parameter values, "
                            f"got {type(params).__name__}")
        current = self._params()
        for name, raw in params.items():
            if name not in current:
                known = ", ".join(self.PARAMS) or "none"
                raise TypeError(f"{self.NAME}: simulate_batch: {name!r} is not a run-time parameter of this stepper "
                                f"(run-time parameters: {known})")
            try:
                arr = np.asarray(raw)
            except (TypeError, ValueError):
                arr = np.asarray(object())
            if arr.dtype.kind not in "iuf":
                raise ValueError(f"{self.NAME}: simulate_batch: params[{name!r}] must be an array of real numbers, "
                                 f"got dtype {arr.dtype}")
            if arr.ndim == 0 or arr.shape[0] != count:
                raise ValueError(f"{self.NAME}: simulate_batch: params[{name!r}] needs a leading batch axis of "
                                 f"length {count} (one value per run), got shape {arr.shape}")
            value = current[name]
            tails: tuple[tuple[int, ...], ...] = ((),) if isinstance(value, float) else ((), (len(value),))
            if arr.shape[1:] not in tails:
                per = "one number per run" if len(tails) == 1 else f"one number or {tails[1][0]} per run"
                raise ValueError(f"{self.NAME}: simulate_batch: params[{name!r}] takes {per}, got shape {arr.shape}")

    @property
    def casadi(self) -> CasadiStepper:
        """The CasADi backend object: ``step_function``, ``start_function``,
        ``simulate_function(steps)``, ``momentum_function``, ... are ``casadi.Function``."""
        if self.backend != "casadi":
            raise AttributeError(f"{self.NAME}: stepper.casadi exists on the casadi backend only "
                                 f"(this one runs on {self.backend}); load it with backend='casadi'")
        return cast("CasadiStepper", self.module)

    def __repr__(self) -> str:
        return f"<vigen stepper {self.NAME!r} ({self.SCHEME}, {self.backend}) from {self.folder}>"

    # ---------------------------------------------------------------- checks

    def _call(self, method: str) -> Callable[..., Any]:
        fn = getattr(self.module, method, None)
        if not callable(fn):
            raise NotImplementedError(
                f"{self.NAME}: the {self.backend} backend does not provide {method}() "
                "(vigen.runtime.Backend); this vigen's backend runtime is incomplete")
        return cast(Callable[..., Any], fn)

    def _state(self, x: ArrayLike, what: str) -> Array:
        a = _real_array(x, what)
        if a.shape != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape ({self.AGENTS}, {self.DIM}), got {a.shape}")
        return np.array(a, dtype=np.float64, order="C", copy=True)

    def _states(self, x: ArrayLike, what: str) -> Array:
        a = _real_array(x, what)
        if a.ndim != 3 or a.shape[1:] != (self.AGENTS, self.DIM):
            raise ValueError(f"{what} must have shape (count, {self.AGENTS}, {self.DIM}), got {a.shape}")
        return np.array(a, dtype=np.float64, order="C", copy=True)

    def _finite_inputs(self, method: str, step: int, **arrays: Array) -> None:
        for what, a in arrays.items():
            if not np.isfinite(a).all():
                needed = f", needed for q_{step}" if step >= 0 else ""
                raise StepFailure(f"{self.NAME}: non-finite input {what} to {method}(){needed}", step=step)

    def _result(self, out: Any, method: str, shape: tuple[int, ...]) -> Array:
        a = np.asarray(out)
        if a.shape != shape or a.dtype.kind != "f":
            raise VigenError(f"internal: {self.NAME}.{method}() on the {self.backend} backend returned "
                             f"{a.dtype} of shape {a.shape}, expected float64 of shape {shape}")
        return np.ascontiguousarray(a, dtype=np.float64)

    def _finite_result(self, out: Any, method: str, shape: tuple[int, ...], step: int) -> Array:
        a = self._result(out, method, shape)
        if not np.isfinite(a).all():
            if method in ("start", "step"):
                what = f"state at q_{step}" if step >= 0 else "state at q_{k+1} in step()"
            else:
                what = f"result of {method}()"
            raise StepFailure(f"{self.NAME}: non-finite {what}", step=step)
        return a

    # ---------------------------------------------------------------- the protocol

    # ---------------------------------------------------------------- control inputs

    @property
    def CONTROL(self) -> str | None:  # noqa: N802 (the protocol's constant-style name)
        """``"force"`` for a stepper with control inputs (the spec's ``control:``), else None."""
        value = getattr(self.module, "CONTROL", None)
        return None if value is None else str(value)

    def _inputs(self, method: str, step: int, **inputs: ArrayLike | None) -> dict[str, Array]:
        """The given control inputs as fresh (AGENTS, DIM) arrays (None ones left out); a
        stepper without control refuses any with a TypeError, a non-finite one is StepFailure."""
        given = {k: v for k, v in inputs.items() if v is not None}
        if given and self.CONTROL is None:
            raise TypeError(f"{self.NAME}: {method}() got {', '.join(given)} but this stepper has no control "
                            "inputs; add `control: {type: force}` to the spec and rebuild")
        out = {k: self._state(v, k) for k, v in given.items()}
        self._finite_inputs(method, step, **out)
        return out

    # ---------------------------------------------------------------- time

    @property
    def TIME_DEPENDENT(self) -> bool:  # noqa: N802 (the protocol's constant-style name)
        """Whether a force or a prescribed path depends on time: ``step``, ``momentum``, ``residual``
        and the Jacobians then need ``t``, the time of ``q`` (docs/math.md section 11)."""
        return bool(getattr(self.module, "TIME_DEPENDENT", False))

    @property
    def LEADERS(self) -> tuple[int, ...]:  # noqa: N802 (the protocol's constant-style name)
        """The prescribed agents (formation leaders), whose positions are given, not solved for."""
        return tuple(int(i) for i in getattr(self.module, "LEADERS", ()))

    def _time(self, method: str, t: object, name: str = "t", required: bool = True) -> dict[str, float]:
        """The keyword a backend takes for the time (``{name: t}``), only for a time-dependent
        stepper; ``t`` must be a finite real number (an autonomous stepper ignores it). A
        time-dependent stepper's ``step``, ``momentum``, ``residual`` and Jacobians have no
        default time: a missing one is a ValueError."""
        if t is None:
            if required and self.TIME_DEPENDENT:
                raise ValueError(f"{self.NAME}: {method}() depends on time; give {name}=..., the time of q "
                                 "(t_k; docs/math.md section 11)")
            return {}
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise TypeError(f"{self.NAME}: {method}(): {name} must be a real number, got {type(t).__name__}")
        value = float(t)
        if not np.isfinite(value):
            raise ValueError(f"{self.NAME}: {method}(): {name} must be finite, got {value!r}")
        return {name: value} if self.TIME_DEPENDENT else {}

    def start(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *, t: float = 0.0) -> Array:
        """q_1 from the initial positions q_0 and velocities v_0, shape (AGENTS, DIM); ``u``
        (controlled steppers) the input on [t_0, t_1]; ``t`` the time of q_0."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        when = self._time("start", t)
        self._finite_inputs("start", 1, q0=a, v0=b)
        given = self._inputs("start", 1, u=u)
        fn = self._call("start")
        with _quiet():
            out = fn(a, b, given["u"], **when) if given else fn(a, b, **when)
        return self._finite_result(out, "start", (self.AGENTS, self.DIM), 1)

    def step(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
             u: ArrayLike | None = None, *, t: float | None = None) -> Array:
        """q_{k+1} from (q_{k-1}, q_k): one forced discrete Euler-Lagrange step; ``u_prev`` and
        ``u`` (controlled steppers) the inputs on [t_{k-1}, t_k] and [t_k, t_{k+1}]; ``t`` the
        time of q (t_k; needed by a time-dependent stepper)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time("step", t)
        self._finite_inputs("step", -1, q_prev=a, q=b)
        given = self._inputs("step", -1, u_prev=u_prev, u=u)
        fn = self._call("step")
        with _quiet():
            out = fn(a, b, given.get("u_prev"), given.get("u"), **when) if given else fn(a, b, **when)
        return self._finite_result(out, "step", (self.AGENTS, self.DIM), -1)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, u: ArrayLike | None = None, *,
                 t0: float = 0.0) -> Array:
        """The trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM); ``u`` (controlled
        steppers) the inputs, shape (steps, AGENTS, DIM), ``u[k]`` held on [t_k, t_{k+1}];
        ``t0`` the time of q_0 (t_k = t0 + k h).

        On failure raises StepFailure naming the step k; its ``trajectory`` attribute
        holds q_0 .. q_{k-1}.
        """
        n = _steps(steps)
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        when = self._time("simulate", t0, "t0")
        inputs = None
        if u is not None:
            if self.CONTROL is None:
                self._inputs("simulate", 1, u=u)  # raises the TypeError
            arr = _real_array(u, "u")
            if arr.shape != (n, self.AGENTS, self.DIM):
                raise ValueError(f"u must have shape ({n}, {self.AGENTS}, {self.DIM}) (one input per interval), "
                                 f"got {arr.shape}")
            inputs = np.array(arr, dtype=np.float64, order="C", copy=True)
        try:
            self._finite_inputs("simulate", 1, q0=a, v0=b)
        except StepFailure as refused:
            refused.trajectory = a[None].copy()  # type: ignore[attr-defined]
            raise
        if inputs is not None and not np.isfinite(inputs).all():
            # u[k] is needed for q_{k+1}: the states before it are computed, as for a failing step.
            k = int(np.argmin(np.isfinite(inputs).all(axis=(1, 2))))
            before = self.simulate(a, b, k, u=inputs[:k], t0=t0)
            failure = StepFailure(f"{self.NAME}: non-finite input u[{k}] to simulate(), needed for q_{k + 1}",
                                  step=k + 1)
            failure.trajectory = before  # type: ignore[attr-defined]
            raise failure
        fn = self._call("simulate")
        with _quiet():
            out = fn(a, b, n, **when) if inputs is None else fn(a, b, n, inputs, **when)
        traj = self._result(out, "simulate", (n + 1, self.AGENTS, self.DIM))
        good = np.isfinite(traj).all(axis=(1, 2))
        if not good.all():
            k = int(np.argmin(good))
            failure = StepFailure(f"{self.NAME}: non-finite state at q_{k}", step=k)
            failure.trajectory = traj[:k].copy()  # type: ignore[attr-defined]
            raise failure
        return traj

    def simulate_batch(self, q0s: ArrayLike, v0s: ArrayLike, steps: int,
                       params: dict[str, Any] | None = None, *, t0: float = 0.0) -> Array:
        """q_steps of ``count`` independent runs, shape (count, AGENTS, DIM), each from time ``t0``.

        ``q0s`` and ``v0s`` have shape (count, AGENTS, DIM). A failing run raises
        StepFailure with ``batch_index`` (the run) and ``step``.
        """
        n = _steps(steps)
        a, b = self._states(q0s, "q0s"), self._states(v0s, "v0s")
        when = self._time("simulate_batch", t0, "t0")
        if a.shape != b.shape:
            raise ValueError(f"q0s and v0s must have the same shape, got {a.shape} and {b.shape}")
        bad = ~(np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2)))
        if bad.any():
            index = int(np.argmax(bad))
            which = "q0s" if not np.isfinite(a[index]).all() else "v0s"
            failure = StepFailure(f"{self.NAME}: non-finite input {which}[{index}] to simulate_batch(), "
                                  f"needed for q_1 (run {index} of the batch)", step=1)
            failure.batch_index = index  # type: ignore[attr-defined]
            raise failure
        fn = self._call("simulate_batch")
        if params is not None:
            self._batch_params(params, a.shape[0])
        with _quiet():
            out = fn(a, b, n, **when) if not params else fn(a, b, n, params=params, **when)
        final = self._result(out, "simulate_batch", a.shape)
        good = np.isfinite(final).all(axis=(1, 2))
        if not good.all():
            index = int(np.argmin(good))
            failure = StepFailure(f"{self.NAME}: non-finite state at q_{n} (run {index} of the batch)", step=n)
            failure.batch_index = index  # type: ignore[attr-defined]
            raise failure
        return final

    def momentum(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None, *,
                 t: float | None = None) -> Array:
        """p_k^+ = D2 L_d(q_{k-1}, q_k) + F_d^+(q_{k-1}, q_k) per agent, shape (AGENTS, DIM)
        (with ``u_prev``, the input on [t_{k-1}, t_k], adding h c_plus u_{k-1}); ``t`` the time of q."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time("momentum", t)
        self._finite_inputs("momentum", -1, q_prev=a, q=b)
        given = self._inputs("momentum", -1, u_prev=u_prev)
        fn = self._call("momentum")
        with _quiet():
            out = fn(a, b, given["u_prev"], **when) if given else fn(a, b, **when)
        return self._finite_result(out, "momentum", (self.AGENTS, self.DIM), -1)

    # ---------------------------------------------------------------- derivatives

    def _derivatives(self, method: str) -> None:
        """Refuse a derivative call on a stepper built without derivative kernels (too large)."""
        if getattr(self.module, "DERIVATIVES", True) is False:
            why = getattr(self.module, "DERIVATIVES_SKIPPED", None) or "it was built without them"
            raise ValueError(f"{self.NAME}: {method}() is not available: {why} (docs/math.md section 9.1)")

    def _square(self, out: Any, method: str) -> Array:
        size = self.AGENTS * self.DIM
        return self._finite_result(out, method, (size, size), -1)

    def _control_factors(self) -> tuple[float, float]:
        """(h c_plus, h c_minus): dq_{k+1}/du_{k-1} and dq_{k+1}/du_k are these times B^{-1}."""
        c_minus, c_plus = self.manifest.rules.force.control_factors()
        return self.STEP * c_plus, self.STEP * c_minus

    def jacobian(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                 u: ArrayLike | None = None, *, t: float | None = None) -> StepJacobian:
        """The step's exact derivatives ``(dq_{k+1}/dq_{k-1}, dq_{k+1}/dq_k)``, each of shape
        (AGENTS*DIM, AGENTS*DIM), rows and columns agent-major (docs/math.md section 9), with
        ``.q_next``, ``.impulse`` (B^{-1}) and, for a controlled stepper, ``.u_prev``, ``.u``
        (:class:`vigen.jacobians.StepJacobian`)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time("jacobian", t)
        self._finite_inputs("jacobian", -1, q_prev=a, q=b)
        self._derivatives("jacobian")
        given = self._inputs("jacobian", -1, u_prev=u_prev, u=u)
        self._dense_size("jacobian")
        fn = self._call("jacobian")
        with _quiet():
            out = fn(a, b, given.get("u_prev"), given.get("u"), **when) if given else fn(a, b, **when)
        j_prev, j_cur, imp = (self._square(x, "jacobian") for x in out[:3])
        q_next = self._finite_result(out[3], "jacobian", (self.AGENTS, self.DIM), -1)
        extra: dict[str, Any] = {"q_next": q_next, "impulse": imp, "u_prev": None, "u": None}
        if self.CONTROL is not None:
            up, uc = self._control_factors()
            extra |= {"u_prev": up * imp, "u": uc * imp}
        return StepJacobian(j_prev, j_cur, **extra)

    def start_jacobian(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *,
                       t: float = 0.0) -> StartJacobian:
        """The start's exact derivatives ``(dq_1/dq_0, dq_1/dv_0)``, with ``.q_next`` (q_1),
        ``.impulse`` (dq_1/dp_0) and for a controlled stepper ``.u`` (dq_1/du_0)."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        when = self._time("start_jacobian", t)
        self._finite_inputs("start_jacobian", 1, q0=a, v0=b)
        self._derivatives("start_jacobian")
        given = self._inputs("start_jacobian", 1, u=u)
        self._dense_size("start_jacobian")
        fn = self._call("start_jacobian")
        with _quiet():
            out = fn(a, b, given["u"], **when) if given else fn(a, b, **when)
        d_q, d_v, imp = (self._square(x, "start_jacobian") for x in out[:3])
        q1 = self._finite_result(out[3], "start_jacobian", (self.AGENTS, self.DIM), 1)
        extra: dict[str, Any] = {"q_next": q1, "impulse": imp, "u": None}
        if self.CONTROL is not None:
            extra["u"] = self._control_factors()[1] * imp
        return StartJacobian(d_q, d_v, **extra)

    def jacobian_params(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> dict[str, Array]:
        """``dq_{k+1}/d theta`` for each run-time parameter (docs/math.md section 9): the step
        ``h`` -> (AGENTS*DIM,), a per-agent parameter -> (AGENTS*DIM, AGENTS), a per-edge one
        -> (AGENTS*DIM, EDGES); ``{}`` without run-time parameters."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time("jacobian_params", t)
        self._finite_inputs("jacobian_params", -1, q_prev=a, q=b)
        self._derivatives("jacobian_params")
        given = self._inputs("jacobian_params", -1, u_prev=u_prev, u=u)
        fn = self._call("jacobian_params")
        with _quiet():
            out = fn(a, b, given.get("u_prev"), given.get("u"), **when) if given else fn(a, b, **when)
        current = self._params()
        result: dict[str, Array] = {}
        size = self.AGENTS * self.DIM
        for name in self.PARAMS:
            value = current[name]
            shape = (size,) if isinstance(value, float) else (size, len(value))
            result[name] = self._finite_result(out[name], "jacobian_params", shape, -1)
        return result

    def _blocks(self, method: str, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None,
                u: ArrayLike | None, t: float | None) -> tuple[Any, Any, Any, Array]:
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        when = self._time(method, t)
        self._finite_inputs(method, -1, q_prev=a, q=b)
        self._derivatives(method)
        given = self._inputs(method, -1, u_prev=u_prev, u=u)
        fn = self._call("jacobian_blocks")
        with _quiet():
            out = fn(a, b, given.get("u_prev"), given.get("u"), **when) if given else fn(a, b, **when)
        s, n, m = self.AGENTS, self.DIM, self.EDGES
        parts = []
        for agent, edge in out[:3]:
            ag = self._finite_result(agent, method, (s, n, n), -1)
            ed = None if edge is None else self._finite_result(edge, method, (m, 4, n, n), -1)
            parts.append((ag, ed))
        q_next = self._finite_result(out[3], method, (s, n), -1)
        return parts[0], parts[1], parts[2], q_next

    def _edge_array(self) -> NDArray[np.int64]:
        # EDGE_LIST (the C and CasADi objects) or the Python module's own table.
        edges = getattr(self.module, "EDGE_LIST", None)
        if edges is None:
            edges = getattr(self.module, "_EDGE_LIST", None)
        if edges is None:
            raise NotImplementedError(f"{self.NAME}: the {self.backend} backend does not provide EDGE_LIST")
        return np.asarray(edges, dtype=np.int64).reshape(self.EDGES, 2)

    def jacobian_terms(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                       u: ArrayLike | None = None, *, t: float | None = None) -> StepTerms:
        """``B``, ``dR/dq_{k-1}``, ``dR/dq_k`` at the step as sparse matrices on the graph's block
        pattern (:mod:`vigen.jacobians`), for any scheme and size: ``dq_{k+1}/dq_{k-1} = B^{-1}
        a_prev`` and ``dq_{k+1}/dq_k = B^{-1} a_cur``, solved with one's own sparse solver."""
        b, a_prev, a_cur, q_next = self._blocks("jacobian_terms", q_prev, q, u_prev, u, t)
        pattern = self._pattern()
        return StepTerms(pattern.matrix(b), pattern.matrix(a_prev), pattern.matrix(a_cur), q_next)

    def _pattern(self) -> BlockPattern:
        """The graph's block pattern, ordered once per stepper."""
        cached: BlockPattern | None = self.__dict__.get("_block_pattern")
        if cached is None:
            cached = BlockPattern(self._edge_array(), self.AGENTS, self.DIM)
            self.__dict__["_block_pattern"] = cached
        return cached

    def jacobian_sparse(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> tuple[Csr, Csr]:
        """``(dq_{k+1}/dq_{k-1}, dq_{k+1}/dq_k)`` as :class:`vigen.jacobians.Csr` on the graph's
        block pattern, for explicit-local schemes (B block diagonal, so the Jacobian has the
        graph's pattern); other schemes couple every agent (use :meth:`jacobian_terms`)."""
        self._derivatives("jacobian_sparse")  # a composed or Galerkin stepper says why first
        if self.SCHEME != "explicit-local":
            raise ValueError(f"{self.NAME}: jacobian_sparse() needs an explicit-local scheme (here {self.SCHEME}: "
                             "B^{-1} couples agents beyond neighbours, so the Jacobian is dense); "
                             "jacobian_terms() gives B, dR/dq_{k-1} and dR/dq_k on the graph")
        b, a_prev, a_cur, _ = self._blocks("jacobian_sparse", q_prev, q, u_prev, u, t)
        pattern = self._pattern()
        return pattern.local_jacobian(b, a_prev), pattern.local_jacobian(b, a_cur)

    @property
    def NEIGHBOURS(self) -> tuple[tuple[int, ...], ...]:  # noqa: N802 (the protocol's constant-style name)
        """Each agent's neighbours, sorted: the order ``agent_step`` takes their states in
        (computed once per stepper from the edge list)."""
        cached: tuple[tuple[int, ...], ...] | None = self.__dict__.get("_neighbours")
        if cached is None:
            nbrs: list[list[int]] = [[] for _ in range(self.AGENTS)]
            for a, b in self._edge_array().tolist():
                nbrs[a].append(b)
                nbrs[b].append(a)
            cached = tuple(tuple(sorted(row)) for row in nbrs)
            self.__dict__["_neighbours"] = cached
        return cached

    def agent_step(self, i: int, q_prev_i: ArrayLike, q_i: ArrayLike, q_prev_nb: ArrayLike, q_nb: ArrayLike,
                   u_prev_i: ArrayLike | None = None, u_i: ArrayLike | None = None, *,
                   t: float | None = None) -> AgentStep:
        """Agent ``i``'s own step for an explicit-local scheme, from what it can sense or receive:
        its (q_{k-1,i}, q_{k,i}) of shape (DIM,) and its neighbours' of shape (len(NEIGHBOURS[i]),
        DIM), in ``NEIGHBOURS[i]``'s order (and its own inputs, controlled steppers). Returns
        :class:`vigen.jacobians.AgentStep`; for every agent together it is :meth:`step`."""
        self._derivatives("agent_step")  # a composed or Galerkin stepper says why first
        if self.SCHEME != "explicit-local":
            raise ValueError(f"{self.NAME}: agent_step() needs an explicit-local scheme (here {self.SCHEME}: an "
                             "agent's next position depends on agents beyond its neighbours)")
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < self.AGENTS:
            raise ValueError(f"{self.NAME}: agent_step: i must be an agent index 0..{self.AGENTS - 1}, got {i!r}")
        i = int(i)
        when = self._time("agent_step", t)
        k = len(self.NEIGHBOURS[i])
        n = self.DIM
        own = {}
        for what, x, shape in (("q_prev_i", q_prev_i, (n,)), ("q_i", q_i, (n,)), ("q_prev_nb", q_prev_nb, (k, n)),
                               ("q_nb", q_nb, (k, n)), ("u_prev_i", u_prev_i, (n,)), ("u_i", u_i, (n,))):
            if x is None:
                continue
            a = _real_array(x, what)
            if a.shape != shape:
                raise ValueError(f"{what} must have shape {shape} (agent {i} has {k} neighbours), got {a.shape}")
            own[what] = np.array(a, dtype=np.float64, order="C", copy=True)
        if ("u_prev_i" in own or "u_i" in own) and self.CONTROL is None:
            raise TypeError(f"{self.NAME}: agent_step() got inputs but this stepper has no control inputs")
        self._finite_inputs("agent_step", -1, **own)
        self._derivatives("agent_step")
        fn = self._call("agent_step")
        args = [own["q_prev_i"], own["q_i"], own["q_prev_nb"], own["q_nb"]]
        with _quiet():
            out = (fn(i, *args, own.get("u_prev_i"), own.get("u_i"), **when) if self.CONTROL is not None
                   else fn(i, *args, **when))
        shapes = ((n,), (n, n), (n, n), (k, n, n), (k, n, n))
        return AgentStep(*(self._finite_result(x, "agent_step", shape, -1)
                           for x, shape in zip(out, shapes, strict=True)))

    def _dense_size(self, method: str) -> None:
        size = self.AGENTS * self.DIM
        if size > DENSE_MAX:
            step_form = ("use jacobian_terms() (or jacobian_sparse() for an explicit-local scheme), the blocks "
                         "on the graph" if method == "jacobian" else
                         "start_jacobian has no sparse form (jacobian_terms() gives the blocks of a step)")
            raise ValueError(f"{self.NAME}: {method}() would return dense {size} x {size} matrices (over "
                             f"{DENSE_MAX} unknowns); {step_form}")

    def _energy(self, method: str, q: ArrayLike, q_next: ArrayLike, t: float | None) -> Array:
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        when = self._time(method, t, required=False)
        self._finite_inputs(method, -1, q=a, q_next=b)
        fn = self._call(method)
        with _quiet():
            out = fn(a, b, **when)
        return self._finite_result(out, method, (self.AGENTS,), -1)

    def energy(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The energy ``discretization.energy`` selects, per agent, shape (AGENTS,)."""
        return self._energy("energy", q, q_next, t)

    def energy_discrete(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The discrete energy of docs/math.md section 5, per agent, shape (AGENTS,)."""
        return self._energy("energy_discrete", q, q_next, t)

    def energy_paper(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The paper's printed energy h (T_i + sum_j V_ij), per agent, shape (AGENTS,)."""
        return self._energy("energy_paper", q, q_next, t)

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike, u_prev: ArrayLike | None = None,
                 u: ArrayLike | None = None, *, t: float | None = None) -> Array:
        """The forced DEL residual per agent, shape (AGENTS, DIM); zero along a computed trajectory
        (with the inputs of a controlled one: ``+ h (c_plus u_{k-1} + c_minus u_k)``); ``t`` the time
        of q. A prescribed agent's row is its prescribed position at t_{k+1} minus q_{k+1}."""
        a, b, c = self._state(q_prev, "q_prev"), self._state(q, "q"), self._state(q_next, "q_next")
        when = self._time("residual", t)
        self._finite_inputs("residual", -1, q_prev=a, q=b, q_next=c)
        given = self._inputs("residual", -1, u_prev=u_prev, u=u)
        fn = self._call("residual")
        with _quiet():
            out = fn(a, b, c, **when)
            if given:
                up, uc = self._control_factors()
                out = np.asarray(out) + up * given.get("u_prev", 0.0) + uc * given.get("u", 0.0)
        return self._finite_result(out, "residual", (self.AGENTS, self.DIM), -1)

    @property
    def EDGE_LIST(self) -> NDArray[np.int64]:  # noqa: N802 (the protocol's constant-style name)
        """The edges as an (EDGES, 2) array of agent indices: the order of the edge blocks and
        parameters (a copy)."""
        return self._edge_array().copy()

    @property
    def C_MINUS(self) -> float | None:  # noqa: N802 (the protocol's constant-style name)
        """c_minus of the force rule: an input u_k's share in the balance at t_k (times h); None
        without control (docs/math.md section 9.2)."""
        return None if self.CONTROL is None else self.manifest.rules.force.control_factors()[0]

    @property
    def C_PLUS(self) -> float | None:  # noqa: N802 (the protocol's constant-style name)
        """c_plus of the force rule: u_{k-1}'s share in the balance at t_k (times h); None without control."""
        return None if self.CONTROL is None else self.manifest.rules.force.control_factors()[1]


# -------------------------------------------------------------------- loading


def load_python_module(path: Path, source: bytes | None = None, data: bytes | None = None) -> ModuleType:
    """The generated module ``path``, compiled from ``source`` (default: the file's bytes).

    It is imported under a name unique to its content and not entered in ``sys.modules``.
    ``data`` is the verified ``<name>.npz`` of a large formation: handed over as
    ``__vigen_data__`` (the module checks its sha256), so it is not read again from disk.
    """
    text = Path(path).read_bytes() if source is None else source
    digest = hashlib.sha256(text).hexdigest()[:16]
    spec = importlib.util.spec_from_loader(f"_vigen_{Path(path).stem}_{digest}", loader=None,
                                           origin=str(path))
    if spec is None:
        raise UserError(f"{path}: cannot be imported")
    module = importlib.util.module_from_spec(spec)
    module.__file__ = str(path)
    if data is not None:
        module.__dict__["__vigen_data__"] = data
    code = compile(text, str(path), "exec", dont_inherit=True)
    exec(code, module.__dict__)
    return module


@contextmanager
def _verified_copy(folder: Path, manifest: Manifest) -> Iterator[Path]:
    """A private folder holding the verified bytes of every listed file and the manifest."""
    files = read_files(folder, manifest)
    tmp = Path(tempfile.mkdtemp(prefix=f"vigen-load-{manifest.name}-"))
    try:
        for file, data in files.items():
            (tmp / file).write_bytes(data)
        (tmp / "manifest.json").write_bytes(manifest.to_json())
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _backend_object(folder: Path, manifest: Manifest,
                    backend: str) -> tuple[object, tuple[bytes, bytes | None] | None]:
    if backend == "python":
        files = read_files(folder, manifest)  # the whole folder must be what was built
        source = files[f"{manifest.name}.py"]
        data = files.get(f"{manifest.name}.npz")
        return load_python_module(folder / f"{manifest.name}.py", source, data), (source, data)
    with _verified_copy(folder, manifest) as copy:
        if backend == "c":
            from .backends.c.runtime import load_c

            return load_c(copy, manifest.to_dict()), None
        from .backends.casadi.load import load_casadi

        return load_casadi(copy, manifest.to_dict()), None


def load(folder: str | Path, backend: str = "python", params: dict[str, Any] | None = None) -> Stepper:
    """The stepper in ``folder`` (written by ``vigen build``) on the chosen backend.

    The manifest is validated and every listed file checked against its sha256 before
    anything is imported or compiled (:mod:`vigen.runtime`). ``params`` binds run-time
    parameters at once (as :meth:`Stepper.with_params`).
    """
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    folder = Path(folder)
    manifest = read_manifest(folder)
    if not manifest.supports(backend):
        why = f" (c_backend: {manifest.c_backend})" if backend == "c" else ""
        raise UserError(f"{folder}: the stepper has no {backend} backend{why}; it supports "
                        f"{', '.join(manifest.backends)}")
    if manifest.rigid:  # the rigid API (docs/contract.md section 3.10), not the point-mass protocol
        if params:
            raise TypeError(f"{folder}: a rigid stepper has no run-time parameters")
        return cast(Stepper, _rigid_object(folder, manifest, backend))
    obj, source = _backend_object(folder, manifest, backend)
    stepper = Stepper(cast(Backend, obj), backend, folder, manifest, source)
    if params:
        if not isinstance(params, dict):
            raise TypeError(f"params must be a dict of run-time parameter values, got {type(params).__name__}")
        stepper = stepper.with_params(**params)
    return stepper


def _rigid_object(folder: Path, manifest: Manifest, backend: str) -> Any:
    """A rigid folder's stepper on ``backend``: the generated module itself (python), the compiled
    library behind the same API (c), or the CasADi stepper of its spec (casadi)."""
    if backend == "python":
        files = read_files(folder, manifest)
        return load_python_module(folder / f"{manifest.name}.py", files[f"{manifest.name}.py"])
    with _verified_copy(folder, manifest) as copy:
        if backend == "c":
            from .backends.c.rigid_runtime import CRigidStepper

            return CRigidStepper.from_files(copy, manifest.name)
        from .backends.casadi.rigid import CasadiRigidStepper
        from .spec import load_spec

        return CasadiRigidStepper.from_spec(load_spec(copy / "spec.yaml"))


def load_rigid(folder: str | Path, backend: str = "python") -> Any:
    """The rigid stepper in ``folder`` on ``backend`` (docs/contract.md section 3.10): an object with
    ``start``, ``step``, ``trajectory``, ``simulate``, ``momentum``, ``angular_momentum``, ``energy``.
    A folder of point masses is a UserError (use :func:`load`)."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    folder = Path(folder)
    manifest = read_manifest(folder)
    if not manifest.rigid:
        raise UserError(f"{folder}: the stepper is not one of rigid agents; use vigen.load")
    if not manifest.supports(backend):
        why = f" (c_backend: {manifest.c_backend})" if backend == "c" else ""
        raise UserError(f"{folder}: the stepper has no {backend} backend{why}; it supports "
                        f"{', '.join(manifest.backends)}")
    return _rigid_object(folder, manifest, backend)
