"""The generated C on the sparse factor at scale (docs/contract.md section 4).

- an implicit midpoint ring with chords of 1000 agents gets a C stepper (Newton's matrix
  assembled on its sparse pattern; the scratch is in the work struct, so the header says
  HAS_WORK) that agrees with the Python stepper;
- a small implicit stepper keeps the API without a work struct (scratch on the stack);
- an explicit-global ring with chords of a few hundred agents (looped, not unrolled)
  agrees with the Python stepper, and its factor tables are the plan's.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from vigen.backends.c.runtime import header_facts, load_c
from vigen.build import build
from vigen.runtime import load


def ring_with_chords(s: int) -> list[list[int]]:
    return [[i, (i + 1) % s] for i in range(s)] + [[i, (i + 7) % s] for i in range(0, s, 3)]


def spec_text(name: str, s: int, scheme: str) -> str:
    rules = {"midpoint": "lagrangian: midpoint, force: midpoint",
             "global": "lagrangian: trapezoidal, force: trapezoidal"}[scheme]
    return (f"name: {name}\ndimension: 2\nagents: {s}\ngraph:\n  edges: {ring_with_chords(s)}\n"
            "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 0.5}\n"
            f"discretization: {{step: 0.01, {rules}}}\n")


def built(tmp: Path, name: str, s: int, scheme: str) -> Path:
    spec = tmp / f"{name}.yaml"
    spec.write_text(spec_text(name, s, scheme), encoding="utf-8")
    build(spec, tmp / "out")
    return tmp / "out" / name


def start(s: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(s)
    ang = np.linspace(0, 2 * np.pi, s, endpoint=False)
    radius = s / (2 * np.pi)  # neighbours about 1 apart: the rest length
    q0 = radius * np.stack([np.cos(ang), np.sin(ang)], axis=1) + 0.05 * rng.normal(size=(s, 2))
    return q0, 0.2 * rng.normal(size=(s, 2))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.slow
def test_implicit_midpoint_ring_of_1000_agents_has_a_c_stepper(tmp_path: Path) -> None:
    s = 1000
    folder = built(tmp_path, "mid1000", s, "midpoint")
    facts = header_facts(folder / "mid1000.h", "mid1000")
    assert facts["has_work"] == 1 and facts["params"] == () and facts["work_bytes"] > 65536
    header = (folder / "mid1000.h").read_text()
    assert "int mid1000_init_default(mid1000_work *w);" in header
    assert "int mid1000_step(mid1000_work *w, const double *q_prev" in header
    c = load(folder, "c")
    py = load(folder, "python")
    q0, v0 = start(s)
    got, want = c.simulate(q0, v0, 8), py.simulate(q0, v0, 8)
    assert got.shape == (9, s, 2)
    # Both run Newton to the same tolerance from the same guess; the roots agree far
    # below the motion of one step.
    assert rel(got, want) <= 1e-10
    assert np.max(np.abs(got[-1] - got[-2])) > 1e-4
    batch = c.simulate_batch(np.stack([q0, q0 + 0.01]), np.stack([v0, v0]), 8)
    assert np.array_equal(batch[0], got[-1])


def test_small_implicit_keeps_the_stack_api(tmp_path: Path) -> None:
    folder = built(tmp_path, "mid12", 12, "midpoint")
    facts = header_facts(folder / "mid12.h", "mid12")
    assert (facts["has_work"], facts["work_bytes"]) == (0, 0)
    header = (folder / "mid12.h").read_text()
    assert "int mid12_step(const double *q_prev, const double *q, double *q_next);" in header
    source = (folder / "mid12.c").read_text()
    assert "vg_sparse_factor(" in source and "vg_lu_solve" not in source
    q0, v0 = start(12)
    got, want = load(folder, "c").simulate(q0, v0, 30), load(folder, "python").simulate(q0, v0, 30)
    assert rel(got, want) <= 1e-10


def test_explicit_global_ring_matches_python_and_the_plan(tmp_path: Path) -> None:
    s = 300
    folder = built(tmp_path, "glob300", s, "global")
    st = load_c(folder, {"name": "glob300"})
    assert not st.HAS_WORK and st.PARAMS == ()
    source = (folder / "glob300.c").read_text()
    assert "vg_sparse_solve(" in source and "vg_sparse_factor" not in source
    from vigen.plan import plan_for
    from vigen.spec import load_spec

    plan = plan_for(load_spec(tmp_path / "glob300.yaml"))
    f = plan.solve.factor
    assert f is not None and plan.solve.kronecker and f.size == s
    table = re.search(r"glob300_lu_off\[(\d+)\]", source)  # the entries, as offsets into x
    assert table is not None and int(table.group(1)) == len(f.cols) > 0
    q0, v0 = start(s)
    got, want = st.simulate(q0, v0, 100), load(folder, "python").simulate(q0, v0, 100)
    assert rel(got, want) <= 1e-12
