"""Energy behaviour of the composed and Galerkin steppers (docs/math.md sections 12.4, 13.3).

The paper's triangle, its initial data, two models:

- **conservative** (the distance potential alone, no consensus): the energy
  H(q_k, p_k) = sum_i |p_k,i|^2 / (2 m_i) + V(q_k), with p_k = ``stepper.momentum(q_{k-1}, q_k)``
  (the momentum the composed map carries), over T = 200; printed: the largest relative
  deviation max_k |H_k - H_0| / H_0 over the first and the last tenth of the run (no drift: the
  two agree), for the second-order base and each composition, at two steps;
- **with consensus** (the paper's model): the energy decays; printed: the relative error of
  H(q_k, p_k) against the continuous energy of DOP853 (rtol 2.3e-14) at t = 1, 2, 5, 10.

    python benchmarks/composition_energy.py [--horizon 200] [--every 50]

The steppers are the generated C (one build per method, the step at run time), or the Python
modules where there is no compiler.
"""

from __future__ import annotations

import argparse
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
BASE = (ROOT / "examples" / "paper_triangle.yaml").read_text()
METHODS = ("base", "yoshida4", "yoshida6", "kahan-li8", "gauss2", "lobatto3")


def spec_text(method: str, consensus: bool) -> str:
    text = BASE if consensus else BASE.replace("  type: consensus\n  gain: 1.0", "  type: none")
    text = re.sub(r"(?m)^name: .*$", f"name: energy_{method.replace('-', '_')}_{int(consensus)}", text)
    if method == "base":
        return text + "runtime: [h]\n"
    galerkin = re.fullmatch(r"(gauss|lobatto)(\d)", method)
    if galerkin:
        rule = f"  lagrangian: {{galerkin: {galerkin[1]}, degree: {galerkin[2]}}}"
        text = text.replace("  lagrangian: trapezoidal", rule)
        return text.replace("  force: trapezoidal\n", "")
    return text.replace("  start: legendre", f"  start: legendre\n  composition: {method}")


def _load(folder: Path):  # type: ignore[no-untyped-def]
    """The C stepper where it compiles, else the Python one (the same numbers to round-off)."""
    try:
        return vigen.load(folder, backend="c")
    except Exception:  # noqa: BLE001 - no compiler
        return vigen.load(folder)


def energy(f: ref.Formation, masses: np.ndarray, q: np.ndarray, p: np.ndarray) -> float:
    return float(np.sum(np.einsum("ia,ia->i", p, p) / (2.0 * masses)) + f.potential(q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=float, default=200.0)
    parser.add_argument("--every", type=int, default=50, help="the energy every this many steps")
    args = parser.parse_args()
    spec0 = load_spec(ROOT / "examples" / "paper_triangle.yaml")
    q0, v0 = initial_data(spec0)
    masses = np.asarray(spec0.masses)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        print("conservative (no consensus): max |H_k - H_0| / H_0 over the first and the last tenth of "
              f"[0, {args.horizon:g}]")
        print("| method | h | first tenth | last tenth |")
        print("|---|---|---|---|")
        f = ref.Formation.build(spec0.masses, np.array(spec0.edges), [10.0] * 3, [0.0] * 3, 2)
        for method in METHODS:
            path = work / f"{method}_0.yaml"
            path.write_text(spec_text(method, False))
            art = build(path, work / "gen")
            st = _load(work / "gen" / art.name)
            for h in (0.005, 0.0025):
                n = int(round(args.horizon / h))
                s = st.with_params(h=h)
                traj = s.simulate(q0, v0, n)
                h0 = energy(f, masses, q0, masses[:, None] * v0)
                ks = range(1, n + 1, args.every)
                dev = np.array([abs(energy(f, masses, traj[k], s.momentum(traj[k - 1], traj[k])) - h0) / h0
                                for k in ks])
                tenth = max(1, len(dev) // 10)
                print(f"| {method} | {h:g} | {dev[:tenth].max():.2e} | {dev[-tenth:].max():.2e} |")
        print()
        print("with consensus: |H(q_k, p_k) - E(t_k)| / E(t_k) against DOP853's energy, h = 0.005")
        print("| method | t = 1 | t = 2 | t = 5 | t = 10 |")
        print("|---|---|---|---|---|")
        f = formation_of(spec0)
        y0 = np.concatenate([q0.ravel(), v0.ravel()])
        sol = solve_ivp(lambda t, y: ref.rhs(f, t, y), (0.0, 10.0), y0, method="DOP853", rtol=2.3e-14,
                        atol=1e-14, dense_output=True)
        times = (1.0, 2.0, 5.0, 10.0)
        truth = []
        for t in times:
            y = sol.sol(t)
            q, v = y[:q0.size].reshape(q0.shape), y[q0.size:].reshape(q0.shape)
            truth.append(energy(f, masses, q, masses[:, None] * v))
        for method in METHODS:
            path = work / f"{method}_1.yaml"
            path.write_text(spec_text(method, True))
            art = build(path, work / "gen")
            st = _load(work / "gen" / art.name)
            traj = st.simulate(q0, v0, 2000)
            cells = []
            for t, e in zip(times, truth, strict=True):
                k = int(round(t / 0.005))
                cells.append(f"{abs(energy(f, masses, traj[k], st.momentum(traj[k - 1], traj[k])) - e) / e:.2e}")
            print(f"| {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
