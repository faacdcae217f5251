"""Rigid agents: the LGVI against RK4, speed and what each keeps (docs/math.md section 14).

Builds ``examples/rigid_formation.yaml`` without damping (so energy and angular momentum are
there to keep) and runs, at the spec's step over T = 200 (20 000 steps):

- the generated LGVI, Python module and compiled C (``vigen.load_rigid``);
- classical RK4 on the same continuous equations with the attitude as a matrix (R' = R hat(Omega)),
  numpy-vectorized over the agents (the reference's ``continuous_rhs``): the baseline of the ratios,
  measured in the same run.

It prints microseconds per step and the ratio to RK4, and after T: max |R^T R - I|, the relative
energy drift max |E - E_0| / |E_0| and the angular momentum drift (the consensus force of the
example is dropped too: with it the angular momentum is not a constant of the motion).

    python benchmarks/rigid.py [--steps N] [--step H]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vigen.build import build  # noqa: E402
from vigen.reference_rigid import RigidState  # noqa: E402
from vigen.rigid_verify import formation_of, initial_data  # noqa: E402
from vigen.runtime import load_rigid  # noqa: E402
from vigen.spec import load_spec  # noqa: E402


def _undamped(text: str) -> str:
    """The example without damping and consensus: a conservative formation."""
    one = text.replace("force:\n  type: consensus\n  gain: 0.8\n", "force: {type: none}\n")
    out = one.replace("  force: {type: damping, gain: 2.0}\n", "")
    if one == text or out == one:
        raise SystemExit("examples/rigid_formation.yaml changed: update benchmarks/rigid.py's _undamped")
    return out


def rk4_matrix(fm, q0, v0, R0, W0, h, steps):  # type: ignore[no-untyped-def]
    """Classical RK4 on y = (q, v, R as 9 numbers, Omega); returns the states' (q, p, R, Pi)."""
    y = fm.pack(q0, v0, R0, W0)
    ys = [y]
    t = 0.0
    for _ in range(steps):
        k1 = fm.continuous_rhs(t, y)
        k2 = fm.continuous_rhs(t + h / 2, y + h / 2 * k1)
        k3 = fm.continuous_rhs(t + h / 2, y + h / 2 * k2)
        k4 = fm.continuous_rhs(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
        ys.append(y)
    return ys


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--step", type=float, default=None, help="the step h (default: the example's, 0.01)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec_path = Path(tmp) / "spec.yaml"
        text = _undamped((ROOT / "examples" / "rigid_formation.yaml").read_text())
        if args.step is not None:
            text = text.replace("  step: 0.01\n", f"  step: {args.step!r}\n")
        spec_path.write_text(text)
        build(spec_path, Path(tmp) / "out")
        spec = load_spec(spec_path)
        folder = Path(tmp) / "out" / spec.name
        q0, v0, R0, W0 = initial_data(spec)
        h, N = spec.discretization.step, args.steps
        fm = formation_of(spec)
        rows = []
        t = time.perf_counter()
        ys = rk4_matrix(fm, q0, v0, R0, W0, h, N)
        base = (time.perf_counter() - t) / N
        states = [fm.unpack(y) for y in ys]
        E = np.array([fm.energy(RigidState(0.0, q, fm.masses[:, None] * v, R, fm.inertias * W))
                      for q, v, R, W in states])
        L = np.array([fm.angular_momentum(RigidState(0.0, q, fm.masses[:, None] * v, R, fm.inertias * W))
                      for q, v, R, W in states])
        Rs = np.stack([s[2] for s in states])
        ortho = float(np.max(np.abs(np.einsum("ksba,ksbc->ksac", Rs, Rs) - np.eye(3))))
        rows.append(("RK4 (matrices, numpy)", base, ortho, E, L))
        for backend in ("python", "c"):
            st = load_rigid(folder, backend)
            t = time.perf_counter()
            tr = st.trajectory(q0, v0, N, R0, W0)
            per = (time.perf_counter() - t) / N
            rows.append((f"LGVI ({backend})", per, st.orthogonality_error(tr.R), np.asarray(st.energy(tr)),
                         np.asarray(st.angular_momentum(tr))))
    print(f"{spec.name}: {spec.agents} rigid agents, h = {h}, {N} steps (T = {N * h:g}), no damping, no consensus")
    print(f"{'method':24s} {'us/step':>9s} {'vs RK4':>8s} {'|R^T R - I|':>12s} {'max|E-E0|/E0':>13s} "
          f"{'|E_N-E0|/E0':>12s} {'ang. mom. drift':>16s}")
    for name, per, ortho, E, L in rows:
        drift = float(np.max(np.abs(E - E[0])) / abs(E[0]))
        final = float(abs(E[-1] - E[0]) / abs(E[0]))
        ldrift = float(np.max(np.abs(L - L[0])) / max(1.0, float(np.max(np.abs(L[0])))))
        print(f"{name:24s} {per * 1e6:9.1f} {per / base:8.4f} {ortho:12.1e} {drift:13.1e} {final:12.1e} "
              f"{ldrift:16.1e}")


if __name__ == "__main__":
    main()
