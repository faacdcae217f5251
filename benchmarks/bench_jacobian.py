"""The cost of the step's derivatives against one step, per backend (issue 13).

Run from the repository top:

    PYTHONPATH=. python benchmarks/bench_jacobian.py [--repeats 7]

For the paper's triangle (explicit-global), the same triangle with an implicit rule pair,
and braced rings of 200 and 2000 agents (explicit-global and explicit-local), each backend's
``step``, ``jacobian`` (dense: the two (s n)^2 matrices and B^{-1}), ``jacobian_terms`` (the
sparse B and dR/dx on the graph) and, for the local ring, ``jacobian_sparse``: microseconds
per call through the facade (best of ``--repeats``, each a loop of calls lasting about
0.2 s), and the ratio to one step measured in the same run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import vigen
from vigen.build import build

ROOT = Path(__file__).resolve().parent.parent
RULES = {"global": "{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}",
         "local": "{step: 0.01, lagrangian: trapezoidal, force: right}",
         "implicit": "{step: 0.01, lagrangian: midpoint, force: midpoint}"}


def ring_spec(folder: Path, name: str, s: int, rules: str) -> Path:
    """A ring of ``s`` agents braced every third agent, unit distances, on a circle."""
    edges = sorted({(min(i, j), max(i, j)) for i in range(s) for j in ((i + 1) % s, (i + 7) % s)
                    if i != j and (j == (i + 1) % s or i % 3 == 0)})
    np.save(folder / f"{name}_edges.npy", np.array(edges, dtype=np.int64))
    path = folder / f"{name}.yaml"
    path.write_text(f"name: {name}\ndimension: 2\nagents: {s}\ngraph:\n  edges: {name}_edges.npy\n"
                    "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
                    f"discretization: {rules}\n", encoding="utf-8")
    return path


def per_call(fn: Callable[[], object], repeats: int) -> float:
    """Best microseconds per call over ``repeats`` loops of about 0.2 s each."""
    t = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t, 1e-7)
    calls = max(1, int(0.2 / once))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t) / calls)
    return best * 1e6


def row(st: Any, repeats: int) -> dict[str, float | None]:
    rng = np.random.default_rng(0)
    s = st.AGENTS
    angle = 2 * np.pi * np.arange(s) / s
    radius = 1.0 / (2 * np.sin(np.pi / s)) if s > 3 else 0.6
    q0 = np.stack((radius * np.cos(angle), radius * np.sin(angle)), axis=1) + 0.01 * rng.normal(size=(s, 2))
    q1 = st.step(q0, q0)
    out: dict[str, float | None] = {"step": per_call(lambda: st.step(q0, q1), repeats)}
    dense_ok = s * st.DIM <= 512
    out["jacobian"] = per_call(lambda: st.jacobian(q0, q1), repeats) if dense_ok else None
    out["jacobian_terms"] = per_call(lambda: st.jacobian_terms(q0, q1), repeats)
    out["jacobian_sparse"] = (per_call(lambda: st.jacobian_sparse(q0, q1), repeats)
                              if st.SCHEME == "explicit-local" else None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backends", default="python,c,casadi")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="vigen-bench-jac-"))
    specs = {"paper_triangle": ROOT / "examples" / "paper_triangle.yaml",
             "triangle_implicit": ring_spec(work, "triangle_implicit", 3, RULES["implicit"]),
             "ring200_global": ring_spec(work, "ring200_global", 200, RULES["global"]),
             "ring2000_local": ring_spec(work, "ring2000_local", 2000, RULES["local"])}
    print("| formation | scheme | backend | step µs | jacobian µs (×step) | jacobian_terms µs (×step) "
          "| jacobian_sparse µs (×step) |")
    print("|---|---|---|---|---|---|---|")
    for name, path in specs.items():
        build(path, work)
        for backend in args.backends.split(","):
            try:
                st = vigen.load(work / name, backend=backend)
            except vigen.UserError as exc:  # a backend this stepper does not have
                print(f"| {name} | | {backend} | n/a ({exc}) | | | |")
                continue
            r = row(st, args.repeats)
            step = r["step"]
            assert step is not None

            def cell(key: str, r: dict[str, float | None] = r, step: float = step) -> str:
                v = r[key]
                return "n/a" if v is None else f"{v:.1f} ({v / step:.1f}×)"

            print(f"| {name} | {st.SCHEME} | {backend} | {step:.1f} | {cell('jacobian')} | {cell('jacobian_terms')} "
                  f"| {cell('jacobian_sparse')} |", flush=True)


if __name__ == "__main__":
    main()
