"""Cost against formation size, one run: steps per edge, build time and memory, with_params.

    PYTHONPATH=. python benchmarks/bench_scale.py [--sizes 100,1000,10000,100000]
        [--schemes local,global,implicit] [--repeats 5] [--implicit-max 10000]

The formation is a ring with chords (``[i, i+1]`` for every agent, ``[i, i+7]`` for every
third), its edges in a ``.npy`` file next to the spec. For each scheme and size it

- builds the stepper in a child process (``vigen build``), timing it and reading the
  child's peak resident memory (``ru_maxrss``);
- times steps of the generated C library and of the generated Python module (best of
  ``--repeats``): ``simulate_batch`` of one run over K steps, divided by K, so the cost is
  the steppers' own and not the per-call checks of ``vigen.load``'s facade; prints the
  cost per edge;
- prints, from the same run: Python / C, and each scheme's C step against the
  explicit-local scheme's on the same graph (the issue's 2x goal for explicit-global);
- for the explicit-global scheme, also builds it with ``runtime: [w, d, m, h]`` and times
  ``with_params`` (the init: B's factor recomputed) against one C step, and checks that the
  run-time stepper at the spec's values steps exactly like the folded one.

Schemes: ``local`` (trapezoidal L, right forces: explicit-local), ``global`` (trapezoidal
L and forces: explicit-global, the paper's scheme), ``implicit`` (midpoint L and forces:
Newton). Machines here are noisy: compare ratios of one run, not absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import vigen

SCHEMES = {
    "local": "{step: 0.01, lagrangian: trapezoidal, force: right}",
    "global": "{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}",
    "implicit": "{step: 0.01, lagrangian: midpoint, force: midpoint}",
}

CHILD = """
import json, resource, sys, time
from vigen.build import build
t0 = time.perf_counter()
build(sys.argv[1], sys.argv[2])
print(json.dumps({"seconds": time.perf_counter() - t0,
                  "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def ring_edges(s: int) -> np.ndarray:
    edges = [(i, (i + 1) % s) for i in range(s)] + [(i, (i + 7) % s) for i in range(0, s, 3)]
    return np.array(sorted({(min(i, j), max(i, j)) for i, j in edges if i != j}), dtype=np.int64)


def write_spec(folder: Path, name: str, s: int, scheme: str, runtime: list[str] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "edges.npy", ring_edges(s))
    text = (f"name: {name}\ndimension: 2\nagents: {s}\ngraph:\n  edges: edges.npy\n"
            "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
            f"discretization: {SCHEMES[scheme]}\n")
    if runtime:
        text += f"runtime: [{', '.join(runtime)}]\n"
    path = folder / f"{name}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def build_child(spec: Path, out: Path) -> dict[str, float]:
    """Build in a fresh interpreter: its wall time and peak memory are the build's own."""
    got = subprocess.run([sys.executable, "-c", CHILD, str(spec), str(out)], capture_output=True, text=True,
                         check=False)
    if got.returncode != 0:
        raise SystemExit(f"build of {spec} failed:\n{got.stderr}")
    return json.loads(got.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def best(fn: object, calls: int, repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()  # type: ignore[operator]
        out = min(out, (time.perf_counter() - t0) / calls)
    return out


def states(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Agents on a circle one unit apart (the distances' rest length), slightly perturbed,
    and small velocities: a formation that stays bounded for any number of steps."""
    rng = np.random.default_rng(0)
    ang = np.linspace(0.0, 2.0 * np.pi, s, endpoint=False)
    q0 = np.stack([np.cos(ang), np.sin(ang)], axis=1) * (s / (2 * np.pi)) + 0.01 * rng.normal(size=(s, 2))
    return q0, 0.1 * rng.normal(size=(s, 2))


def calls_for(seconds: float) -> int:
    """Enough calls for about 0.2 s per repeat."""
    return max(1, min(10_000, int(0.2 / max(seconds, 1e-9))))


def per_step(st: vigen.Stepper, q0: np.ndarray, v0: np.ndarray, repeats: int) -> float:
    """Seconds per step of ``st``: one run of K steps in one call (K for about 0.2 s)."""
    q0s, v0s = q0[None], v0[None]
    one = best(lambda: st.simulate_batch(q0s, v0s, 4), 1, 1) / 4
    k = max(4, min(100_000, int(0.2 / max(one, 1e-9))))
    return best(lambda: st.simulate_batch(q0s, v0s, k), 1, repeats) / k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,1000,10000,100000")
    ap.add_argument("--schemes", default="local,global,implicit")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--implicit-max", type=int, default=10_000, help="largest size for the implicit scheme")
    ap.add_argument("--python-max", type=int, default=100_000, help="largest size timed on the Python stepper")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    schemes = args.schemes.split(",")
    print("| scheme | agents | edges | build s | build peak MiB | C us/step | C ns/edge | python ms/step | "
          "python ns/edge | python / C | C / local C |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    local_c: dict[int, float] = {}
    params_rows: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for s in sizes:
            q0, v0 = states(s)
            q1 = q0 + 0.01 * v0
            for scheme in schemes:
                if scheme == "implicit" and s > args.implicit_max:
                    continue
                name = f"{scheme}{s}"
                spec = write_spec(root / name, name, s, scheme)
                info = build_child(spec, root / "out")
                folder = root / "out" / name
                c = vigen.load(folder, "c")
                m = c.EDGES
                tc = per_step(c, q0, v0, args.repeats)
                if scheme == "local":
                    local_c[s] = tc
                tp = float("nan")
                if s <= args.python_max:
                    py = vigen.load(folder, "python")
                    assert np.max(np.abs(py.step(q0, q1) - c.step(q0, q1))) <= 1e-9 * np.max(np.abs(q1))
                    tp = per_step(py, q0, v0, max(1, min(args.repeats, 3)))
                vs_local = f"{tc / local_c[s]:.2f}" if s in local_c else "-"
                print(f"| {scheme} | {s} | {m} | {info['seconds']:.1f} | {info['peak_mib']:.0f} | {tc * 1e6:.1f} | "
                      f"{tc / m * 1e9:.1f} | {tp * 1e3:.2f} | {tp / m * 1e9:.0f} | {tp / tc:.0f} | {vs_local} |",
                      flush=True)
                if scheme == "global":
                    rname = f"runtime{s}"
                    rspec = write_spec(root / rname, rname, s, "global", ["w", "d", "m", "h"])
                    rinfo = build_child(rspec, root / "out")
                    rc = vigen.load(root / "out" / rname, "c")
                    same = float(np.max(np.abs(rc.step(q0, q1) - c.step(q0, q1))))
                    w = np.linspace(0.5, 1.5, m)
                    one = best(lambda: rc.with_params(w=w), 1, 1)  # noqa: B023
                    ti = best(lambda: rc.with_params(w=w), calls_for(one), args.repeats)  # noqa: B023
                    trc = per_step(rc, q0, v0, args.repeats)
                    tpi = float("nan")
                    if s <= args.python_max:
                        rp = vigen.load(root / "out" / rname, "python")
                        one = best(lambda: rp.with_params(w=w), 1, 1)  # noqa: B023
                        tpi = best(lambda: rp.with_params(w=w), calls_for(one), max(1, min(args.repeats, 3)))  # noqa: B023
                    params_rows.append(
                        f"| {s} | {rinfo['seconds']:.1f} | {trc / tc:.2f} | {same:.1e} | {ti * 1e3:.2f} | "
                        f"{ti / trc:.0f} | {tpi * 1e3:.1f} |")
    print()
    print("Run-time parameters (explicit-global, `runtime: [w, d, m, h]`): C with_params(w=...) recomputes "
          "B's factor; ratios against one C step of the same stepper.")
    print()
    print("| agents | build s | runtime C step / folded C step | max diff at the defaults | "
          "C with_params ms | with_params / step | python with_params ms |")
    print("|---|---|---|---|---|---|---|")
    for row in params_rows:
        print(row)


if __name__ == "__main__":
    main()
