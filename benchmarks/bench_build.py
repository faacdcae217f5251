"""Build time against formation size: the symbolic work must not grow with the agents.

Builds the paper triangle and rings of s agents with chords (every third agent linked to
the one 7 ahead), in-process (`vigen.build.generate`, all backends, nothing written),
best of a few repeats, and prints each time as a ratio to the triangle's, measured in
the same run.

    python benchmarks/bench_build.py [--repeats 3] [--sizes 30,100,300,1000]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

from vigen.build import generate
from vigen.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent


def ring_spec(s: int) -> str:
    edges = [[i, (i + 1) % s] for i in range(s)] + [[i, (i + 7) % s] for i in range(0, s, 3)]
    radius = 10 * s / (2 * math.pi)
    target = [[round(radius * math.cos(2 * math.pi * i / s), 6), round(radius * math.sin(2 * math.pi * i / s), 6)]
              for i in range(s)]
    return (f"name: ring{s}\ndimension: 2\nagents: {s}\ngraph:\n  edges: {edges}\n"
            f"potential:\n  type: distance\n  target: {target}\nforce:\n  type: consensus\n  gain: 1.0\n"
            "discretization:\n  step: 0.005\n  lagrangian: trapezoidal\n  force: trapezoidal\n")


def best_time(path: Path, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        generate(load_spec(path))
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="30,100,300,1000")
    args = ap.parse_args()
    base = best_time(ROOT / "examples" / "paper_triangle.yaml", args.repeats)
    print(f"{'formation':<16}{'agents':>8}{'edges':>8}{'build s':>10}{'ratio':>8}")
    print(f"{'paper_triangle':<16}{3:>8}{3:>8}{base:>10.3f}{1.0:>8.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        for s in (int(x) for x in args.sizes.split(",")):
            path = Path(tmp) / f"ring{s}.yaml"
            path.write_text(ring_spec(s))
            t = best_time(path, args.repeats)
            edges = s + len(range(0, s, 3))
            print(f"{'ring' + str(s):<16}{s:>8}{edges:>8}{t:>10.3f}{t / base:>8.2f}")


if __name__ == "__main__":
    main()
