"""The pictures of ``vigen sweep``: outcome fractions, and the basin map of a slice.

Both return PNG bytes (matplotlib's Agg, no pyplot: :mod:`vigen.plots`); the caller
writes them with the rest of the sweep's folder.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .plots import _figure, _png

COLORS = {"target": "#2ca02c", "elsewhere": "#ff7f0e", "diverged": "#d62728", "unsettled": "#7f7f7f",
          "failed": "#9467bd"}
"""One colour per outcome name (vigen.sweep.OUTCOMES), the same in both pictures."""


def outcomes_png(summary: dict[str, Any]) -> bytes:
    """A bar per outcome: the fraction of the samples that ended so (count on the bar)."""
    names = list(summary["counts"])
    counts = [summary["counts"][n] for n in names]
    total = max(1, sum(counts))
    fig = _figure((6.4, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    bars = ax.bar(names, [c / total for c in counts], color=[COLORS[n] for n in names])
    for bar, c in zip(bars, counts):
        ax.annotate(f"{c}", (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom",
                    fontsize=8)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("fraction of samples")
    st = summary["settings"]
    ax.set_title(f"{summary['name']}: {summary['samples']} samples, {st['steps']} steps, seed {st['seed']}",
                 fontsize=10)
    fig.tight_layout()
    return _png(fig, {"Software": "vigen sweep"})


def basin_png(bundle: Any, arrays: dict[str, Any]) -> bytes:
    """The outcome over the grid of one agent's initial position, the others fixed (marked)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    from .backends.c.sweep import OUTCOMES

    st = bundle.settings
    basin = np.asarray(arrays["basin"])
    gx, gy = np.asarray(arrays["grid_x"]), np.asarray(arrays["grid_y"])
    cmap = ListedColormap([COLORS[n] for n in OUTCOMES])
    norm = BoundaryNorm(np.arange(len(OUTCOMES) + 1) - 0.5, len(OUTCOMES))
    fig = _figure((6.0, 5.4))
    ax = fig.add_subplot(1, 1, 1)
    dx = (gx[1] - gx[0]) / 2 if len(gx) > 1 else 0.5
    dy = (gy[1] - gy[0]) / 2 if len(gy) > 1 else 0.5
    ax.imshow(basin, origin="lower", cmap=cmap, norm=norm, interpolation="nearest",
              extent=(gx[0] - dx, gx[-1] + dx, gy[0] - dy, gy[-1] + dy), aspect="equal")
    others = [i for i in range(len(bundle.base_q)) if i != st.slice_agent]
    if others:
        pts = np.asarray([bundle.base_q[i][:2] for i in others])
        ax.plot(pts[:, 0], pts[:, 1], "k^", ms=7, label="other agents (fixed)")
    ax.set_xlabel(f"agent {st.slice_agent}: initial x")
    ax.set_ylabel(f"agent {st.slice_agent}: initial y")
    present = sorted(set(np.unique(basin).tolist()))
    handles: list[Any] = [Patch(color=COLORS[OUTCOMES[k]], label=OUTCOMES[k]) for k in present]
    if others:
        handles += ax.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_title(f"{bundle.name}: basin of agent {st.slice_agent} ({st.grid} x {st.grid}, {st.steps} steps)",
                 fontsize=10)
    fig.tight_layout()
    return _png(fig, {"Software": "vigen sweep"})
