"""Work against precision on the paper's triangle (T = 10).

Sweeps the step h for the VI (trapezoidal/trapezoidal, both starts), explicit Euler and
RK4, and the tolerance of DOP853; for each run measures

- error: max_{k,i,a} |q_{k,i,a} - q_{i,a}(t_k)| against DOP853 at rtol = atol = 1e-12
  (:func:`vigen.reference.exact_solution`), and
- work: CPU seconds (``time.process_time``) per simulated second,

plots error against work (log-log) to ``docs/figures/work_precision.png`` and prints the
table quoted in ``docs/study.md``. ``--spec`` runs the same sweep on another spec with the
built-in distance potential and consensus force (its initial data, its model through
:func:`vigen.verify.formation_of`, e.g. ``examples/mismatch_triangle.yaml``, where each edge
end steers to its own target), ``--out`` names the figure, ``--horizon`` sets T. The VI is
timed on the generated C stepper when ``vigen.load(..., backend="c")`` works, else on the
generated Python one (the legend says which). Euler and RK4 are the numpy loops of :mod:`vigen.reference` (Python);
DOP853 is SciPy's (Python right-hand side).

    /tmp/venv/bin/python benchmarks/work_precision.py
    python benchmarks/work_precision.py --spec examples/mismatch_triangle.yaml \
        --out docs/figures/work_precision_mismatch.png
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import vigen
from vigen import reference as ref
from vigen.build import build
from vigen.plots import plt
from vigen.spec import load_spec
from vigen.verify import formation_of, initial_data

ROOT = Path(__file__).resolve().parent.parent
T = 10.0
SPEC_PATH = ROOT / "examples" / "paper_triangle.yaml"
SPEC = SPEC_PATH.read_text()
NAME = "paper_triangle"


def _cpu(fn, repeat: int = 1):  # type: ignore[no-untyped-def]
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def vi_runs(exact, q0, v0, work: Path) -> tuple[dict[str, list[tuple[float, float, float]]], str]:  # type: ignore[no-untyped-def]
    out: dict[str, list[tuple[float, float, float]]] = {}
    backend_used = "python"
    for start in ("legendre", "euler"):
        rows = []
        for k in range(0, 8):
            h = 0.005 / 2**k
            text = SPEC.replace("step: 0.005", f"step: {h!r}").replace("start: legendre", f"start: {start}")
            text = text.replace(f"name: {NAME}", f"name: wp_{start}_{k}")
            if f"step: {h!r}" not in text or f"start: {start}" not in text or f"name: wp_{start}_{k}" not in text:
                raise SystemExit(f"the spec must have 'name: {NAME}', 'step: 0.005' and 'start: legendre' lines")
            spec_path = work / f"wp_{start}_{k}.yaml"
            spec_path.write_text(text)
            art = build(spec_path, work / "gen")
            try:
                stepper = vigen.load(work / "gen" / art.name, backend="c")
                backend_used = "c"
            except Exception:  # noqa: BLE001 - no C backend or no compiler: time the Python one
                stepper = vigen.load(work / "gen" / art.name, backend="python")
                if k > 5:
                    continue
            steps = int(round(T / h))
            cpu, traj = _cpu(lambda s=stepper, n=steps: s.simulate(q0, v0, n), repeat=3 if backend_used == "c" else 1)
            t = h * np.arange(steps + 1)
            rows.append((h, cpu / T, ref.max_error(traj, exact(t))))
            if start == "legendre" and k <= 3 and backend_used == "c":  # the same scheme in Python, for fairness
                py = vigen.load(work / "gen" / art.name, backend="python")
                cpu_py, traj_py = _cpu(lambda s=py, n=steps: s.simulate(q0, v0, n))
                out.setdefault("python", []).append((h, cpu_py / T, ref.max_error(traj_py, exact(t))))
        out[start] = rows
    return out, backend_used


def main() -> None:
    global T, SPEC, NAME
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", type=Path, default=SPEC_PATH,
                    help="a spec with the built-in distance potential and consensus force, step 0.005, "
                         "legendre start and initial data (default: examples/paper_triangle.yaml)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "work_precision.png")
    ap.add_argument("--horizon", type=float, default=T)
    args = ap.parse_args()
    T = args.horizon
    if args.spec.resolve() == SPEC_PATH:
        f, q0, v0 = ref.paper_triangle()
    else:
        spec = load_spec(args.spec)
        if spec.potential.kind != "distance" or spec.force.kind != "consensus" or spec.leaders:
            raise SystemExit(f"{args.spec}: needs the built-in distance potential, consensus force and no leaders")
        SPEC, NAME = args.spec.read_text(), spec.name
        f = formation_of(spec)
        q0, v0 = initial_data(spec)
    s, n = q0.shape
    exact = ref.exact_solution(f, q0, v0, T)
    results: dict[str, list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        vi, backend = vi_runs(exact, q0, v0, Path(tmp))
    results[f"VI trapezoidal, legendre start ({backend.upper() if backend == 'c' else 'Python'})"] = vi["legendre"]
    results[f"VI trapezoidal, euler start ({backend.upper() if backend == 'c' else 'Python'})"] = vi["euler"]
    if "python" in vi:
        results["VI trapezoidal, legendre start (Python)"] = vi["python"]
    classical = (("explicit Euler (Python)", ref.euler, range(1, 8)), ("RK4 (Python)", ref.rk4, range(0, 6)))
    for name, method, ks in classical:
        rows = []
        for k in ks:
            h = 0.005 / 2**k
            steps = int(round(T / h))
            with np.errstate(all="ignore"):
                cpu, traj = _cpu(lambda m=method, hh=h, n=steps: m(f, hh, q0, v0, n))
            t = h * np.arange(steps + 1)
            err = ref.max_error(traj, exact(t))
            if np.isfinite(err):
                rows.append((h, cpu / T, err))
        results[name] = rows
    rows = []
    t_grid = np.linspace(0.0, T, 2001)
    from scipy.integrate import solve_ivp

    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    for tol in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        cpu, sol = _cpu(lambda tl=tol: solve_ivp(lambda t, y: f.rhs(t, y), (0.0, T), y0, method="DOP853",
                                                  rtol=tl, atol=tl, dense_output=True), repeat=2)
        q = sol.sol(t_grid)[: s * n].T.reshape(-1, s, n)
        rows.append((tol, cpu / T, ref.max_error(q, exact(t_grid))))
    results["DOP853, rtol = atol swept (Python rhs)"] = rows

    fig, ax = plt.subplots(figsize=(8, 5.5))
    marks = ["o-", "s--", "o:", "v-", "^-", "d-"]
    for (name, rs), mk in zip(results.items(), marks[:len(results)], strict=True):
        if rs:
            ax.loglog([r[1] for r in rs], [r[2] for r in rs], mk, label=name, ms=5)
    ax.set_xlabel("CPU seconds per simulated second")
    ax.set_ylabel(f"max position error against DOP853 (1e-12), t in [0, {T:g}]")
    ax.set_title(f"Work against precision, {NAME.replace('_', ' ')} (T = {T:g})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = args.out
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    print("| method | h or tol | CPU s per simulated s | max position error |")
    print("|---|---|---|---|")
    for name, rs in results.items():
        for p, w, e in rs:
            print(f"| {name} | {p:.3g} | {w:.3g} | {e:.3g} |")


if __name__ == "__main__":
    main()
