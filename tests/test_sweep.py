"""Region-of-attraction sweeps: ``vigen.sweeper.sweep``, the C kernel ``<name>_sweep`` and
``vigen sweep`` (docs/contract.md sections 2.8, 3.6 and 4.6, docs/math.md section 8).

What is checked, against references that do not use the sweep's code:

- the states: ``q_final`` of every (non-diverged) run equals, bit for bit, the embedded C
  stepper's state after ``steps_run`` steps, and ``v_final`` the backward difference there,
  on the three code paths (lanes of an unrolled explicit step, one run at a time through an
  implicit step, and one at a time with a per-run init for a B that depends on the run);
- the classification: a numpy transcription of the header's rule (checks at K, 2K, ... and
  the horizon, two quiet checks to settle, early exit on and off) applied to the stepper's
  full trajectory gives the same ``steps_run`` and ``outcome`` for every sample;
- the samples: the documented seeding (``SeedSequence(seed, spawn_key=(chunk,))``, X then Y
  then the varied values), the slice's grid, and that threads, repeated runs, resumes and
  damaged chunk files change no byte;
- the command line: bad options exit 2 with one message before anything is written, a good
  run writes ``sweep.npz``, and two runs with different hash seeds write the same arrays.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vigen
from tests.helpers import EXAMPLES, GENERATED, run_vigen
from vigen.build import build
from vigen.errors import Interrupted, StepFailure, UserError
from vigen.runtime import Stepper
from vigen.spec import load_spec
from vigen.sweeper import chunk_range, draw, kernel_for, prepare, run_chunk, settings_for, sweep

PAPER = EXAMPLES / "paper_triangle.yaml"
MIDPOINT = GENERATED / "paper_triangle_midpoint" / "spec.yaml"
BARRIER = EXAMPLES / "barrier_triangle.yaml"

TARGET, ELSEWHERE, DIVERGED, UNSETTLED, FAILED = range(5)
OUTCOMES = ("target", "elsewhere", "diverged", "unsettled", "failed")

CASES = {
    # name: (spec, generated folder, --target, scheme, lanes of the sweep kernel)
    "explicit-lanes": (PAPER, GENERATED / "paper_triangle", None, "explicit-global", 32),
    "implicit-midpoint": (MIDPOINT, GENERATED / "paper_triangle_midpoint", None, "implicit", 1),
    "implicit-expression": (BARRIER, GENERATED / "barrier_triangle", 10.0, "implicit", 1),
}

MIXED: dict[str, Any] = {"q_spread": 15.0, "speed_tol": 0.3, "bound": 2.0}
"""Settings under which 600 steps give target, elsewhere, diverged and unsettled runs."""

_STEPPERS: dict[str, Stepper] = {}


def c_stepper(folder: Path) -> Stepper:
    key = str(folder)
    if key not in _STEPPERS:
        _STEPPERS[key] = vigen.load(folder, "c")
    return _STEPPERS[key]


def same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return set(a) == set(b) and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def with_line(spec: Path, folder: Path, extra: str = "", **replace: str) -> Path:
    """A copy of ``spec`` in ``folder`` with top-level lines replaced (``key: value``) or added."""
    text = spec.read_text(encoding="utf-8")
    for key, value in replace.items():
        text, count = re.subn(rf"(?m)^(\s*){key}:.*$", rf"\g<1>{key}: {value}", text)
        assert count == 1, key
    path = folder / spec.name
    path.write_text(text + extra, encoding="utf-8")
    return path


# ------------------------------------------------------------------ the reference rule


def trajectory(stepper: Stepper, q0: np.ndarray, v0: np.ndarray, steps: int) -> tuple[np.ndarray, int | None]:
    """q_0 .. q_steps from ``simulate``; a state that could not be computed and every later one
    are NaN. Returns (trajectory, k of a failed Newton solve or None)."""
    try:
        return stepper.simulate(q0, v0, steps), None
    except StepFailure as exc:
        traj = np.full((steps + 1, stepper.AGENTS, stepper.DIM), np.nan)
        good = exc.trajectory  # type: ignore[attr-defined]
        traj[:len(good)] = good
        return traj, None if "non-finite" in str(exc) else exc.step


def classify(traj: np.ndarray, newton_failed: int | None, edges: list[tuple[int, int]], targets: np.ndarray,
             h: float, check_every: int, steps: int, shape_tol: float, speed_tol: float, bound: float,
             early_exit: bool) -> tuple[int, int]:
    """(steps_run, outcome) by the rule of ``<name>_sweep_options`` (stepper.h), the C
    formulas transcribed one operation at a time."""
    if newton_failed is not None and newton_failed == 1:  # no q_1: the run stopped at q_0
        beyond = any(not np.sqrt(sum(float(traj[0, i, a] - traj[0, j, a]) ** 2 for a in range(traj.shape[2])))
                     <= bound * float(targets[e]) for e, (i, j) in enumerate(edges))
        return 0, DIVERGED if beyond else FAILED
    if not np.isfinite(traj[1]).all():
        return 1, DIVERGED  # a start that is not finite
    shadow = steps - check_every  # the check the horizon is compared with, K steps before it
    shadow = shadow if shadow >= 1 and shadow % check_every else -1  # on the grid: an ordinary check
    checks = sorted({*range(check_every, steps, check_every), steps} | ({shadow} if shadow > 0 else set()))
    quiet_grid = quiet_shadow = False
    for k in checks:
        if newton_failed is not None and newton_failed <= k:
            # Newton failed computing q_j: the run stopped at q_(j-1), diverged if that is beyond the bound
            last = newton_failed - 1
            beyond = any(not np.sqrt(sum(float(traj[last, i, a] - traj[last, j, a]) ** 2
                                         for a in range(traj.shape[2]))) <= bound * float(targets[e])
                         for e, (i, j) in enumerate(edges))
            return last, DIVERGED if beyond else FAILED
        cur, prev = traj[k], traj[k - 1]
        if not np.isfinite(cur).all():
            return k, DIVERGED
        shape, moving = True, False
        for e, (i, j) in enumerate(edges):
            d = float(targets[e])
            len2 = 0.0
            rel2 = 0.0
            for a in range(cur.shape[1]):
                dx = float(cur[i, a] - cur[j, a])
                dp = float(prev[i, a] - prev[j, a])
                len2 += dx * dx
                rel2 += (dx - dp) * (dx - dp)
            length = np.sqrt(len2)
            if not length <= bound * d:
                return k, DIVERGED
            if not abs(length - d) <= shape_tol * d:
                shape = False
            if not np.sqrt(rel2) <= speed_tol * d * h:
                moving = True
        code = TARGET if shape else ELSEWHERE
        if k >= steps:  # compared with the check K steps before: the last grid check or the shadow
            before = quiet_grid if steps % check_every == 0 else quiet_shadow
            return k, code if (not moving and before) else UNSETTLED
        if k == shadow:
            quiet_shadow = not moving
            continue
        settled = not moving and quiet_grid
        quiet_grid = not moving
        if settled and early_exit:
            return k, code
    raise AssertionError("unreachable")


def check_against_reference(res: Any, stepper: Stepper, spec_path: Path, *, steps: int, check_every: int = 50,
                            early_exit: bool = True, shape_tol: float = 1e-2, speed_tol: float = 1e-2,
                            bound: float = 100.0, target: float | None = None, every: int = 1,
                            vary: str | None = None) -> dict[str, int]:
    """Compare every ``every``-th sample of a sweep with the reference rule and with the
    stepper's states; the counts of outcomes seen."""
    spec = load_spec(spec_path)
    edges = [(int(i), int(j)) for i, j in spec.edges]
    seen = dict.fromkeys(OUTCOMES, 0)
    for b in range(0, len(res["outcome"]), every):
        st = stepper.with_params(**{vary: float(res[f"param_{vary}"][b])}) if vary else stepper
        if target is not None:
            targets = np.full(len(edges), target)
        elif vary == "d":
            targets = np.full(len(edges), res["param_d"][b])
        else:
            targets = np.asarray(spec.potential.distances, dtype=float)
        traj, newton = trajectory(st, res["q0"][b], res["v0"][b], steps)
        want = classify(traj, newton, edges, targets, st.STEP, check_every, steps, shape_tol, speed_tol, bound,
                        early_exit)
        got = (int(res["steps_run"][b]), int(res["outcome"][b]))
        assert got == want, f"sample {b}: sweep {got}, reference {want}"
        seen[OUTCOMES[got[1]]] += 1
        if got[1] in (TARGET, ELSEWHERE, UNSETTLED) or (got[1] == FAILED and got[0] >= 1):
            k = got[0]
            assert np.array_equal(res["q_final"][b], traj[k]), f"sample {b}: q_final is not q_{k}"
            assert np.array_equal(res["v_final"][b], (traj[k] - traj[k - 1]) / st.STEP), f"sample {b}: v_final"
    return seen


# ------------------------------------------------------------------ which path runs


@pytest.mark.parametrize("case", CASES)
def test_each_example_runs_the_expected_kernel_path(case: str) -> None:
    spec_path, folder, target, scheme, lanes = CASES[case]
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["scheme"] == scheme
    _, bundle = prepare(spec_path, samples=10, steps=10, target=target)
    assert kernel_for(bundle).lanes == lanes


# ------------------------------------------------------------------ bit for bit


@pytest.mark.parametrize("case", CASES)
def test_final_states_equal_the_embedded_stepper_bit_for_bit(case: str) -> None:
    spec_path, folder, target, _, _ = CASES[case]
    stepper = c_stepper(folder)
    steps = 610
    res = sweep(spec_path, samples=600, steps=steps, target=target, threads=2, **MIXED)
    outcome, steps_run = res["outcome"], res["steps_run"]
    assert res["q_final"].shape == res["q0"].shape == (600, 3, 2)
    assert steps_run.dtype == np.int64 and outcome.dtype == np.int8
    compared = 0
    for b in range(0, 600, 3):
        if outcome[b] in (DIVERGED, FAILED):
            continue
        k = int(steps_run[b])
        traj = stepper.simulate(res["q0"][b], res["v0"][b], k)
        assert np.array_equal(res["q_final"][b], traj[k]), f"sample {b}: q_final differs from q_{k}"
        assert np.array_equal(res["v_final"][b], (traj[k] - traj[k - 1]) / stepper.STEP), f"sample {b}: v_final"
        compared += 1
    assert compared >= 100
    # simulate_batch too (the contract's words), for the runs that stopped at one state index
    k = int(np.bincount(steps_run[outcome != DIVERGED]).argmax())
    pick = np.flatnonzero((steps_run == k) & (outcome != DIVERGED))[:40]
    assert np.array_equal(stepper.simulate_batch(res["q0"][pick], res["v0"][pick], k), res["q_final"][pick])


# ------------------------------------------------------------------ the rule


RULES: dict[str, dict[str, Any]] = {
    "mixed": dict(MIXED, check_every=50),
    "check-every-37": {"q_spread": 12.0, "speed_tol": 0.2, "bound": 3.0, "check_every": 37},
    "check-every-1": {"q_spread": 12.0, "speed_tol": 0.5, "shape_tol": 0.05, "bound": 2.5, "check_every": 1},
    "loose-speed": {"speed_tol": 0.5, "check_every": 50},
    "blow-up": {"q_spread": 3000.0, "check_every": 50},
}


@pytest.mark.parametrize("early_exit", [True, False], ids=["early-exit", "no-early-exit"])
@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("case", CASES)
def test_outcomes_follow_the_documented_rule(case: str, rule: str, early_exit: bool) -> None:
    spec_path, folder, target, _, _ = CASES[case]
    opts = dict(RULES[rule])
    steps = 163 if rule == "check-every-1" else 610
    check_every = int(opts.pop("check_every"))
    res = sweep(spec_path, samples=200, steps=steps, check_every=check_every, early_exit=early_exit,
                target=target, threads=2, **opts)
    opts.pop("q_spread", None)
    seen = check_against_reference(res, c_stepper(folder), spec_path, steps=steps, check_every=check_every,
                                   early_exit=early_exit, target=target, **opts)
    if rule == "mixed" and case != "implicit-expression":
        assert all(seen[k] for k in ("target", "elsewhere", "diverged", "unsettled")), seen
    if not early_exit:
        done = (res["outcome"] != DIVERGED) & (res["outcome"] != FAILED)
        assert (res["steps_run"][done] == steps).all()


def test_one_target_per_edge() -> None:
    targets = [10.0, 9.0, 11.0]
    res = sweep(PAPER, samples=200, steps=610, target=targets, threads=2, speed_tol=0.3)
    spec = load_spec(PAPER)
    stepper = c_stepper(GENERATED / "paper_triangle")
    edges = [(int(i), int(j)) for i, j in spec.edges]
    for b in range(200):
        traj, newton = trajectory(stepper, res["q0"][b], res["v0"][b], 610)
        want = classify(traj, newton, edges, np.array(targets), stepper.STEP, 50, 610, 1e-2, 0.3, 100.0, True)
        assert (int(res["steps_run"][b]), int(res["outcome"][b])) == want, b
    assert res.summary["counts"]["elsewhere"] > 0


# ------------------------------------------------------------------ each outcome


def test_target_is_reached_from_the_spec_state() -> None:
    res = sweep(PAPER, samples=40, steps=1500, q_spread=0.0, v_spread=0.0, threads=2)
    assert (res["outcome"] == TARGET).all()
    assert len(set(res["steps_run"].tolist())) == 1 and res["steps_run"][0] % 50 == 0
    assert res.summary["counts"]["target"] == 40


def test_collinear_agents_settle_elsewhere(tmp_path: Path) -> None:
    # On the x axis with no velocity the agents stay on it (every force is along it) and
    # settle in a collinear equilibrium: an undesired one, of other edge lengths.
    spec = with_line(PAPER, tmp_path, positions="[[-6.0, 0.0], [1.0, 0.0], [4.0, 0.0]]",
                     velocities="[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]")
    for early_exit in (True, False):
        res = sweep(spec, samples=8, steps=3000, q_spread=0.0, v_spread=0.0, early_exit=early_exit, threads=2)
        assert (res["outcome"] == ELSEWHERE).all(), res.summary["counts"]
        q = res["q_final"][0]
        assert (q[:, 1] == 0.0).all()
        lengths = sorted(abs(q[i, 0] - q[j, 0]) for i, j in ((0, 1), (1, 2), (0, 2)))
        assert abs(lengths[2] - lengths[0] - lengths[1]) < 1e-9  # collinear
        assert max(abs(x - 10.0) for x in lengths) > 1.0
        if early_exit:
            assert (res["steps_run"] < 3000).all()
        else:
            assert (res["steps_run"] == 3000).all()
    check_against_reference(res, _built(spec, tmp_path), spec, steps=3000, early_exit=False)


def _built(spec: Path, tmp_path: Path) -> Stepper:
    art = build(spec, tmp_path / "built")
    return vigen.load(tmp_path / "built" / art.name, "c")


def test_small_bound_and_huge_positions_diverge() -> None:
    res = sweep(PAPER, samples=200, steps=400, q_spread=10.0, bound=1.01, threads=2)
    assert (res["outcome"] == DIVERGED).mean() > 0.9
    # a start q_1 that is not finite: diverged at k = 1, on the lane path ...
    res = sweep(PAPER, samples=50, steps=400, q_spread=1e300, threads=2)
    assert (res["outcome"] == DIVERGED).all() and (res["steps_run"] == 1).all()
    assert not np.isfinite(res["q_final"]).all(axis=(1, 2)).any()
    # ... and one at a time (a varied w makes B depend on the run)
    res = sweep(PAPER, samples=50, steps=400, q_spread=1e300, vary=["w=0.5:2"], threads=2)
    assert (res["outcome"] == DIVERGED).all() and (res["steps_run"] == 1).all()
    # a later state that is not finite is reported at the next check, on both paths
    for vary in ([], ["w=0.5:2"]):
        res = sweep(PAPER, samples=50, steps=400, q_spread=1e10, vary=vary, threads=2)
        assert (res["outcome"] == DIVERGED).all() and (res["steps_run"] == 50).all(), vary
        assert not np.isfinite(res["q_final"]).all(axis=(1, 2)).any(), vary
    with pytest.raises(StepFailure, match="non-finite") as failed:
        c_stepper(GENERATED / "paper_triangle").simulate(res["q0"][0], res["v0"][0], 400)
    assert 1 < failed.value.step < 50


def test_few_steps_are_unsettled_and_newton_failures_are_failed() -> None:
    res = sweep(PAPER, samples=100, steps=120, threads=2)
    assert (res["outcome"] == UNSETTLED).all() and (res["steps_run"] == 120).all()
    # a horizon shorter than check_every: one check, never two quiet ones
    res = sweep(PAPER, samples=20, steps=30, q_spread=0.0, v_spread=0.0, speed_tol=1e6, shape_tol=1e6)
    assert (res["outcome"] == UNSETTLED).all() and (res["steps_run"] == 30).all()
    res = sweep(MIDPOINT, samples=20, steps=100, q_spread=0.0, v_spread=1e155, threads=2)
    # Newton fails computing q_1: the run stopped at q_0 (within the bound), which is where it says it is
    assert (res["outcome"] == FAILED).all() and (res["steps_run"] == 0).all()
    res = sweep(MIDPOINT, samples=20, steps=100, q_spread=1e10, threads=2)
    assert (res["outcome"] == DIVERGED).all() and (res["steps_run"] == 0).all()  # q_0 beyond the bound
    assert np.array_equal(res["q_final"], res["q0"]) and np.array_equal(res["v_final"], res["v0"])
    # a horizon of one step: the only check is at q_1
    for spec_path, folder in ((PAPER, GENERATED / "paper_triangle"), (MIDPOINT, GENERATED / "paper_triangle_midpoint")):
        res = sweep(spec_path, samples=40, steps=1, check_every=1)
        assert (res["outcome"] == UNSETTLED).all() and (res["steps_run"] == 1).all()
        stepper = c_stepper(folder)
        assert np.array_equal(stepper.simulate_batch(res["q0"], res["v0"], 1), res["q_final"])


# ------------------------------------------------------------------ samples and invariance


def test_samples_are_drawn_as_documented() -> None:
    spec = load_spec(PAPER)
    assert spec.initial is not None
    res = sweep(PAPER, samples=250, chunk=100, seed=7, steps=50, q_spread=3.0, v_spread=0.5,
                vary=["d=8:12"], threads=2)
    base_q, base_v = np.array(spec.initial.positions), np.array(spec.initial.velocities)
    for c, (lo, hi) in enumerate(((0, 100), (100, 200), (200, 250))):
        rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(c,)))
        x, y = rng.uniform(-1.0, 1.0, (hi - lo, 3, 2)), rng.uniform(-1.0, 1.0, (hi - lo, 3, 2))
        d = rng.uniform(8.0, 12.0, hi - lo)
        assert np.array_equal(res["q0"][lo:hi], base_q + 3.0 * x)
        assert np.array_equal(res["v0"][lo:hi], base_v + 0.5 * y)
        assert np.array_equal(res["param_d"][lo:hi], d)
    normal = sweep(PAPER, samples=100, seed=7, steps=20, q_spread=3.0, distribution="normal")
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(0,)))
    assert np.array_equal(normal["q0"], base_q + 3.0 * rng.standard_normal((100, 3, 2)))


@pytest.mark.parametrize("case", ["explicit-lanes", "implicit-midpoint"])
def test_threads_and_repeats_change_no_byte(case: str) -> None:
    spec_path, _, target, _, _ = CASES[case]
    opts: dict[str, Any] = dict(samples=1500, steps=500, chunk=400, target=target, **MIXED)
    one = sweep(spec_path, threads=1, **opts)
    two = sweep(spec_path, threads=2, **opts)
    again = sweep(spec_path, threads=2, **opts)
    assert same_arrays(one.arrays, two.arrays) and same_arrays(two.arrays, again.arrays)
    assert len(set(one["outcome"].tolist())) >= 3
    # the chunk size is part of the settings: another one draws other samples (X of all the
    # chunk's samples comes before its Y)
    other = sweep(spec_path, threads=2, **(opts | {"chunk": 1500}))
    assert not np.array_equal(other["v0"][:400], one["v0"][:400])


def test_a_chunk_depends_on_its_index_only() -> None:
    spec = load_spec(PAPER)
    _, small = prepare(spec, settings_for(spec, samples=350, chunk=100, steps=300, **MIXED))
    _, large = prepare(spec, settings_for(spec, samples=1000, chunk=100, steps=300, **MIXED))
    full = sweep(spec, samples=350, chunk=100, steps=300, threads=2, **MIXED)
    for c in range(3):
        a, b = draw(small, c), draw(large, c)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        lo, hi = chunk_range(small.settings, c)
        alone = run_chunk(small, c, threads=1)
        for key in ("q0", "v0", "q_final", "v_final", "steps_run", "outcome"):
            assert np.array_equal(alone[key], full[key][lo:hi]), (c, key)
    # the last, shorter chunk of the small sweep is its own
    last = run_chunk(small, 3)
    assert np.array_equal(last["q_final"], full["q_final"][300:350])


# ------------------------------------------------------------------ run-time parameters


VARIED = {
    # id: (spec, parameter, LO, HI, lanes of the sweep kernel, --target)
    "d-lanes": (PAPER, "d", 8.0, 12.0, 32, None),
    "w-serial-init": (PAPER, "w", 0.5, 2.0, 1, None),
    "h-serial-init": (PAPER, "h", 0.004, 0.006, 1, None),
    "k-implicit": (BARRIER, "k", 10.0, 80.0, 1, 10.0),
}


@pytest.fixture(scope="module")
def runtime_steppers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Stepper]:
    """Each spec of VARIED built with ``runtime: [<parameter>]`` (the stepper the sweep makes)."""
    out: dict[str, Stepper] = {}
    for case, (spec_path, name, *_) in VARIED.items():
        folder = tmp_path_factory.mktemp(f"runtime_{name}")
        spec = with_line(spec_path, folder, extra=f"runtime: [{name}]\n")
        art = build(spec, folder / "out")
        out[case] = vigen.load(folder / "out" / art.name, "c")
    return out


@pytest.mark.parametrize("case", VARIED)
def test_varied_parameters_are_the_runs_own(runtime_steppers: dict[str, Stepper], case: str) -> None:
    spec_path, vary, lo, hi, lanes, target = VARIED[case]
    text = f"{vary}={lo:g}:{hi:g}"
    spec = load_spec(spec_path)
    _, bundle = prepare(spec, settings_for(spec, samples=10, steps=10, vary=[text], target=target))
    assert kernel_for(bundle).lanes == lanes
    steps = 610
    res = sweep(spec_path, samples=300, steps=steps, vary=[text], target=target, threads=2, **MIXED)
    values = res[f"param_{vary}"]
    assert values.shape == (300,) and values.dtype == np.float64
    assert (values >= lo).all() and (values <= hi).all() and values.std() > 0.2 * (hi - lo)
    seen = check_against_reference(res, runtime_steppers[case], spec_path, steps=steps, every=3, vary=vary,
                                   speed_tol=MIXED["speed_tol"], bound=MIXED["bound"], target=target)
    assert seen["target"] and (seen["unsettled"] or seen["elsewhere"]), seen
    # the values matter: the same samples at the spec's value end elsewhere
    plain = sweep(spec_path, samples=300, steps=steps, target=target, threads=2, **MIXED)
    assert np.array_equal(plain["q0"], res["q0"])
    assert not np.array_equal(plain["q_final"], res["q_final"])
    # and threads do not
    assert same_arrays(sweep(spec_path, samples=300, steps=steps, vary=[text], target=target, threads=1,
                             **MIXED).arrays, res.arrays)


def test_varied_d_is_each_runs_target() -> None:
    # from the spec's state at rest, every run settles at its own d: target, never elsewhere
    res = sweep(PAPER, samples=64, steps=3000, q_spread=0.0, v_spread=0.0, vary=["d=9:11"], threads=2)
    assert (res["outcome"] == TARGET).all(), res.summary["counts"]
    q = res["q_final"]
    lengths = np.linalg.norm(q[:, [0, 1, 0]] - q[:, [1, 2, 2]], axis=2)
    assert (np.abs(lengths - res["param_d"][:, None]) <= 1e-2 * res["param_d"][:, None]).all()
    # a fixed --target with a varied d: the target is the given one
    fixed = sweep(PAPER, samples=64, steps=3000, q_spread=0.0, v_spread=0.0, vary=["d=9:11"], target=10.0)
    far = np.abs(res["param_d"] - 10.0) > 0.2
    assert far.any() and (fixed["outcome"][far] == ELSEWHERE).all()


# ------------------------------------------------------------------ slice


def test_slice_is_a_grid_with_a_basin_map(tmp_path: Path) -> None:
    spec = load_spec(PAPER)
    assert spec.initial is not None
    res = sweep(PAPER, tmp_path, slice_agent=0, grid=12, steps=1500, q_spread=25.0, bound=2.0, samples=5,
                threads=2)
    grid_x, grid_y, basin = res["grid_x"], res["grid_y"], res["basin"]
    assert basin.shape == (12, 12) and grid_x.shape == grid_y.shape == (12,)
    assert res.summary["samples"] == 144 == len(res["outcome"])
    base_q, base_v = np.array(spec.initial.positions), np.array(spec.initial.velocities)
    axis = np.linspace(-1.0, 1.0, 12) * 25.0
    assert np.array_equal(grid_x, base_q[0, 0] + axis) and np.array_equal(grid_y, base_q[0, 1] + axis)
    for g in range(144):
        r, c = divmod(g, 12)
        assert basin[r, c] == res["outcome"][g]
        assert res["q0"][g, 0, 0] == grid_x[c] and res["q0"][g, 0, 1] == grid_y[r]
        assert np.array_equal(res["q0"][g, 1:], base_q[1:]) and np.array_equal(res["v0"][g], base_v)
    assert {TARGET, DIVERGED} <= set(basin.ravel().tolist())  # a basin with a boundary
    folder = tmp_path / "paper_triangle"
    assert {"sweep.npz", "sweep.json", "basin.png", "outcomes.png"} <= {p.name for p in folder.iterdir()}
    for png in ("basin.png", "outcomes.png"):
        assert (folder / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((folder / "sweep.json").read_text(encoding="utf-8"))
    assert summary["kind"] == "vigen-sweep" and summary["name"] == "paper_triangle"
    assert sum(summary["counts"].values()) == summary["samples"] == 144
    assert summary["counts"] == {k: int((res["outcome"] == i).sum()) for i, k in enumerate(OUTCOMES)}
    with np.load(folder / "sweep.npz") as z:
        assert np.array_equal(z["basin"], basin) and np.array_equal(z["grid_x"], grid_x)
    assert not (tmp_path / ".paper_triangle.sweep").exists()


# ------------------------------------------------------------------ resume


RESUME: dict[str, Any] = {"samples": 500, "chunk": 100, "steps": 300, "threads": 2, "pictures": False, **MIXED}


def interrupt_after(chunks: int, calls: list[tuple[int, int, int]]) -> Callable[[int, int, int], None]:
    def progress(done: int, total: int, samples: int) -> None:
        calls.append((done, total, samples))
        if done == chunks:
            raise KeyboardInterrupt

    return progress


def recorder(calls: list[tuple[int, int, int]]) -> Callable[[int, int, int], None]:
    def progress(done: int, total: int, samples: int) -> None:
        calls.append((done, total, samples))

    return progress


def interrupted(out: Path, **opts: Any) -> list[tuple[int, int, int]]:
    calls: list[tuple[int, int, int]] = []
    with pytest.raises(Interrupted, match="2 of 5 chunks"):
        sweep(PAPER, out, progress=interrupt_after(2, calls), **(RESUME | opts))
    assert calls == [(0, 5, 0), (1, 5, 100), (2, 5, 200)]
    work = out / ".paper_triangle.sweep"
    assert sorted(p.name for p in work.glob("chunk_*.npz")) == ["chunk_000000.npz", "chunk_000001.npz"]
    return calls


def test_resume_computes_only_the_missing_chunks(tmp_path: Path) -> None:
    fresh = sweep(PAPER, **RESUME)
    interrupted(tmp_path)
    assert not (tmp_path / "paper_triangle").exists()
    calls: list[tuple[int, int, int]] = []
    res = sweep(PAPER, tmp_path, resume=True, progress=recorder(calls), **RESUME)
    assert calls[0] == (2, 5, 200) and calls[-1] == (5, 5, 500)
    assert same_arrays(res.arrays, fresh.arrays)
    assert not (tmp_path / ".paper_triangle.sweep").exists()
    with np.load(tmp_path / "paper_triangle" / "sweep.npz") as z:
        assert same_arrays({k: z[k] for k in z.files}, fresh.arrays)


@pytest.mark.parametrize("damage", ["truncated", "empty", "flipped-byte", "other-index"])
def test_resume_recomputes_a_damaged_chunk(tmp_path: Path, damage: str) -> None:
    fresh = sweep(PAPER, **RESUME)
    interrupted(tmp_path)
    path = tmp_path / ".paper_triangle.sweep" / "chunk_000001.npz"
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "flipped-byte":
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(flipped))
    else:  # chunk 0's file under chunk 1's name
        path.write_bytes((tmp_path / ".paper_triangle.sweep" / "chunk_000000.npz").read_bytes())
    calls: list[tuple[int, int, int]] = []
    res = sweep(PAPER, tmp_path, resume=True, progress=recorder(calls), **RESUME)
    assert calls[0] == (1, 5, 100)  # chunk 0 kept, chunk 1 computed again
    assert same_arrays(res.arrays, fresh.arrays)


def test_resume_with_other_settings_reuses_nothing(tmp_path: Path) -> None:
    interrupted(tmp_path)
    for change in ({"steps": 310}, {"seed": 1}, {"speed_tol": 0.2}):
        calls: list[tuple[int, int, int]] = []
        res = sweep(PAPER, tmp_path, resume=True, progress=recorder(calls), **(RESUME | change))
        assert calls[0] == (0, 5, 0), change
        assert same_arrays(res.arrays, sweep(PAPER, **(RESUME | change)).arrays), change
        interrupted(tmp_path)  # the chunks of the original settings again


def test_resume_needs_an_output_folder() -> None:
    with pytest.raises(UserError, match="resume"):
        sweep(PAPER, samples=10, steps=10, resume=True)


def test_ctrl_c_exits_130_saying_what_was_kept(tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = [sys.executable, "-m", "vigen.cli", "sweep", str(PAPER), "-o", str(out), "--samples", "200000",
            "--chunk", "1000", "--steps", "3000", "--no-early-exit", "--threads", "1", "--no-pictures", "--quiet"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    work = out / ".paper_triangle.sweep"
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if work.is_dir() and len(list(work.glob("chunk_*.npz"))) >= 2:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    kept = len(list(work.glob("chunk_*.npz")))
    said = re.search(r"\b(\d+) of 200 chunks are saved", err)
    assert said is not None and kept >= 2, err
    # (kept + 1: a Ctrl-C during a chunk's save, test_an_interrupted_save_is_not_counted)
    assert int(said.group(1)) in (kept, kept + 1), err
    assert not (out / "paper_triangle").exists()


def test_an_interrupted_save_is_not_counted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A Ctrl-C that lands while a finished chunk is being written: the message must count
    the chunk files that are there (a resume finds only those)."""
    import vigen.sweeper as sweeper

    real = sweeper._save_chunk
    saves = []

    def save(work: Path, key: str, chunk: dict[str, Any]) -> None:
        saves.append(int(chunk["index"]))
        if len(saves) == 3:
            raise KeyboardInterrupt  # as a SIGINT would, inside np.savez
        real(work, key, chunk)

    monkeypatch.setattr(sweeper, "_save_chunk", save)
    with pytest.raises(Interrupted) as caught:
        sweep(PAPER, tmp_path, **RESUME)
    files = sorted((tmp_path / ".paper_triangle.sweep").glob("chunk_*.npz"))
    # Chunk files are written by a background thread while the next chunk runs: the others
    # may be written, the interrupted one is not, and the message counts what is there.
    assert 2 <= len(files) <= 4 and len(saves) >= 3
    assert f"{len(files)} of 5 chunks are saved" in str(caught.value), str(caught.value)
    assert not (tmp_path / ".paper_triangle.sweep" / f"chunk_{saves[2]:06d}.npz").exists()


# ------------------------------------------------------------------ the output folder


def tree(folder: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in folder.rglob("*")}


def test_a_stepper_folder_is_never_replaced(tmp_path: Path) -> None:
    build(PAPER, tmp_path / "out")
    assert (tmp_path / "out" / "paper_triangle" / "manifest.json").is_file()
    before = tree(tmp_path)
    with pytest.raises(UserError, match="not a vigen sweep folder"):
        sweep(PAPER, tmp_path / "out", samples=100, steps=50)
    assert tree(tmp_path) == before
    proc = run_vigen("sweep", str(PAPER), "-o", str(tmp_path / "out"), "--samples", "100", "--steps", "50")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert tree(tmp_path) == before


def test_an_earlier_sweep_is_replaced(tmp_path: Path) -> None:
    sweep(PAPER, tmp_path, samples=100, steps=50)
    again = sweep(PAPER, tmp_path, samples=120, steps=50)
    with np.load(tmp_path / "paper_triangle" / "sweep.npz") as z:
        assert np.array_equal(z["q0"], again["q0"])
    (tmp_path / "paper_triangle" / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(UserError, match="notes.txt"):
        sweep(PAPER, tmp_path, samples=100, steps=50)
    assert (tmp_path / "paper_triangle" / "notes.txt").read_text(encoding="utf-8") == "mine"


# ------------------------------------------------------------------ the command line


BAD_SPEC = "name: x\n  agents: [\n"

BAD_OPTIONS: dict[str, tuple[list[str], str]] = {
    "unknown-vary": (["--vary", "zz=1:2"], "zz"),
    "vary-lo-above-hi": (["--vary", "d=12:8"], "d=12:8"),
    "vary-not-positive": (["--vary", "d=-1:2"], "positive"),
    "vary-malformed": (["--vary", "d=abc"], "NAME=LO:HI"),
    "samples-0": (["--samples", "0"], "samples"),
    "slice-out-of-range": (["--slice", "7"], "slice"),
    "slice-with-vary": (["--slice", "0", "--vary", "d=8:12"], "--vary"),
    "check-every-0": (["--check-every", "0"], "check_every"),
    "bound-1": (["--bound", "1"], "bound"),
}

BAD_SETTINGS: dict[str, tuple[dict[str, Any], str]] = {
    "vary-not-a-number": ({"vary": ["d=1:x"]}, "NAME=LO:HI"),
    "vary-twice": ({"vary": ["d=8:12", "d=9:10"]}, "twice"),
    "vary-nan": ({"vary": ["d=nan:1"]}, "finite"),
    "vary-w-negative": ({"vary": ["w=-1:1"]}, "nonnegative"),
    "vary-h-zero": ({"vary": ["h=0:1"]}, "positive"),
    "target-count": ({"target": [1.0, 2.0]}, "target"),
    "target-zero": ({"target": 0.0}, "target"),
    "negative-spread": ({"q_spread": -1.0}, "q_spread"),
    "nan-tolerance": ({"shape_tol": float("nan")}, "shape_tol"),
    "steps-0": ({"steps": 0}, "steps"),
    "chunk-0": ({"chunk": 0}, "chunk"),
    "grid-1": ({"slice_agent": 0, "grid": 1}, "grid"),
    "distribution": ({"distribution": "cauchy"}, "distribution"),
    "threads-0": ({"threads": 0}, "threads"),
    "workers-negative": ({"workers": -1}, "workers"),
    "scheduler-empty": ({"scheduler": " "}, "scheduler"),
}


@pytest.mark.parametrize("case", BAD_SETTINGS)
def test_bad_settings_raise_user_error_before_writing(tmp_path: Path, case: str) -> None:
    opts, needle = BAD_SETTINGS[case]
    with pytest.raises(UserError, match=re.escape(needle)):
        sweep(PAPER, tmp_path / "out", **({"samples": 100, "steps": 50} | opts))
    assert list(tmp_path.iterdir()) == []


def test_a_potential_without_distances_needs_a_target() -> None:
    with pytest.raises(UserError, match="--target"):
        sweep(BARRIER, samples=10, steps=10)


def one_error(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and needle in lines[0], proc.stderr


@pytest.mark.parametrize("case", BAD_OPTIONS)
def test_bad_options_exit_2_before_writing(tmp_path: Path, case: str) -> None:
    args, needle = BAD_OPTIONS[case]
    proc = run_vigen("sweep", str(PAPER), "-o", str(tmp_path / "out"), "--steps", "50", *args, cwd=tmp_path)
    one_error(proc, needle)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("case", ["missing", "syntax-error"])
def test_bad_spec_files_exit_2(tmp_path: Path, case: str) -> None:
    spec = tmp_path / "spec.yaml"
    if case == "syntax-error":
        spec.write_text(BAD_SPEC, encoding="utf-8")
    proc = run_vigen("sweep", str(spec), "-o", str(tmp_path / "out"), cwd=tmp_path)
    one_error(proc, "spec.yaml")
    assert [p.name for p in tmp_path.iterdir()] == (["spec.yaml"] if case == "syntax-error" else [])


def test_a_small_run_writes_the_arrays(tmp_path: Path) -> None:
    common = [str(PAPER), "--samples", "300", "--steps", "200", "--check-every", "20"]
    loud, quiet = (subprocess.Popen([sys.executable, "-m", "vigen.cli", "sweep", *common, "-o", str(tmp_path / name),
                                     *extra], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                   for name, extra in (("loud", ["--threads", "2"]), ("quiet", ["--quiet"])))
    out, err = loud.communicate(timeout=300)
    assert loud.returncode == 0, err
    summary = out.strip().splitlines()
    assert len(summary) == 1 and re.match(r"paper_triangle: 300 samples in [\d.]+ s \(local\): target \d+, "
                                          r"elsewhere \d+, diverged \d+, unsettled \d+, failed \d+; wrote ",
                                          summary[0]), out
    out, err = quiet.communicate(timeout=300)
    assert quiet.returncode == 0 and out == "" and err == "", err
    files = {p.name for p in (tmp_path / "quiet" / "paper_triangle").iterdir()}
    assert files == {"sweep.npz", "sweep.json", "outcomes.png"}
    api = sweep(PAPER, samples=300, steps=200, check_every=20)
    with np.load(tmp_path / "quiet" / "paper_triangle" / "sweep.npz") as z, \
            np.load(tmp_path / "loud" / "paper_triangle" / "sweep.npz") as z_loud:
        assert set(z.files) == {"q0", "v0", "q_final", "v_final", "steps_run", "outcome", "outcome_names"}
        assert list(z["outcome_names"]) == list(OUTCOMES)
        assert z["q0"].shape == (300, 3, 2) and z["steps_run"].dtype == np.int64 and z["outcome"].dtype == np.int8
        assert same_arrays({k: z[k] for k in z.files}, api.arrays)
        assert same_arrays({k: z[k] for k in z.files}, {k: z_loud[k] for k in z_loud.files})


def test_hash_seed_changes_nothing(tmp_path: Path) -> None:
    """Each run generates its stepper afresh (its own empty compile cache) under another hash
    seed; the two run at once."""
    runs = []
    for seed in ("1", "2"):
        cache = tmp_path / f"cache{seed}"
        cache.mkdir(mode=0o700)
        env = dict(os.environ, PYTHONHASHSEED=seed, VIGEN_CACHE=str(cache))
        args = ["sweep", str(BARRIER), "-o", str(tmp_path / seed), "--samples", "300", "--steps", "300",
                "--target", "10", "--speed-tol", "0.5", "--threads", "1", "--quiet", "--no-pictures"]
        runs.append(subprocess.Popen([sys.executable, "-m", "vigen.cli", *args], env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True))
    arrays = []
    for seed, proc in zip(("1", "2"), runs):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        assert any((tmp_path / f"cache{seed}" / "sweep-sources").iterdir())
        with np.load(tmp_path / seed / "barrier_triangle" / "sweep.npz") as z:
            arrays.append({k: z[k] for k in z.files})
    assert same_arrays(arrays[0], arrays[1])
    assert len(set(arrays[0]["outcome"].tolist())) >= 2
