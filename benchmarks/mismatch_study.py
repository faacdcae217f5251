"""The mismatch triangle's steady motion, measured: DOP853 against the VI, Euler and RK4.

On ``examples/mismatch_triangle.yaml`` (the paper's triangle, d = 10, w = 1, with the ends of
each edge steering to different distances; docs/math.md section 10) the formation settles,
distorted, into a steady rigid motion: a rotation at a constant angular velocity omega and a
centroid that, pushed by the net remainder force F_net = sum_e (a_ij^2 - a_ji^2) q_ij (which turns
with the body), runs on a circle of radius |F_net| / (M omega^2) at speed |F_net| / (M |omega|)
about a centre that drifts at a constant velocity v_d (M = sum m_i; the consensus forces cancel
in the sum, so M c'' = F_net exactly).

For each method, over a window after settling, this measures

- omega: the slope of a least-squares line through the unwrapped angles of the three edge
  vectors (their mean);
- the centroid's circle: a least-squares fit c(t) = c_0 + v_d (t - t_mid) + A cos(omega t)
  + B sin(omega t) per coordinate with the method's omega; the radius, the circular speed
  radius * |omega|, the drift velocity v_d, and how far the fit is from a circle and from
  the centroid;
- the steady edge lengths (their mean over the window) and their spread.

The truth is DOP853 (``vigen.reference.exact_solution`` of ``vigen.verify.formation_of(spec)``,
rtol = atol = 1e-12); its own accuracy is estimated against DOP853 at rtol = atol = 1e-10. The
VI is the generated stepper (``vigen.build.build`` into a temporary folder, loaded with the C
backend and with the Python one); Euler and RK4 are :func:`vigen.reference.euler` and
:func:`vigen.reference.rk4` on the same formation (each end with its own target), all at h.

Prints the tables (relative errors against DOP853 and the ratio VI error / Euler error, from
this one run) and writes ``docs/figures/mismatch_steady.png``.

Then, on ``examples/leader_pentagon.yaml`` (agent 0 on a prescribed circle, docs/math.md section
11), it runs ``vigen simulate`` (library form, Python backend, Euler, RK4 and DOP853 at the
spec's h = 0.005 over its horizon 50) into a temporary folder and measures how well the
followers keep the shape after settling (t >= 10): the max over edges and steps of
``| |q_i - q_j| - d_ij |``, the max of ``| |q_i - q_j| - |q_i - q_j|_DOP853 |``, the leader's
distance from its circle, and the max position error against DOP853.

    python benchmarks/mismatch_study.py [--horizon 100] [--out docs/figures/mismatch_steady.png]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

import vigen
from vigen import reference as ref
from vigen.build import build
from vigen.plots import plt
from vigen.spec import load_spec
from vigen.verify import formation_of, initial_data

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "examples" / "mismatch_triangle.yaml"
LEADER = ROOT / "examples" / "leader_pentagon.yaml"
LEADER_SETTLED = 10.0  # the leader example's transient is over by t ~ 5 (edge_error.png); window t >= 10
SETTLED = 1e-9  # settled: every edge length within this of its value at T, from then on (DOP853)


def _timed(fn):  # type: ignore[no-untyped-def]
    t0 = time.process_time()
    out = fn()
    return time.process_time() - t0, out


def edge_vectors(q: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return q[:, edges[:, 0]] - q[:, edges[:, 1]]


def angular_velocity_series(t: np.ndarray, q: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """omega(t): the mean over edges of d/dt of the edge vector's angle (central differences)."""
    r = edge_vectors(q, edges)
    ang = np.unwrap(np.arctan2(r[..., 1], r[..., 0]), axis=0)
    return np.gradient(ang, t, axis=0).mean(axis=1)


def steady(t: np.ndarray, q: np.ndarray, masses: np.ndarray, edges: np.ndarray,
           formation: ref.Formation) -> dict[str, object]:
    """The steady motion's numbers over the samples (t, q) of the window."""
    r = edge_vectors(q, edges)
    lengths = np.linalg.norm(r, axis=2)
    ang = np.unwrap(np.arctan2(r[..., 1], r[..., 0]), axis=0)
    tm = float(t.mean())
    omega = float(np.mean([np.polyfit(t - tm, ang[:, e], 1)[0] for e in range(edges.shape[0])]))
    M = float(masses.sum())
    c = (masses[None, :, None] * q).sum(axis=1) / M
    X = np.column_stack([np.ones_like(t), t - tm, np.cos(omega * t), np.sin(omega * t)])
    coef, *_ = np.linalg.lstsq(X, c, rcond=None)
    fit = X @ coef
    (ax_, ay), (bx, by) = coef[2], coef[3]
    radius = math.sqrt(0.5 * (ax_**2 + bx**2 + ay**2 + by**2))
    # A circle run at omega has (A_y, B_y) = (-B_x, A_x); how far from that, relative to the radius:
    not_circle = math.hypot(ay + bx, by - ax_) / radius
    # The net force of the remainders (the consensus forces cancel), its turning with the body,
    # and where it points: at the circle's centre (centripetal) in the picture.
    fn = np.array([formation.remainder(qk).sum(axis=0) for qk in q])
    fmag = np.linalg.norm(fn, axis=1)
    rel_angle = np.unwrap(np.arctan2(fn[:, 1], fn[:, 0]) - np.arctan2(r[:, 0, 1], r[:, 0, 0]))
    centre = coef[0][None, :] + np.outer(t - tm, coef[1])
    to_centre = centre - c
    cosang = np.einsum("ka,ka->k", fn, to_centre) / (fmag * np.linalg.norm(to_centre, axis=1))
    return {
        "omega": omega,
        "lengths": lengths.mean(axis=0),
        "lengths_spread": float((lengths.max(axis=0) - lengths.min(axis=0)).max()),
        "radius": radius,
        "speed": radius * abs(omega),
        "drift": coef[1].copy(),
        "fit_residual": float(np.sqrt(np.mean(np.sum((c - fit) ** 2, axis=1)))),
        "not_circle": not_circle,
        "f_net": float(fmag.mean()),
        "f_net_spread": float((fmag.max() - fmag.min()) / fmag.mean()),
        "f_turn_spread": float(rel_angle.max() - rel_angle.min()),
        "f_centripetal": float(np.arccos(np.clip(cosang, -1.0, 1.0)).max()),
        "radius_pred": float(fmag.mean()) / (M * omega**2),
        "speed_pred": float(fmag.mean()) / (M * abs(omega)),
        "M": M,
    }


def _rel(a: object, b: object) -> float:
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a_ - b_)) / np.max(np.abs(b_)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=100.0)
    ap.add_argument("--step", type=float, default=0.005)
    ap.add_argument("--refine", type=int, default=2, help="also the VI (C) at h/2 .. h/2^REFINE")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "mismatch_steady.png")
    args = ap.parse_args()
    T, h = args.horizon, args.step
    spec = load_spec(SPEC)
    f = formation_of(spec)
    q0, v0 = initial_data(spec)
    edges = np.array(spec.edges, dtype=np.int64).reshape(-1, 2)
    masses = np.asarray(spec.masses, dtype=float)
    N = int(round(T / h))
    t = h * np.arange(N + 1)

    cpu: dict[str, float] = {}
    cpu["DOP853"], exact = _timed(lambda: ref.exact_solution(f, q0, v0, T))
    traj: dict[str, np.ndarray] = {"DOP853": exact(t)}
    # DOP853's own accuracy: against itself at rtol = atol = 1e-10.
    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    loose = solve_ivp(f.rhs, (0.0, T), y0, method="DOP853", rtol=1e-10, atol=1e-10, dense_output=True)
    q_loose = loose.sol(t)[: q0.size].T.reshape(-1, *q0.shape)

    with tempfile.TemporaryDirectory() as tmp:
        b0 = time.perf_counter()
        art = build(SPEC, Path(tmp) / "gen")
        build_s = time.perf_counter() - b0
        for backend, name in (("c", "VI (C)"), ("python", "VI (Python)")):
            stepper = vigen.load(Path(tmp) / "gen" / art.name, backend=backend)
            cpu[name], traj[name] = _timed(lambda s=stepper: s.simulate(q0, v0, N))
        # The VI at h/2 and h/4 (C): which of its errors are the scheme's O(h^2).
        finer: dict[float, np.ndarray] = {}
        for k in range(1, args.refine + 1):
            hk = h / 2**k
            text = SPEC.read_text().replace(f"step: {h!r}", f"step: {hk!r}")
            text = text.replace("name: mismatch_triangle", f"name: mismatch_triangle_{k}")
            path = Path(tmp) / f"mismatch_triangle_{k}.yaml"
            path.write_text(text)
            art_k = build(path, Path(tmp) / "gen")
            finer[hk] = vigen.load(Path(tmp) / "gen" / art_k.name, backend="c").simulate(q0, v0, N * 2**k)
    with np.errstate(all="ignore"):
        cpu["Euler"], traj["Euler"] = _timed(lambda: ref.euler(f, h, q0, v0, N))
        cpu["RK4"], traj["RK4"] = _timed(lambda: ref.rk4(f, h, q0, v0, N))

    # Settling, from DOP853: the last time an edge length is farther than SETTLED from its value at T.
    L_ex = np.linalg.norm(edge_vectors(traj["DOP853"], edges), axis=2)
    far = np.nonzero(np.abs(L_ex - L_ex[-1]).max(axis=1) > SETTLED)[0]
    t_settle = float(t[far[-1] + 1]) if far.size else 0.0
    t_w = 5.0 * math.ceil(t_settle / 5.0)
    win = t >= t_w
    results = {m: steady(t[win], q[win], masses, edges, f) for m, q in traj.items()}
    results["DOP853 1e-10"] = steady(t[win], q_loose[win], masses, edges, f)
    ex = results["DOP853"]
    period = 2 * math.pi / abs(float(ex["omega"]))  # type: ignore[arg-type]
    if T - t_w < period:
        print(f"warning: the window [{t_w:g}, {T:g}] is shorter than one period ({period:.1f} s)")

    print(f"# {SPEC.name}: h = {h:g}, T = {T:g}, {N} steps; VI build {build_s:.1f} s wall "
          f"({art.notes[0].split(':')[0] if art.notes else ''})")
    print(f"# settled (every edge length within {SETTLED:g} of its value at T, DOP853) from t = {t_settle:.2f};"
          f" window [{t_w:g}, {T:g}] = {(T - t_w) / period:.2f} periods of {period:.2f} s")
    print()
    print("## The steady motion (DOP853, rtol = atol = 1e-12)")
    print()
    d = ex
    drift = np.asarray(d["drift"])
    print(f"- omega = {d['omega']:.9f} rad/s (period {period:.3f} s)")
    print(f"- edge lengths {np.array2string(np.asarray(d['lengths']), precision=9)} "
          f"(targets a_ij {f.targets[0]}, a_ji {f.targets[1]}), spread over the window {d['lengths_spread']:.1e}")
    print(f"- |F_net| = {d['f_net']:.6f} (M = {d['M']:g}), constant to {d['f_net_spread']:.1e} relative, turning with "
          f"edge 0 to {d['f_turn_spread']:.1e} rad; it points at the circle's centre to {d['f_centripetal']:.1e} rad")
    print(f"- centroid circle: radius {d['radius']:.6f} against |F_net|/(M omega^2) = {d['radius_pred']:.6f}; "
          f"speed {d['speed']:.6f} against |F_net|/(M|omega|) = {d['speed_pred']:.6f}")
    print(f"- the fit is a circle to {d['not_circle']:.1e} (relative); rms distance centroid - fit "
          f"{d['fit_residual']:.1e}")
    print(f"- drift of the centre v_d = ({drift[0]:.6f}, {drift[1]:.6f}), |v_d| = {np.linalg.norm(drift):.6f}")
    lo = results["DOP853 1e-10"]
    print(f"- DOP853's own accuracy (against rtol = atol = 1e-10): omega {_rel(lo['omega'], d['omega']):.1e}, "
          f"edge lengths {_rel(lo['lengths'], d['lengths']):.1e}, radius {_rel(lo['radius'], d['radius']):.1e}, "
          f"drift {_rel(lo['drift'], d['drift']):.1e}, positions "
          f"{np.abs(q_loose - traj['DOP853']).max():.1e}")
    print()
    print(f"## Relative errors against DOP853 over the window t in [{t_w:g}, {T:g}], h = {h:g}")
    print()
    methods = ("VI (C)", "VI (Python)", "RK4", "Euler")
    rows = {}
    for m in methods:
        r = results[m]
        rows[m] = {
            "omega": _rel(r["omega"], ex["omega"]),
            "edge lengths (max)": _rel(r["lengths"], ex["lengths"]),
            "edge-length spread": float(r["lengths_spread"]),  # type: ignore[arg-type]
            "circle radius": _rel(r["radius"], ex["radius"]),
            "circular speed": _rel(r["speed"], ex["speed"]),
            "drift velocity": float(np.linalg.norm(np.asarray(r["drift"]) - drift) / np.linalg.norm(drift)),
            "max position error": float(np.abs(traj[m][win] - traj["DOP853"][win]).max()),
        }
    keys = list(rows["VI (C)"])
    print("| quantity | DOP853 | " + " | ".join(methods) + " | VI (C) / Euler |")
    print("|---|---|" + "---|" * len(methods) + "---|")
    truth = {"omega": f"{ex['omega']:.7f}", "edge lengths (max)": "see above",
             "edge-length spread": f"{ex['lengths_spread']:.1e}", "circle radius": f"{ex['radius']:.4f}",
             "circular speed": f"{ex['speed']:.4f}", "drift velocity": f"{np.linalg.norm(drift):.4f}",
             "max position error": "0"}
    for k in keys:
        cells = " | ".join(f"{rows[m][k]:.2e}" for m in methods)
        ratio = rows["VI (C)"][k] / rows["Euler"][k] if rows["Euler"][k] else float("nan")
        print(f"| {k} | {truth[k]} | {cells} | {ratio:.1e} |")
    print()
    print("(edge-length spread: max - min of an edge's length over the window, absolute; max position error:")
    print(" max |q - q_DOP853| over the window, absolute; the other rows relative to DOP853)")
    print()
    if finer:
        print("## The VI (C) as h is halved (same window): relative errors against DOP853")
        print()
        print("| h | omega | edge lengths | circle radius | drift velocity | max position error |")
        print("|---|---|---|---|---|---|")
        for hk, qk in ((h, traj["VI (C)"]), *finer.items()):
            tk = hk * np.arange(qk.shape[0])
            wk = tk >= t_w
            rk = steady(tk[wk], qk[wk], masses, edges, f)
            pos = float(np.abs(qk[wk] - exact(tk[wk])).max())
            dv = float(np.linalg.norm(np.asarray(rk["drift"]) - drift) / np.linalg.norm(drift))
            print(f"| {hk:g} | {_rel(rk['omega'], ex['omega']):.2e} | {_rel(rk['lengths'], ex['lengths']):.2e} | "
                  f"{_rel(rk['radius'], ex['radius']):.2e} | {dv:.2e} | {pos:.3g} |")
        print()
    print("| method | omega | edge lengths (0-1, 1-2, 0-2) | radius | speed | drift v_d | CPU s |")
    print("|---|---|---|---|---|---|---|")
    for m in ("DOP853", *methods):
        r = results[m]
        L = ", ".join(f"{x:.8f}" for x in np.asarray(r["lengths"]))
        dv = np.asarray(r["drift"])
        print(f"| {m} | {r['omega']:.8f} | {L} | {r['radius']:.5f} | {r['speed']:.5f} | "
              f"({dv[0]:.5f}, {dv[1]:.5f}) | {cpu[m]:.3g} |")

    # The figure: omega(t), edge lengths, their error against DOP853, the centroid's path.
    shown = (("DOP853", "k-", 2.0), ("VI (C)", "C0--", 1.2), ("Euler", "C3-", 0.8))
    fig = plt.figure(figsize=(12, 10.5))
    grid = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.0, 0.62])
    axs = np.array([[fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])],
                    [fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])]])
    path_ax = fig.add_subplot(grid[2, :])
    thin = slice(None, None, max(1, N // 4000))
    block = max(1, int(round(0.5 / h)))  # Euler oscillates fast: drawn as its min-max band per 0.5 s

    def band(ax, y, colour, label):  # type: ignore[no-untyped-def]
        n = (y.size // block) * block
        yb = y[:n].reshape(-1, block)
        tb = t[:n].reshape(-1, block).mean(axis=1)
        ax.fill_between(tb, yb.min(axis=1), yb.max(axis=1), color=colour, alpha=0.35, lw=0, label=label)

    for m, style, lw in shown:
        om = angular_velocity_series(t, traj[m], edges)
        L = np.linalg.norm(edge_vectors(traj[m], edges), axis=2)
        if m == "Euler":
            band(axs[0, 0], om, "C3", f"{m} (min-max per 0.5 s)")
            for e in range(edges.shape[0]):
                band(axs[0, 1], L[:, e], "C3", f"{m} (min-max per 0.5 s)" if e == 0 else None)
        else:
            axs[0, 0].plot(t[thin], om[thin], style, lw=lw, label=m)
            for e in range(edges.shape[0]):
                axs[0, 1].plot(t[thin], L[thin, e], style, lw=lw, label=m if e == 0 else None)
        if m != "DOP853":
            err = np.abs(L - L_ex).max(axis=1)
            axs[1, 0].semilogy(t[thin], np.maximum(err[thin], 1e-16), style, lw=lw, label=m)
        c = traj[m].mean(axis=1)
        speed = np.linalg.norm(np.gradient(c, t, axis=0), axis=1)
        axs[1, 1].plot(t[thin], speed[thin], style, lw=lw, label=m)
        path_ax.plot(c[thin, 0], c[thin, 1], style, lw=lw, label=m)
    axs[0, 0].axhline(float(ex["omega"]), color="0.5", lw=0.6)
    axs[0, 0].set_ylim(-0.3, -0.1)
    axs[0, 0].set_title(f"angular velocity (DOP853 steady omega = {ex['omega']:.5f} rad/s)")
    axs[0, 0].set_xlabel("t")
    axs[0, 1].set_ylim(8.5, 11.5)
    axs[0, 1].set_title("edge lengths |q_i - q_j| (targets 10 +- mismatch)")
    axs[0, 1].set_xlabel("t")
    axs[1, 0].set_title("max over edges of |length - length_DOP853|")
    axs[1, 0].set_xlabel("t")
    axs[1, 1].set_title(f"centroid speed |dc/dt| (DOP853: |v_d| = {np.linalg.norm(drift):.2f}, "
                        f"circular speed {ex['speed']:.2f})")
    axs[1, 1].set_xlabel("t")
    path_ax.set_title("centroid path c(t), t in [0, T]: a circle run at omega about a drifting centre")
    path_ax.set_aspect("equal", adjustable="datalim")
    for a in axs.flat:
        a.axvline(t_w, color="0.6", ls=":", lw=0.8)
    for a in (*axs.flat, path_ax):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"mismatch triangle, h = {h:g}: VI vs explicit Euler vs DOP853 (window from t = {t_w:g})")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print()
    print(f"wrote {args.out}")
    print()
    leader_study()


def leader_study() -> None:
    """The followers' shape behind the leader of examples/leader_pentagon.yaml (see the docstring)."""
    from vigen.reference_expr import path_functions
    from vigen.simulate import run_simulation

    spec = load_spec(LEADER)
    with tempfile.TemporaryDirectory() as tmp:
        w0 = time.perf_counter()
        folder = run_simulation(LEADER, tmp, "euler,rk4,exact", None, "python", quiet=True)
        wall = time.perf_counter() - w0
        z = dict(np.load(folder / "simulation.npz"))
        q0, v0 = initial_data(spec)
        try:  # the same stepper on the C backend, as a cross-check
            c_traj = vigen.load(folder / "stepper", backend="c").simulate(q0, v0, z["t"].size - 1)
            c_gap = f"{np.abs(c_traj - z['q_vi']).max():.1e}"
        except Exception as exc:  # noqa: BLE001 - report, do not fail the study
            c_gap = f"n/a ({type(exc).__name__}: {exc})"
    t, edges, d = z["t"], z["edges"], z["distances"]
    leader = spec.leaders[0].agent
    path = path_functions(spec)[leader]
    P = np.array([path(float(tk)) for tk in t])
    win = t >= LEADER_SETTLED
    L = {m: np.linalg.norm(edge_vectors(z[f"q_{m}"], edges), axis=2) for m in z["methods"]}
    # Periodicity of DOP853's shape over one period of the leader (8 pi): how steady "settled" is.
    period = 8 * math.pi
    k = int(round(period / float(z["step"])))
    idx = np.nonzero(win & (t <= t[-1] - period))[0]
    periodic = float(np.abs(L["exact"][idx + k] - L["exact"][idx]).max())
    r = edge_vectors(z["q_exact"], edges)
    ang = np.unwrap(np.arctan2(r[..., 1], r[..., 0]), axis=0)[win]
    print(f"# {LEADER.name}: h = {float(z['step']):g}, T = {float(z['horizon']):g}, vigen simulate {wall:.1f} s wall "
          f"(Python VI); window t >= {LEADER_SETTLED:g}")
    print(f"# DOP853's edge lengths repeat after one leader period (8 pi) to {periodic:.1e}; the body's "
          f"orientation swings by {float((ang.max(axis=0) - ang.min(axis=0)).max()):.3f} rad over the window "
          f"(the leader turns by {(t[-1] - LEADER_SETTLED) / 4:.1f} rad): the followers translate round the "
          "circle, they do not turn with it")
    print(f"# the C backend's VI against the Python one, whole run: {c_gap}")
    print()
    names = {"vi": "VI (vigen)", "euler": "explicit Euler", "rk4": "RK4", "exact": "DOP853"}
    shape = {m: float(np.abs(L[m][win] - d).max()) for m in L}
    vs = {m: float(np.abs(L[m][win] - L["exact"][win]).max()) for m in L}
    pos = {m: float(np.nanmax(z[f"position_error_{m}"][win])) for m in L}
    off = {m: float(np.abs(z[f"q_{m}"][:, leader] - P).max()) for m in L}
    print("| method | max edge-length error, t >= 10 | max edge-length gap to DOP853, t >= 10 "
          "| max position error vs DOP853, t >= 10 | leader off its circle, whole run |")
    print("|---|---|---|---|---|")
    for m in ("vi", "euler", "rk4", "exact"):
        print(f"| {names[m]} | {shape[m]:.6f} | {vs[m]:.2e} | {pos[m]:.2e} | {off[m]:.1e} |")
    print(f"| VI / Euler | {shape['vi'] / shape['euler']:.4f} | {vs['vi'] / vs['euler']:.1e} "
          f"| {pos['vi'] / pos['euler']:.1e} | |")


if __name__ == "__main__":
    main()
