"""Region-of-attraction sweeps on the paper's triangle: samples per second against the scalar stepper.

Run from the repository top:

    python benchmarks/bench_sweep.py [--quick] [--json FILE] [--repeats 5] [--no-dask] [--no-jax]

Everything is measured in this one run, its baseline included, repetitions interleaved
(the order of the configurations rotates every repetition); the tables give medians and
ratios. Machines here are noisy: compare the ratios of one run, not absolute numbers.

1. Baseline: the embedded C stepper's ``simulate_batch`` (``vigen.load(generated/paper_triangle,
   "c")``, one core, no early exit) on ``--samples`` x ``--steps``, from the very initial
   states the sweep draws (and its final states must equal the sweep kernel's, bit for bit).
2. The sweep kernel through ``vigen.sweeper.sweep(spec, None, ...)``: early exit off / on,
   threads 1 / 2; both ``summary["run"]["seconds"]`` (the chunks only) and the wall clock
   around the call (spec loading and the stepper's sources from their cache included).
   Speed-up = baseline seconds / sweep seconds; ns per sample-step over samples x steps
   (and, with early exit, per step actually run).
3. The whole command, ``vigen sweep examples/paper_triangle.yaml -o TMP --quiet`` in a child
   process: 10^6 x 2000 without early exit, the same with early exit, the default sweep, and
   ``vigen --version`` (the interpreter and CLI start-up floor); the issue's goals (10^6 x 2000
   without early exit under 6 s on 2 cores; with early exit, under half of that).
4. Dask: the same chunks (``--dask-samples``, ``--chunk``, no early exit) on an embedded
   ``LocalCluster`` (``workers=2``) and on a real ``dask scheduler`` with two ``dask worker
   --nworkers 1 --nthreads 1`` processes started here, against the local threaded run
   (threads 2); the goal is within 1.5x of local.
5. JAX (only if ``import jax`` works): ``jit(vmap(jit(rk4)))``, fixed-step RK4 (h = 0.005,
   float64) of the continuous model of docs/math.md section 1, m q_i'' = -sum_j (|q_ij|^2 -
   d^2) q_ij - w sum_j (v_i - v_j) (m 1, d 10, w 1), on the same samples; compile time
   excluded and reported apart, timed with ``block_until_ready``. RK4 does four force
   evaluations per step against the variational integrator's one.

``--quick`` (a smoke test, about 20 s) uses small sizes and one repetition of sections 3 and
4; the goals are then not judged. ``--json FILE`` writes every measurement (``-``: stdout).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import vigen
from vigen import sweeper

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "examples" / "paper_triangle.yaml"
STEPPER = ROOT / "generated" / "paper_triangle"
GOAL_NO_EXIT = 6.0
"""Seconds: 10^6 samples x 2000 steps without early exit, the whole command, 2 cores."""
GOAL_EARLY = GOAL_NO_EXIT / 2
"""Seconds: with early exit, half of that."""
GOAL_DASK = 1.5
"""Dask wall time / local threaded wall time, same chunks."""


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs))


def rotated(items: Sequence[Any], rep: int) -> list[Any]:
    """``items`` starting at ``rep % len``: each configuration leads one repetition in turn."""
    k = rep % len(items)
    return [*items[k:], *items[:k]]


def load_note(results: dict[str, Any], section: str) -> None:
    """Print (and keep) the 1-minute load average: other processes on the machine change the absolute numbers."""
    load = os.getloadavg()[0]
    results.setdefault("load_average_1min", {})[section] = load
    print(f"(load average {load:.2f} on {os.cpu_count()} cores)\n", flush=True)


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(flush=True)


# ------------------------------------------------------------------ sections 1 and 2


def sweep_call(samples: int, steps: int, early_exit: bool, threads: int, **extra: Any) -> tuple[float, Any]:
    """One ``vigen.sweeper.sweep`` call without output folder: (wall seconds, SweepOutcome)."""
    t0 = time.perf_counter()
    res = sweeper.sweep(SPEC, None, samples=samples, steps=steps, early_exit=early_exit, threads=threads, **extra)
    return time.perf_counter() - t0, res


def kernel_section(args: argparse.Namespace, results: dict[str, Any]) -> dict[str, Any]:
    n, steps = args.samples, args.steps
    print(f"## 1-2. Scalar simulate_batch against the sweep kernel: {n} samples x {steps} steps, "
          f"median of {args.repeats}\n")
    load_note(results, "kernel")
    stepper = vigen.load(STEPPER, "c")
    _, ref = sweep_call(n, steps, False, 1)  # warm-up: sources, kernel, and the samples themselves
    q0s = np.ascontiguousarray(ref["q0"])
    v0s = np.ascontiguousarray(ref["v0"])
    base_final = stepper.simulate_batch(q0s, v0s, steps)
    same = float(np.max(np.abs(base_final - ref["q_final"])))
    sweep_call(n, steps, True, 2)

    configs: list[tuple[str, bool, int]] = [(f"sweep, early exit {'on' if ee else 'off'}, threads {t}", ee, t)
                                            for ee in (False, True) for t in (1, 2)]
    base_label = "scalar simulate_batch (C, 1 core, no early exit)"
    times: dict[str, list[float]] = {base_label: []}
    walls: dict[str, list[float]] = {}
    steps_run: dict[str, float] = {}
    for label, _, _ in configs:
        times[label], walls[label] = [], []
    jobs: list[str] = [base_label] + [c[0] for c in configs]
    by_label = {c[0]: c for c in configs}
    for rep in range(args.repeats):
        for label in rotated(jobs, rep):
            if label == base_label:
                t0 = time.perf_counter()
                stepper.simulate_batch(q0s, v0s, steps)
                times[label].append(time.perf_counter() - t0)
                continue
            _, ee, t = by_label[label]
            wall, res = sweep_call(n, steps, ee, t)
            times[label].append(float(res.summary["run"]["seconds"]))
            walls[label].append(wall)
            steps_run[label] = float(res.summary["steps_run_mean"])

    base = median(times[base_label])
    nominal = n * steps
    rows = [[base_label, f"{base:.4f}", f"{base:.4f}", f"{n / base:,.0f}", f"{base / nominal * 1e9:.2f}",
             f"{base / nominal * 1e9:.2f}", "1.00", "1.00", "-"]]
    out_rows: dict[str, Any] = {base_label: {"seconds": times[base_label], "median": base}}
    for label, _, _ in configs:
        chunks, wall = median(times[label]), median(walls[label])
        ran = n * steps_run[label]
        rows.append([label, f"{chunks:.4f}", f"{wall:.4f}", f"{n / chunks:,.0f}", f"{chunks / nominal * 1e9:.2f}",
                     f"{chunks / ran * 1e9:.2f}", f"{base / chunks:.2f}", f"{base / wall:.2f}",
                     f"{(wall - chunks) * 1e3:.1f}"])
        out_rows[label] = {"chunk_seconds": times[label], "wall_seconds": walls[label], "median_chunks": chunks,
                           "median_wall": wall, "steps_run_mean": steps_run[label], "speedup_chunks": base / chunks,
                           "speedup_wall": base / wall}
    print(f"sweep kernel (early exit off) final states vs simulate_batch, max |diff|: {same:.1e}; "
          f"steps run per sample with early exit: {steps_run[configs[2][0]]:.0f} of {steps}; chunks = "
          "summary['run']['seconds'] (vigen rounds it to 1 ms), wall = around the sweep() call\n")
    table(["config", "median s (chunks)", "median s (wall)", "samples/s (chunks)", "ns/sample-step",
           "ns/step run", "speed-up (chunks)", "speed-up (wall)", "wall - chunks ms"], rows)
    results["kernel"] = {"samples": n, "steps": steps, "max_abs_diff_vs_simulate_batch": same, "rows": out_rows}
    return {"stepper": stepper, "q0s": q0s, "v0s": v0s, "base_final": base_final}


# ------------------------------------------------------------------ section 3


def run_child(cmd: Sequence[str], cwd: Path, log: Path) -> tuple[float, float, int]:
    """Run ``cmd``: (wall seconds, user + sys CPU seconds, peak RSS KiB) of that child alone."""
    with open(log, "wb") as fh:
        t0 = time.perf_counter()
        proc = subprocess.Popen(list(cmd), cwd=cwd, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{log.read_text(errors='replace')}")
    return wall, usage.ru_utime + usage.ru_stime, int(usage.ru_maxrss)


def cli_section(args: argparse.Namespace, tmp: Path, results: dict[str, Any]) -> None:
    big = args.cli_samples
    print(f"## 3. The whole command (child process, wall clock), median of {args.cli_repeats}\n")
    load_note(results, "cli")
    exe = shutil.which("vigen") or str(Path(sys.executable).parent / "vigen")
    spec = str(SPEC)
    cmds = {
        "no-early-exit": [exe, "sweep", spec, "-o", "TMP", "--samples", str(big), "--steps", "2000",
                          "--no-early-exit", "--quiet"],
        "early-exit": [exe, "sweep", spec, "-o", "TMP", "--samples", str(big), "--steps", "2000", "--quiet"],
        "default": [exe, "sweep", spec, "-o", "TMP", "--quiet"],
        "startup": [exe, "--version"],
    }
    record: dict[str, dict[str, list[float]]] = {k: {"wall": [], "cpu": [], "chunks": [], "rss_mib": []}
                                                 for k in cmds}
    for rep in range(args.cli_repeats):
        for key in rotated(list(cmds), rep):
            out = Path(tempfile.mkdtemp(prefix="out-", dir=tmp))
            cmd = [str(out) if c == "TMP" else c for c in cmds[key]]
            wall, cpu, rss = run_child(cmd, tmp, tmp / "child.log")
            rec = record[key]
            rec["wall"].append(wall)
            rec["cpu"].append(cpu)
            rec["rss_mib"].append(rss / 1024)
            summary = out / "paper_triangle" / "sweep.json"
            if summary.is_file():
                rec["chunks"].append(float(json.loads(summary.read_text())["run"]["seconds"]))
            shutil.rmtree(out, ignore_errors=True)
    base = median(record["no-early-exit"]["wall"])
    rows = []
    for key, cmd in cmds.items():
        rec = record[key]
        wall = median(rec["wall"])
        chunks = median(rec["chunks"]) if rec["chunks"] else float("nan")
        shown = " ".join("TMP" if c == "TMP" else Path(c).name if c in (exe, spec) else c for c in cmd)
        shown = shown.replace("paper_triangle.yaml", "examples/paper_triangle.yaml")
        rows.append([f"`{shown}`", f"{wall:.2f}", f"{chunks:.2f}", f"{wall - chunks:.2f}" if rec["chunks"] else "-",
                     f"{median(rec['cpu']):.2f}", f"{max(rec['rss_mib']):.0f}", f"{wall / base:.2f}"])
    table(["command", "median wall s", "median chunks s", "wall - chunks s", "CPU s (user+sys)", "peak RSS MiB",
           "wall / no-early-exit"], rows)
    judged = big == 1_000_000
    goals = [(f"10^6 x 2000, no early exit, wall < {GOAL_NO_EXIT:g} s", "no-early-exit", GOAL_NO_EXIT),
             (f"default sweep (early exit), wall < {GOAL_EARLY:g} s", "default", GOAL_EARLY),
             (f"10^6 x 2000, early exit, wall < {GOAL_EARLY:g} s", "early-exit", GOAL_EARLY)]
    rows = []
    verdicts = {}
    for text, key, limit in goals:
        got = median(record[key]["wall"])
        ok = got < limit
        sized = judged or key == "default"
        verdicts[key] = ok if sized else None
        rows.append([text, f"{got:.2f} s", ("PASS" if ok else "FAIL") if sized else "n/a (--quick sizes)"])
    table(["goal", "measured (median wall)", "pass"], rows)
    results["cli"] = {"samples": big, "commands": {k: " ".join(v) for k, v in cmds.items()}, "runs": record,
                      "goals": verdicts}


# ------------------------------------------------------------------ section 4


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop(procs: Sequence[subprocess.Popen[bytes]]) -> None:
    """SIGTERM the process groups of ``procs`` (each started in its own session), then SIGKILL."""
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    for proc in procs:  # a nanny's worker process left behind in the group
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)


def start_scheduler(tmp: Path, procs: list[subprocess.Popen[bytes]]) -> str:
    """``dask scheduler`` and two single-thread ``dask worker`` processes; their address once registered."""
    from distributed import Client

    dask = shutil.which("dask") or str(Path(sys.executable).parent / "dask")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = open(tmp / "dask.log", "ab")  # noqa: SIM115  (kept open by the children)
    procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                                   "--dashboard-address", "127.0.0.1:0"],
                                  cwd=tmp, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
    for _ in range(2):
        procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                                       "--local-directory", str(tmp)],
                                      cwd=tmp, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
    t0 = time.perf_counter()
    client = None
    while client is None:
        try:
            client = Client(address, timeout="2s")
        except (OSError, TimeoutError):
            if time.perf_counter() - t0 > 60 or any(p.poll() is not None for p in procs):
                raise SystemExit(f"dask scheduler at {address} did not start; see {tmp / 'dask.log'}") from None
            time.sleep(0.2)
    try:
        client.wait_for_workers(2, timeout=60)
    finally:
        client.close()
    return address


def dask_section(args: argparse.Namespace, tmp: Path, results: dict[str, Any]) -> None:
    n, chunk = args.dask_samples, args.chunk
    chunks = -(-n // chunk)
    print(f"## 4. Dask: {n} samples x {args.steps} steps in {chunks} chunks of {chunk}, no early exit, "
          f"median of {args.dask_repeats}\n")
    load_note(results, "dask")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        t0 = time.perf_counter()
        address = start_scheduler(tmp, procs)
        startup = time.perf_counter() - t0
        modes: dict[str, dict[str, Any]] = {
            "local threaded kernel (threads 2)": {"threads": 2},
            "dask LocalCluster (workers=2)": {"workers": 2},
            f"dask scheduler ({address}, 2 workers x 1 thread)": {"scheduler": address},
        }
        for extra in modes.values():  # warm-up: one chunk, so that workers import vigen and load the kernel
            sweep_call(chunk, args.steps, False, extra.get("threads", 1), chunk=chunk,
                       **{k: v for k, v in extra.items() if k != "threads"})
        walls: dict[str, list[float]] = {k: [] for k in modes}
        secs: dict[str, list[float]] = {k: [] for k in modes}
        for rep in range(args.dask_repeats):
            for label in rotated(list(modes), rep):
                extra = modes[label]
                wall, res = sweep_call(n, args.steps, False, extra.get("threads", 1), chunk=chunk,
                                       **{k: v for k, v in extra.items() if k != "threads"})
                walls[label].append(wall)
                secs[label].append(float(res.summary["run"]["seconds"]))
    finally:
        stop(procs)
    local = next(iter(modes))
    base_w, base_s = median(walls[local]), median(secs[local])
    rows, out = [], {}
    for label in modes:
        w, s = median(walls[label]), median(secs[label])
        ratio = w / base_w
        verdict = "-" if label == local else ("PASS" if ratio <= GOAL_DASK else "FAIL")
        rows.append([label, f"{w:.2f}", f"{s:.2f}", f"{n / s:,.0f}", f"{ratio:.2f}", f"{s / base_s:.2f}", verdict])
        out[label] = {"wall_seconds": walls[label], "run_seconds": secs[label], "median_wall": w, "median_run": s,
                      "ratio_wall": ratio, "ratio_run": s / base_s}
    print(f"(scheduler and 2 workers started and registered in {startup:.1f} s, not counted; run seconds of a "
          "LocalCluster include starting it)\n")
    table(["mode", "median wall s", "median run s", "samples/s (run)", "wall / local",
           "run / local", f"within {GOAL_DASK:g}x"], rows)
    results["dask"] = {"samples": n, "chunk": chunk, "steps": args.steps, "scheduler_startup_seconds": startup,
                       "rows": out}


# ------------------------------------------------------------------ section 5


def jax_runner(steps: int, h: float, m: float, d: float, w: float) -> tuple[Any, Any]:
    """``(jax, jit(vmap(jit(rk4))))``: RK4 of docs/math.md section 1 on the triangle's edges."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    i_idx, j_idx = jnp.asarray(edges[:, 0]), jnp.asarray(edges[:, 1])
    incidence = np.zeros((3, len(edges)))
    incidence[edges[:, 0], np.arange(len(edges))] = 1.0
    incidence[edges[:, 1], np.arange(len(edges))] = -1.0
    dmat = jnp.asarray(incidence)

    def accel(q: Any, v: Any) -> Any:
        r = q[i_idx] - q[j_idx]  # q_ij per edge (E, n)
        g = (jnp.sum(r * r, axis=1, keepdims=True) - d * d) * r + w * (v[i_idx] - v[j_idx])
        return -(dmat @ g) / m  # each edge pushes i with -g and j with +g

    def rk4(q0: Any, v0: Any) -> tuple[Any, Any]:
        def body(_: Any, state: tuple[Any, Any]) -> tuple[Any, Any]:
            q, v = state
            a1 = accel(q, v)
            q2, v2 = q + 0.5 * h * v, v + 0.5 * h * a1
            a2 = accel(q2, v2)
            q3, v3 = q + 0.5 * h * v2, v + 0.5 * h * a2
            a3 = accel(q3, v3)
            q4, v4 = q + h * v3, v + h * a3
            a4 = accel(q4, v4)
            return (q + h / 6 * (v + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4))

        return jax.lax.fori_loop(0, steps, body, (q0, v0))  # type: ignore[no-any-return]

    return jax, jax.jit(jax.vmap(jax.jit(rk4)))


def edge_lengths(q: np.ndarray) -> np.ndarray:
    """(count, 3) lengths of the triangle's edges [0, 1], [1, 2], [0, 2] of states (count, 3, n)."""
    return np.stack([np.linalg.norm(q[:, i] - q[:, j], axis=1) for i, j in ((0, 1), (1, 2), (0, 2))], axis=1)


def jax_section(args: argparse.Namespace, state: dict[str, Any], results: dict[str, Any]) -> None:
    n, steps = args.samples, args.steps
    print(f"## 5. JAX: jit(vmap(jit(RK4))), float64, {n} samples x {steps} steps, median of {args.repeats}\n")
    try:
        jax, run = jax_runner(steps, 0.005, 1.0, 10.0, 1.0)
    except ImportError as exc:
        print(f"JAX: skipped (import jax failed: {exc})\n")
        results["jax"] = {"skipped": str(exc)}
        return
    load_note(results, "jax")
    stepper, q0s, v0s = state["stepper"], state["q0s"], state["v0s"]
    qj, vj = jax.device_put(q0s), jax.device_put(v0s)
    t0 = time.perf_counter()
    compiled = run.lower(qj, vj).compile()
    compile_s = time.perf_counter() - t0
    qf, _ = compiled(qj, vj)
    qf = np.asarray(qf.block_until_ready())
    diff = np.abs(qf - state["base_final"]).max(axis=(1, 2))
    shape_diff = np.abs(edge_lengths(qf) - edge_lengths(state["base_final"])).max(axis=1)
    base_label = "scalar simulate_batch (C, 1 core, no early exit)"
    sweep_label = "sweep kernel, early exit off, threads 2 (chunks)"
    jax_label = f"JAX RK4 ({jax.devices()[0].platform}, {jax.__version__}, compile excluded)"
    times: dict[str, list[float]] = {base_label: [], sweep_label: [], jax_label: []}
    for rep in range(args.repeats):
        for label in rotated(list(times), rep):
            if label == base_label:
                t0 = time.perf_counter()
                stepper.simulate_batch(q0s, v0s, steps)
                times[label].append(time.perf_counter() - t0)
            elif label == sweep_label:
                _, res = sweep_call(n, steps, False, 2)
                times[label].append(float(res.summary["run"]["seconds"]))
            else:
                t0 = time.perf_counter()
                compiled(qj, vj)[0].block_until_ready()
                times[label].append(time.perf_counter() - t0)
    base = median(times[base_label])
    rows, out = [], {}
    for label, ts in times.items():
        t = median(ts)
        rows.append([label, f"{t:.4f}", f"{n / t:,.0f}", f"{t / (n * steps) * 1e9:.2f}", f"{base / t:.2f}"])
        out[label] = {"seconds": ts, "median": t, "speedup": base / t}
    print(f"JAX compile {compile_s:.2f} s (excluded). RK4 vs the variational integrator (simulate_batch) after "
          f"{steps} steps, per sample: edge lengths max |diff| {shape_diff.max():.1e}; positions max |diff| "
          f"median {np.median(diff):.1e}, 99th percentile {np.percentile(diff, 99):.1e}, max {diff.max():.1e} "
          "(edge lengths are the shape; positions also carry where the formation drifts and turns, which is "
          "sensitive to the scheme)\n")
    table(["config", "median s", "samples/s", "ns/sample-step", "speed-up vs scalar"], rows)
    results["jax"] = {"version": jax.__version__, "compile_seconds": compile_s,
                      "edge_length_max_abs_diff_vs_vi": float(shape_diff.max()),
                      "position_max_abs_diff_vs_vi": float(diff.max()),
                      "position_median_abs_diff_vs_vi": float(np.median(diff)), "rows": out}


# ------------------------------------------------------------------ main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, one repetition of sections 3-4 (~20 s)")
    ap.add_argument("--json", metavar="FILE", help="write every measurement as JSON to FILE ('-': stdout)")
    ap.add_argument("--samples", type=int, help="samples of sections 1, 2, 5 [10^4; quick 2000]")
    ap.add_argument("--steps", type=int, help="steps of sections 1, 2, 4, 5 [2000; quick 500]")
    ap.add_argument("--repeats", type=int, help="repetitions of sections 1, 2, 5 [5; quick 3]")
    ap.add_argument("--cli-samples", type=int, help="samples of the commands of section 3 [10^6; quick 10^5]")
    ap.add_argument("--cli-repeats", type=int, help="repetitions of section 3 [3; quick 1]")
    ap.add_argument("--dask-samples", type=int, help="samples of section 4 [10^6; quick 65536]")
    ap.add_argument("--dask-repeats", type=int, help="repetitions of section 4 [3; quick 1]")
    ap.add_argument("--chunk", type=int, help="samples per chunk of section 4 [65536; quick 16384]")
    ap.add_argument("--no-cli", action="store_true", help="skip section 3")
    ap.add_argument("--no-dask", action="store_true", help="skip section 4")
    ap.add_argument("--no-jax", action="store_true", help="skip section 5")
    args = ap.parse_args()
    q = args.quick
    defaults = {"samples": 2000 if q else 10_000, "steps": 500 if q else 2000, "repeats": 3 if q else 5,
                "cli_samples": 100_000 if q else 1_000_000, "cli_repeats": 1 if q else 3,
                "dask_samples": 65536 if q else 1_000_000, "dask_repeats": 1 if q else 3,
                "chunk": 16384 if q else 65536}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)

    t_start = time.perf_counter()
    results: dict[str, Any] = {
        "benchmark": "bench_sweep", "quick": q, "spec": str(SPEC.relative_to(ROOT)),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__},
        "options": {k: getattr(args, k) for k in defaults},
    }
    print(f"paper triangle ({SPEC.relative_to(ROOT)}), h = 0.005; {os.cpu_count()} cores; "
          f"{'quick' if q else 'full'} run\n", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="vigen-bench-sweep-"))
    try:
        state = kernel_section(args, results)
        if not args.no_cli:
            cli_section(args, tmp, results)
        if not args.no_dask:
            dask_section(args, tmp, results)
        if args.no_jax:
            print("## 5. JAX: skipped (--no-jax)\n")
        else:
            jax_section(args, state, results)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    results["seconds"] = time.perf_counter() - t_start
    print(f"total {results['seconds']:.0f} s; load average at the end {os.getloadavg()[0]:.2f}")
    if args.json == "-":
        print(json.dumps(results, indent=2))
    elif args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
