"""Every pair of the five built-in rules (Lagrangian rule x force rule = 25 pairs).

For two formations (the paper's triangle, and a braced pentagon with unequal masses,
per-edge distances and per-edge gains) each pair is built once (module-scoped cache) and loaded on the
three backends (python, c, casadi); each is compared with the hand-written
residual-based VI :class:`vigen.reference.ResidualVI` (which does not use SymPy):

- one step at a time along the reference trajectory and the start, to 1e-10 relative;
- whole trajectories of a few hundred steps, to 1e-8 relative;
- the total momentum ``sum_i p_{k,i}^+``, conserved to round-off (the forces are
  internal and antisymmetric, L_d translation invariant: docs/math.md section 5);
- the manifest's scheme class and expected order against tables worked out by hand;
- the measured convergence order against the manifest's ``order``.

The class table, by hand from ``B = dp^-/dq_{k+1}`` (docs/math.md section 4), for the built-in
model (kinetic ``1/2 m|v|^2``, quartic distance potential, linear consensus force):

- kinetic part of p^-: ``(sum_m w_m) M (q_{k+1} - q_k)/h``: affine, constant, block diagonal;
- potential part: ``h sum_m w_m (1 - tau_m) grad V(q(tau_m))``: it depends on q_{k+1}
  exactly for the nodes with ``0 < tau_m < 1`` (at tau = 0 only q_k enters, at tau = 1
  the factor ``1 - tau`` vanishes). midpoint and simpson have such a node: implicit.
  left, right, trapezoidal have not: explicit;
- force part: ``-F_d^- = (sum_m w'_m (1 - tau'_m)) Lbar (q_{k+1} - q_k)``, linear with a
  constant matrix that couples neighbours unless ``sum w'(1 - tau') = 0``, which holds
  for the right rule only (1 for left, 1/2 for midpoint, trapezoidal, simpson).
  So an explicit Lagrangian rule gives explicit-local with the right force rule and
  explicit-global otherwise.

The order table: second order when the Lagrangian rule and the force rule are both
symmetric under tau -> 1 - tau (midpoint, trapezoidal, simpson) with the Legendre
start; first order as soon as one of them is left or right.
"""

from __future__ import annotations

import importlib.util
import json
import multiprocessing
import os
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, ROOT, SPECS
from vigen import reference as ref
from vigen.build import build
from vigen.runtime import Stepper
from vigen.spec import load_spec
from vigen.spec_model import Spec
from vigen.verify import reference_integrator

RULES = ("left", "right", "midpoint", "trapezoidal", "simpson")
# 25 rule pairs x 2 formations x 3 backends plus measured orders: the long numeric study.
pytestmark = pytest.mark.slow

PAIRS = [(lag, frc) for lag in RULES for frc in RULES]
BACKENDS = ("python", "c", "casadi")

# Rows: Lagrangian rule; columns: force rule in the order of RULES.
# L = explicit-local, G = explicit-global, I = implicit (module docstring).
_CLASS_TABLE = """
left         G L G G G
right        G L G G G
midpoint     I I I I I
trapezoidal  G L G G G
simpson      I I I I I
"""
_ORDER_TABLE = """
left         1 1 1 1 1
right        1 1 1 1 1
midpoint     1 1 2 2 2
trapezoidal  1 1 2 2 2
simpson      1 1 2 2 2
"""
_CLASS_NAMES = {"L": "explicit-local", "G": "explicit-global", "I": "implicit"}


def _table(text: str) -> dict[tuple[str, str], str]:
    out: dict[tuple[str, str], str] = {}
    for line in text.strip().splitlines():
        lag, *cells = line.split()
        out.update({(lag, frc): c for frc, c in zip(RULES, cells, strict=True)})
    return out


EXPECTED_CLASS = {k: _CLASS_NAMES[v] for k, v in _table(_CLASS_TABLE).items()}
EXPECTED_ORDER = {k: int(v) for k, v in _table(_ORDER_TABLE).items()}

FORMATIONS = {
    "triangle": (EXAMPLES / "paper_triangle.yaml", 200),   # h = 0.005: T = 1, the violent transient
    "pentagon": (SPECS / "pentagon_mixed.yaml", 200),      # h = 0.004, unequal masses, per-edge d, w
}
ONE_STEP_TOL = 1e-10
TRAJECTORY_TOL = 1e-8
MOMENTUM_TOL = 1e-11

# Order measurement: the paper triangle on [0, ORDER_HORIZON], h = T/N.
ORDER_HORIZON = 0.5
ORDER_STEPS = (250, 500)


def _load_order_module() -> ModuleType:
    path = ROOT / "benchmarks" / "order_table.py"
    spec = importlib.util.spec_from_file_location("_vigen_order_table", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


order_table = _load_order_module()


@dataclass
class Case:
    """One formation with one rule pair: its build, its backends and its reference run."""

    spec: Spec
    manifest: dict[str, Any]
    folder: Path
    q0: np.ndarray
    v0: np.ndarray
    reference: np.ndarray
    steppers: dict[str, Stepper] = field(default_factory=dict)

    def stepper(self, backend: str) -> Stepper:
        if backend not in self.steppers:
            self.steppers[backend] = vigen.load(self.folder, backend=backend)
        return self.steppers[backend]


def _build_one(path: Path, out: Path) -> str:
    """Build one spec (in a worker process); the folder name."""
    return build(path, out).name


class Cases:
    """Builds each (formation, pair) once per module.

    The first request builds every case at once in a small process pool (the builds are
    independent and deterministic); references and backends are made on first use.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.cache: dict[tuple[str, str, str], Case] = {}
        self.folders: dict[tuple[str, str, str], Path] = {}

    def _path(self, formation: str, lag: str, frc: str) -> Path:
        base, _ = FORMATIONS[formation]
        name = f"{formation}_{lag}_{frc}"
        path = self.root / f"{name}.yaml"
        if not path.exists():
            path.write_text(order_table.pair_spec_text(base.read_text(encoding="utf-8"), lag, frc, name),
                            encoding="utf-8")
        return path

    def _build_all(self) -> None:
        keys = [(f, lag, frc) for f in sorted(FORMATIONS) for lag, frc in PAIRS]
        paths = [self._path(*k) for k in keys]
        out = self.root / "out"
        workers = max(1, min(4, os.cpu_count() or 1))
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            names = list(pool.map(_build_one, paths, [out] * len(paths)))
        self.folders = {k: out / n for k, n in zip(keys, names, strict=True)}

    def get(self, formation: str, lag: str, frc: str) -> Case:
        key = (formation, lag, frc)
        if key not in self.cache:
            if not self.folders:
                self._build_all()
            _, steps = FORMATIONS[formation]
            spec = load_spec(self._path(*key))
            assert spec.initial is not None
            q0 = np.array(spec.initial.positions, dtype=np.float64)
            v0 = np.array(spec.initial.velocities, dtype=np.float64)
            traj = reference_integrator(spec).run(q0, v0, steps, start="legendre")
            folder = self.folders[key]
            manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
            self.cache[key] = Case(spec, manifest, folder, q0, v0, traj)
        return self.cache[key]


@pytest.fixture(scope="module")
def cases(tmp_path_factory: pytest.TempPathFactory) -> Cases:
    return Cases(tmp_path_factory.mktemp("rule_pairs"))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_tables_cover_every_pair() -> None:
    assert set(EXPECTED_CLASS) == set(PAIRS) == set(EXPECTED_ORDER)
    assert len(PAIRS) == 25


@pytest.mark.parametrize("formation", sorted(FORMATIONS))
@pytest.mark.parametrize(("lag", "frc"), PAIRS)
def test_scheme_class_matches_hand_table(cases: Cases, formation: str, lag: str, frc: str) -> None:
    case = cases.get(formation, lag, frc)
    assert case.manifest["scheme"] == EXPECTED_CLASS[(lag, frc)], case.manifest["reason"]
    assert case.manifest["order"] == EXPECTED_ORDER[(lag, frc)]
    assert case.manifest["rules"]["lagrangian"]["name"] == lag
    assert case.manifest["rules"]["force"]["name"] == frc


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("formation", sorted(FORMATIONS))
@pytest.mark.parametrize(("lag", "frc"), PAIRS)
def test_backend_matches_reference(cases: Cases, formation: str, lag: str, frc: str, backend: str) -> None:
    case = cases.get(formation, lag, frc)
    st = case.stepper(backend)
    traj_ref = case.reference
    steps = traj_ref.shape[0] - 1
    scale = float(np.max(np.abs(traj_ref)))
    # One step at a time along the reference trajectory: no amplification of round-off.
    assert float(np.max(np.abs(st.start(case.q0, case.v0) - traj_ref[1]))) / scale <= ONE_STEP_TOL
    one = max(float(np.max(np.abs(st.step(traj_ref[k - 1], traj_ref[k]) - traj_ref[k + 1])))
              for k in range(1, steps))
    assert one / scale <= ONE_STEP_TOL, f"one-step {one / scale:.2e}"
    # The whole trajectory.
    traj = st.simulate(case.q0, case.v0, steps)
    assert traj.shape == traj_ref.shape
    whole = _rel(traj, traj_ref)
    assert whole <= TRAJECTORY_TOL, f"trajectory {whole:.2e}"
    # Total momentum sum_i p_{k,i}^+ along the stepper's own trajectory.
    moms = np.array([st.momentum(traj[k - 1], traj[k]) for k in range(1, steps + 1)])
    totals = moms.sum(axis=1)
    drift = float(np.max(np.abs(totals - totals[0]))) / max(1.0, float(np.max(np.abs(moms))))
    assert drift <= MOMENTUM_TOL, f"momentum drift {drift:.2e}"


@pytest.fixture(scope="module")
def exact_triangle() -> Any:
    formation, q0, v0 = ref.paper_triangle()
    return ref.exact_solution(formation, q0, v0, ORDER_HORIZON)


@pytest.mark.parametrize(("lag", "frc"), PAIRS)
def test_measured_order_matches_manifest(cases: Cases, exact_triangle: Any, lag: str, frc: str) -> None:
    """log2 of the error ratio of one halving of h on [0, 0.5] (the benchmark's table uses
    four h); the scheme derived for the built pair runs on CasADi at each h."""
    case = cases.get("triangle", lag, frc)
    base = case.stepper("casadi").module  # planned from the folder's spec.yaml
    errs = order_table.errors_for(base, case.q0, case.v0, exact_triangle, ORDER_HORIZON, ORDER_STEPS)
    measured = float(np.log2(errs[0] / errs[1]))
    assert abs(measured - case.manifest["order"]) <= 0.3, f"errors {errs}, measured order {measured:.2f}"


def test_pair_spec_text_rewrites_only_the_rules() -> None:
    base = (EXAMPLES / "paper_triangle.yaml").read_text(encoding="utf-8")
    text = order_table.pair_spec_text(base, "simpson", "right", "x")
    assert re.search(r"(?m)^  lagrangian: simpson$", text) and re.search(r"(?m)^  force: right$", text)
    assert re.search(r"(?m)^force:$", text) and re.search(r"(?m)^name: x$", text)
