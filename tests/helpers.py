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
