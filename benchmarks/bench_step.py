"""Nanoseconds per step on the paper's triangle: generated C against a hand-written C loop.

Run from the repository top:

    PYTHONPATH=. python benchmarks/bench_step.py [--steps 1000000] [--repeats 7]

Measured in one process: the generated ``paper_triangle_simulate`` and
``benchmarks/handwritten_triangle.c`` (both compiled with the C backend's flags,
``-O2 -fPIC -shared -std=c99``, called once for ``--steps`` steps through ctypes), the
generated Python module, the numpy reference ``vigen.reference.vi_trapezoidal``, and
SciPy ``solve_ivp`` RK45 / DOP853 (rtol = atol = 1e-9) over the same horizon, reported
per step of h. Best of ``--repeats``; ratios against the hand-written C.
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from vigen import reference as ref
from vigen.backends.c.compile import FLAGS, compiler, shared_library
from vigen.build import build
from vigen.runtime import load

ROOT = Path(__file__).resolve().parent.parent
_DP = ctypes.POINTER(ctypes.c_double)


def best(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000, help="steps of the C runs")
    ap.add_argument("--py-steps", type=int, default=2000, help="steps of the Python runs (T = 10)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="vigen-bench-"))
    try:
        build(ROOT / "examples" / "paper_triangle.yaml", work)
        folder = work / "paper_triangle"
        gen = ctypes.CDLL(str(shared_library(folder, "paper_triangle")))
        hw_so = work / "handwritten.so"
        subprocess.run([*compiler(), *FLAGS, "-o", str(hw_so), str(ROOT / "benchmarks" / "handwritten_triangle.c"),
                        "-lm"], check=True)
        hw = ctypes.CDLL(str(hw_so))
        gen.paper_triangle_simulate.argtypes = [_DP, _DP, ctypes.c_long, _DP]
        gen.paper_triangle_simulate.restype = ctypes.c_int
        hw.handwritten_triangle_simulate.argtypes = [_DP, _DP, ctypes.c_long, ctypes.c_double, _DP]
        hw.handwritten_triangle_simulate.restype = ctypes.c_int

        formation, q0, v0 = ref.paper_triangle()
        h = 0.005
        q0 = np.ascontiguousarray(q0, dtype=np.float64)
        v0 = np.ascontiguousarray(v0, dtype=np.float64)
        n = args.steps
        traj_g = np.empty((n + 1, 3, 2))
        traj_h = np.empty((n + 1, 3, 2))
        p = lambda a: a.ctypes.data_as(_DP)  # noqa: E731

        def run_gen() -> None:
            if gen.paper_triangle_simulate(p(q0), p(v0), n, p(traj_g)) != 0:
                raise RuntimeError("generated C failed")

        def run_hw() -> None:
            hw.handwritten_triangle_simulate(p(q0), p(v0), n, h, p(traj_h))

        run_gen()
        run_hw()
        agree = float(np.max(np.abs(traj_g[:2001] - traj_h[:2001])))
        rows: list[tuple[str, float]] = []
        rows.append(("hand-written C", best(run_hw, args.repeats) / n))
        rows.append(("generated C (paper_triangle_simulate)", best(run_gen, args.repeats) / n))

        m = args.py_steps
        py = load(folder)
        rows.append(("generated Python module", best(lambda: py.simulate(q0, v0, m), max(2, args.repeats // 3)) / m))
        rows.append(("numpy reference vi_trapezoidal",
                     best(lambda: ref.vi_trapezoidal(formation, h, q0, v0, m), max(2, args.repeats // 3)) / m))
        y0 = np.concatenate([q0.ravel(), v0.ravel()])
        for method in ("RK45", "DOP853"):
            def ivp(method: str = method) -> None:
                solve_ivp(lambda t, y: ref.rhs(formation, t, y), (0.0, m * h), y0, method=method,
                          rtol=1e-9, atol=1e-9)
            rows.append((f"scipy solve_ivp {method} (rtol=atol=1e-9), per h", best(ivp, 2) / m))

        base = rows[0][1]
        print(f"paper triangle, h = {h}; C: {n} steps per call, Python: {m} steps; best of {args.repeats}")
        print(f"generated C vs hand-written C, max |diff| over the first 2000 steps: {agree:.2e}")
        print(f"{'implementation':<52} {'ns/step':>12} {'ratio':>10}")
        for label, sec in rows:
            print(f"{label:<52} {sec * 1e9:>12.1f} {sec / base:>10.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
