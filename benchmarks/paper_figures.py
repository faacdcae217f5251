"""The paper's Figures 1 and 3, done right: the triangle at h = 0.005 and h = 0.00005.

Runs ``vigen simulate`` (library form) on ``examples/paper_triangle.yaml`` and
``examples/paper_triangle_fine.yaml`` with Euler, RK4 and DOP853 (exact) for comparison,
copies the figures to ``docs/figures/`` as ``figure1_*.png`` (h = 0.005) and
``figure3_*.png`` (h = 0.00005), and prints the numbers quoted in ``docs/study.md``.

    /tmp/venv/bin/python benchmarks/paper_figures.py [--backend python|c] [--out DIR]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from vigen.simulate import run_simulation

ROOT = Path(__file__).resolve().parent.parent
CASES = (("figure1", ROOT / "examples" / "paper_triangle.yaml"),
         ("figure3", ROOT / "examples" / "paper_triangle_fine.yaml"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="python", choices=["python", "c"])
    ap.add_argument("--out", default="/tmp/vigen_paper_figures", type=Path)
    args = ap.parse_args()
    figures = ROOT / "docs" / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    rows = []
    for fig, spec in CASES:
        t0 = time.perf_counter()
        folder = run_simulation(spec, args.out, "euler,rk4,exact", None, args.backend, quiet=True)
        wall = time.perf_counter() - t0
        for png in sorted(folder.glob("*.png")):
            shutil.copyfile(png, figures / f"{fig}_{png.name}")
        with np.load(folder / "simulation.npz") as z:
            h = float(z["step"])
            for m in z["methods"]:
                final_edge = float(np.max(z[f"edge_error_{m}"][-1]))
                err = z[f"position_error_{m}"]
                max_err = float(np.nanmax(err)) if np.any(np.isfinite(err)) else float("nan")
                e = z[f"energy_total_{m}"]
                ep = z[f"energy_paper_total_{m}"]
                rows.append((fig, h, str(m), final_edge, max_err, float(e[0]), float(e[-1]), float(ep[-1])))
        print(f"# {fig}: {spec.name}, {wall:.1f} s wall (backend {args.backend})")
    print()
    print("| figure | h | method | final edge-length error max_ij | max position error vs DOP853 "
          "| discrete energy E_0 -> E_N | paper's energy at T |")
    print("|---|---|---|---|---|---|---|")
    for fig, h, m, fe, me, e0, e1, ep in rows:
        me_text = "0 (reference)" if m == "exact" else f"{me:.3g}"
        print(f"| {fig} | {h:g} | {m} | {fe:.3g} | {me_text} | {e0:.6g} -> {e1:.6g} | {ep:.4g} |")


if __name__ == "__main__":
    main()
