"""Measured orders of the composed and Galerkin schemes (docs/math.md sections 12-13, README
"Higher order").

For each method (the second-order base, every named composition, Gauss-Galerkin of degrees 1-3
and Lobatto-Galerkin of degrees 2-3) and each model (the
paper's triangle and a 3-D tetrahedron, with and without the consensus force) the spec's
initial data are integrated over ``[0, T]`` with ``h = T/N`` for N doubling, and the largest
Euclidean position error of an agent over the run, against DOP853 at rtol 2.3e-14,
atol 1e-14 (the tightest SciPy takes), gives the order ``log2(e(h)/e(h/2))`` of each halving.
Halvings whose finer error is below ``--floor`` (round-off and the truth's own error) are
left out of the measured order, which is the last halving above the floor.

One stepper per method and model is built (the step is a run-time parameter of every
composed stepper, and of the base here) and run with ``with_params(h=...)``, on the C
backend when it loads, else the Python one.

    python benchmarks/order_high.py [--horizon 0.5] [--steps 25,50,100,200] [--floor 1e-11]

prints one markdown table per model.
"""

from __future__ import annotations

import argparse
import math
import re
import tempfile
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

import vigen
from vigen import reference as ref
from vigen.build import build
from vigen.spec import load_spec
from vigen.verify import formation_of, initial_data

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("base", "yoshida4", "suzuki4", "yoshida6", "suzuki6", "kahan-li8", "gauss1", "gauss2", "gauss3",
           "lobatto2", "lobatto3")
MODELS = {"triangle": ROOT / "examples" / "paper_triangle.yaml",
          "tetrahedron": ROOT / "tests" / "specs" / "tetra3d.yaml"}


def spec_text(path: Path, method: str, consensus: bool, name: str) -> str:
    text = path.read_text()
    if not consensus:
        text = re.sub(r"(?ms)^force:\n  type: consensus\n  gain: [0-9.]+\n", "force:\n  type: none\n", text)
        if "type: none" not in text:
            raise SystemExit(f"{path}: expected a 'force: type: consensus, gain: ...' block")
    text = re.sub(r"(?m)^name: .*$", f"name: {name}", text)
    if method == "base":
        return text + "runtime: [h]\n"
    galerkin = re.fullmatch(r"(gauss|lobatto)(\d)", method)
    if galerkin:
        rule = f"  lagrangian: {{galerkin: {galerkin[1]}, degree: {galerkin[2]}}}"
        text = re.sub(r"(?m)^  lagrangian: .*$", rule, text)
        return re.sub(r"(?m)^  force: .*\n", "", text)
    return re.sub(r"(?m)^(  force: .*)$", rf"\1\n  composition: {method}", text, count=1)


def truth(f: ref.Formation, q0: np.ndarray, v0: np.ndarray, horizon: float):  # type: ignore[no-untyped-def]
    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    sol = solve_ivp(lambda t, y: ref.rhs(f, t, y), (0.0, horizon), y0, method="DOP853", rtol=2.3e-14, atol=1e-14,
                    dense_output=True)
    return lambda ts: sol.sol(ts)[:q0.size].T.reshape(len(ts), *q0.shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=float, default=0.5)
    parser.add_argument("--steps", default="25,50,100,200")
    parser.add_argument("--floor", type=float, default=1e-12)
    args = parser.parse_args()
    steps = [int(x) for x in args.steps.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for label, path in MODELS.items():
            for consensus in (True, False):
                spec0 = load_spec(path)
                q0, v0 = initial_data(spec0)
                f = formation_of(spec0)
                if not consensus:
                    f = ref.Formation.build(spec0.masses, np.array(spec0.edges), f.distances,
                                            np.zeros(len(spec0.edges)), spec0.dimension)
                exact = truth(f, q0, v0, args.horizon)
                title = f"{label}, {'with' if consensus else 'without'} consensus, T = {args.horizon:g}"
                print(f"\n{title}\n")
                print("| method | expected | " + " | ".join(f"N = {n}" for n in steps) + " | measured |")
                print("|---|---|" + "---|" * len(steps) + "---|")
                for method in METHODS:
                    name = f"oh_{label}_{int(consensus)}_{method.replace('-', '_')}"
                    spec_path = work / f"{name}.yaml"
                    spec_path.write_text(spec_text(path, method, consensus, name))
                    art = build(spec_path, work / "gen")
                    try:
                        st = vigen.load(work / "gen" / art.name, backend="c")
                    except Exception:  # noqa: BLE001 - no compiler: the Python stepper
                        st = vigen.load(work / "gen" / art.name)
                    errors = []
                    for n in steps:
                        h = args.horizon / n
                        tr = st.with_params(h=h).simulate(q0, v0, n)
                        errors.append(float(np.max(np.linalg.norm(tr - exact(np.arange(n + 1) * h), axis=2))))
                    slopes = [math.log2(a / b) for a, b in zip(errors, errors[1:]) if b > args.floor]
                    measured = f"{slopes[-1]:.2f}" if slopes else "n/a"
                    cells = " | ".join(f"{e:.2e}" for e in errors)
                    print(f"| {method} | {st.ORDER} | {cells} | {measured} |")


if __name__ == "__main__":
    main()
