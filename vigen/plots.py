"""Figures of ``vigen simulate`` and of the benchmark scripts (matplotlib, Agg backend).

Every function takes the arrays of ``simulation.npz`` (see :mod:`vigen.simulate`) and
writes PNG files; nothing here computes physics.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .spec_model import Spec  # noqa: E402

LABELS = {"vi": "VI (vigen)", "euler": "explicit Euler", "rk4": "RK4", "exact": "DOP853 (exact)"}
COLORS = {"vi": "C0", "euler": "C3", "rk4": "C2", "exact": "k"}
STYLES = {"vi": "-", "euler": "-", "rk4": "--", "exact": ":"}


def _finite_mask(x: np.ndarray) -> np.ndarray:
    return np.asarray(np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1))


def _thin(n: int, limit: int = 4000) -> slice:
    """Plot at most about ``limit`` points per curve."""
    return slice(None, None, max(1, n // limit))


def trajectories(data: Mapping[str, Any], path: Path, title: str, limit: float | None = None) -> None:
    """One panel per method: agent paths in the plane, crosses at the initial positions.

    3-D specs are shown in their x-y projection (said in the title). Points beyond
    ``limit`` (default: 5 times the extent of the exact or VI run) are clipped so an
    unstable run does not flatten the others; the clip is said in the panel.
    """
    methods = list(data["methods"])
    n = data["q_vi"].shape[2]
    ref = data["q_exact"] if "q_exact" in data else data["q_vi"]
    ok = ref[_finite_mask(ref)]
    center = ok.reshape(-1, n)[:, :2].mean(axis=0)
    extent = float(np.max(np.abs(ok.reshape(-1, n)[:, :2] - center))) * 1.15
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.4), squeeze=False)
    for ax, m in zip(axes[0], methods, strict=True):
        q = data[f"q_{m}"]
        sl = _thin(q.shape[0])
        clipped = False
        for i in range(q.shape[1]):
            xy = q[sl, i, :2]
            far = ~np.all(np.isfinite(xy), axis=1) | (np.max(np.abs(xy - center), axis=1) > 5 * extent)
            if np.any(far):
                clipped = True
                xy = xy.copy()
                xy[far] = np.nan
            ax.plot(xy[:, 0], xy[:, 1], lw=1.0, color=f"C{i}", label=f"agent {i}")
            ax.plot(q[0, i, 0], q[0, i, 1], "x", color=f"C{i}", ms=9, mew=2)
            last = q[-1, i, :2]
            if np.all(np.isfinite(last)) and np.max(np.abs(last - center)) <= 5 * extent:
                ax.plot(last[0], last[1], "o", color=f"C{i}", ms=5)
        ax.set_title(LABELS.get(m, m) + (" (clipped: diverges)" if clipped else ""), fontsize=10)
        ax.set_aspect("equal")
        lim = extent if limit is None else limit
        ax.set_xlim(center[0] - lim, center[0] + lim)
        ax.set_ylim(center[1] - lim, center[1] + lim)
        ax.grid(alpha=0.3)
        ax.set_xlabel("x")
    axes[0][0].set_ylabel("y")
    axes[0][0].legend(fontsize=8, loc="best")
    proj = " (x-y projection)" if n == 3 else ""
    fig.suptitle(f"{title}: trajectories{proj}; x = initial, o = final position", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def energy(data: Mapping[str, Any], path: Path, title: str, paper: bool = False) -> None:
    """Per-agent (thin) and total (thick) discrete energy against time, one panel per method."""
    key = "energy_paper" if paper else "energy"
    methods = list(data["methods"])
    t = data["t"][:-1]
    sl = _thin(t.size)
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 3.8), squeeze=False, sharey=False)
    for ax, m in zip(axes[0], methods, strict=True):
        e = data[f"{key}_{m}"]
        tot = data[f"{key}_total_{m}"]
        for i in range(e.shape[1]):
            ax.plot(t[sl], e[sl, i], lw=0.9, color=f"C{i}", label=f"agent {i}")
        ax.plot(t[sl], tot[sl], lw=2.0, color="k", label="total")
        ax.set_yscale("log")  # energies are >= 0; zeros are simply not drawn
        good = np.isfinite(tot)
        if np.any(good) and np.nanmax(np.abs(tot[good])) > 1e6:
            ax.set_title(LABELS.get(m, m) + " (grows without bound)", fontsize=10)
        else:
            ax.set_title(LABELS.get(m, m), fontsize=10)
        ax.set_xlabel("t")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("paper's E^d = h (T + sum_j V_ij)" if paper else "discrete energy E_k")
    axes[0][0].legend(fontsize=8)
    what = "the paper's printed energy (MATH.md 6.5)" if paper else "discrete energy (MATH.md section 5)"
    fig.suptitle(f"{title}: {what}, per agent and total", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def edge_errors(data: Mapping[str, Any], path: Path, title: str) -> None:
    """max over edges of | |q_i - q_j| - d_ij | against time, log scale, all methods."""
    methods = list(data["methods"])
    t = data["t"]
    sl = _thin(t.size)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for m in methods:
        err = np.max(data[f"edge_error_{m}"], axis=1)
        ax.semilogy(t[sl], np.maximum(err[sl], 1e-16), STYLES.get(m, "-"), color=COLORS.get(m), lw=1.3,
                    label=LABELS.get(m, m))
    ax.set_xlabel("t")
    ax.set_ylabel("max_ij | |q_i - q_j| - d_ij |")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    ax.set_title(f"{title}: edge-length error", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def momentum(data: Mapping[str, Any], path: Path, title: str) -> None:
    """|sum_i p_k,i - sum_i p_1,i| (max over components) against time, log scale."""
    methods = list(data["methods"])
    t = data["t"][1:]
    sl = _thin(t.size)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for m in methods:
        p = data[f"momentum_{m}"]
        drift = np.max(np.abs(p - p[0]), axis=1)
        ax.semilogy(t[sl], np.maximum(drift[sl], 1e-17), STYLES.get(m, "-"), color=COLORS.get(m), lw=1.2,
                    label=LABELS.get(m, m))
    ax.set_xlabel("t")
    ax.set_ylabel("|P_k - P_1|, P = sum_i p_i^+ (floored at 1e-17)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    ax.set_title(f"{title}: drift of the total discrete momentum", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def simulation_figures(data: Mapping[str, Any], spec: Spec, folder: Path) -> list[Path]:
    """All figures of one ``vigen simulate`` run into ``folder``; returns the paths."""
    title = f"{spec.name} (h = {data['step']:g})"
    out = [folder / "trajectories.png", folder / "energy.png", folder / "energy_paper.png"]
    trajectories(data, out[0], title)
    energy(data, out[1], title)
    energy(data, out[2], title, paper=True)
    if "edge_error_vi" in data:
        out.append(folder / "edge_error.png")
        edge_errors(data, out[-1], title)
    out.append(folder / "momentum.png")
    momentum(data, out[-1], title)
    return out
