"""Figures of ``vigen simulate`` on a spec of rigid agents (:mod:`vigen.simulate_rigid`).

Every function takes the arrays of the rigid ``simulation.npz`` and returns PNG bytes, drawn
as :mod:`vigen.plots` draws (matplotlib without pyplot, its configuration kept out of
``$HOME``); :func:`rigid_figures` stamps each with the sha256 of the archive
(:data:`vigen.plots.SOURCE_KEY`). Nothing here computes physics or writes files.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .plots import SOURCE_KEY, _figure, _png, _thin, private_config
from .spec_model import Spec

RIGID_FIGURES = ("trajectories.png", "attitude_error.png", "energy.png", "orthogonality.png", "momentum.png")
"""The figures of a rigid run (``orthogonality.png`` in 3-D only: an angle is always a rotation)."""

LABELS = {"vi": "LGVI (vigen)", "euler": "explicit Euler", "rk4": "RK4", "rk4_quaternion": "RK4, quaternions",
          "rk4_matrix": "RK4, matrices", "exact": "DOP853 (exact)"}
COLORS = {"vi": "C0", "euler": "C3", "rk4": "C2", "rk4_quaternion": "C1", "rk4_matrix": "C2", "exact": "k"}
STYLES = {"vi": "-", "euler": "-", "rk4": "--", "rk4_quaternion": "--", "rk4_matrix": "-.", "exact": ":"}
FLOOR = 1e-17
"""Log-scale curves are floored here (an exact zero is not drawn otherwise)."""


def _label(m: str) -> str:
    return LABELS.get(m, m)


def _line(ax: Any, t: np.ndarray, y: np.ndarray, m: str, log: bool = True) -> None:
    sl = _thin(t.size)
    yy = np.maximum(y[sl], FLOOR) if log else y[sl]
    ax.plot(t[sl], yy, STYLES.get(m, "-"), color=COLORS.get(m), lw=1.3, label=_label(m))
    if log:
        ax.set_yscale("log")


def _body_axis(R: np.ndarray) -> np.ndarray:
    """The body x axis of each agent in the plane, (s, 2): 3-D the first column of R projected on
    x-y; 2-D (cos theta, sin theta)."""
    if R.ndim == 1:
        return np.stack([np.cos(R), np.sin(R)], axis=-1)
    return np.asarray(R[:, :2, 0])


def trajectories(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG: a panel per method, agent paths in the x-y plane (3-D: projected), crosses at the initial
    positions, dots at the final ones with a tick along each agent's body x axis (the attitude).
    Points beyond 5 times the extent of the exact (or VI) run are clipped, said in the panel title."""
    methods = [str(m) for m in data["methods"]]
    ref = data["q_exact"] if "q_exact" in data else data["q_vi"]
    n = ref.shape[2]
    good = ref[np.all(np.isfinite(ref.reshape(ref.shape[0], -1)), axis=1)].reshape(-1, n)[:, :2]
    center = good.mean(axis=0)
    extent = max(float(np.max(np.abs(good - center))) * 1.15, 1e-12)
    fig = _figure((4.2 * len(methods), 4.4))
    axes = fig.subplots(1, len(methods), squeeze=False)
    for ax, m in zip(axes[0], methods, strict=True):
        q, R = data[f"q_{m}"], data[f"R_{m}"]
        sl = _thin(q.shape[0])
        clipped = False
        for i in range(q.shape[1]):
            xy = np.array(q[sl, i, :2], dtype=np.float64)
            far = ~np.all(np.isfinite(xy), axis=1) | (np.max(np.abs(xy - center), axis=1) > 5 * extent)
            if np.any(far):
                clipped = True
                xy[far] = np.nan
            ax.plot(xy[:, 0], xy[:, 1], lw=1.0, color=f"C{i}", label=f"agent {i}")
            ax.plot(q[0, i, 0], q[0, i, 1], "x", color=f"C{i}", ms=9, mew=2)
        last, axis = q[-1, :, :2], _body_axis(R[-1])
        for i in range(q.shape[1]):
            if np.all(np.isfinite(last[i])) and np.max(np.abs(last[i] - center)) <= 5 * extent:
                ax.plot(last[i, 0], last[i, 1], "o", color=f"C{i}", ms=5)
                if np.all(np.isfinite(axis[i])):
                    tip = last[i] + 0.12 * extent * axis[i]
                    ax.plot([last[i, 0], tip[0]], [last[i, 1], tip[1]], color=f"C{i}", lw=2.0)
        ax.set_title(_label(m) + (" (clipped: diverges)" if clipped else ""), fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlim(center[0] - extent, center[0] + extent)
        ax.set_ylim(center[1] - extent, center[1] + extent)
        ax.grid(alpha=0.3)
        ax.set_xlabel("x")
    axes[0][0].set_ylabel("y")
    axes[0][0].legend(fontsize=8, loc="best")
    proj = " (x-y projection)" if n == 3 else ""
    fig.suptitle(f"{title}: trajectories{proj}; x = initial, o = final position, tick = body x axis", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def attitude_error(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG, log scale: with ``exact``, the largest geodesic angle |log(R_exact^T R)| over the agents for
    each method, beside the alignment angle; without, the alignment angle alone (the largest angle
    between the attitudes of an edge's two agents)."""
    methods = [str(m) for m in data["methods"]]
    t = np.asarray(data["t"])
    with_exact = "attitude_error_vi" in data
    fig = _figure((12.0, 4.2) if with_exact else (7.5, 4.2))
    axes = fig.subplots(1, 2 if with_exact else 1, squeeze=False)[0]
    if with_exact:
        ax = axes[0]
        for m in methods:
            if m != "exact":
                _line(ax, t, np.asarray(data[f"attitude_error_{m}"]), m)
        ax.set_ylabel("max_i |log(R_exact,i^T R_i)| (rad)")
        ax.set_title("attitude error against DOP853", fontsize=10)
    ax = axes[-1]
    for m in methods:
        _line(ax, t, np.asarray(data[f"alignment_{m}"]), m)
    ax.set_ylabel("max over edges of the angle of R_i^T R_j (rad)")
    ax.set_title("alignment: largest angle between neighbours", fontsize=10)
    for a in axes:
        a.set_xlabel("t")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.suptitle(f"{title}: attitudes (log scale, floored at {FLOOR:g})", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def energy(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG: the energy sum |p|^2/2m + 1/2 Omega.J Omega + V of every method against time (left; the
    y range from the VI and exact runs, so a diverging method does not flatten the others), and its
    change |E_k - E_0| on a log scale (right)."""
    methods = [str(m) for m in data["methods"]]
    t = np.asarray(data["t"])
    fig = _figure((12.0, 4.2))
    left, right = fig.subplots(1, 2, squeeze=True)
    keep = [np.asarray(data[f"energy_{m}"]) for m in methods if m in ("vi", "exact")]
    ok = np.concatenate([e[np.isfinite(e)] for e in keep]) if keep else np.zeros(1)
    lo, hi = float(np.min(ok)), float(np.max(ok))
    pad = max(0.1 * (hi - lo), 1e-6 * max(abs(hi), 1.0))
    diverged, top = [], FLOOR
    for m in methods:
        e = np.asarray(data[f"energy_{m}"], dtype=np.float64)
        off = ~np.isfinite(e) | (e > hi + 5 * pad) | (e < lo - 5 * pad)
        if np.any(off):
            diverged.append(m)
        else:
            top = max(top, float(np.max(np.abs(e - e[0]))))
    for m in methods:
        e = np.asarray(data[f"energy_{m}"], dtype=np.float64)
        change = np.abs(e - e[0])
        _line(left, t, np.where((e > hi + 5 * pad) | (e < lo - 5 * pad), np.nan, e), m, log=False)
        _line(right, t, np.where(change > 100 * top, np.nan, change), m)
    left.set_ylim(lo - pad, hi + pad)
    left.set_ylabel("E = sum |p|^2/2m + 1/2 Omega.J Omega + V")
    off_scale = f" ({', '.join(_label(m) for m in diverged)}: off the scale)" if diverged else ""
    left.set_title("energy" + off_scale, fontsize=10)
    right.set_ylabel("|E_k - E_0|")
    right.set_title("change of the energy (log scale)" + off_scale, fontsize=10)
    for a in (left, right):
        a.set_xlabel("t")
        a.grid(alpha=0.3, which="both")
    left.legend(fontsize=8)
    fig.suptitle(f"{title}: continuous energy at each state, one formula for every method", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def orthogonality(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None) -> bytes:
    """PNG, log scale: max over the agents of max |R^T R - I| for every method (3-D)."""
    methods = [str(m) for m in data["methods"]]
    t = np.asarray(data["t"])
    fig = _figure((7.5, 4.2))
    ax = fig.subplots()
    for m in methods:
        _line(ax, t, np.asarray(data[f"orthogonality_{m}"]), m)
    ax.set_xlabel("t")
    ax.set_ylabel(f"max_i |R_i^T R_i - I| (floored at {FLOOR:g})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    ax.set_title(f"{title}: distance from the rotation group\n(RK4 on quaternions: the unnormalized "
                 "quadratic matrix of the quaternion)", fontsize=10)
    fig.tight_layout()
    return _png(fig, metadata)


def momentum(data: Mapping[str, Any], title: str, metadata: Mapping[str, str] | None = None,
             linear_why: str | None = None, angular_why: str | None = None) -> bytes:
    """PNG: the change |P_k - P_0| (max over components) of the total linear momentum sum_i p_i (left)
    and of the total spatial angular momentum sum_i (q_i x p_i + R_i Pi_i) (right). A conserved
    quantity (``*_why`` None) is drawn on a log scale, its round-off drift; one the model changes
    on a linear scale, the title saying why."""
    methods = [str(m) for m in data["methods"]]
    t = np.asarray(data["t"])
    fig = _figure((12.0, 4.2))
    axes = fig.subplots(1, 2, squeeze=True)
    for ax, key, what, why in ((axes[0], "momentum", "linear momentum sum_i p_i", linear_why),
                               (axes[1], "angular_momentum", "angular momentum sum_i (q_i x p_i + R_i Pi_i)",
                                angular_why)):
        for m in methods:
            p = np.asarray(data[f"{key}_{m}"], dtype=np.float64)
            _line(ax, t, np.max(np.abs(p - p[0]), axis=1), m, log=why is None)
        ax.set_xlabel("t")
        ax.set_ylabel("|P_k - P_0|")
        ax.grid(alpha=0.3, which="both")
        ax.set_title(f"{what}:\n" + ("drift (log scale)" if why is None else f"change (not conserved: {why})"),
                     fontsize=9)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title}: total momenta", fontsize=11)
    fig.tight_layout()
    return _png(fig, metadata)


def linear_not_conserved(spec: Spec) -> str | None:
    """Why the model does not conserve sum_i p_i (None: it does): agent forces and directed edges
    (an attitude potential of the pair's difference r keeps it, as the distance potential does)."""
    why = []
    if spec.agent_force is not None:
        why.append("agent forces")
    if spec.potential.directed or spec.force.directed:
        why.append("directed edges")
    return ", ".join(why) or None


def angular_not_conserved(spec: Spec) -> str | None:
    """Why the model does not conserve the total spatial angular momentum (None: it does): besides
    :func:`linear_not_conserved`'s reasons, velocity forces (consensus pulls along v_i - v_j, not
    along q_i - q_j), body torques, and expression potentials (not assumed invariant under rotations)."""
    why = [] if linear_not_conserved(spec) is None else [str(linear_not_conserved(spec))]
    att = spec.rigid.attitude if spec.rigid is not None else None
    if spec.force.kind != "none":
        why.append("edge forces")
    if att is not None and att.force != "none":
        why.append("body torques")
    if spec.potential.kind == "expression" or (att is not None and att.potential == "expression"):
        why.append("an expression potential")
    return ", ".join(why) or None


def rigid_figures(data: Mapping[str, Any], spec: Spec, source_sha256: str | None = None) -> dict[str, bytes]:
    """Every figure of one rigid run as PNG bytes, by name (:data:`RIGID_FIGURES`; ``orthogonality.png``
    in 3-D only), each stamped with ``source_sha256`` in its text chunk :data:`vigen.plots.SOURCE_KEY`."""
    title = f"{spec.name} (h = {float(data['step']):g})"
    meta = {SOURCE_KEY: source_sha256} if source_sha256 is not None else None
    with private_config():
        out = {"trajectories.png": trajectories(data, title, meta),
               "attitude_error.png": attitude_error(data, title, meta),
               "energy.png": energy(data, title, meta)}
        if "orthogonality_vi" in data:
            out["orthogonality.png"] = orthogonality(data, title, meta)
        out["momentum.png"] = momentum(data, title, meta, linear_not_conserved(spec), angular_not_conserved(spec))
    return out
