"""Defects an outside try found in ``vigen sweep`` (each test failed before its fix).

The try saw only the README and the documents: it varied ambiguous names, made Newton fail,
drove an oscillator whose turning point fell on the horizon, planted files in the work
folder, forged a chunk, and mixed options that do not go together.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import EXAMPLES, GENERATED, run_vigen
from vigen.errors import Interrupted, UserError
from vigen.sweeper import sweep

PAPER = EXAMPLES / "paper_triangle.yaml"
MIDPOINT = GENERATED / "paper_triangle_midpoint" / "spec.yaml"
FAILED, UNSETTLED, ELSEWHERE = 4, 3, 1


def _variant(tmp_path: Path, name: str, old: str, new: str, source: Path = PAPER) -> Path:
    text = source.read_text()
    assert old in text, old
    path = tmp_path / f"{name}.yaml"
    path.write_text(text.replace(old, new).replace("name: paper_triangle", f"name: {name}"))
    return path


@pytest.mark.parametrize("name,old,new,vary", [
    # w: a potential parameter and the consensus gain
    ("amb_w", "  type: distance\n  distance: 10.0",
     '  type: expression\n  expr: "(dot(r, r) - w**2)**2/4"\n  parameters: {w: 10.0}', "w=9:11"),
    # h: a potential parameter and the step
    ("amb_h", "  type: distance\n  distance: 10.0",
     '  type: expression\n  expr: "(dot(r, r) - h**2)**2/4"\n  parameters: {h: 10.0}', "h=9:11"),
    # d: the distance and a force parameter
    ("amb_d", "  type: consensus\n  gain: 1.0", '  type: expression\n  expr: "-d*(v_i - v_j)"\n  parameters: {d: 1.0}',
     "d=0.5:2"),
])
def test_an_ambiguous_name_is_not_varied(tmp_path: Path, name: str, old: str, new: str, vary: str) -> None:
    spec = _variant(tmp_path, name, old, new)
    with pytest.raises(UserError, match="ambiguous"):
        sweep(spec, samples=10, vary=[vary], target=10.0)
    proc = run_vigen("sweep", str(spec), "-o", str(tmp_path / "out"), "--samples", "10", "--vary", vary,
                     "--target", "10", "--quiet")
    assert proc.returncode == 2 and "ambiguous" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_sweep_json_says_what_a_varied_name_is(tmp_path: Path) -> None:
    res = sweep(PAPER, tmp_path, samples=50, steps=100, vary=["w=0.5:2", "d=8:12"], pictures=False)
    assert res.summary["varied"] == {"w": "force.gain (of a consensus force)",
                                     "d": "potential.distance (of a distance potential)"}


def test_a_failed_newton_step_stops_at_the_last_state(tmp_path: Path) -> None:
    """Newton's cap of 2 iterations: the runs fail; q_final is the state they reached (q_0
    when q_1 failed), never the iterate Newton gave up on."""
    text = MIDPOINT.read_text()
    head, _, rest = text.partition("  newton:\n")
    body = rest.split("\n")
    while body and body[0].startswith("    "):  # drop the spec's own newton block
        body.pop(0)
    spec = tmp_path / "midfail.yaml"
    spec.write_text((head + "  newton: {tolerance: 1.0e-15, max_iterations: 2}\n" + "\n".join(body))
                    .replace("name: paper_triangle_midpoint", "name: midfail"))
    res = sweep(spec, samples=20, q_spread=20.0, v_spread=5.0, steps=200)
    assert (res["outcome"] == FAILED).all() and (res["steps_run"] == 0).all()
    assert np.array_equal(res["q_final"], res["q0"]) and np.array_equal(res["v_final"], res["v0"])


def test_a_failure_mid_run_reports_the_state_before_it() -> None:
    import vigen
    from vigen.errors import StepFailure

    res = sweep(MIDPOINT, samples=60, steps=300, vary=["h=0.05:0.5"], q_spread=10.0)
    failed = np.flatnonzero((res["outcome"] == FAILED) & (res["steps_run"] >= 2))
    assert failed.size, "some runs should fail after a few steps"
    base = vigen.load(GENERATED / "paper_triangle_midpoint", "python")
    for b in failed[:5]:
        k = int(res["steps_run"][b])
        h = float(res["param_h"][b])
        # the h of the run, through a stepper of the same spec with runtime: [h] (built by the sweep)
        from vigen.spec import load_spec
        from vigen.sweeper import kernel_for, prepare, settings_for

        spec = load_spec(MIDPOINT)
        _, bundle = prepare(spec, settings_for(spec, samples=1, vary=["h=0.05:0.5"]))
        st = kernel_for(bundle).stepper.with_params({"h": h})
        with pytest.raises(StepFailure) as caught:
            st.simulate(res["q0"][b], res["v0"][b], 300)
        traj = caught.value.trajectory  # type: ignore[attr-defined]
        assert caught.value.step == k + 1 and np.array_equal(res["q_final"][b], traj[k])
        assert np.array_equal(res["v_final"][b], (traj[k] - traj[k - 1]) / h)
    del base


def test_the_horizon_is_compared_with_a_check_k_steps_before(tmp_path: Path) -> None:
    """Two agents on a line, no damping, 1.5 apart at rest: they oscillate for ever; the first
    turning point is at step 3261. A horizon one step after a check at that turning point
    must not call the run settled."""
    spec = tmp_path / "osc.yaml"
    spec.write_text("""name: osc
dimension: 1
agents: 2
graph:
  edges: [[0, 1]]
potential:
  type: distance
  distance: 1.0
force:
  type: none
discretization:
  step: 0.001
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions: [[0.0], [1.5]]
  velocities: [[0.0], [0.0]]
""")
    # K = 1087: grid checks at 1087, 2174, 3261 (the turning point), horizon 3262, shadow 2175.
    # Compared with 3261 (one step before) the horizon looked settled; compared with 2175 it is not.
    for k_every, steps in ((1087, 3262), (2000, 3262), (1000, 3262)):
        res = sweep(spec, samples=1, q_spread=0.0, v_spread=0.0, check_every=k_every, steps=steps)
        assert int(res["outcome"][0]) == UNSETTLED, (k_every, steps, int(res["outcome"][0]))
    # What two checks K apart cannot tell (math.md 8): K a multiple of the half-period, 3261.
    res = sweep(spec, samples=1, q_spread=0.0, v_spread=0.0, check_every=3261, steps=6522)
    assert int(res["outcome"][0]) == ELSEWHERE


def _interrupted(out: Path) -> None:
    def stop(done: int, total: int, samples: int) -> None:
        if done >= 2:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted):
        sweep(PAPER, out, samples=500, chunk=100, steps=300, progress=stop)


def test_resume_with_a_foreign_file_is_refused_before_any_work(tmp_path: Path) -> None:
    _interrupted(tmp_path)
    work = tmp_path / ".paper_triangle.sweep"
    (work / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="notes.txt"):
        sweep(PAPER, tmp_path, samples=500, chunk=100, steps=300, resume=True)
    assert (work / "notes.txt").read_text() == "mine" and not (tmp_path / "paper_triangle").exists()
    (work / "notes.txt").unlink()
    (work / "chunk_000004.npz").mkdir()  # a folder where a chunk file would go
    with pytest.raises(UserError, match="chunk_000004.npz"):
        sweep(PAPER, tmp_path, samples=500, chunk=100, steps=300, resume=True)
    (work / "chunk_000004.npz").rmdir()
    with pytest.raises(UserError, match="notes.txt"):  # nor does a run without --resume delete them
        (work / "notes.txt").write_text("mine")
        sweep(PAPER, tmp_path, samples=500, chunk=100, steps=300)
    assert (work / "notes.txt").exists()


def test_a_forged_chunk_is_computed_again(tmp_path: Path) -> None:
    """A chunk file rewritten with its own key and index but other outcomes."""
    fresh = sweep(PAPER, samples=500, chunk=100, steps=300)
    _interrupted(tmp_path)
    path = tmp_path / ".paper_triangle.sweep" / "chunk_000001.npz"
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["outcome"] = np.full_like(data["outcome"], ELSEWHERE)
    with open(path, "wb") as fh:
        np.savez(fh, **data)
    res = sweep(PAPER, tmp_path, samples=500, chunk=100, steps=300, resume=True)
    for key in ("q_final", "v_final", "steps_run", "outcome"):
        assert np.array_equal(res[key], fresh[key]), key


def test_options_that_do_not_go_together(tmp_path: Path) -> None:
    proc = run_vigen("sweep", str(PAPER), "-o", str(tmp_path / "o"), "--workers", "2", "--scheduler",
                     "tcp://127.0.0.1:1", "--quiet")
    assert proc.returncode == 2 and "--workers" in proc.stderr and not (tmp_path / "o").exists()
    for bad, match in (({"vary": "w=1:2"}, "one string"), ({"target": "10"}, "target"),
                       ({"pictures": "no"}, "pictures"), ({"resume": 1}, "resume"),
                       ({"vary": ["w=1_0:2"]}, "not a finite number")):
        with pytest.raises(UserError, match=match):
            sweep(PAPER, samples=10, **bad)  # type: ignore[arg-type]


def test_an_unreachable_scheduler_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "new" / "deeper"
    proc = run_vigen("sweep", str(PAPER), "-o", str(out), "--samples", "10", "--scheduler", "tcp://127.0.0.1:1",
                     "--quiet")
    assert proc.returncode == 2 and "cannot connect" in proc.stderr
    assert not (tmp_path / "new").exists()


@pytest.mark.slow
def test_ctrl_c_at_the_terminal_with_workers_is_one_line(tmp_path: Path) -> None:
    """A terminal's Ctrl-C signals the whole process group, Dask's workers included: they
    must not print a traceback each; the sweep says what it kept, in one line."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "vigen.cli", "sweep", str(PAPER), "-o", str(out), "--samples",
                             "3000000", "--no-early-exit", "--workers", "2", "--quiet"],
                            start_new_session=True, stderr=subprocess.PIPE, text=True)
    work = out / ".paper_triangle.sweep"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (work.is_dir() and any(work.glob("chunk_*.npz"))):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "--resume" in err and "Traceback" not in err, err


# ------------------------------------------------------------------ the second outside try


def test_a_run_that_fails_at_q0_beyond_the_bound_is_diverged(tmp_path: Path) -> None:
    """Newton fails computing q_1 (huge velocities); q_0 has an edge of 20.2 > 1.5 x 10."""
    res = sweep(MIDPOINT, samples=10, q_spread=0.0, v_spread=1e155, bound=1.5, steps=100)
    assert (res["outcome"] == 2).all() and (res["steps_run"] == 0).all()
    res = sweep(MIDPOINT, samples=10, q_spread=0.0, v_spread=1e155, bound=100.0, steps=100)
    assert (res["outcome"] == FAILED).all()


def test_a_folder_that_appears_during_the_sweep_is_not_replaced(tmp_path: Path) -> None:
    """`vigen build` (or a user) writes OUT/<name> while the sweep runs: the sweep refuses to
    replace it at the end and keeps its chunks for --resume."""
    from vigen.build import build

    made: list[bool] = []

    def meanwhile(done: int, total: int, samples: int) -> None:
        if done == 1 and not made:
            build(PAPER, tmp_path)  # a stepper folder at tmp_path/paper_triangle
            made.append(True)

    with pytest.raises(UserError, match="changed while the sweep ran"):
        sweep(PAPER, tmp_path, samples=300, chunk=100, steps=200, progress=meanwhile)
    assert (tmp_path / "paper_triangle" / "manifest.json").exists()
    assert len(list((tmp_path / ".paper_triangle.sweep").glob("chunk_*.npz"))) == 3


def test_a_chunk_edited_in_place_is_computed_again(tmp_path: Path) -> None:
    """One float of q_final changed, the file rewritten well formed (new CRCs)."""
    fresh = sweep(PAPER, samples=500, chunk=100, steps=300)
    _interrupted(tmp_path)
    path = tmp_path / ".paper_triangle.sweep" / "chunk_000001.npz"
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["q_final"][50, 1, 0] += 1.0
    data["steps_run"][7] = -1
    with open(path, "wb") as fh:
        np.savez(fh, **data)
    res = sweep(PAPER, tmp_path, samples=500, chunk=100, steps=300, resume=True)
    for key in ("q_final", "v_final", "steps_run", "outcome"):
        assert np.array_equal(res[key], fresh[key]), key


@pytest.mark.parametrize("bad,match", [
    ({"spec": None}, "spec"), ({"spec": 5}, "spec"), ({"spec": b"x.yaml"}, "spec"),
    ({"out": 5}, "out"), ({"out": b"x"}, "out"), ({"progress": 5}, "progress"),
])
def test_api_arguments_of_the_wrong_type(tmp_path: Path, bad: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"spec": PAPER, "samples": 10} | bad
    if "out" not in bad:
        args["out"] = tmp_path / "o"
    with pytest.raises(UserError, match=match):
        sweep(**args)  # type: ignore[arg-type]
    assert not (tmp_path / "o").exists()


def test_one_name_for_an_agent_and_an_edge_parameter_is_refused(tmp_path: Path) -> None:
    """It was an internal error (a symbol with no value in the CasADi kernels) in build,
    simulate and sweep alike."""
    text = PAPER.read_text().replace("name: paper_triangle", "name: amb_b").replace(
        "force:\n  type: consensus\n  gain: 1.0",
        'force:\n  type: expression\n  expr: "-b*(v_i - v_j)"\n  parameters: {b: 1.0}\n'
        'agent_force:\n  type: expression\n  expr: "-b*v"\n  parameters: {b: 0.5}')
    spec = tmp_path / "amb_b.yaml"
    spec.write_text(text)
    for args in (("build", str(spec), "-o", str(tmp_path / "b")),
                 ("sweep", str(spec), "-o", str(tmp_path / "s"), "--samples", "10", "--quiet")):
        proc = run_vigen(*args)
        assert proc.returncode == 2, proc.stderr
        assert "agent_force.parameters.b: also a force parameter" in proc.stderr and "Traceback" not in proc.stderr
