"""Build time against formation size: the symbolic work must not grow with the agents.

Builds the paper triangle and rings of s agents with chords (every third agent linked to
the one 7 ahead) two ways, best of a few repeats, each time printed as a ratio to the
triangle's measured in the same run:

- ``cli``: ``vigen build`` in a fresh process, as a user runs it (imports, parsing,
  derivation, Python and C generation, writing the folder);
- ``warm``: ``vigen.build.generate`` in one process, where SymPy's cache already
  holds the kernels of earlier builds (the marginal cost of one more build).

    python benchmarks/bench_build.py [--repeats 3] [--sizes 30,100,300,1000]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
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


def cli_time(path: Path, repeats: int, out: Path) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "vigen.cli", "build", str(path), "-o", str(out)],
                       check=True, capture_output=True)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="30,100,300,1000")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        tri = ROOT / "examples" / "paper_triangle.yaml"
        base_cli, base_warm = cli_time(tri, args.repeats, out), best_time(tri, args.repeats)
        print(f"{'formation':<16}{'agents':>7}{'edges':>7}{'cli s':>9}{'ratio':>7}{'warm s':>9}{'ratio':>7}")
        print(f"{'paper_triangle':<16}{3:>7}{3:>7}{base_cli:>9.2f}{1.0:>7.2f}{base_warm:>9.2f}{1.0:>7.2f}")
        for s in (int(x) for x in args.sizes.split(",")):
            path = Path(tmp) / f"ring{s}.yaml"
            path.write_text(ring_spec(s))
            t_cli, t_warm = cli_time(path, args.repeats, out), best_time(path, args.repeats)
            edges = s + len(range(0, s, 3))
            print(f"{'ring' + str(s):<16}{s:>7}{edges:>7}{t_cli:>9.2f}{t_cli / base_cli:>7.2f}"
                  f"{t_warm:>9.2f}{t_warm / base_warm:>7.2f}")


if __name__ == "__main__":
    main()
