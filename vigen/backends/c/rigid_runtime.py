"""Run a compiled rigid C stepper (``templates/c/rigid.c.jinja``) from Python through ctypes.

:class:`CRigidStepper` has the API of the generated Python module of a rigid formation
(``templates/python/rigid.py.jinja``): the constants, ``State``, ``start``, ``step``, ``trajectory``,
``simulate``, ``momentum``, ``angular_momentum``, ``energy``, ``orthogonality_error`` and the
quaternion conversions, with the same input checks and the same messages. The numbers are the C
library's; inputs are checked and converted here (quaternions to matrices, the module's formulas).
Calls into one process's rigid libraries are serialized by a lock: a large stepper keeps its work
arrays in static storage, and every one keeps its failure record there.
"""

from __future__ import annotations

import ctypes
import math
import re
import threading
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...errors import StepFailure, VigenError
from ...rigid_inputs import RigidInputs
from .compile import BAD_ARGUMENT, NONFINITE, NOT_CONVERGED, OK, load_library

Array = NDArray[np.float64]
_DP = ctypes.POINTER(ctypes.c_double)
_IP = ctypes.POINTER(ctypes.c_int)
_LP = ctypes.POINTER(ctypes.c_long)
_LONG_MAX = 2 ** (8 * ctypes.sizeof(ctypes.c_long) - 1) - 1

SYMBOLS = ("start", "step", "simulate", "energy", "momentum", "last_failure", "masses", "inertia", "edge_list")
"""What a rigid C library exports (suffixes of ``<name>_``), checked when it is loaded."""

FAILED_NONE, FAILED_CAYLEY, FAILED_ANGLE, FAILED_POSITIONS, FAILED_TORQUE, FAILED_STATE, FAILED_INPUT = range(7)
"""``<NAME>_FAILED_*`` of the header: what ``<name>_last_failure`` says failed."""

_LOCK = threading.RLock()


class State(NamedTuple):
    """One state of the integrator at time ``t``: positions ``q`` and momenta ``p``
    (AGENTS, DIM); attitudes ``R`` (AGENTS, 3, 3) in 3-D, angles (AGENTS,) in 2-D; body angular
    momenta ``Pi = J Omega`` (AGENTS, 3) in 3-D, (AGENTS,) in 2-D (the generated module's fields;
    a trajectory stacks them with a leading axis)."""

    t: Any
    q: Any
    p: Any
    R: Any
    Pi: Any


RigidState = State


def header_facts(header: Path, name: str) -> dict[str, Any]:
    """The ``#define``\\ s of a rigid stepper's header: sizes, step, Newton settings and flags."""
    try:
        text = header.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise VigenError(f"{header}: cannot read the header of the rigid C stepper ({exc}); was the folder built "
                         "with the C backend?") from None
    up = re.escape(name.upper())
    facts: dict[str, Any] = {}
    for key, cast in (("AGENTS", int), ("DIM", int), ("ROT", int), ("MOM", int), ("STEP", float), ("EDGES", int),
                      ("RIGID", int), ("ORDER", int), ("NEWTON_TOLERANCE", float), ("NEWTON_MAX_ITERATIONS", int),
                      ("VELOCITY_FORCES", int), ("IMPLICIT_TORQUE", int), ("TIME_DEPENDENT", int),
                      ("STATIC_WORK", int)):
        m = re.search(rf"(?m)^#define {up}_{key} (\S+)", text)
        if m is None:
            raise VigenError(f"{header}: no {up}_{key}; is this a rigid C stepper? rebuild the folder")
        try:
            facts[key] = cast(m.group(1))
        except ValueError:
            raise VigenError(f"{header}: {up}_{key} is {m.group(1)!r}; rebuild the folder") from None
    if facts["RIGID"] != 1 or facts["DIM"] not in (2, 3) or facts["AGENTS"] < 1 or facts["EDGES"] < 0 or (
            (facts["ROT"], facts["MOM"]) != ((9, 3) if facts["DIM"] == 3 else (1, 1))):
        raise VigenError(f"{header}: not the header of a rigid C stepper (RIGID, DIM, ROT, MOM); rebuild the folder")
    return facts


class CRigidStepper(RigidInputs):
    """ctypes wrapper of one compiled rigid stepper with the API of the generated Python module."""

    SCHEME = "implicit"
    ORDER = 2
    RIGID = True
    State = RigidState

    def __init__(self, lib: ctypes.CDLL, name: str, facts: dict[str, Any]) -> None:
        """``facts`` are the header's (:func:`header_facts`), ``lib`` the library compiled with it."""
        self._lib = lib
        self.NAME = name
        self.AGENTS = s = int(facts["AGENTS"])
        self.DIM = int(facts["DIM"])
        self.ROT = int(facts["ROT"])
        self.MOM = int(facts["MOM"])
        self.STEP = float(facts["STEP"])
        self.EDGES = int(facts["EDGES"])
        self.ORDER = int(facts["ORDER"])
        self.NEWTON_TOLERANCE = float(facts["NEWTON_TOLERANCE"])
        self.NEWTON_MAX_ITERATIONS = int(facts["NEWTON_MAX_ITERATIONS"])
        self.VELOCITY_FORCES = bool(facts["VELOCITY_FORCES"])
        self.IMPLICIT_TORQUE = bool(facts["IMPLICIT_TORQUE"])
        self.TIME_DEPENDENT = bool(facts["TIME_DEPENDENT"])
        self.MASSES = np.array((ctypes.c_double * s).in_dll(lib, f"{name}_masses")[:], dtype=np.float64)
        self.INERTIA = np.array((ctypes.c_double * (s * self.MOM)).in_dll(lib, f"{name}_inertia")[:],
                                dtype=np.float64).reshape(s, self.MOM)
        pairs = (ctypes.c_int * max(2 * self.EDGES, 2)).in_dll(lib, f"{name}_edge_list")[:2 * self.EDGES]
        edges = np.array(pairs, dtype=np.int64).reshape(self.EDGES, 2)
        self.EDGE_I, self.EDGE_J = edges[:, 0].copy(), edges[:, 1].copy()
        f = self._fn
        self._start = f("start", [_DP] * 8)
        self._step = f("step", [ctypes.c_double] + [_DP] * 8)
        self._simulate = f("simulate", [ctypes.c_long, ctypes.c_double] + [_DP] * 8)
        self._energy = f("energy", [_DP] * 4, ctypes.c_double)
        self._momentum = f("momentum", [_DP] * 6, None)
        self._last_failure = f("last_failure", [_LP, _IP, _DP])

    @classmethod
    def from_files(cls, folder: str | Path, name: str, extra_flags: tuple[str, ...] = ()) -> CRigidStepper:
        """Compile (or reuse from the cache) ``<name>.c`` of ``folder`` and wrap it; the sizes come
        from ``<name>.h``, the header the library is compiled with."""
        folder = Path(folder)
        facts = header_facts(folder / f"{name}.h", name)
        lib = load_library(folder, name, SYMBOLS, tuple(extra_flags))
        return cls(lib, name, facts)

    @property
    def library(self) -> ctypes.CDLL:
        return self._lib

    def _fn(self, suffix: str, argtypes: list[Any], restype: Any = ctypes.c_int) -> Any:
        fn = getattr(self._lib, f"{self.NAME}_{suffix}")
        fn.argtypes = argtypes
        fn.restype = restype
        return fn

    @staticmethod
    def _ptr(a: Array | None) -> Any:
        return None if a is None else a.ctypes.data_as(_DP)

    # ------------------------------------------------------------------ inputs, as the module checks them

    def _initial(self, q0: ArrayLike, v0: ArrayLike, attitudes: ArrayLike | None,
                 angular_velocities: ArrayLike | None) -> tuple[Array, Array, Array, Array | None]:
        s, n = self.AGENTS, self.DIM
        q = self._array(q0, (s, n), "q0")
        v = self._array(v0, (s, n), "v0")
        W = (None if angular_velocities is None
             else self._array(angular_velocities, (s, self.MOM), "angular_velocities"))
        return q, v, self._attitudes(attitudes), W

    def _shapes(self, count: int | None = None) -> tuple[tuple[int, ...], ...]:
        """Shapes of q, p, R, Pi as the library writes them (with a leading ``count``)."""
        s, n = self.AGENTS, self.DIM
        lead = () if count is None else (count,)
        R = (s, 3, 3) if n == 3 else (s,)
        Pi = (s, 3) if n == 3 else (s,)
        return (lead + (s, n), lead + (s, n), lead + R, lead + Pi)

    # ------------------------------------------------------------------ failures

    def _failure(self, status: int, what: str) -> Exception:
        """The error of a nonzero status, from the library's failure record (call under the lock)."""
        step, agent, value = ctypes.c_long(0), ctypes.c_int(0), ctypes.c_double(0.0)
        kind = int(self._last_failure(ctypes.byref(step), ctypes.byref(agent), ctypes.byref(value)))
        k, i, x, it = int(step.value), int(agent.value), float(value.value), self.NEWTON_MAX_ITERATIONS
        nm = self.NAME
        at = f"at step {k}" if k >= 0 else "in step()"
        nxt = k + 1 if k >= 0 else -1  # StepFailure.step: the state that could not be computed
        if status == BAD_ARGUMENT or kind == FAILED_INPUT:
            return ValueError(f"{nm}: {nm}_{what} refused its input (a non-finite number, steps < 0 or attitudes "
                              "that are not rotations)")
        if status == NOT_CONVERGED and kind == FAILED_CAYLEY:
            return StepFailure(f"{nm}: the attitude step (Cayley Newton) of agent {i} did not converge in {it} "
                               f"iterations {at} (|h Pi + h^2/2 M| = {x:.3e}); take a smaller step", step=nxt,
                               iterations=it)
        if status == NOT_CONVERGED and kind == FAILED_ANGLE:
            return StepFailure(f"{nm}: the attitude step of agent {i} has no solution {at}: "
                               f"|h pi + h^2/2 M| / J = {x:.3e} >= 1; take a smaller step", step=nxt)
        if status == NOT_CONVERGED and kind == FAILED_POSITIONS:
            return StepFailure(f"{nm}: the position step's Newton solve did not converge in {it} iterations "
                               f"{at} (residual {x:.3e}); raise discretization.newton.max_iterations or take a "
                               "smaller step", step=nxt, iterations=it, residual=x)
        if status == NOT_CONVERGED and kind == FAILED_TORQUE:
            return StepFailure(f"{nm}: the end torque's Newton solve did not converge in {it} iterations {at} "
                               f"(residual {x:.3e})", step=nxt, iterations=it, residual=x)
        if status == NONFINITE:
            return StepFailure(f"{nm}: non-finite state {at}", step=k)
        return StepFailure(f"{nm}: {nm}_{what} returned status {status} (failure record {kind})", step=k)

    # ------------------------------------------------------------------ the module's API

    def start(self, q0: ArrayLike, v0: ArrayLike, attitudes: ArrayLike | None = None,
              angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> RigidState:
        """The initial state: ``p_0 = m v_0``, ``Pi_0 = J Omega_0`` (body frame), ``R_0`` from matrices
        or unit quaternions ``[w, x, y, z]`` (angles in 2-D); None: the identity and zero."""
        q, v, R, W = self._initial(q0, v0, attitudes, angular_velocities)
        out = [np.empty(shape) for shape in self._shapes()]
        with _LOCK:
            st = self._start(self._ptr(q), self._ptr(v), self._ptr(R), self._ptr(W), *map(self._ptr, out))
            if st != OK:
                raise self._failure(st, "start")
        return RigidState(float(t0), *out)

    def step(self, state: Any) -> RigidState:
        """The state one step ``STEP`` later: a ``State(t, q, p, R, Pi)``."""
        if not isinstance(state, tuple) or len(state) != 5:
            state = RigidState(*state)
        s, n, mom = self.AGENTS, self.DIM, self.MOM
        t = float(state[0])
        q = self._array(state[1], (s, n), "q")
        p = self._array(state[2], (s, n), "p")
        R = self._array(state[3], (s, 3, 3) if n == 3 else (s, 1), "R")
        if n == 3:
            R = self._rotations(R)
        Pi = self._array(state[4], (s, mom), "Pi")
        if not math.isfinite(t):
            raise ValueError(f"{self.NAME}: t is not finite")
        out = [np.empty(shape) for shape in self._shapes()]
        with _LOCK:
            st = self._step(t, self._ptr(q), self._ptr(p), self._ptr(R), self._ptr(Pi), *map(self._ptr, out))
            if st != OK:
                raise self._failure(st, "step")
        return RigidState(t + self.STEP, *out)

    def trajectory(self, q0: ArrayLike, v0: ArrayLike, steps: int, attitudes: ArrayLike | None = None,
                   angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> RigidState:
        """Every state ``k = 0..steps``, stacked: a ``State`` of arrays with a leading axis ``steps + 1``."""
        steps = self._steps(steps)
        t0 = float(t0)
        if not math.isfinite(t0):
            raise ValueError(f"{self.NAME}: t0 is not finite")
        q, v, R, W = self._initial(q0, v0, attitudes, angular_velocities)
        out = [np.empty(shape) for shape in self._shapes(steps + 1)]
        with _LOCK:
            st = self._simulate(steps, t0, self._ptr(q), self._ptr(v), self._ptr(R), self._ptr(W),
                                *map(self._ptr, out))
            if st != OK:
                raise self._failure(st, "simulate")
        times = np.empty(steps + 1)
        t = t0
        for k in range(steps + 1):  # t_{k+1} = t_k + h, as the module and the library accumulate it
            times[k] = t
            t = t + self.STEP
        return RigidState(times, *out)

    def simulate(self, q0: ArrayLike, v0: ArrayLike, steps: int, attitudes: ArrayLike | None = None,
                 angular_velocities: ArrayLike | None = None, t0: float = 0.0) -> tuple[Array, Array]:
        """``(positions, attitudes)``: positions (steps + 1, AGENTS, DIM); attitudes (steps + 1, AGENTS, 3, 3)
        rotation matrices in 3-D, angles (steps + 1, AGENTS) in 2-D."""
        tr = self.trajectory(q0, v0, steps, attitudes, angular_velocities, t0)
        return tr.q, tr.R

    def _rows(self, state: Any) -> tuple[bool, list[Array]]:
        """``(q, p, R, Pi)`` contiguous with a leading batch axis, as (B, AGENTS, ...)."""
        s, n = self.AGENTS, self.DIM
        q = np.asarray(state[1], dtype=np.float64)
        single = q.ndim == 2
        shape_R = (s, 3, 3) if n == 3 else (s,)
        shape_Pi = (s, 3) if n == 3 else (s,)
        parts = [np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape((-1,) + sh))
                 for x, sh in ((state[1], (s, n)), (state[2], (s, n)), (state[3], shape_R), (state[4], shape_Pi))]
        if len({a.shape[0] for a in parts}) != 1:
            raise ValueError(f"{self.NAME}: q, p, R and Pi hold different numbers of states")
        return single, parts

    def _momenta(self, state: Any) -> tuple[bool, Array, Array]:
        single, (q, p, R, Pi) = self._rows(state)
        count = q.shape[0]
        lin = np.empty((count, self.DIM))
        ang = np.empty((count, 3 if self.DIM == 3 else 1))
        for b in range(count):
            self._momentum(self._ptr(q[b]), self._ptr(p[b]), self._ptr(R[b]), self._ptr(Pi[b]),
                           self._ptr(lin[b]), self._ptr(ang[b]))
        return single, lin, ang

    def momentum(self, state: Any) -> Array:
        """Total linear momentum ``sum_i p_i`` (DIM,); with a leading time axis, one row per state."""
        single, lin, _ = self._momenta(state)
        return lin[0] if single else lin

    def angular_momentum(self, state: Any) -> Array:
        """Total spatial angular momentum: 3-D ``sum_i (q_i x p_i + R_i Pi_i)`` (3,); 2-D the scalar
        ``sum_i (q_i x p_i) + pi_i`` as (1,); with a leading time axis, one row per state."""
        single, _, ang = self._momenta(state)
        return ang[0] if single else ang

    def energy(self, state: Any) -> Any:
        """``sum |p_i|^2/(2 m_i) + sum 1/2 Omega_i . J_i Omega_i + sum_e (V_e + U_e)``; a float, or one
        per state with a leading time axis."""
        single, (q, p, R, Pi) = self._rows(state)
        out = np.array([float(self._energy(self._ptr(q[b]), self._ptr(p[b]), self._ptr(R[b]), self._ptr(Pi[b])))
                        for b in range(q.shape[0])])
        return float(out[0]) if single else out

