"""Work against precision of the higher-order steppers on the paper's triangle (T = 10).

For each method the step is swept and each run measures

- error: the largest position error max_{k,i,a} |q_{k,i,a} - q_{i,a}(t_k)| against DOP853 at
  rtol 2.3e-14, atol 1e-14 (the tightest SciPy takes), over the states t_k of the run (for runs
  of more than 2e5 steps, every stride-th state: at most 2e5 + 1 times, spaced at most 5e-5);
- work: CPU seconds (``time.process_time``, best of three for runs under a second) per simulated
  second.

Methods: the second-order VI (trapezoidal/trapezoidal, Legendre start) built at each step (its
fastest C: the unrolled step, the factor's numbers written in, in position form), the same scheme
in momentum form (``composition: {coefficients: [1.0]}``: one stage, the momentum advanced by the
interval's impulse, which keeps round-off out of it); the compositions and Galerkin
steppers built once with the step at run time, on the generated C (``vigen.load(..., "c")``);
the classical RK4 of ``benchmarks/handwritten_triangle.c``, compiled with the same flags (the
same model written by hand in C, the fair baseline for a fixed-step explicit method); DOP853 of
SciPy at tolerances 1e-3 .. 1e-13 (a Python right-hand side: its cost is not comparable with
compiled code, shown for its errors). It prints the table of the README's *Higher order* section
and the cost of each method at an error of 1e-8 (log-log interpolation between the two runs that
bracket it), and plots error against work to ``--out``.

    python benchmarks/work_precision_order.py [--out docs/figures/work_precision_order.png]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import re
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

import vigen
from vigen import reference as ref
from vigen.backends.c.compile import compiler
from vigen.build import build
from vigen.spec import load_spec
from vigen.verify import formation_of, initial_data

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "examples" / "paper_triangle.yaml"
T = 10.0
SAMPLES = 200_000
TARGET = 1e-8
FLAGS = ["-O2", "-fPIC", "-shared", "-std=c99"]
_DP = ctypes.POINTER(ctypes.c_double)

HIGHER = {
    "order2-momentum": ("composition: {coefficients: [1.0]}", tuple(2000 * 2 ** k for k in range(15))),
    "yoshida4": ("composition: yoshida4", (2000, 4000, 8000, 16000, 32000, 64000, 128000, 256000)),
    "suzuki4": ("composition: suzuki4", (2000, 4000, 8000, 16000, 32000, 64000, 128000)),
    "yoshida6": ("composition: yoshida6", (2000, 4000, 8000, 16000, 32000, 64000)),
    "suzuki6": ("composition: suzuki6", (1000, 2000, 4000, 8000, 16000)),
    "kahan-li8": ("composition: kahan-li8", (1000, 2000, 4000, 8000, 16000)),
    "gauss2": ("galerkin: gauss, degree: 2", (2000, 4000, 8000, 16000, 32000, 64000, 128000)),
    "gauss3": ("galerkin: gauss, degree: 3", (1000, 2000, 4000, 8000, 16000)),
    "lobatto3": ("galerkin: lobatto, degree: 3", (1000, 2000, 4000, 8000, 16000)),
}


def truth(f: ref.Formation, q0: np.ndarray, v0: np.ndarray):  # type: ignore[no-untyped-def]
    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    sol = solve_ivp(lambda t, y: ref.rhs(f, t, y), (0.0, T), y0, method="DOP853", rtol=2.3e-14, atol=1e-14,
                    dense_output=True)
    return lambda ts: sol.sol(ts)[:q0.size].T.reshape(len(ts), *q0.shape)


def error(traj: np.ndarray, h: float, stride: int, exact) -> float:  # type: ignore[no-untyped-def]
    t = h * stride * np.arange(len(traj))
    return float(np.max(np.abs(traj - exact(t))))


def cpu(fn, long: bool):  # type: ignore[no-untyped-def]
    best, out = math.inf, None
    for _ in range(1 if long else 3):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def spec_text(extra: str, name: str, step: float | None = None) -> str:
    text = re.sub(r"(?m)^name: .*$", f"name: {name}", SPEC.read_text())
    if step is not None:
        text = text.replace("step: 0.005", f"step: {step!r}")
    if extra.startswith("composition"):
        return text.replace("  start: legendre", f"  start: legendre\n  {extra}")
    if extra.startswith("galerkin"):
        text = text.replace("  lagrangian: trapezoidal", f"  lagrangian: {{{extra}}}")
        return text.replace("  force: trapezoidal\n", "")
    return text


def run_second_order(work: Path, q0, v0, exact, rows: dict) -> None:  # type: ignore[no-untyped-def]
    out = []
    for k in range(0, 15):
        h = 0.005 / 2 ** k
        path = work / f"vi2_{k}.yaml"
        path.write_text(spec_text("", f"vi2_{k}", h))
        art = build(path, work / "gen")
        st = vigen.load(work / "gen" / art.name, backend="c")
        n = int(round(T / h))
        seconds, traj = cpu(lambda s=st, n=n: s.simulate(q0, v0, n), n > 400_000)
        stride = max(1, n // SAMPLES)
        out.append((h, seconds / T, error(traj[::stride], h, stride, exact)))
        del traj
        print(f"  second order h = {h:.3g}: {out[-1][1]:.3g} s/s, error {out[-1][2]:.3g}", flush=True)
    rows["VI order 2 (trapezoidal)"] = out


def run_higher(work: Path, q0, v0, exact, rows: dict, only: set[str] | None) -> None:  # type: ignore[no-untyped-def]
    for label, (extra, counts) in HIGHER.items():
        if only and label not in only:
            continue
        name = "wp_" + label.replace("-", "_")
        path = work / f"{name}.yaml"
        path.write_text(spec_text(extra, name))
        art = build(path, work / "gen")
        st = vigen.load(work / "gen" / art.name, backend="c")
        out = []
        for n in counts:
            h = T / n
            s = st.with_params(h=h)
            seconds, traj = cpu(lambda s=s, n=n: s.simulate(q0, v0, n), n > 400_000)
            stride = max(1, n // SAMPLES)
            out.append((h, seconds / T, error(traj[::stride], h, stride, exact)))
            print(f"  {label} h = {h:.3g}: {out[-1][1]:.3g} s/s, error {out[-1][2]:.3g}", flush=True)
        rows["VI order 2, momentum form" if label == "order2-momentum" else f"{label} (order {st.ORDER})"] = out


def run_rk4(work: Path, q0, v0, exact, rows: dict) -> None:  # type: ignore[no-untyped-def]
    so = work / "handwritten.so"
    subprocess.run([*compiler(), *FLAGS, "-o", str(so), str(ROOT / "benchmarks" / "handwritten_triangle.c"), "-lm"],
                   check=True)
    lib = ctypes.CDLL(str(so))
    lib.handwritten_triangle_rk4.argtypes = [_DP, _DP, ctypes.c_long, ctypes.c_double, ctypes.c_long, _DP]
    lib.handwritten_triangle_rk4.restype = ctypes.c_int
    a, b = np.ascontiguousarray(q0), np.ascontiguousarray(v0)
    out = []
    for k in range(0, 11):
        n = 2000 * 2 ** k
        h = T / n
        stride = max(1, n // SAMPLES)
        traj = np.empty((n // stride + 1, 3, 2))

        def go(n: int = n, h: float = h, stride: int = stride, traj: np.ndarray = traj) -> np.ndarray:
            lib.handwritten_triangle_rk4(a.ctypes.data_as(_DP), b.ctypes.data_as(_DP), n, h, stride,
                                         traj.ctypes.data_as(_DP))
            return traj

        seconds, traj = cpu(go, n > 400_000)
        out.append((h, seconds / T, error(traj, h, stride, exact)))
        print(f"  rk4 h = {h:.3g}: {out[-1][1]:.3g} s/s, error {out[-1][2]:.3g}", flush=True)
    rows["RK4 (hand-written C)"] = out


def run_dop853(f: ref.Formation, q0, v0, exact, rows: dict) -> None:  # type: ignore[no-untyped-def]
    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    out = []
    for tol in (1e-3, 1e-5, 1e-7, 1e-9, 1e-11, 1e-13):
        t_eval = np.linspace(0.0, T, 20001)

        def go(tol: float = tol, t_eval: np.ndarray = t_eval):  # type: ignore[no-untyped-def]
            return solve_ivp(lambda t, y: ref.rhs(f, t, y), (0.0, T), y0, method="DOP853", rtol=tol, atol=tol,
                             t_eval=t_eval)

        seconds, sol = cpu(go, False)
        traj = sol.y[:q0.size].T.reshape(-1, *q0.shape)
        out.append((tol, seconds / T, float(np.max(np.abs(traj - exact(t_eval))))))
        print(f"  dop853 tol = {tol:g}: {out[-1][1]:.3g} s/s, error {out[-1][2]:.3g}", flush=True)
    rows["DOP853 (SciPy, Python)"] = out


def cost_at(points: list[tuple[float, float, float]], target: float) -> float | None:
    """Work at error ``target``: log-log interpolation between the runs that bracket it."""
    pts = sorted(((e, w) for _, w, e in points if e > 0), reverse=True)
    for (e1, w1), (e2, w2) in zip(pts, pts[1:]):
        if e1 >= target >= e2:
            s = (math.log(target) - math.log(e1)) / (math.log(e2) - math.log(e1))
            return math.exp(math.log(w1) + s * (math.log(w2) - math.log(w1)))
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "work_precision_order.png")
    parser.add_argument("--only", default="", help="comma-separated labels of the higher-order methods to run")
    parser.add_argument("--skip-second-order", action="store_true")
    parser.add_argument("--replot", type=Path, help="only redraw --out from the JSON a run wrote")
    args = parser.parse_args()
    if args.replot is not None:
        plot({k: [tuple(r) for r in v] for k, v in json.loads(args.replot.read_text()).items()}, args.out)
        return
    spec = load_spec(SPEC)
    q0, v0 = initial_data(spec)
    f = formation_of(spec)
    exact = truth(f, q0, v0)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        run_higher(work, q0, v0, exact, rows, set(args.only.split(",")) - {""} or None)
        run_rk4(work, q0, v0, exact, rows)
        run_dop853(f, q0, v0, exact, rows)
        if not args.skip_second_order:
            run_second_order(work, q0, v0, exact, rows)
    print("\n| method | h (or tol) | CPU s per simulated s | max error |")
    print("|---|---|---|---|")
    for label, pts in rows.items():
        for h, w, e in pts:
            print(f"| {label} | {h:.3g} | {w:.3g} | {e:.2e} |")
    print(f"\ncost at a max error of {TARGET:g} (CPU s per simulated s, interpolated):")
    seconds = [c for c in (cost_at(rows.get(k, []), TARGET) for k in ("VI order 2 (trapezoidal)",
                                                                       "VI order 2, momentum form")) if c]
    base = min(seconds) if seconds else None
    for label, pts in rows.items():
        c = cost_at(pts, TARGET)
        ratio = f" = {c / base:.3g} x the cheaper second-order VI" if c is not None and base else ""
        print(f"  {label}: {'not reached' if c is None else f'{c:.3g}'}{ratio}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    plot(rows, args.out)


def plot(rows: dict[str, list[tuple[float, float, float]]], out: Path) -> None:
    """Error against work, one colour per method (tab20: more methods than the default cycle)."""
    from vigen.plots import plt

    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    colours = plt.get_cmap("tab20").colors
    for k, (label, pts) in enumerate(rows.items()):
        style = "s--" if "DOP" in label else "^-" if "RK4" in label else "o-"
        ax.loglog([w for _, w, _ in pts], [e for _, _, e in pts], style, label=label, markersize=3,
                  color=colours[(2 * k) % 20 if k < 10 else (2 * k + 1) % 20])
    ax.axhline(TARGET, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("CPU seconds per simulated second")
    ax.set_ylabel("max position error over [0, 10]")
    ax.set_title("paper's triangle: work against precision")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out} and {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
