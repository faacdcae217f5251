"""Shared helpers for the tests: build a spec into a temporary folder and load it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

import vigen
from vigen.build import build
from vigen.runtime import Stepper
from vigen.spec import load_spec
from vigen.spec_model import Spec

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
SPECS = ROOT / "tests" / "specs"
GENERATED = ROOT / "generated"


def build_and_load(spec_path: Path, out: Path, backend: str = "python") -> tuple[Stepper, Spec]:
    art = build(spec_path, out)
    return vigen.load(out / art.name, backend=backend), load_spec(spec_path)


def initial(spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    assert spec.initial is not None
    return np.array(spec.initial.positions), np.array(spec.initial.velocities)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def run_vigen(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
              timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run the ``vigen`` command line in a subprocess (as a user would)."""
    return subprocess.run([sys.executable, "-m", "vigen.cli", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)


def write_spec(tmp_path: Path, text: str, stem: str = "spec") -> Path:
    """``text`` as ``tmp_path/<stem>.yaml``."""
    path = tmp_path / f"{stem}.yaml"
    path.write_text(text)
    return path


def tight_truth(formation, q0: np.ndarray, v0: np.ndarray, horizon: float):  # type: ignore[no-untyped-def]
    """DOP853 of the built-in model at rtol 2.3e-14, atol 1e-14 (the tightest SciPy takes), as
    ``t -> q(t)`` of shape (len(t), s, n): the truth for errors down to 1e-12 (rtol = atol = 1e-12,
    :func:`vigen.reference.exact_solution`, resolves about 1e-10 over the paper's horizon)."""
    from scipy.integrate import solve_ivp

    from vigen import reference as ref

    y0 = np.concatenate([q0.ravel(), v0.ravel()])
    sol = solve_ivp(lambda t, y: ref.rhs(formation, t, y), (0.0, horizon), y0, method="DOP853", rtol=2.3e-14,
                    atol=1e-14, dense_output=True)
    return lambda ts: sol.sol(ts)[:q0.size].T.reshape(len(ts), *q0.shape)
