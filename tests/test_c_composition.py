"""The composed C stepper (docs/math.md section 12, docs/contract.md section 4): against the
Python module step by step, its run-time parameters, its failures, its files, and the
hand-written composed loop (vigen/backends/c/compose.c) on its own.

A composed build writes four C files: ``<name>_base.c`` / ``.h``, the base scheme as a stepper
of its own with the step at run time, and ``<name>.c`` / ``.h``, which include them and add the
composed loop. The Python module (templates/python/composed.py.jinja) is the specification:
every entry point of the C must give its numbers to round-off per step. The position-form
calls (step, momentum, residual) go through the momentum iteration, whose momenta carry the
round-off of a state divided by the step (about 1e-16 |q| / h): they are compared relative
to 1 + |p| at 1e-11, the others at 1e-12.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import mpmath
import numpy as np
import pytest
from helpers import EXAMPLES, SPECS, run_vigen

import vigen
from vigen.backends.c.compile import BAD_ARGUMENT, NONFINITE, NOT_CONVERGED, OK, SINGULAR, _entry
from vigen.backends.c.files import COMPOSE, compose_source
from vigen.backends.c.runtime import header_facts, load_c
from vigen.build import build
from vigen.composition import named
from vigen.errors import StepFailure
from vigen.manifest import ManifestError, read_manifest
from vigen.spec import load_spec
from vigen.verify import initial_data

GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
TIGHT = 1e-12
"""Per-step agreement of states, energies (relative to 1 + |q| or 1 + |e|)."""
MOMENTA = 1e-11
"""Agreement of the position form's momenta and residuals, relative to 1 + |p| (module docstring)."""
TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()


def composed_text(base: str, composition: str, name: str, **rules: str) -> str:
    """``base`` renamed, its rules replaced, with ``composition`` after its force rule."""
    text = re.sub(r"(?m)^name: .*$", f"name: {name}", base)
    for key, rule in rules.items():
        text = re.sub(rf"(?m)^  {key}: .*$", f"  {key}: {rule}", text)
    return re.sub(r"(?m)^(  force: .*)$", rf"\1\n  composition: {composition}", text, count=1)


def time_text(name: str, rules: str, composition: str) -> str:
    """tests/specs/time_force_implicit.yaml (a force in t) under ``rules``, composed."""
    base = (SPECS / "time_force_implicit.yaml").read_text()
    text = re.sub(r"(?m)^name: .*$", f"name: {name}", base)
    text = text.replace("lagrangian: midpoint, force: midpoint}", f"{rules}, composition: {composition}}}")
    return text + "initial:\n  positions: [[0, 0], [2.1, 0], [1, 1.6]]\n  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]\n"


def tetra_text(name: str, step: float = 0.01, gain: float = 0.7, runtime: bool = True) -> str:
    base = (SPECS / "tetra3d.yaml").read_text().replace("step: 0.01", f"step: {step!r}")
    text = composed_text(base.replace("gain: 0.7", f"gain: {gain!r}"), "yoshida6", name)
    return text + ("runtime: [w]\n" if runtime else "")


SPECS_TEXT = {
    "c15_yo4": lambda: composed_text(TRIANGLE, "yoshida4", "c15_yo4"),
    "c15_mid4": lambda: composed_text(TRIANGLE, "yoshida4", "c15_mid4", lagrangian="midpoint", force="midpoint"),
    "c15_kl8": lambda: composed_text(TRIANGLE, "kahan-li8", "c15_kl8"),
    "c15_time_imp": lambda: time_text("c15_time_imp", "lagrangian: midpoint, force: midpoint", "yoshida4"),
    "c15_time_exp": lambda: time_text("c15_time_exp", "lagrangian: trapezoidal, force: trapezoidal", "suzuki4"),
    "c15_tet": lambda: tetra_text("c15_tet"),
    "c15_tet_folded": lambda: tetra_text("c15_tet_folded", step=0.005, gain=0.3, runtime=False),
}


class Built:
    """The composed folders of this module, each built once (on first use)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.folders: dict[str, Path] = {}

    def __call__(self, name: str) -> Path:
        if name not in self.folders:
            spec = self.root / f"{name}.yaml"
            spec.write_text(SPECS_TEXT[name](), encoding="utf-8")
            build(spec, self.root / "out")
            self.folders[name] = self.root / "out" / name
        return self.folders[name]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Built:
    return Built(tmp_path_factory.mktemp("c15"))


def _both(folder: Path) -> tuple[Any, Any]:
    return vigen.load(folder, backend="python"), vigen.load(folder, backend="c")


def _rel(a: np.ndarray, b: np.ndarray, scale: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) / (1.0 + float(np.max(np.abs(scale))))


# ----------------------------------------------------------------- against the Python module


def _agreement(folder: Path, steps: int = 30) -> dict[str, float]:
    """The worst disagreement of every entry point along the Python trajectory (``t0`` = 0.3 for
    a time-dependent model, so that every time is off zero)."""
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    t0 = 0.3 if py.TIME_DEPENDENT else 0.0
    at = (lambda k: {"t": t0 + k * py.STEP}) if py.TIME_DEPENDENT else (lambda k: {})
    when = {"t0": t0} if py.TIME_DEPENDENT else {}
    tp = py.simulate(q0, v0, steps, **when)
    worst = {"simulate": _rel(c.simulate(q0, v0, steps, **when), tp, tp),
             "start": _rel(c.start(q0, v0, **at(0)), py.start(q0, v0, **at(0)), tp)}
    for key in ("step", "momentum", "residual", "residual_off", "energy", "energy_discrete", "energy_paper"):
        worst[key] = 0.0
    for k in range(1, steps):
        kw = at(k)
        worst["step"] = max(worst["step"], _rel(c.step(tp[k - 1], tp[k], **kw), tp[k + 1], tp))
        p = py.momentum(tp[k - 1], tp[k], **kw)
        worst["momentum"] = max(worst["momentum"], _rel(c.momentum(tp[k - 1], tp[k], **kw), p, p))
        r = c.residual(tp[k - 1], tp[k], tp[k + 1], **kw)
        worst["residual"] = max(worst["residual"], _rel(r, py.residual(tp[k - 1], tp[k], tp[k + 1], **kw), p))
        off = tp[k + 1] + 1e-3
        worst["residual_off"] = max(worst["residual_off"], _rel(c.residual(tp[k - 1], tp[k], off, **kw),
                                                                py.residual(tp[k - 1], tp[k], off, **kw), p))
        for e in ("energy", "energy_discrete", "energy_paper"):
            expect = getattr(py, e)(tp[k], tp[k + 1], **kw)
            worst[e] = max(worst[e], _rel(getattr(c, e)(tp[k], tp[k + 1], **kw), expect, expect))
    return worst


def _assert_agrees(worst: dict[str, float]) -> None:
    for key, value in worst.items():
        bound = MOMENTA if key in ("momentum", "residual", "residual_off") else TIGHT
        assert value < bound, (key, value, worst)


@pytest.mark.parametrize("name", ["c15_yo4", "c15_mid4"])
def test_c_agrees_with_python_per_step(built: Built, name: str) -> None:
    """Explicit-global and implicit bases: every entry point, step by step."""
    _assert_agrees(_agreement(built(name)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["c15_kl8", "c15_tet", "c15_time_imp", "c15_time_exp"])
def test_c_agrees_with_python_per_step_more(built: Built, name: str) -> None:
    """Kahan-Li (15 stages, negative fractions), a 3-D formation with a run-time gain, and a force
    in time under an implicit and an explicit base (each stage at its own times)."""
    _assert_agrees(_agreement(built(name)))


def test_header_says_what_the_stepper_is(built: Built) -> None:
    folder = built("c15_yo4")
    facts = header_facts(folder / "c15_yo4.h", "c15_yo4")
    assert facts["composition"] == "yoshida4" and facts["stages"] == 3 and facts["base_order"] == 2
    assert facts["order"] == 4 and facts["scheme"] == "explicit-global" and facts["derivatives"] == 0
    assert facts["has_work"] == 1 and facts["params"] == (("h", "step", "positive"),)
    assert facts["sweep_lanes"] is None and facts["agent_step"] == 0 and facts["control"] == ""
    base = header_facts(folder / "c15_yo4_base.h", "c15_yo4_base")
    assert base["order"] == 2 and base["composition"] is None and base["stages"] is None
    c = vigen.load(folder, backend="c")
    assert c.ORDER == 4 and c.SCHEME == "explicit-global" and c.PARAMS == ("h",)
    assert np.array_equal(c.EDGE_LIST, [[0, 1], [1, 2], [0, 2]])
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    for call in (lambda: c.jacobian(q0, q0), lambda: c.start_jacobian(q0, v0), lambda: c.jacobian_params(q0, q0)):
        with pytest.raises(ValueError, match="composed stepper: the derivatives of the composed map"):
            call()


# ----------------------------------------------------------------- run-time parameters


@pytest.mark.slow
def test_with_params_equals_the_folded_build(built: Built) -> None:
    """with_params(h, w) recomputes every stage's tables (h = g STEP) and B's factor: the same
    trajectory as a build with those values in the spec."""
    c = vigen.load(built("c15_tet"), backend="c")
    folded = vigen.load(built("c15_tet_folded"), backend="c")
    q0, v0 = initial_data(load_spec(built("c15_tet") / "spec.yaml"))
    other = c.with_params(h=0.005, w=0.3)
    assert other.STEP == 0.005 and c.STEP == 0.01
    a, b = other.simulate(q0, v0, 100), folded.simulate(q0, v0, 100)
    assert _rel(a, b, b) < TIGHT
    tr = b
    for k in (1, 50, 99):
        assert _rel(other.step(tr[k - 1], tr[k]), folded.step(tr[k - 1], tr[k]), tr) < TIGHT
        assert _rel(other.momentum(tr[k - 1], tr[k]), folded.momentum(tr[k - 1], tr[k]), tr) < MOMENTA


def test_with_params_and_batch_params_agree_with_python(built: Built) -> None:
    folder = built("c15_yo4")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    for h in (0.0025, 0.011):
        a, b = py.with_params(h=h).simulate(q0, v0, 40), c.with_params(h=h).simulate(q0, v0, 40)
        assert _rel(b, a, a) < TIGHT
    q0s = np.stack([q0, q0 + 0.3, q0 - 0.2])
    v0s = np.stack([v0, 0.5 * v0, v0 + 0.1])
    hs = np.array([0.005, 0.0025, 0.008])
    got = c.simulate_batch(q0s, v0s, 25, params={"h": hs})
    assert _rel(got, py.simulate_batch(q0s, v0s, 25, params={"h": hs}), got) < TIGHT
    for b in range(3):  # run b as one run at its own step, bit for bit
        assert np.array_equal(got[b], c.with_params(h=hs[b]).simulate(q0s[b], v0s[b], 25)[-1])
    plain = c.simulate_batch(q0s, v0s, 25)
    assert np.array_equal(plain[0], c.simulate(q0, v0, 25)[-1])
    assert _rel(plain, py.simulate_batch(q0s, v0s, 25), plain) < TIGHT


@pytest.mark.slow
def test_time_dependent_batch_and_times(built: Built) -> None:
    """A force in time: simulate from t0, simulate_batch from t0 and with per-run steps (from t0,
    and from 0 through simulate_batch_params) agree with Python; the time matters."""
    folder = built("c15_time_imp")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    q0s, v0s = np.stack([q0, q0 + 0.1]), np.stack([v0, -v0])
    hs = np.array([0.01, 0.007])
    for t0 in (0.0, 0.45):
        a = c.simulate_batch(q0s, v0s, 20, params={"h": hs}, t0=t0)
        assert _rel(a, py.simulate_batch(q0s, v0s, 20, params={"h": hs}, t0=t0), a) < TIGHT
        b = c.simulate_batch(q0s, v0s, 20, t0=t0)
        assert _rel(b, py.simulate_batch(q0s, v0s, 20, t0=t0), b) < TIGHT
    assert _rel(c.simulate(q0, v0, 20, t0=0.45), c.simulate(q0, v0, 20), q0) > 1e-6


# ----------------------------------------------------------------- failures


def test_non_finite_states_fail_where_python_fails(built: Built) -> None:
    folder = built("c15_yo4")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    fails = []
    for s in (py, c):
        with pytest.raises(StepFailure) as err:
            s.simulate(q0, v0 * 1e155, 5)
        fails.append(err.value)
    assert fails[0].step == fails[1].step >= 1
    assert len(fails[1].trajectory) == fails[1].step
    assert np.array_equal(fails[0].trajectory, fails[1].trajectory)
    with pytest.raises(StepFailure):
        c.step(q0, q0 * 1e300)


def _capped(built: Built, name: str, **rules: str) -> Path:
    """A composed triangle with newton.max_iterations 1."""
    text = composed_text(TRIANGLE, "yoshida4", name, **rules).replace(
        "  start: legendre", "  start: legendre\n  newton: {max_iterations: 1}")
    spec = built.root / f"{name}.yaml"
    spec.write_text(text, encoding="utf-8")
    build(spec, built.root / "out")
    return built.root / "out" / name


def test_a_momentum_iteration_at_its_cap_is_not_converged(built: Built) -> None:
    """One update cannot converge: step fails (NOT_CONVERGED), the momentum form (simulate) does not."""
    folder = _capped(built, "c15_cap")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    tr = c.simulate(q0, v0, 3)
    assert _rel(tr, py.simulate(q0, v0, 3), tr) < TIGHT
    with pytest.raises(StepFailure, match="did not converge"):
        c.step(tr[0], tr[1])
    raw = load_c(folder, {"name": "c15_cap"})
    out = np.empty_like(q0)
    status = raw._step(*raw._pre, raw._ptr(np.ascontiguousarray(tr[0])), raw._ptr(np.ascontiguousarray(tr[1])),
                       raw._ptr(out))
    assert status == NOT_CONVERGED


@pytest.mark.slow
def test_a_stage_newton_at_its_cap_fails_in_both(built: Built) -> None:
    """Implicit base, one Newton iteration: the first stage's solve fails in simulate, as in Python."""
    folder = _capped(built, "c15_cap_mid", lagrangian="midpoint", force="midpoint")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    steps = []
    for s in (py, c):
        with pytest.raises(StepFailure) as err:
            s.simulate(q0, v0, 5)
        steps.append(err.value.step)
    assert steps[0] == steps[1] == 1


# ----------------------------------------------------------------- init through ctypes


def _params(c: Any, **values: float) -> np.ndarray:
    return c._pack(c._values | values)


def test_init_refuses_and_poisons(built: Built) -> None:
    """<name>_init: a step <= 0 or not finite is BAD_ARGUMENT with the work unchanged; a stage whose
    B is singular (a backward stage, M/(g h) + w L/2 = 0) is SINGULAR and poisons every stage."""
    folder = built("c15_yo4")
    c = load_c(folder, {"name": "c15_yo4"})
    init = c._fn("init", [ctypes.POINTER(ctypes.c_double), ctypes.c_void_p])
    work = ctypes.create_string_buffer(c.WORK_BYTES)
    ptr = ctypes.cast(work, ctypes.c_void_p)
    assert init(c._ptr(_params(c)), ptr) == OK
    before = work.raw
    for bad in (0.0, -0.005, float("nan"), float("inf"), 1.5e308):  # 1.5e308: a stage step overflows
        assert init(c._ptr(_params(c, h=bad)), ptr) == BAD_ARGUMENT, bad
        assert work.raw == before
    assert init(None, ptr) == OK and work.raw == before  # the spec's values
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    q0 = np.ascontiguousarray(q0)
    out = np.empty_like(q0)
    step = c._fn("step", [ctypes.c_void_p, *[ctypes.POINTER(ctypes.c_double)] * 3])
    assert step(ptr, c._ptr(q0), c._ptr(q0 + 0.01), c._ptr(out)) == OK


def test_a_singular_stage_poisons_the_work(built: Built) -> None:
    text = composed_text(TRIANGLE, "yoshida4", "c15_rtw") + "runtime: [w]\n"
    spec = built.root / "c15_rtw.yaml"
    spec.write_text(text, encoding="utf-8")
    build(spec, built.root / "out")
    folder = built.root / "out" / "c15_rtw"
    py, cw = _both(folder)
    hg = abs(named("yoshida4").gammas[1]) * 0.005
    w = 2.0 / (3.0 * hg)  # B = M/(g h) + (w/2) L of the backward stage: eigenvalue 1/(g h) + 3 w / 2 = 0
    for s in (py, cw):
        with pytest.raises(ValueError, match="factored"):
            s.with_params(w=w)
    c = load_c(folder, {"name": "c15_rtw"})
    init = c._fn("init", [ctypes.POINTER(ctypes.c_double), ctypes.c_void_p])
    work = ctypes.create_string_buffer(c.WORK_BYTES)
    ptr = ctypes.cast(work, ctypes.c_void_p)
    assert init(c._ptr(_params(c)), ptr) == OK
    assert init(c._ptr(_params(c, w=np.full(3, w))), ptr) == SINGULAR
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    dp = ctypes.POINTER(ctypes.c_double)
    out, e = np.empty_like(q0), np.empty(3)
    assert c._fn("step", [ctypes.c_void_p, dp, dp, dp])(ptr, c._ptr(q0), c._ptr(q0 + 0.01), c._ptr(out)) == NONFINITE
    assert c._fn("start", [ctypes.c_void_p, dp, dp, dp])(ptr, c._ptr(q0), c._ptr(v0), c._ptr(out)) == NONFINITE
    assert c._fn("energy", [ctypes.c_void_p, dp, dp, dp])(ptr, c._ptr(q0), c._ptr(q0 + 0.01), c._ptr(e)) == NONFINITE
    assert init(c._ptr(_params(c)), ptr) == OK  # a successful init heals it
    assert c._fn("step", [ctypes.c_void_p, dp, dp, dp])(ptr, c._ptr(q0), c._ptr(q0 + 0.01), c._ptr(out)) == OK


# ----------------------------------------------------------------- files, manifest, compiler, sweep


def test_files_manifest_and_cache_key(built: Built, tmp_path: Path) -> None:
    folder = built("c15_yo4")
    names = {"c15_yo4.c", "c15_yo4.h", "c15_yo4_base.c", "c15_yo4_base.h"}
    manifest = read_manifest(folder)
    assert names <= set(manifest.files) and "c" in manifest.backends
    assert set(manifest.backend_files("c")) == names
    text = (folder / "c15_yo4.c").read_text()
    assert '#include "c15_yo4_base.c"' in text and compose_source() in text
    assert ">>> not pasted" not in text and ">>> not pasted" in COMPOSE.read_text()
    assert '#include "c15_yo4_base.h"' in (folder / "c15_yo4.h").read_text()
    entry = _entry(folder, "c15_yo4", ())
    assert [f for f, _ in entry.sources] == ["c15_yo4.c", "c15_yo4.h", "c15_yo4_base.c", "c15_yo4_base.h"]
    # An edited base is refused by its sha256, and a manifest that drops it from the list is refused.
    copy = tmp_path / "c15_yo4"
    shutil.copytree(folder, copy)
    (copy / "c15_yo4_base.c").write_text((copy / "c15_yo4_base.c").read_text() + "\n/* edited */\n")
    with pytest.raises(ManifestError, match="c15_yo4_base.c"):
        vigen.load(copy, backend="c")
    shutil.copy(folder / "c15_yo4_base.c", copy / "c15_yo4_base.c")
    data = json.loads((copy / "manifest.json").read_text())
    del data["files"]["c15_yo4_base.h"]
    (copy / "manifest.json").write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    with pytest.raises(ManifestError, match="c15_yo4_base.h is not listed"):
        read_manifest(copy)


@pytest.mark.parametrize("name", ["c15_yo4", "c15_mid4"])
def test_composed_c_compiles_warning_free(built: Built, name: str, tmp_path: Path) -> None:
    folder = built(name)
    for source in (f"{name}.c", f"{name}_base.c"):
        proc = subprocess.run([GCC, *STRICT, "-O2", "-c", str(folder / source), "-o", str(tmp_path / "x.o")],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr


@pytest.mark.slow
def test_time_dependent_composed_c_compiles_warning_free(built: Built, tmp_path: Path) -> None:
    for name in ("c15_time_imp", "c15_time_exp", "c15_tet"):
        folder = built(name)
        proc = subprocess.run([GCC, *STRICT, "-O2", "-c", str(folder / f"{name}.c"), "-o", str(tmp_path / "x.o")],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr


SANITIZED_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "{name}.h"

#define N ({NAME}_AGENTS * {NAME}_DIM)

/* Every entry point once, under the sanitizers: the work's scratch and the stage works. */
int main(void) {{
    {name}_work *w = ({name}_work *)malloc(sizeof({name}_work));
    {name}_params prm;
    double q0[N], v0[N], traj[11 * N], out[N], e[{NAME}_AGENTS], fin[2 * N];
    long k, fs, fi;
    int st;
    for (k = 0; k < N; ++k) {{
        q0[k] = {q0}[k];
        v0[k] = {v0}[k];
    }}
    st = {name}_init_default(w);
{time}    st |= {name}_simulate_status(w, q0, v0, 10, traj, &fs);
    st |= {name}_step(w, traj + N, traj + 2 * N, out);
    st |= {name}_momentum(w, traj + N, traj + 2 * N, out);
    st |= {name}_residual(w, traj, traj + N, traj + 2 * N, out);
    st |= {name}_energy(w, traj, traj + N, e);
    st |= {name}_energy_paper(w, traj, traj + N, e);
    st |= {name}_start(w, q0, v0, out);
    st |= {name}_simulate_batch_status(w, 1, q0, v0, 10, fin, &fi, &fs);
    {name}_default_params(&prm);
    st |= {name}_simulate_batch_params(1, &prm, q0, v0, 10, fin + N, w, &fi, &fs);
    printf("%d %.17g %.17g\n", st, fin[0], traj[10 * N]);
    free(w);
    return st;
}}
"""


def _sanitized_run(folder: Path, tmp: Path) -> list[str]:
    name = folder.name
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    def literal(x: np.ndarray) -> str:  # a C99 compound literal
        return "((const double[]){" + ", ".join(repr(float(v)) for v in x.ravel()) + "})"

    timed = "TIME_DEPENDENT 1" in (folder / f"{name}.h").read_text()
    text = SANITIZED_MAIN.format(name=name, NAME=name.upper(), q0=literal(q0), v0=literal(v0),
                                 time=f"    {name}_set_time(w, 0.25);\n" if timed else "")
    (tmp / "main.c").write_text(text, encoding="utf-8")
    exe = tmp / "main"
    proc = subprocess.run([GCC, "-std=c99", "-g", "-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                           f"-I{folder}", str(tmp / "main.c"), str(folder / f"{name}.c"), "-o", str(exe), "-lm"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and not run.stderr, (run.stdout, run.stderr)
    return run.stdout.split()


@pytest.mark.parametrize("name", ["c15_yo4", "c15_mid4"])
def test_every_entry_point_is_clean_under_the_sanitizers(built: Built, name: str, tmp_path: Path) -> None:
    """The composed C called from C (no wrapper), compiled with ASan and UBSan: no access outside
    the work's scratch, the final states those of the Python module."""
    folder = built(name)
    status, final, last = _sanitized_run(folder, tmp_path)
    assert status == "0" and float(final) == float(last)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    expect = vigen.load(folder, backend="python").simulate(q0, v0, 10)[-1]
    assert abs(float(final) - expect.ravel()[0]) < TIGHT * (1 + np.max(np.abs(expect)))


@pytest.mark.slow
def test_time_dependent_entry_points_are_clean_under_the_sanitizers(built: Built, tmp_path: Path) -> None:
    status, _, _ = _sanitized_run(built("c15_time_imp"), tmp_path)
    assert status == "0"


@pytest.mark.slow
def test_the_base_is_a_stepper_of_its_own(built: Built) -> None:
    """<name>_base is the base scheme with a run-time step: loaded alone, it steps as a plain build
    of the same spec with runtime: [h] (second order, no composition)."""
    folder = built("c15_yo4")
    base = load_c(folder, {"name": "c15_yo4_base"})
    assert base.ORDER == 2 and base.PARAMS == ("h",) and base.COMPOSITION is None
    spec = built.root / "c15_plain.yaml"
    plain_text = re.sub(r"(?m)^name: .*$", "name: c15_plain", TRIANGLE) + "runtime: [h]\n"
    spec.write_text(plain_text, encoding="utf-8")
    build(spec, built.root / "out")
    plain = vigen.load(built.root / "out" / "c15_plain", backend="c")
    q0, v0 = initial_data(load_spec(spec))
    for h in (0.005, 0.003):
        a, b = base.with_params({"h": h}).simulate(q0, v0, 50), plain.with_params(h=h).simulate(q0, v0, 50)
        assert _rel(a, b, b) < TIGHT


def test_vigen_sweep_refuses_a_composed_spec(tmp_path: Path) -> None:
    spec = tmp_path / "c15_sweep.yaml"
    spec.write_text(composed_text(TRIANGLE, "yoshida4", "c15_sweep"), encoding="utf-8")
    proc = run_vigen("sweep", str(spec), "-o", str(tmp_path / "out"), "--samples", "8")
    assert proc.returncode == 2, proc.stderr
    assert "discretization.composition: vigen sweep does not run a composed stepper" in proc.stderr
    assert "Traceback" not in proc.stderr


# ----------------------------------------------------------------- compose.c on its own

HARNESS = r"""
#include "compose.c"

/* The base: L = |v|^2/2 - |q|^2/2 under the trapezoidal rules (Stormer-Verlet in momentum form):
 * p^-(x, y; s) = (y - x)/s + s x/2, p^+(x, y; s) = (y - x)/s - s y/2, so the jump p^+ - p^- is
 * -s (x + y)/2; s = fraction[j] * H. */
typedef struct {
    double H;
    const double *fraction;
    long calls, fail_at;           /* the fail_at-th solve returns VG_NONFINITE (0: never) */
    double *solve_times, *jump_times, *minus_times;
    long n_solve, n_jump, n_minus;
} osc;

static int osc_solve(void *ctx, int j, double t, const double *x, const double *p, const double *guess,
                     double *y) {
    osc *o = (osc *)ctx;
    const double s = o->fraction[j] * o->H;
    long k;
    (void)guess;
    o->solve_times[o->n_solve++] = t;
    if (++o->calls == o->fail_at) {
        return VG_NONFINITE;
    }
    for (k = 0; k < 2; ++k) {
        y[k] = x[k] + s * (p[k] - s * x[k] / 2.0);
    }
    return VG_OK;
}

static int osc_p_jump(void *ctx, int j, double t, const double *x, const double *y, double *out) {
    osc *o = (osc *)ctx;
    const double s = o->fraction[j] * o->H;
    long k;
    o->jump_times[o->n_jump++] = t;
    for (k = 0; k < 2; ++k) {
        out[k] = -s * (x[k] + y[k]) / 2.0;
    }
    return vg_compose_finite(out, 2) ? VG_OK : VG_NONFINITE;
}

static int osc_p_minus(void *ctx, int j, double t, const double *x, const double *y, double *out) {
    osc *o = (osc *)ctx;
    const double s = o->fraction[j] * o->H;
    long k;
    o->minus_times[o->n_minus++] = t;
    for (k = 0; k < 2; ++k) {
        out[k] = (y[k] - x[k]) / s + s * x[k] / 2.0;
    }
    return vg_compose_finite(out, 2) ? VG_OK : VG_NONFINITE;
}

int harness(int what, double H, int stages, const int *stage_size, const double *offsets, const double *fraction,
            int full, double tol, long max_it, long fail_at, double t, long steps, double *x, double *p, double *v,
            double *q_prev, double *q, double *traj, long *failed, double *times, long *counts, double *work) {
    osc o;
    vg_composition c;
    o.H = H;
    o.fraction = fraction;
    o.calls = 0;
    o.fail_at = fail_at;
    o.solve_times = times;
    o.jump_times = times + 1000;
    o.minus_times = times + 2000;
    o.n_solve = o.n_jump = o.n_minus = 0;
    c.n = 2;
    c.m = 2;
    c.stages = stages;
    c.stage_size = stage_size;
    c.offsets = offsets;
    c.full = full;
    c.tolerance = tol;
    c.max_iterations = max_it;
    c.solve = osc_solve;
    c.p_jump = osc_p_jump;
    c.p_minus = osc_p_minus;
    c.node = 0;  /* a composition: the stages' states are the public ones */
    c.embed = 0;
    c.guess = 0;
    {
        int status = what == 0 ? vg_compose_advance(&c, &o, t, H, x, p, v, work)
            : what == 1 ? vg_compose_momenta(&c, &o, t, H, q_prev, q, x, p, work)
            : vg_compose_run(&c, &o, t, H, x, p, v, steps, traj, failed, work);
        counts[0] = o.n_solve;
        counts[1] = o.n_jump;
        counts[2] = o.n_minus;
        return status;
    }
}
"""


class Harness:
    """compose.c compiled alone (the not-pasted block gives it <math.h> and the status codes)
    with the oscillator base above, as a shared library."""

    def __init__(self, folder: Path) -> None:
        src = folder / "harness.c"
        src.write_text(HARNESS, encoding="utf-8")
        lib = folder / "harness.so"
        proc = subprocess.run([GCC, *STRICT, "-O2", "-fPIC", "-shared", f"-I{COMPOSE.parent}", str(src), "-o",
                               str(lib), "-lm"], capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
        self.lib = ctypes.CDLL(str(lib))
        self.fn = self.lib.harness
        self.fn.restype = ctypes.c_int

    def __call__(self, what: int, comp_name: str, h: float, *, t: float = 0.0, steps: int = 0,
                 x: Any = None, p: Any = None, v: Any = None, q_prev: Any = None, q: Any = None,
                 tol: float = 1e-13, max_it: int = 50, fail_at: int = 0) -> dict[str, Any]:
        comp = named(comp_name)
        arr = {k: np.array(val if val is not None else np.zeros(2), dtype=np.float64)  # copies: C writes them
               for k, val in (("x", x), ("p", p), ("v", v), ("q_prev", q_prev), ("q", q))}
        stage_size = np.array(comp.stage_size, dtype=np.intc)
        offsets, fraction = np.array(comp.offsets), np.array(comp.sizes)
        traj = np.full((max(steps, 1), 2), np.nan)
        failed = ctypes.c_long(-7)
        times, counts, work = np.full(3000, np.nan), np.zeros(3, dtype=np.int64), np.full(16, np.nan)

        def dp(a: np.ndarray) -> Any:
            return a.ctypes.data_as(ctypes.c_void_p)

        status = self.fn(ctypes.c_int(what), ctypes.c_double(h), ctypes.c_int(comp.stages), dp(stage_size), dp(offsets),
                         dp(fraction), ctypes.c_int(comp.full), ctypes.c_double(tol), ctypes.c_long(max_it),
                         ctypes.c_long(fail_at), ctypes.c_double(t), ctypes.c_long(steps), dp(arr["x"]),
                         dp(arr["p"]), dp(arr["v"]), dp(arr["q_prev"]), dp(arr["q"]), dp(traj),
                         ctypes.byref(failed), dp(times), dp(counts), dp(work))
        return {"status": status, **arr, "traj": traj, "failed": failed.value, "counts": counts.tolist(),
                "solve_times": times[:counts[0]], "jump_times": times[1000:1000 + counts[1]],
                "minus_times": times[2000:2000 + counts[2]]}


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Harness:
    return Harness(tmp_path_factory.mktemp("compose_c"))


def exact_map(comp_name: str, h: float) -> mpmath.matrix:
    """The composed oscillator map on (x, p) in 50 digits: stage s = gamma_i H is
    x' = (1 - s^2/2) x + s p, p' = p - s (x + x')/2."""
    with mpmath.workdps(50):
        out = mpmath.eye(2)
        for g in named(comp_name).gammas:
            s = mpmath.mpf(g) * h
            stage = mpmath.matrix([[1 - s * s / 2, s], [-s + s ** 3 / 4, 1 - s * s / 2]])
            out = stage * out
        return out


@pytest.mark.parametrize("comp_name", ["yoshida4", "suzuki4", "kahan-li8"])
def test_compose_c_advance_is_the_exact_composed_map(harness: Harness, comp_name: str) -> None:
    h = 0.1
    x, p = np.array([0.7, -1.2]), np.array([0.3, 2.0])
    got = harness(0, comp_name, h, t=0.7, x=x, p=p, v=np.array([5.0, -3.0]))
    assert got["status"] == 0
    a = exact_map(comp_name, h)
    for k in range(2):
        ex = float(a[0, 0] * x[k] + a[0, 1] * p[k])
        ep = float(a[1, 0] * x[k] + a[1, 1] * p[k])
        assert abs(got["x"][k] - ex) < 1e-14 and abs(got["p"][k] - ep) < 1e-14, (k, got, ex, ep)
    comp = named(comp_name)
    # the times: stage i solves and takes its jump with the tables of t + c_i h
    assert np.array_equal(got["solve_times"], [0.7 + c * h for c in comp.offsets[:-1]])
    assert np.array_equal(got["jump_times"], got["solve_times"])
    assert got["counts"] == [comp.stages, comp.stages, 0]


@pytest.mark.parametrize("comp_name", ["yoshida4", "kahan-li8"])
def test_compose_c_momenta_join_two_positions(harness: Harness, comp_name: str) -> None:
    """The composed map is linear here: p_a = (q - A00 q_prev) / A01, p_b = A10 q_prev + A11 p_a."""
    h = 0.05
    q_prev, q = np.array([0.4, -0.9]), np.array([0.45, -0.82])
    got = harness(1, comp_name, h, t=1.5, q_prev=q_prev, q=q, tol=1e-13)
    assert got["status"] == 0
    a = exact_map(comp_name, h)
    for k in range(2):
        pa = (q[k] - float(a[0, 0]) * q_prev[k]) / float(a[0, 1])
        pb = float(a[1, 0]) * q_prev[k] + float(a[1, 1]) * pa
        assert abs(got["x"][k] - pa) < 1e-12 * (1 + abs(pa)) and abs(got["p"][k] - pb) < 1e-12 * (1 + abs(pb))
    # every p^- is at the whole step's fraction and the time of q_prev
    assert len(got["minus_times"]) >= 2 and np.all(got["minus_times"] == 1.5)
    capped = harness(1, comp_name, h, q_prev=q_prev, q=q, max_it=1)
    assert capped["status"] == 2  # VG_NOT_CONVERGED: one update is not enough
    bad = harness(1, comp_name, h, q_prev=q_prev, q=np.array([np.inf, 0.0]))
    assert bad["status"] == 1  # VG_NONFINITE


def test_compose_c_momenta_stop_at_round_off(harness: Harness) -> None:
    """|q| = 1e6 at h = 0.01: the update's floor |q| eps / h (1e-8) is above tol (1 + |p|), so
    the iteration stops on the landing gap once the update no longer halves (without a last
    step: as many steps as updates), at the exact momenta to that floor."""
    h = 0.01
    q_prev = np.array([1e6, -1e6])
    q = q_prev * (1 - 0.5e-4) + 1e-3
    got = harness(1, "yoshida4", h, q_prev=q_prev, q=q, tol=1e-12)
    assert got["status"] == 0
    solves, _, minus = got["counts"]
    assert solves == 3 * (minus - 1)  # one composed step per p^- after the target's
    a = exact_map("yoshida4", h)
    pa = (q - float(a[0, 0]) * q_prev) / float(a[0, 1])
    assert np.max(np.abs(got["x"] - pa)) < 1e-7 * (1 + np.max(np.abs(pa)))


def test_compose_c_run_reports_the_failing_state(harness: Harness) -> None:
    h = 0.1
    x, p = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    whole = harness(2, "yoshida4", h, t=2.0, steps=4, x=x, p=p)
    assert whole["status"] == 0 and whole["failed"] == 0
    a = exact_map("yoshida4", h)
    state = np.array([x, p])
    for k in range(4):
        state = np.array([[float(a[0, 0] * state[0, m] + a[0, 1] * state[1, m]) for m in range(2)],
                          [float(a[1, 0] * state[0, m] + a[1, 1] * state[1, m]) for m in range(2)]])
        assert np.max(np.abs(whole["traj"][k] - state[0])) < 1e-14
    # step k runs from t0 + (k - 1) H: its first stage solves there
    assert np.array_equal(whole["solve_times"][::3], [2.0 + k * h for k in range(4)])
    failing = harness(2, "yoshida4", h, steps=4, x=x, p=p, fail_at=5)  # the 5th solve: step 2's second stage
    assert failing["status"] == 1 and failing["failed"] == 2
    assert np.array_equal(failing["traj"][0], whole["traj"][0]) and np.all(np.isnan(failing["traj"][1:]))
    blown = harness(0, "yoshida4", h, x=np.array([1.7e308, 0.0]), p=np.array([1.7e308, 0.0]))  # overflows
    assert blown["status"] == 1


def test_compose_source_strips_exactly_the_standalone_block() -> None:
    text = COMPOSE.read_text()
    pasted = compose_source()
    assert "#define VG_OK" in text and "#define VG_OK" not in pasted and "#include" not in pasted
    assert "static int vg_compose_advance(" in pasted and "static int vg_compose_momenta(" in pasted
    with pytest.raises(ValueError, match="one not-pasted block"):
        compose_source(text.replace("/* >>> not pasted", "/* >>> not-pasted"))
