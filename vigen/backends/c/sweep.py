"""The generated C sweep (``<name>_sweep``, docs/contract.md section 4.6) from Python.

:func:`sweep_library` compiles a stepper's ``<name>.c`` with :data:`SWEEP_FLAGS` (OpenMP,
the machine's vector unit, and no floating-point contraction, so every lane does the
operations of ``<name>_step`` and the numbers are the same as the embedded library's)
into the compile cache, and :class:`SweepKernel` calls it on numpy arrays.
"""

from __future__ import annotations

import ctypes
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...errors import VigenError
from .compile import BAD_ARGUMENT, OK, load_library
from .runtime import CStepper, header_facts, stepper_symbols

_WIDE = ("-mprefer-vector-width=512",) if platform.machine().lower() in ("x86_64", "amd64") else ()
"""On x86-64, 512-bit vectors where the machine has them (gcc prefers 256 even there; 512 was
25% faster for the triangle on AVX-512, benchmarks/bench_sweep.py); harmless elsewhere."""

OPENMP_FLAGS = ("-O3", "-march=native", *_WIDE, "-fopenmp", "-ffp-contract=off", "-fno-math-errno")
"""The sweep library's flags: ``-ffp-contract=off`` keeps a * b + c two roundings, as in the
embedded library (``-std=c99`` implies it there), so lanes and ``<name>_step`` agree to the bit."""

SERIAL_FLAGS = ("-O3", "-march=native", *_WIDE, "-ffp-contract=off", "-fno-math-errno")
"""The flags without OpenMP, for a compiler that has none (one thread)."""

OUTCOMES = ("target", "elsewhere", "diverged", "unsettled", "failed")
"""The outcome codes of ``<NAME>_SWEEP_TARGET`` .. ``<NAME>_SWEEP_FAILED``, in code order."""

_DP = ctypes.POINTER(ctypes.c_double)
_LP = ctypes.POINTER(ctypes.c_long)
_IP = ctypes.POINTER(ctypes.c_int)


class SweepOptions(ctypes.Structure):
    """``<name>_sweep_options`` (the header's field order; longs, then doubles)."""

    _fields_ = [("steps", ctypes.c_long), ("check_every", ctypes.c_long), ("early_exit", ctypes.c_long),
                ("threads", ctypes.c_long), ("shape_tol", ctypes.c_double), ("speed_tol", ctypes.c_double),
                ("bound", ctypes.c_double)]


@dataclass(frozen=True)
class SweepResult:
    """What ``<name>_sweep`` wrote for ``count`` runs: states (count, s, n), the rest (count,)."""

    q_final: NDArray[np.float64]
    v_final: NDArray[np.float64]
    steps_run: NDArray[np.int64]
    outcome: NDArray[np.int8]


class SweepKernel:
    """``<name>_sweep`` of one compiled library, with the stepper's default work struct.

    For a time-dependent stepper (``stepper.TIME_DEPENDENT``) every run starts at t = 0 and the
    kernel runs one at a time (``lanes`` 1), each run with a private copy of the work."""

    def __init__(self, lib: ctypes.CDLL, name: str, facts: dict[str, Any], lanes: int, scratch: int,
                 openmp: bool) -> None:
        self.stepper = CStepper(lib, name, facts)
        self.name = name
        self.lanes = lanes
        self.scratch_doubles = scratch
        self.openmp = openmp
        self._fn = getattr(lib, f"{name}_sweep")
        w = [ctypes.c_void_p] if self.stepper.HAS_WORK else []
        self._fn.argtypes = [*w, ctypes.POINTER(SweepOptions), ctypes.c_long, _DP, _DP, _DP, _DP, ctypes.c_long,
                             _DP, _DP, _LP, _IP, _DP]
        self._fn.restype = ctypes.c_int

    def run(self, q0s: NDArray[np.float64], v0s: NDArray[np.float64], params: NDArray[np.float64] | None,
            targets: NDArray[np.float64], target_stride: int, *, steps: int, check_every: int, early_exit: bool,
            threads: int, shape_tol: float, speed_tol: float, bound: float,
            out: dict[str, NDArray[Any]] | None = None) -> SweepResult:
        """Run ``len(q0s)`` samples (arrays already validated: C-contiguous float64 of the
        right shapes; ``params`` (count, PARAMS_SIZE) or None; ``targets`` (count or 1, E)).

        ``out`` may hold C-contiguous ``q_final``, ``v_final`` (float64) and ``steps_run``
        (int64) arrays of the right shapes to write into (the sweep's own arrays: no copy)."""
        count = int(q0s.shape[0])
        st = self.stepper
        shape = (count, st.AGENTS, st.DIM)
        out = out or {}
        long_type = np.int64 if ctypes.sizeof(ctypes.c_long) == 8 else np.int32

        def buffer(key: str, shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
            """``out[key]`` where it fits what C writes, else a new array."""
            a = out.get(key)
            fits = a is not None and a.shape == shape and a.dtype == dtype and a.flags.c_contiguous
            return a if fits else np.empty(shape, dtype=dtype)  # type: ignore[return-value]

        q_final = buffer("q_final", shape, np.float64)
        v_final = buffer("v_final", shape, np.float64)
        steps_run = buffer("steps_run", (count,), long_type)
        outcome = np.empty(count, dtype=np.intc)
        nthreads = max(1, int(threads)) if self.openmp else 1
        scratch = np.empty(max(1, nthreads * self.scratch_doubles))
        opt = SweepOptions(int(steps), int(check_every), int(bool(early_exit)), nthreads, float(shape_tol),
                           float(speed_tol), float(bound))
        ptr = CStepper._ptr
        pre = list(st._pre)
        status = self._fn(*pre, ctypes.byref(opt), count, ptr(q0s), ptr(v0s),
                          ptr(params) if params is not None else None, ptr(targets), int(target_stride),
                          ptr(q_final), ptr(v_final), steps_run.ctypes.data_as(_LP), outcome.ctypes.data_as(_IP),
                          ptr(scratch))
        if status == BAD_ARGUMENT:
            raise ValueError(f"{self.name}_sweep refused its arguments (BAD_ARGUMENT): options out of range")
        if status != OK:
            raise VigenError(f"{self.name}_sweep returned status {status}")
        return SweepResult(q_final, v_final, steps_run.astype(np.int64, copy=False), outcome.astype(np.int8))


SWEEP_SYMBOLS = ("sweep",)


def sweep_kernel(folder: Path, name: str, flags: tuple[str, ...] = ()) -> SweepKernel:
    """The sweep kernel of the C stepper in ``folder``, compiled with ``flags`` added to the
    embedded library's (none: the embedded library itself, one thread)."""
    facts = header_facts(folder / f"{name}.h", name)
    if facts.get("galerkin"):
        raise VigenError(f"{name}: a Galerkin stepper (docs/math.md section 13) has no sweep kernel; sweep a spec "
                         "whose lagrangian is a quadrature rule")
    if facts["sweep_lanes"] is None or facts["sweep_scratch"] is None:
        raise VigenError(f"{folder / (name + '.h')}: no {name.upper()}_SWEEP_LANES; rebuild the stepper")
    lib = load_library(folder, name, stepper_symbols(facts) + SWEEP_SYMBOLS, extra_flags=flags)
    return SweepKernel(lib, name, facts, int(facts["sweep_lanes"]), int(facts["sweep_scratch"]),
                       openmp="-fopenmp" in flags)


def sweep_library(folder: Path, name: str) -> SweepKernel:
    """The sweep kernel of the C stepper in ``folder``, compiled with OpenMP where the
    compiler has it (otherwise :data:`SERIAL_FLAGS`, one thread)."""
    try:
        return sweep_kernel(folder, name, OPENMP_FLAGS)
    except VigenError as exc:
        if "fopenmp" not in str(exc) and "omp" not in str(exc):
            raise
        return sweep_kernel(folder, name, SERIAL_FLAGS)
