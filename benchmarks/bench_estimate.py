"""EKF with the VI prediction against the same EKF with RK4 prediction, at the paper's two steps.

Run from the repository top:

    python benchmarks/bench_estimate.py [--horizon 2] [--measure distances] [--repeats 9] [--backends python,c]
                                        [--quick] [--json FILE]

For ``examples/paper_triangle.yaml`` (h = 0.005) and ``examples/paper_triangle_fine.yaml``
(h = 0.00005), over the same horizon (K = T / h filter steps), everything as
``vigen estimate`` does it (:mod:`vigen.estimation`): the truth (DOP853, rtol = atol = 1e-12,
from the spec's initial data), one draw of the initial estimate and the measurements
(``--seed``), then the two filters on the same measurements:

- **RMSE** of each filter over the whole run (one run each; deterministic given the seed),
  and the RMSE ratio VI / RK4 (the issue's goal: at most 1.1);
- **cost per filter step** in microseconds: the median over ``--repeats`` interleaved runs
  (the order alternates) of a window of ``min(K, --window)`` steps, each step timed as a
  whole (prediction + update) and split into prediction and update (the update code is the
  same for both filters); the cost ratio VI / RK4 (the goal: below 1). "Of which the model"
  is the time inside the model calls, measured in a separate run of the same window: for the
  VI ``stepper.jacobian`` (one step and its exact Jacobian), for RK4 the four evaluations of
  the acceleration and its Jacobian. ``--backends python,c`` adds the VI filter on the C
  stepper (compiled against numpy: shown, not judged).

Both filters run in Python on numpy: the VI prediction is ``stepper.jacobian`` of the
generated Python stepper (one step and its exact Jacobian, implicit function theorem), the
RK4 prediction four evaluations of the continuous model's acceleration and its Jacobian
(:class:`vigen.estimation_models.BuiltinDynamics`, vectorized over edges) and the exact
tangent of the stages. A second table gives the RMSE ratio at h = 0.005 over the three measurement kinds, two
noise levels and three sigma_a (one run each). The baseline (RK4) is measured in the same run; compare the ratios,
not the absolute numbers (the machines here are noisy). ``--json FILE`` writes every
measurement (``-``: stdout).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import vigen
from vigen import estimation as est
from vigen.build import generate
from vigen.estimation_models import dynamics_for
from vigen.fsio import write_folder
from vigen.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
SPECS = (ROOT / "examples" / "paper_triangle.yaml", ROOT / "examples" / "paper_triangle_fine.yaml")
GOAL_RMSE = 1.1
"""The VI filter's RMSE over the RK4 filter's: at most this."""


class Timed:
    """A stepper or a model whose ``methods`` are timed (the rest passes through)."""

    def __init__(self, inner: Any, methods: tuple[str, ...]) -> None:
        self._inner = inner
        self.seconds = 0.0
        for name in methods:
            setattr(self, name, self._timed(getattr(inner, name)))

    def _timed(self, fn: Any) -> Any:
        def call(*args: Any) -> Any:
            t = time.perf_counter()
            out = fn(*args)
            self.seconds += time.perf_counter() - t
            return out

        return call

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def timed_window(filt: Any, drawn: Any, steps: int) -> tuple[float, float, float]:
    """(us per step, us per prediction, us per update) over the first ``steps`` filter steps."""
    pred = upd = 0.0
    t0 = time.perf_counter()
    a = time.perf_counter()
    filt.initialize(drawn.q0_hat, drawn.v0_hat, drawn.P0)
    b = time.perf_counter()
    pred += b - a
    for k in range(1, steps + 1):
        if k > 1:
            a = time.perf_counter()
            filt.predict()
            b = time.perf_counter()
            pred += b - a
        a = time.perf_counter()
        filt.update(drawn.ys[k - 1])
        upd += time.perf_counter() - a
    total = time.perf_counter() - t0
    return 1e6 * total / steps, 1e6 * pred / steps, 1e6 * upd / steps


def bench_spec(path: Path, horizon: float, measure: str, noise: float, sigma_a: float, seed: int,
               repeats: int, window: int, folder: Path, backends: tuple[str, ...]) -> dict[str, Any]:
    spec = load_spec(path)
    h = float(spec.discretization.step)
    K = max(1, int(round(horizon / h)))
    settings = est.settings_for(spec, measure=measure, noise=noise, seed=seed, steps=K, process_noise=sigma_a)
    t0 = time.perf_counter()
    t, truth = est.truth_for(spec, K)
    truth_s = time.perf_counter() - t0
    meas = est.MeasurementModel(measure, spec.agents, spec.dimension, np.asarray(spec.edges).reshape(-1, 2),
                                settings.anchors, noise)
    drawn = est._draw(spec, settings, meas, truth)
    write_folder(folder / spec.name, dict(generate(spec).files))
    steppers = {b: vigen.load(folder / spec.name, backend=b) for b in backends}
    masses = np.asarray(spec.masses, dtype=np.float64)
    names = ["rk4", *(("vi" if b == "python" else f"vi_{b}") for b in backends)]

    def make(name: str, timed: bool = False) -> tuple[Any, Timed | None]:
        if name == "rk4":
            dyn: Any = dynamics_for(spec)
            clock = Timed(dyn, ("acceleration", "jacobian")) if timed else None
            return est.RK4Filter(clock if clock is not None else dyn, h, sigma_a, meas), clock
        st: Any = steppers["python" if name == "vi" else name[3:]]
        clock = Timed(st, ("jacobian", "start_jacobian")) if timed else None
        return est.VIFilter(clock if clock is not None else st, masses, h, sigma_a, meas), clock

    rows: dict[str, Any] = {}
    for name in names:
        run = est.run_filter(make(name)[0], drawn.q0_hat, drawn.v0_hat, drawn.P0, drawn.ys)
        _, rmse = est.errors_of(run.estimate, truth)
        rows[name] = {"rmse": rmse, "run_us_per_step": 1e6 * run.seconds / K, "failed_step": run.failed_step,
                      "window": [], "predict": [], "update": [], "model": []}
    W = min(K, window)
    for rep in range(repeats):
        for name in (names if rep % 2 == 0 else names[::-1]):
            filt, _ = make(name)
            total, pred, upd = timed_window(filt, drawn, W)
            rows[name]["window"].append(total)
            rows[name]["predict"].append(pred)
            rows[name]["update"].append(upd)
            filt, clock = make(name, timed=True)  # the model's share, in a run of its own
            timed_window(filt, drawn, W)
            assert clock is not None
            rows[name]["model"].append(1e6 * clock.seconds / W)
    for r in rows.values():
        for key in ("window", "predict", "update", "model"):
            r[f"{key}_median"] = float(statistics.median(r[key]))
    return {"spec": path.name, "name": spec.name, "h": h, "steps": K, "horizon": K * h, "window": W,
            "truth_seconds": truth_s, "measure": measure, "anchors": list(settings.anchors), "filters": rows,
            "rmse_ratio": rows["vi"]["rmse"] / rows["rk4"]["rmse"],
            "cost_ratio": rows["vi"]["window_median"] / rows["rk4"]["window_median"],
            "predict_ratio": rows["vi"]["predict_median"] / rows["rk4"]["predict_median"],
            "order": names}


LABELS = {"rk4": "EKF, RK4 prediction (numpy)", "vi": "EKF, VI prediction (python stepper)",
          "vi_c": "EKF, VI prediction (C stepper)"}


def sensitivity(path: Path, horizon: float, seed: int, folder: Path) -> list[dict[str, Any]]:
    """RMSE of both filters (python stepper) over measurement kinds, noise and sigma_a, one run each."""
    spec = load_spec(path)
    h = float(spec.discretization.step)
    K = max(1, int(round(horizon / h)))
    _, truth = est.truth_for(spec, K)
    write_folder(folder / f"{spec.name}-s", dict(generate(spec).files))
    stepper = vigen.load(folder / f"{spec.name}-s", backend="python")
    masses = np.asarray(spec.masses, dtype=np.float64)
    out = []
    for measure in est.MEASURES:
        for noise in (0.1, 1.0):
            for sigma_a in (0.01, 1.0, 100.0):
                st = est.settings_for(spec, measure=measure, noise=noise, seed=seed, steps=K, process_noise=sigma_a)
                meas = est.MeasurementModel(measure, spec.agents, spec.dimension,
                                            np.asarray(spec.edges).reshape(-1, 2), st.anchors, noise)
                drawn = est._draw(spec, st, meas, truth)
                rmse = {}
                for name, filt in (("vi", est.VIFilter(stepper, masses, h, sigma_a, meas)),
                                   ("rk4", est.RK4Filter(dynamics_for(spec), h, sigma_a, meas))):
                    run = est.run_filter(filt, drawn.q0_hat, drawn.v0_hat, drawn.P0, drawn.ys)
                    rmse[name] = est.errors_of(run.estimate, truth)[1]
                out.append({"measure": measure, "noise": noise, "sigma_a": sigma_a, **rmse,
                            "ratio": rmse["vi"] / rmse["rk4"]})
    return out


def sensitivity_table(rows: list[dict[str, Any]], h: float, K: int) -> str:
    lines = [f"RMSE of the VI filter over the RK4 filter's, h = {h:g}, K = {K} (one run each, same measurements):",
             "", "| measure | noise | sigma_a = 0.01 | sigma_a = 1 | sigma_a = 100 |", "|---|---|---|---|---|"]
    for measure in est.MEASURES:
        for noise in (0.1, 1.0):
            cells = [r for r in rows if r["measure"] == measure and r["noise"] == noise]
            lines.append(f"| {measure} | {noise:g} | " + " | ".join(
                f"{r['ratio']:.3f} ({r['vi']:.3g} / {r['rk4']:.3g})" for r in cells) + " |")
    return "\n".join(lines)


def table(results: list[dict[str, Any]]) -> str:
    lines = ["| h | steps K | filter | us / step | us / prediction | of which the model | us / update | RMSE "
             "| us / step vs RK4 | RMSE vs RK4 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        base = res["filters"]["rk4"]
        for name in res["order"]:
            r = res["filters"][name]
            lines.append(f"| {res['h']:g} | {res['steps']} | {LABELS.get(name, name)} | {r['window_median']:.1f} | "
                         f"{r['predict_median']:.1f} | {r['model_median']:.1f} | {r['update_median']:.1f} | "
                         f"{r['rmse']:.4g} | {r['window_median'] / base['window_median']:.2f} | "
                         f"{r['rmse'] / base['rmse']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizon", type=float, default=2.0, help="Simulated time T of both runs (default 2).")
    p.add_argument("--measure", default="distances", choices=est.MEASURES)
    p.add_argument("--noise", type=float, default=est.DEFAULT_NOISE)
    p.add_argument("--process-noise", type=float, default=est.DEFAULT_PROCESS_NOISE)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=9, help="Interleaved timing repetitions (median).")
    p.add_argument("--window", type=int, default=2000, help="Steps per timing repetition.")
    p.add_argument("--backends", default="python", help="Steppers of the VI filter, comma-separated "
                   "(python, c); the RMSE goal and the cost ratio are judged on python.")
    p.add_argument("--no-sensitivity", action="store_true", help="Skip the RMSE table over measurement kinds, "
                   "noise and sigma_a (h = 0.005).")
    p.add_argument("--quick", action="store_true", help="T = 0.2, 2 repetitions of 500 steps (a smoke test).")
    p.add_argument("--json", default=None, help="Write every measurement here (- for stdout).")
    a = p.parse_args(argv)
    if a.quick:
        a.horizon, a.repeats, a.window = 0.2, 2, 500
    results = []
    with tempfile.TemporaryDirectory(prefix="vigen-bench-estimate-") as tmp:
        for path in SPECS:
            res = bench_spec(path, a.horizon, a.measure, a.noise, a.process_noise, a.seed, a.repeats, a.window,
                             Path(tmp), tuple(b.strip() for b in a.backends.split(",") if b.strip()))
            results.append(res)
            print(f"{res['name']}: h = {res['h']:g}, K = {res['steps']}: RMSE VI {res['filters']['vi']['rmse']:.4g}, "
                  f"RK4 {res['filters']['rk4']['rmse']:.4g} (ratio {res['rmse_ratio']:.3f}); us/step VI "
                  f"{res['filters']['vi']['window_median']:.1f}, RK4 {res['filters']['rk4']['window_median']:.1f} "
                  f"(ratio {res['cost_ratio']:.2f})", file=sys.stderr)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"measure {a.measure}, noise {a.noise:g}, sigma_a {a.process_noise:g}, seed {a.seed}, T = {a.horizon:g}, "
          f"median of {a.repeats} interleaved windows; python {platform.python_version()}, numpy {np.__version__}, "
          f"{os.cpu_count()} cores, load average {load}")
    print(table(results))
    for res in results:
        ok = "yes" if res["rmse_ratio"] <= GOAL_RMSE else "NO"
        cheaper = "yes" if res["cost_ratio"] < 1.0 else "NO"
        print(f"h = {res['h']:g}: RMSE within 10% of RK4's: {ok} ({res['rmse_ratio']:.3f}); cheaper per step: "
              f"{cheaper} ({res['cost_ratio']:.2f}; prediction alone {res['predict_ratio']:.2f})")
    sens: list[dict[str, Any]] = []
    if not a.no_sensitivity:
        with tempfile.TemporaryDirectory(prefix="vigen-bench-estimate-") as tmp:
            sens = sensitivity(SPECS[0], a.horizon, a.seed, Path(tmp))
        h0 = results[0]["h"]
        print()
        print(sensitivity_table(sens, h0, results[0]["steps"]))
        worst = max(r["ratio"] for r in sens)
        print(f"worst RMSE ratio over these settings: {worst:.3f} (goal <= {GOAL_RMSE})")
    if a.json:
        text = json.dumps({"settings": vars(a), "results": results, "sensitivity": sens}, indent=2)
        if a.json == "-":
            print(text)
        else:
            Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
