"""Cost of one step against formation size: the paper's scheme (explicit-global) on rings
with chords, generated Python against generated C, in one run.

    PYTHONPATH=. python benchmarks/bench_scale.py [--sizes 100,500,2000] [--repeats 5]

For each size it builds the stepper (timed), then times ``step`` of the Python module and
of the C library (best of ``--repeats``), and prints per-step and per-edge costs and the
Python/C ratio measured in the same run (machines here are noisy: compare ratios).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import vigen
from vigen.build import build


def ring_spec(s: int) -> str:
    edges = [[i, (i + 1) % s] for i in range(s)] + [[i, (i + 7) % s] for i in range(0, s, 3)]
    return (f"name: ring{s}\ndimension: 2\nagents: {s}\ngraph:\n  edges: {edges}\n"
            "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
            "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n")


def best(fn: object, calls: int, repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()  # type: ignore[operator]
        out = min(out, (time.perf_counter() - t0) / calls)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="100,500,2000")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print("| agents | edges | build s | python ms/step | C us/step | python ns/edge | C ns/edge | python / C |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for s in (int(x) for x in args.sizes.split(",")):
            spec = Path(tmp) / f"ring{s}.yaml"
            spec.write_text(ring_spec(s), encoding="utf-8")
            t0 = time.perf_counter()
            art = build(spec, Path(tmp) / "out")
            built = time.perf_counter() - t0
            folder = Path(tmp) / "out" / art.name
            py, c = vigen.load(folder, "python").module, vigen.load(folder, "c").module
            rng = np.random.default_rng(0)
            q0 = rng.normal(size=(s, 2)) * 3.0
            q1 = q0 + 0.01 * rng.normal(size=(s, 2))
            assert np.max(np.abs(py.step(q0, q1) - c.step(q0, q1))) < 1e-12 * np.max(np.abs(q1))
            tp = best(lambda: py.step(q0, q1), 5, args.repeats)  # noqa: B023
            tc = best(lambda: c.step(q0, q1), 100, args.repeats)  # noqa: B023
            m = len(art.spec.edges)
            print(f"| {s} | {m} | {built:.1f} | {tp * 1e3:.2f} | {tc * 1e6:.1f} | {tp / m * 1e9:.0f} | "
                  f"{tc / m * 1e9:.0f} | {tp / tc:.0f} |", flush=True)


if __name__ == "__main__":
    main()
