"""Figures of ``vigen simulate`` and of the benchmark scripts, rendered with matplotlib's Agg.

Every function takes the arrays of ``simulation.npz`` (see :mod:`vigen.simulate`) and
returns PNG bytes; nothing here computes physics or writes files (the caller writes the
bytes, atomically, with :mod:`vigen.fsio`).

matplotlib is used without pyplot: each figure is a :class:`matplotlib.figure.Figure` on
its own :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`, so the caller's
matplotlib backend and pyplot state are untouched and no display is needed. matplotlib
is imported lazily, inside :func:`private_config`: unless ``MPLCONFIGDIR`` is set, its
configuration and font cache go to a folder private to this process
(:func:`vigen.fsio.private_temp_folder`), never under ``$HOME``; the environment is
restored when the figures are done.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from .spec_model import Spec

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURES = ("trajectories.png", "energy.png", "energy_paper.png", "edge_error.png", "momentum.png")
"""The figures ``vigen simulate`` writes (``edge_error.png`` for distance potentials only)."""
SOURCE_KEY = "vigen simulation.npz sha256"
"""PNG text key holding the sha256 of the ``simulation.npz`` a figure was drawn from."""
DPI = 110


@contextmanager
def private_config() -> Iterator[None]:
    """Inside the block, matplotlib keeps its config and caches out of ``$HOME``.

    Unless ``MPLCONFIGDIR`` is set (non-empty), it points at
    :func:`vigen.fsio.private_temp_folder` ``("mpl")`` inside the block and is unset again
    on exit (the folder stays for the life of the process, as matplotlib remembers it,
    and is removed at exit). Blocks nest.
    """
    if os.environ.get("MPLCONFIGDIR"):
        yield
        return
    from .fsio import private_temp_folder

    before = os.environ.get("MPLCONFIGDIR")
    os.environ["MPLCONFIGDIR"] = str(private_temp_folder("mpl"))
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MPLCONFIGDIR", None)
        else:
            os.environ["MPLCONFIGDIR"] = before


def _figure(figsize: tuple[float, float]) -> Figure:
    """A new figure on its own Agg canvas (no pyplot, no global backend change)."""
    with private_config():
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=figsize)
        FigureCanvasAgg(fig)
        return fig


def _png(fig: Figure, metadata: Mapping[str, str] | None) -> bytes:
    buf = io.BytesIO()
    with private_config():
        fig.savefig(buf, format="png", dpi=DPI, metadata=dict(metadata or {}))
    return buf.getvalue()


def __getattr__(name: str) -> Any:
    """``vigen.plots.plt``: pyplot on the Agg backend, for the benchmark scripts (lazily)."""
    if name == "plt":
        with private_config():
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        return plt
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


LABELS = {"vi": "VI (vigen)", "euler": "explicit Euler", "rk4": "RK4", "exact": "DOP853 (exact)"}
COLORS = {"vi": "C0", "euler": "C3", "rk4": "C2", "exact": "k"}
STYLES = {"vi": "-", "euler": "-", "rk4": "--", "exact": ":"}


def _finite_mask(x: np.ndarray) -> np.ndarray:
    return np.asarray(np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1))


def _thin(n: int, limit: int = 4000) -> slice:
    """Plot at most about ``limit`` points per curve."""
    return slice(None, None, max(1, n // limit))


def trajectories(data: Mapping[str, Any], title: str, limit: float | None = None,
                 metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG: one panel per method, agent paths in the plane, crosses at the initial positions.

    3-D specs are shown in their x-y projection (said in the title), 1-D ones as x against t.
    Points beyond ``limit`` (default: 5 times the extent of the exact or VI run) are clipped so
    an unstable run does not flatten the others; the clip is said in the panel.
    """
    methods = list(data["methods"])
    n = data["q_vi"].shape[2]
    if n == 1:
        return _trajectories_1d(data, title, methods, metadata)
    ref = data["q_exact"] if "q_exact" in data else data["q_vi"]
    ok = ref[_finite_mask(ref)]
    center = ok.reshape(-1, n)[:, :2].mean(axis=0)
    extent = float(np.max(np.abs(ok.reshape(-1, n)[:, :2] - center))) * 1.15
    fig = _figure(figsize=(4.2 * len(methods), 4.4))
    axes = fig.subplots(1, len(methods), squeeze=False)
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
    return _png(fig, metadata)


def _trajectories_1d(data: Mapping[str, Any], title: str, methods: list[str],
                     metadata: Mapping[str, str] | None) -> bytes:
    """1-D trajectories: x against t, a panel per method, diverging runs clipped."""
    t = np.asarray(data["t"])
    ref = data["q_exact"] if "q_exact" in data else data["q_vi"]
    ok = ref[_finite_mask(ref)].reshape(-1)
    center = float(ok.mean()) if ok.size else 0.0
    extent = max(float(np.max(np.abs(ok - center))) if ok.size else 1.0, 1e-300) * 1.15
    fig = _figure(figsize=(4.2 * len(methods), 4.4))
    axes = fig.subplots(1, len(methods), squeeze=False)
    for ax, m in zip(axes[0], methods, strict=True):
        q = data[f"q_{m}"]
        sl = _thin(q.shape[0])
        clipped = False
        for i in range(q.shape[1]):
            x = np.array(q[sl, i, 0], dtype=np.float64)
            far = ~np.isfinite(x) | (np.abs(x - center) > 5 * extent)
            if np.any(far):
                clipped = True
                x[far] = np.nan
            ax.plot(t[sl], x, lw=1.0, color=f"C{i}", label=f"agent {i}")
        ax.set_title(LABELS.get(m, m) + (" (clipped: diverges)" if clipped else ""), fontsize=10)
        ax.set_ylim(center - extent, center + extent)
        ax.grid(alpha=0.3)
        ax.set_xlabel("t")
    axes[0][0].set_ylabel("x")
    axes[0][0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{title}: trajectories (1-D: position against time)", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def energy(data: Mapping[str, Any], title: str, paper: bool = False,
           metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG: per-agent (thin) and total (thick) discrete energy against time, a panel per method."""
    key = "energy_paper" if paper else "energy"
    methods = list(data["methods"])
    t = data["t"][:-1]
    sl = _thin(t.size)
    fig = _figure(figsize=(4.2 * len(methods), 3.8))
    axes = fig.subplots(1, len(methods), squeeze=False, sharey=False)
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
    what = "the paper's printed energy (docs/math.md 6.5)" if paper else "discrete energy (docs/math.md section 5)"
    fig.suptitle(f"{title}: {what}, per agent and total", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def edge_errors(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG: max over edges of | |q_i - q_j| - d_ij | against time, log scale, all methods."""
    methods = list(data["methods"])
    t = data["t"]
    sl = _thin(t.size)
    fig = _figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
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
    return _png(fig, metadata)


def momentum(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None,
             not_conserved: str | None = None) -> bytes:
    """PNG: |sum_i p_k,i - sum_i p_1,i| (max over components) against time, log scale.

    ``not_conserved``: why the model does not conserve the total momentum, or None. Then the
    curve is its change, not a round-off drift: on a linear scale, the title saying why."""
    methods = list(data["methods"])
    t = data["t"][1:]
    sl = _thin(t.size)
    fig = _figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    for m in methods:
        p = data[f"momentum_{m}"]
        drift = np.max(np.abs(p - p[0]), axis=1)
        if not_conserved is None:
            ax.semilogy(t[sl], np.maximum(drift[sl], 1e-17), STYLES.get(m, "-"), color=COLORS.get(m), lw=1.2,
                        label=LABELS.get(m, m))
        else:
            ax.plot(t[sl], drift[sl], STYLES.get(m, "-"), color=COLORS.get(m), lw=1.2, label=LABELS.get(m, m))
    ax.set_xlabel("t")
    ax.set_ylabel("|P_k - P_1|, P = sum_i p_i^+" + (" (floored at 1e-17)" if not_conserved is None else ""))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    if not_conserved is None:
        ax.set_title(f"{title}: drift of the total discrete momentum", fontsize=11)
    else:
        ax.set_title(f"{title}: change of the total discrete momentum\n(not conserved: {not_conserved})",
                     fontsize=10)
    fig.tight_layout()
    return _png(fig, metadata)


def simulation_figures(data: Mapping[str, Any], spec: Spec, source_sha256: str | None = None) -> dict[str, bytes]:
    """Every figure of one ``vigen simulate`` run as PNG bytes, by file name (see :data:`FIGURES`).

    ``edge_error.png`` is there only for distance potentials. With ``source_sha256`` (the
    sha256 of the ``simulation.npz`` the figures are drawn from) every PNG carries it in
    the text chunk :data:`SOURCE_KEY`, so a reader can tell that figures and archive
    belong together.
    """
    title = f"{spec.name} (h = {data['step']:g})"
    meta = {SOURCE_KEY: source_sha256} if source_sha256 is not None else None
    with private_config():
        out = {"trajectories.png": trajectories(data, title, metadata=meta),
               "energy.png": energy(data, title, metadata=meta),
               "energy_paper.png": energy(data, title, paper=True, metadata=meta)}
        if "edge_error_vi" in data:
            out["edge_error.png"] = edge_errors(data, title, metadata=meta)
        out["momentum.png"] = momentum(data, title, metadata=meta, not_conserved=momentum_not_conserved(spec))
    return out


def momentum_not_conserved(spec: Spec) -> str | None:
    """Why the spec's model does not conserve the total momentum sum_i p_i (None: it does).

    Prescribed agents are moved by their prescription, not by the edges' forces; an agent
    force or an agent Lagrangian acts from outside; a directed edge's forces on its two ends
    do not cancel (docs/math.md sections 10 and 11)."""
    why = []
    if spec.leaders:
        why.append("prescribed agents")
    if spec.agent_force is not None or spec.lagrangian is not None:
        why.append("agent forces")
    if spec.potential.directed or spec.force.directed:
        why.append("directed edges")
    return ", ".join(why) or None
