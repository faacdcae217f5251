"""Run a compiled C stepper from Python through ctypes (:mod:`.compile` builds it)."""

from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, VigenError
from ..python.numerics import check_params
from .compile import BAD_ARGUMENT, NONFINITE, NOT_CONVERGED, OK, RUNTIME_SYMBOLS, SINGULAR, load_library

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


COMPOSED_NO_DERIVATIVES = ("a composed stepper: the derivatives of the composed map are not generated "
                           "(docs/math.md section 12)")
"""Why a composed C stepper has no derivatives (the Python module's DERIVATIVES_SKIPPED)."""
GALERKIN_NO_DERIVATIVES = ("a Galerkin stepper: the derivatives of its step are not generated "
                           "(docs/math.md section 13)")
"""Why a Galerkin C stepper has none (the Python module's DERIVATIVES_SKIPPED)."""


class CStepper:
    """ctypes wrapper of one compiled stepper with the API of the generated Python module.

    A stepper whose header says ``HAS_WORK`` gets its own ``<name>_work`` buffer
    (``WORK_BYTES``), initialized with the spec's values, or with ``values`` (the
    run-time parameters, validated) for :meth:`with_params`; every call passes it first.

    A ``TIME_DEPENDENT`` stepper takes the time of the state ``q`` as the keyword ``t`` (``t0``
    for simulate and simulate_batch, the time of q_0) and writes it into its work with
    ``<name>_set_time`` before the C call: the calls of one object must not run concurrently.
    An autonomous stepper accepts and ignores these keywords. ``LEADERS``: the prescribed agents.
    """

    def __init__(self, lib: ctypes.CDLL, name: str, facts: dict[str, Any],
                 values: dict[str, Any] | None = None) -> None:
        """``facts`` are the sizes the library was compiled with (:func:`header_facts`)."""
        self._lib = lib
        self._facts = facts
        self.NAME = name
        self.AGENTS = int(facts["agents"])
        self.DIM = int(facts["dimension"])
        self.STEP = float(facts["step"])
        self.EDGES = int(facts["edges"])
        self.SCHEME = str(facts["scheme"])
        self.ORDER = int(facts["order"])
        self.START = str(facts["start"])
        self.ENERGY = str(facts["energy"])
        self.HAS_WORK = bool(facts["has_work"])
        # A symmetric composition (docs/math.md section 12): its name, None for a plain stepper.
        self.COMPOSITION: str | None = facts.get("composition")
        self.BASE_ORDER: int | None = facts.get("base_order") if self.COMPOSITION else None
        # A Galerkin discrete Lagrangian (docs/math.md section 13): the family and the degree, None for
        # another stepper; DIM is then the nodes' dimension (the base's augmented states have DEGREE x DIM).
        self.GALERKIN: str | None = facts.get("galerkin")
        self.GALERKIN_DEGREE: int | None = facts.get("galerkin_degree") if self.GALERKIN else None
        # False: built without derivative kernels (too large, or a composed or Galerkin stepper); the
        # facade refuses those calls.
        self.DERIVATIVES = facts.get("derivatives") != 0
        self.DERIVATIVES_SKIPPED = (None if self.DERIVATIVES else COMPOSED_NO_DERIVATIVES if self.COMPOSITION
                                    else GALERKIN_NO_DERIVATIVES if self.GALERKIN else (
            "the derivative kernels were too large to derive (VIGEN_MAX_DERIVATIVE_OPS), so this stepper "
            "was built without them"))
        self.WORK_BYTES = int(facts["work_bytes"])
        self.TIME_DEPENDENT = bool(facts.get("time_dependent"))
        fields: tuple[tuple[str, str, str], ...] = tuple(facts["params"])
        self._fields = fields
        self.PARAMS = tuple(f[0] for f in fields)
        self._size = self.AGENTS * self.DIM
        f = self._fn
        w = [ctypes.c_void_p] if self.HAS_WORK else []
        self._start = f("start", [*w, _DP, _DP, _DP])
        self._step = f("step", [*w, _DP, _DP, _DP])
        self._simulate = f("simulate_status", [*w, _DP, _DP, ctypes.c_long, _DP, _LP])
        self._batch = f("simulate_batch_status", [*w, ctypes.c_long, _DP, _DP, ctypes.c_long, _DP, _LP, _LP])
        self._momentum = f("momentum", [*w, _DP, _DP, _DP])
        self._residual = f("residual", [*w, _DP, _DP, _DP, _DP])
        self._energy = f("energy", [*w, _DP, _DP, _DP])
        self._energy_discrete = f("energy_discrete", [*w, _DP, _DP, _DP])
        self._energy_paper = f("energy_paper", [*w, _DP, _DP, _DP])
        self.CONTROL: str | None = facts.get("control") or None
        self._bind_derivatives(w)
        self._set_time = f("set_time", [ctypes.c_void_p, ctypes.c_double], restype=None) \
            if self.TIME_DEPENDENT else None
        count = int(facts.get("leaders") or 0)
        self.LEADERS: tuple[int, ...] = ()
        if count:
            table = (ctypes.c_int * count).in_dll(lib, f"{name}_leaders")
            self.LEADERS = tuple(int(table[k]) for k in range(count))
        self._work: Any = None
        self._pre: tuple[Any, ...] = ()
        self._values: dict[str, Any] = {}
        if self.PARAMS:
            defaults = np.empty(int(facts["params_size"]))
            self._fn("default_params", [_DP], restype=None)(self._ptr(defaults))
            self._values = self._unpack(defaults)
            if values:
                self._values |= values
            if "h" in self._values:  # a run-time step: STEP is the bound value
                self.STEP = float(self._values["h"])
        if self.HAS_WORK:
            self._work = ctypes.create_string_buffer(self.WORK_BYTES)
            self._pre = (ctypes.cast(self._work, ctypes.c_void_p),)
            if self.PARAMS:
                packed = self._pack(self._values)
                st = self._fn("init", [_DP, ctypes.c_void_p])(self._ptr(packed), self._pre[0])
            else:
                st = self._fn("init_default", [ctypes.c_void_p])(self._pre[0])
            if st != OK:
                raise self._init_error(st, "")

    def _bind_derivatives(self, w: list[Any]) -> None:
        """The Jacobians, the controlled entry points and the graph tables (docs/contract.md §4.7),
        where the library has them (a folder built before them lacks them: the methods say so)."""
        lib, name = self._lib, self.NAME

        def opt(suffix: str, argtypes: list[Any]) -> Any:
            return self._fn(suffix, argtypes) if hasattr(lib, f"{name}_{suffix}") else None

        u2 = [_DP, _DP]
        self._jacobian = opt("jacobian", [*w, _DP, _DP, *u2, _DP, _DP, _DP, _DP])
        self._start_jacobian = opt("start_jacobian", [*w, _DP, _DP, _DP, _DP, _DP, _DP, _DP])
        self._jacobian_blocks = opt("jacobian_blocks", [*w, _DP, _DP, *u2, _DP, *([_DP] * 6)])
        self._jacobian_params = opt("jacobian_params", [*w, _DP, _DP, *u2, _DP, _DP, _DP])
        self._agent_step = opt("agent_step", [*w, ctypes.c_int, _DP, _DP, _DP, _DP, _DP, _DP, _DP, _DP, _DP, _DP,
                                              _DP])
        self._step_u = opt("step_u", [*w, _DP, _DP, _DP, _DP, _DP])
        self._start_u = opt("start_u", [*w, _DP, _DP, _DP, _DP])
        self._simulate_u = opt("simulate_u_status", [*w, _DP, _DP, ctypes.c_long, _DP, _DP, _LP])
        self._momentum_u = opt("momentum_u", [*w, _DP, _DP, _DP, _DP])
        self.EDGE_LIST: NDArray[np.int64] | None = None
        self.NEIGHBOURS: tuple[tuple[int, ...], ...] | None = None
        if hasattr(lib, f"{name}_edge_list"):
            pairs = (ctypes.c_int * max(2 * self.EDGES, 2)).in_dll(lib, f"{name}_edge_list")
            self.EDGE_LIST = np.array(pairs[:2 * self.EDGES], dtype=np.int64).reshape(self.EDGES, 2)
            ptr = (ctypes.c_int * (self.AGENTS + 1)).in_dll(lib, f"{name}_neighbour_ptr")
            agents = (ctypes.c_int * max(int(ptr[self.AGENTS]), 1)).in_dll(lib, f"{name}_neighbour_agent")
            self.NEIGHBOURS = tuple(tuple(int(agents[k]) for k in range(ptr[i], ptr[i + 1]))
                                    for i in range(self.AGENTS))

    def _at(self, t: float | None, what: str, required: bool = True) -> None:
        """Write ``t`` (the time of the state q) into the work of a time-dependent stepper (None:
        ValueError when ``required``, else 0.0); nothing for an autonomous one."""
        if not self.TIME_DEPENDENT:
            return
        if t is None:
            if required:
                raise ValueError(f"{self.NAME}: {what} of a time-dependent stepper needs t, the time of q")
            t = 0.0
        value = float(t)
        if not math.isfinite(value):
            raise ValueError(f"{self.NAME}: {what}: t must be a finite number, got {t!r}")
        assert self._set_time is not None
        self._set_time(self._pre[0], value)

    def _need(self, fn: Any, what: str) -> Any:
        if fn is None:
            raise NotImplementedError(f"{self.NAME}: this C library has no {self.NAME}_{what} (the folder was "
                                      "built by an older vigen, or the scheme has none); rebuild the folder")
        return fn

    def _u(self, u: ArrayLike | None, what: str) -> Any:
        """An input as a C pointer (None: a null pointer, zero input); kept alive by the caller."""
        if u is None:
            return None
        if self.CONTROL is None:
            raise TypeError(f"{self.NAME}: {what} given but this stepper has no control inputs")
        return self._state(u, what)

    def _uptr(self, a: Array | None) -> Any:
        return None if a is None else self._ptr(a)

    def _status(self, st: int, step: int, what: str) -> None:
        if st == OK:
            return
        if st == SINGULAR:
            raise StepFailure(f"{self.NAME}: B = dp^-/dq_(k+1) cannot be factored at this state ({what})", step=step)
        raise self._fail(st, step)

    @property
    def library(self) -> ctypes.CDLL:
        """The loaded shared library (shared by every :meth:`with_params` stepper)."""
        return self._lib

    @property
    def fields(self) -> tuple[tuple[str, str, str], ...]:
        """``<name>_params``' fields in order: (name, kind agent|edge|step, bound)."""
        return self._fields

    @property
    def params_size(self) -> int:
        """Doubles in one ``<name>_params``."""
        return int(self._facts["params_size"])

    def _count_of(self, kind: str) -> int:
        return {"agent": self.AGENTS, "edge": self.EDGES, "step": 1}[kind]

    def _unpack(self, flat: Array) -> dict[str, Any]:
        out: dict[str, Any] = {}
        at = 0
        for nm, kind, _ in self._fields:
            c = self._count_of(kind)
            out[nm] = float(flat[at]) if kind == "step" else flat[at:at + c].copy()
            at += c
        return out

    def _pack(self, values: dict[str, Any], out: Array | None = None) -> Array:
        """The doubles of one ``<name>_params``, fields in header order."""
        if out is None:
            out = np.empty(int(self._facts["params_size"]))
        at = 0
        for nm, kind, _ in self._fields:
            c = self._count_of(kind)
            out[at:at + c] = values[nm]
            at += c
        return out

    def _init_error(self, status: int, where: str) -> ValueError:
        what = {BAD_ARGUMENT: "a run-time parameter is not finite or out of its range",
                SINGULAR: "B = dp^-/dq_{k+1} cannot be factored without pivoting for these parameters "
                          "(singular or too badly scaled)"}.get(status, f"unknown status {status}")
        return ValueError(f"{self.NAME}: {self.NAME}_init refused the parameters{where}: {what}")

    def params(self) -> dict[str, Any]:
        """The current run-time parameter values: name -> float (h) or array (per agent or edge)."""
        return {k: (v if isinstance(v, float) else v.copy()) for k, v in self._values.items()}

    def _check(self, values: dict[str, Any], where: str) -> dict[str, Any]:
        kinds = {nm: kind for nm, kind, _ in self._fields}
        bounds = {nm: bound for nm, _, bound in self._fields}
        return dict(check_params(values, kinds, bounds, self.AGENTS, self.EDGES, where))

    def with_params(self, values: dict[str, Any]) -> CStepper:
        """A new stepper (its own work buffer, the same library) with the run-time
        parameters in ``values`` replaced (the others keep their current values).
        TypeError for a name that is not a run-time parameter, ValueError for a bad value
        or one for which B cannot be factored."""
        checked = self._check(values, f"{self.NAME}.with_params")
        return CStepper(self._lib, self.NAME, self._facts, self._values | checked)

    def _fn(self, suffix: str, argtypes: list[Any], restype: Any = ctypes.c_int) -> Any:
        fn = getattr(self._lib, f"{self.NAME}_{suffix}")
        fn.argtypes = argtypes
        fn.restype = restype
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

    def start(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *, t: float = 0.0) -> Array:
        """q_1 from the initial positions q_0 and velocities v_0 (and the input u on [t_0, t_1]);
        ``t`` = t_0, the time of q_0."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        out = np.empty((self.AGENTS, self.DIM))
        uu = self._u(u, "u")
        self._at(t, "start")
        if uu is None:
            st = self._start(*self._pre, self._ptr(a), self._ptr(b), self._ptr(out))
        else:
            st = self._need(self._start_u, "start_u")(*self._pre, self._ptr(a), self._ptr(b), self._ptr(uu),
                                                      self._ptr(out))
        if st != OK:
            raise self._fail(st, 1)
        return out

    def step(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
             u: ArrayLike | None = None, *, t: float | None = None) -> Array:
        """q_{k+1} from (q_{k-1}, q_k) (and the inputs u_prev on [t_{k-1}, t_k], u on [t_k, t_{k+1}]);
        ``t`` = t_k, the time of q_k."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        out = np.empty((self.AGENTS, self.DIM))
        up, uc = self._u(u_prev, "u_prev"), self._u(u, "u")
        self._at(t, "step")
        if up is None and uc is None:
            st = self._step(*self._pre, self._ptr(a), self._ptr(b), self._ptr(out))
        else:
            st = self._need(self._step_u, "step_u")(*self._pre, self._ptr(a), self._ptr(b), self._uptr(up),
                                                    self._uptr(uc), self._ptr(out))
        if st != OK:
            raise self._fail(st, -1)
        return out

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, u: ArrayLike | None = None, *,
                 t0: float = 0.0) -> Array:
        """Trajectory q_0 .. q_steps, shape (steps + 1, AGENTS, DIM); ``u`` (controlled steppers)
        the inputs, shape (steps, AGENTS, DIM); ``t0`` the time of q_0 (q_k at t0 + k h). On failure
        the StepFailure's ``trajectory`` holds the states before the failing one."""
        steps = _count(steps, "steps")
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        traj = np.empty((steps + 1, self.AGENTS, self.DIM))
        failed = ctypes.c_long(0)
        self._at(t0, "simulate")
        if u is not None:
            if self.CONTROL is None:
                raise TypeError(f"{self.NAME}: u given but this stepper has no control inputs")
            uu = np.ascontiguousarray(u, dtype=np.float64)
            if uu.shape != (steps, self.AGENTS, self.DIM):
                raise ValueError(f"u must have shape ({steps}, {self.AGENTS}, {self.DIM}), got {uu.shape}")
            st = self._need(self._simulate_u, "simulate_u_status")(*self._pre, self._ptr(a), self._ptr(b), steps,
                                                                   self._ptr(uu), self._ptr(traj),
                                                                   ctypes.byref(failed))
        else:
            st = self._simulate(*self._pre, self._ptr(a), self._ptr(b), steps, self._ptr(traj),
                                ctypes.byref(failed))
        if st != OK:
            err = self._fail(st, failed.value)
            err.trajectory = traj[:failed.value].copy()  # type: ignore[attr-defined]
            raise err
        return traj

    def simulate_batch(self, q0s: ArrayLike, v0s: ArrayLike, steps: int,
                       params: dict[str, Any] | None = None, *, t0: float = 0.0) -> Array:
        """q_steps of ``count`` independent runs, shape (count, AGENTS, DIM), each from t0.

        ``params`` maps run-time parameter names to per-run values with a leading axis
        of length count: shape (count,) for one number per run, (count, AGENTS) or
        (count, EDGES) per agent or edge; parameters it omits keep this stepper's values.
        """
        steps = _count(steps, "steps")
        a, b = self._states(q0s, "q0s"), self._states(v0s, "v0s")
        if a.shape != b.shape:
            raise ValueError(f"q0s and v0s must have the same shape, got {a.shape} and {b.shape}")
        out = np.empty_like(a)
        index, failed = ctypes.c_long(-1), ctypes.c_long(0)
        self._at(t0, "simulate_batch")
        if params is None:
            st = self._batch(*self._pre, a.shape[0], self._ptr(a), self._ptr(b), steps, self._ptr(out),
                             ctypes.byref(index), ctypes.byref(failed))
        else:
            st = self._batch_params(a.shape[0], params, a, b, steps, out, index, failed, float(t0))
        if st != OK:
            if failed.value == 0 and st in (BAD_ARGUMENT, SINGULAR) and params is not None:
                raise self._init_error(st, f" of run {index.value} of the batch")
            err = self._fail(st, failed.value)
            err.args = (f"{err.args[0]} (run {index.value} of the batch)",)
            err.batch_index = index.value  # type: ignore[attr-defined]
            raise err
        return out

    def _batch_params(self, count: int, params: dict[str, Any], a: Array, b: Array, steps: int, out: Array,
                      index: Any, failed: Any, t0: float = 0.0) -> int:
        where = f"{self.NAME}.simulate_batch"
        if not self.PARAMS:
            self._check(dict(params), where)  # names no run-time parameter: TypeError
        arrays = {}
        for nm, raw in params.items():
            arr = np.asarray(raw)
            if arr.ndim < 1 or arr.shape[0] != count:
                raise ValueError(f"{where}: params[{nm!r}] must have a leading axis of length {count} (one entry "
                                 f"per run), got shape {arr.shape}")
            arrays[nm] = arr
        packed = np.empty((count, int(self._facts["params_size"])))
        for run in range(count):
            checked = self._check({nm: arr[run] for nm, arr in arrays.items()}, f"{where} (run {run})")
            self._pack(self._values | checked, packed[run])
        scratch = ctypes.create_string_buffer(self.WORK_BYTES)
        if self.TIME_DEPENDENT and t0 != 0.0:
            # <name>_simulate_batch_params starts every run at t = 0: run by run from t0 instead.
            return self._batch_params_at(packed, a, b, steps, out, index, failed, t0, scratch)
        fn = self._fn("simulate_batch_params", [ctypes.c_long, _DP, _DP, _DP, ctypes.c_long, _DP, ctypes.c_void_p,
                                                _LP, _LP])
        return int(fn(count, self._ptr(packed), self._ptr(a), self._ptr(b), steps, self._ptr(out),
                      ctypes.cast(scratch, ctypes.c_void_p), ctypes.byref(index), ctypes.byref(failed)))

    def _batch_params_at(self, packed: Array, a: Array, b: Array, steps: int, out: Array, index: Any, failed: Any,
                         t0: float, scratch: Any) -> int:
        """simulate_batch_params' runs from the time t0: init, set_time, one run, for each run."""
        init = self._fn("init", [_DP, ctypes.c_void_p])
        work = ctypes.cast(scratch, ctypes.c_void_p)
        one = ctypes.c_long(-1)
        assert self._set_time is not None
        for run in range(packed.shape[0]):
            st = int(init(self._ptr(packed[run]), work))
            if st == OK:
                self._set_time(work, t0)
                st = int(self._batch(work, 1, self._ptr(a[run]), self._ptr(b[run]), steps, self._ptr(out[run]),
                                     ctypes.byref(one), ctypes.byref(failed)))
            else:
                failed.value = 0
            if st != OK:
                index.value = run
                return st
        return OK

    def _call(self, fn: Any, what: str, out: Array, *inputs: Array) -> Array:
        st = fn(*self._pre, *(self._ptr(a) for a in inputs), self._ptr(out))
        if st == NOT_CONVERGED:
            raise StepFailure(f"{self.NAME}: {what}: Newton did not converge (C status {st})", step=-1)
        if st != OK:
            raise StepFailure(f"{self.NAME}: non-finite {what} (C status {st})", step=-1)
        return out

    def momentum(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None, *,
                 t: float | None = None) -> Array:
        """p_k^+ per agent, shape (AGENTS, DIM) (plus h c_plus u_prev); StepFailure when not finite.
        ``t`` = t_k, the time of q_k."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        up = self._u(u_prev, "u_prev")
        self._at(t, "momentum")
        if up is None:
            return self._call(self._momentum, "momentum", np.empty((self.AGENTS, self.DIM)), a, b)
        return self._call(self._need(self._momentum_u, "momentum_u"), "momentum", np.empty((self.AGENTS, self.DIM)),
                          a, b, up)

    # ------------------------------------------------------------ derivatives of the step

    def jacobian(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                 u: ArrayLike | None = None, *, t: float | None = None) -> tuple[Array, Array, Array, Array]:
        """(dq_{k+1}/dq_{k-1}, dq_{k+1}/dq_k, B^{-1}, q_{k+1}): <name>_jacobian (``t`` of q_k)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        up, uc = self._u(u_prev, "u_prev"), self._u(u, "u")
        self._at(t, "jacobian")
        size = self._size
        q_next = np.empty((self.AGENTS, self.DIM))
        mats = [np.empty((size, size)) for _ in range(3)]
        st = self._need(self._jacobian, "jacobian")(*self._pre, self._ptr(a), self._ptr(b), self._uptr(up),
                                                    self._uptr(uc), self._ptr(q_next), *map(self._ptr, mats))
        self._status(st, -1, "jacobian")
        return mats[0], mats[1], mats[2], q_next

    def start_jacobian(self, q0: ArrayLike, v0: ArrayLike, u: ArrayLike | None = None, *,
                       t: float = 0.0) -> tuple[Array, Array, Array, Array]:
        """(dq_1/dq_0, dq_1/dv_0, dq_1/dp_0, q_1): <name>_start_jacobian (``t`` of q_0)."""
        a, b = self._state(q0, "q0"), self._state(v0, "v0")
        uc = self._u(u, "u")
        self._at(t, "start_jacobian")
        size = self._size
        q1 = np.empty((self.AGENTS, self.DIM))
        mats = [np.empty((size, size)) for _ in range(3)]
        st = self._need(self._start_jacobian, "start_jacobian")(*self._pre, self._ptr(a), self._ptr(b), self._uptr(uc),
                                                                self._ptr(q1), *map(self._ptr, mats))
        self._status(st, 1, "start_jacobian")
        return mats[0], mats[1], mats[2], q1

    def jacobian_params(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> dict[str, Array]:
        """dq_{k+1}/d theta per run-time parameter: h -> (AGENTS*DIM,), per agent -> (AGENTS*DIM,
        AGENTS), per edge -> (AGENTS*DIM, EDGES); {} without run-time parameters (``t`` of q_k)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        up, uc = self._u(u_prev, "u_prev"), self._u(u, "u")
        self._at(t, "jacobian_params")
        if not self.PARAMS:
            return {}
        columns = int(self._facts["jacobian_params_columns"] or 0)
        out = np.empty((self._size, columns))
        q_next, scratch = np.empty((self.AGENTS, self.DIM)), np.empty(self._size)
        st = self._need(self._jacobian_params, "jacobian_params")(*self._pre, self._ptr(a), self._ptr(b),
                                                                  self._uptr(up), self._uptr(uc), self._ptr(q_next),
                                                                  self._ptr(out), self._ptr(scratch))
        self._status(st, -1, "jacobian_params")
        result: dict[str, Array] = {}
        at = 0
        for nm, kind, _ in self._fields:
            width = self._count_of(kind)
            result[nm] = out[:, at].copy() if kind == "step" else out[:, at:at + width].copy()
            at += width
        return result

    def jacobian_blocks(self, q_prev: ArrayLike, q: ArrayLike, u_prev: ArrayLike | None = None,
                        u: ArrayLike | None = None, *, t: float | None = None) -> tuple[Any, Any, Any, Array]:
        """The blocks of B, dR/dq_{k-1}, dR/dq_k, each (agent (AGENTS, DIM, DIM), edge (EDGES, 4, DIM,
        DIM) or None where the matrix has no edge blocks), and q_{k+1}: <name>_jacobian_blocks
        (``t`` of q_k)."""
        a, b = self._state(q_prev, "q_prev"), self._state(q, "q")
        up, uc = self._u(u_prev, "u_prev"), self._u(u, "u")
        self._at(t, "jacobian_blocks")
        s, n, m = self.AGENTS, self.DIM, self.EDGES
        q_next = np.empty((s, n))
        parts = [(np.empty((s, n, n)), np.empty((max(m, 1), 4, n, n))) for _ in range(3)]
        ptrs = [self._ptr(x) for pair in parts for x in pair]
        st = self._need(self._jacobian_blocks, "jacobian_blocks")(*self._pre, self._ptr(a), self._ptr(b),
                                                                  self._uptr(up), self._uptr(uc), self._ptr(q_next),
                                                                  *ptrs)
        self._status(st, -1, "jacobian_blocks")
        mask = int(self._facts["jacobian_edge_blocks"] or 0)
        out = tuple((ag, ed[:m] if (mask >> k) & 1 and m else None) for k, (ag, ed) in enumerate(parts))
        return out[0], out[1], out[2], q_next

    def agent_step(self, i: int, q_prev_i: ArrayLike, q_i: ArrayLike, q_prev_nb: ArrayLike, q_nb: ArrayLike,
                   u_prev_i: ArrayLike | None = None, u_i: ArrayLike | None = None, *,
                   t: float | None = None) -> tuple[Array, ...]:
        """Agent i's own step (explicit-local schemes): (q_{k+1,i} (DIM,), dq_{k+1,i}/dq_{k-1,i},
        dq_{k+1,i}/dq_{k,i} (DIM, DIM), and per neighbour (in NEIGHBOURS[i]'s order) the blocks
        dq_{k+1,i}/dq_{k-1,j}, dq_{k+1,i}/dq_{k,j} (k, DIM, DIM)): <name>_agent_step."""
        fn = self._need(self._agent_step, "agent_step")
        assert self.NEIGHBOURS is not None
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < self.AGENTS:
            raise ValueError(f"{self.NAME}: agent_step: i must be an agent index 0..{self.AGENTS - 1}, got {i!r}")
        i = int(i)
        k, n = len(self.NEIGHBOURS[i]), self.DIM
        arrays = []
        for what, x, shape in (("q_prev_i", q_prev_i, (n,)), ("q_i", q_i, (n,)), ("q_prev_nb", q_prev_nb, (k, n)),
                               ("q_nb", q_nb, (k, n))):
            arr = np.ascontiguousarray(x, dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"{what} must have shape {shape} (agent {i} has {k} neighbours), got {arr.shape}")
            arrays.append(arr)
        inputs: list[Array | None] = []
        for what, given in (("u_prev_i", u_prev_i), ("u_i", u_i)):
            if given is not None and self.CONTROL is None:
                raise TypeError(f"{self.NAME}: {what} given but this stepper has no control inputs")
            one = None if given is None else np.ascontiguousarray(given, dtype=np.float64)
            if one is not None and one.shape != (n,):
                raise ValueError(f"{what} must have shape ({n},), got {one.shape}")
            inputs.append(one)
        outs = [np.empty(n), np.empty((n, n)), np.empty((n, n)), np.empty((max(k, 1), n, n)),
                np.empty((max(k, 1), n, n))]
        self._at(t, "agent_step")
        st = fn(*self._pre, i, *map(self._ptr, arrays), *map(self._uptr, inputs), *map(self._ptr, outs))
        self._status(st, -1, "agent_step")
        return outs[0], outs[1], outs[2], outs[3][:k], outs[4][:k]

    def residual(self, q_prev: ArrayLike, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The forced DEL residual per agent, shape (AGENTS, DIM) (``t`` of q_k)."""
        a, b, c = self._state(q_prev, "q_prev"), self._state(q, "q"), self._state(q_next, "q_next")
        self._at(t, "residual")
        return self._call(self._residual, "residual", np.empty((self.AGENTS, self.DIM)), a, b, c)

    def energy(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """Discrete energy per agent (the spec's definition), shape (AGENTS,) (``t`` of q; None: 0.0)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        self._at(t, "energy", required=False)
        return self._call(self._energy, "energy", np.empty(self.AGENTS), a, b)

    def energy_discrete(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """Discrete energy per agent (docs/math.md section 5), shape (AGENTS,) (``t`` of q; None: 0.0)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        self._at(t, "energy_discrete", required=False)
        return self._call(self._energy_discrete, "energy", np.empty(self.AGENTS), a, b)

    def energy_paper(self, q: ArrayLike, q_next: ArrayLike, *, t: float | None = None) -> Array:
        """The paper's printed discrete energy per agent, shape (AGENTS,) (``t`` of q; None: 0.0)."""
        a, b = self._state(q, "q"), self._state(q_next, "q_next")
        self._at(t, "energy_paper", required=False)
        return self._call(self._energy_paper, "energy", np.empty(self.AGENTS), a, b)


C_SYMBOLS = (*RUNTIME_SYMBOLS, "residual", "energy_discrete", "energy_paper")
"""Every function of the generated C the wrapper calls (checked after dlopen); a stepper
with a work struct also exports :data:`WORK_SYMBOLS`, one with run-time parameters
:data:`PARAMS_SYMBOLS`."""
WORK_SYMBOLS = ("init_default",)
PARAMS_SYMBOLS = ("init", "default_params", "simulate_batch_params")
TIME_SYMBOLS = ("set_time",)


def stepper_symbols(facts: dict[str, Any]) -> tuple[str, ...]:
    """Every function the wrapper calls in the library of a header with these ``facts``."""
    return (C_SYMBOLS + (WORK_SYMBOLS if facts["has_work"] else ()) + (PARAMS_SYMBOLS if facts["params"] else ())
            + (TIME_SYMBOLS if facts.get("time_dependent") else ()))


def load_c(folder: str | Path, manifest: dict[str, Any]) -> CStepper:
    """Compile (or reuse from the cache) the C stepper in ``folder``, load it and wrap it.

    The library is proven to be this stepper built from these sources, exporting every
    function the wrapper uses (:func:`.compile.load_library`).
    """
    name = str(manifest["name"])
    # The sizes come from the header the library was compiled with, never from what
    # manifest.json says about them: the protocol then refuses a manifest that lies.
    facts = header_facts(Path(folder) / f"{name}.h", name)
    return CStepper(load_library(Path(folder), name, stepper_symbols(facts)), name, facts)


_KINDS = ("agent", "edge", "step")
_BOUNDS = ("positive", "nonnegative", "finite")


def header_facts(header: Path, name: str) -> dict[str, Any]:
    """``AGENTS, DIM, EDGES, STEP, SCHEME, ORDER, START, ENERGY`` and the work-struct facts
    ``HAS_WORK, WORK_BYTES, PARAMS, PARAMS_SIZE`` as ``#define``d in the stepper's header;
    ``params`` is a tuple of (name, kind, bound); ``sweep_lanes`` and ``sweep_scratch`` the
    sweep kernel's ``SWEEP_LANES`` and ``SWEEP_SCRATCH_DOUBLES`` (None without one); ``control``
    (``CONTROL``, "" without inputs), ``jacobian_params_columns``, ``jacobian_edge_blocks`` and
    ``agent_step`` the derivatives' (None in a header from before them); ``time_dependent`` and
    ``leaders`` (the count) those of docs/math.md section 11 (None: an autonomous stepper without
    prescribed agents, whose header does not define them); ``composition``, ``stages`` and
    ``base_order`` a composed stepper's (docs/math.md section 12; None otherwise, and
    ``composition`` None for ``COMPOSITION ""``); ``galerkin`` and ``galerkin_degree`` a Galerkin
    stepper's (docs/math.md section 13; None otherwise), whose ``dimension`` is the nodes'."""
    import re

    text = header.read_text(encoding="utf-8")
    up = name.upper()
    facts: dict[str, Any] = {}
    for key, field, cast in (("AGENTS", "agents", int), ("DIM", "dimension", int), ("EDGES", "edges", int),
                             ("STEP", "step", float), ("ORDER", "order", int), ("HAS_WORK", "has_work", int),
                             ("WORK_BYTES", "work_bytes", int), ("PARAMS_SIZE", "params_size", int)):
        m = re.search(rf"(?m)^#define {up}_{key} (\S+)$", text)
        if m is None:
            raise VigenError(f"{header}: no {up}_{key}; rebuild the folder")
        facts[field] = cast(m.group(1))
    for key, field in (("SCHEME", "scheme"), ("START", "start"), ("ENERGY", "energy")):
        m = re.search(rf'(?m)^#define {up}_{key} "([a-z-]+)"$', text)
        if m is None:
            raise VigenError(f"{header}: no {up}_{key}; rebuild the folder")
        facts[field] = m.group(1)
    m = re.search(rf'(?m)^#define {up}_PARAMS "([A-Za-z0-9_: ]*)"$', text)
    if m is None:
        raise VigenError(f"{header}: no {up}_PARAMS; rebuild the folder")
    params = []
    for item in m.group(1).split():
        parts = tuple(item.split(":"))
        if len(parts) != 3 or parts[1] not in _KINDS or parts[2] not in _BOUNDS:
            raise VigenError(f"{header}: {up}_PARAMS has a malformed entry {item!r}; rebuild the folder")
        params.append(parts)
    facts["params"] = tuple(params)
    m = re.search(rf'(?m)^#define {up}_CONTROL "([a-z]*)"$', text)
    facts["control"] = m.group(1) if m else ""
    # A composed stepper's (docs/math.md section 12); None in a plain stepper's header.
    m = re.search(rf'(?m)^#define {up}_COMPOSITION "([a-z0-9-]+)"$', text)
    facts["composition"] = m.group(1) if m else None
    # A Galerkin stepper's (docs/math.md section 13).
    m = re.search(rf'(?m)^#define {up}_GALERKIN "([a-z]+)"$', text)
    facts["galerkin"] = m.group(1) if m else None
    for key, field in (("SWEEP_LANES", "sweep_lanes"), ("SWEEP_SCRATCH_DOUBLES", "sweep_scratch"),
                       ("JACOBIAN_PARAMS_COLUMNS", "jacobian_params_columns"),
                       ("JACOBIAN_EDGE_BLOCKS", "jacobian_edge_blocks"), ("AGENT_STEP", "agent_step"),
                       ("DERIVATIVES", "derivatives"), ("TIME_DEPENDENT", "time_dependent"), ("LEADERS", "leaders"),
                       ("STAGES", "stages"), ("BASE_ORDER", "base_order"), ("GALERKIN_DEGREE", "galerkin_degree")):
        # The sweep kernel's sizes (contract section 4.6); absent in a header without one.
        m = re.search(rf"(?m)^#define {up}_{key} (\d+)", text)
        facts[field] = int(m.group(1)) if m else None
    size = sum({"agent": facts["agents"], "edge": facts["edges"], "step": 1}[k] for _, k, _ in params)
    if facts["time_dependent"] and not facts["has_work"]:
        raise VigenError(f"{header}: {up}_TIME_DEPENDENT without a work struct; rebuild the folder")
    if size != facts["params_size"] or (params and not facts["has_work"]) or (facts["has_work"]
                                                                           and facts["work_bytes"] <= 0):
        raise VigenError(f"{header}: {up}_PARAMS, {up}_PARAMS_SIZE and {up}_WORK_BYTES disagree; rebuild the folder")
    return facts
