"""The Galerkin C stepper (docs/math.md section 13): against the Python module step by step, its
header and facade, run-time parameters, failures, strict compilation, and vigen check.

A Galerkin build writes ``<name>_base.c`` / ``.h``, the DEL system of the augmented formation
(each agent's state z = (Q_1 .. Q_{r-1}, q), r n values), and ``<name>.c`` / ``.h``, the composed
layer of the composed steppers with one stage at h, whose functions take and return the nodes q
(n values per agent) through compose.c's node, embed and guess hooks. The Python module
(templates/python/composed.py.jinja with ``galerkin``) is the specification: every entry point
of the C gives its numbers to 1e-12 per step (relative to 1 + |q|, 1 + |p| or 1 + |e|); the
measured worst is about 2e-13, on the momenta of the position form.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import EXAMPLES, SPECS

import vigen
from vigen.backends.c.compile import NOT_CONVERGED
from vigen.backends.c.runtime import header_facts, load_c
from vigen.build import build
from vigen.check import check_folder
from vigen.errors import StepFailure
from vigen.manifest import read_manifest
from vigen.spec import load_spec
from vigen.verify import initial_data

GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
TIGHT = 1e-12
"""Per-step agreement of every entry point (module docstring)."""
TRIANGLE = (EXAMPLES / "paper_triangle.yaml").read_text()
TIME_INITIAL = "initial:\n  positions: [[0, 0], [2.1, 0], [1, 1.6]]\n  velocities: [[0.1, 0], [0, 0.2], [-0.1, 0]]\n"


def galerkin_text(base: str, family: str, degree: int, name: str) -> str:
    """``base`` renamed, its Lagrangian rule the Galerkin one and its force rule removed (tests/test_galerkin.py)."""
    text = re.sub(r"(?m)^  lagrangian: .*$", f"  lagrangian: {{galerkin: {family}, degree: {degree}}}", base)
    text = re.sub(r"(?m)^  force: .*\n", "", text)
    return re.sub(r"(?m)^name: .*$", f"name: {name}", text)


def time_text(name: str) -> str:
    """tests/specs/time_force_implicit.yaml (a force in t) with Lobatto degree 2 and Simpson's force rule."""
    base = (SPECS / "time_force_implicit.yaml").read_text().replace(
        "lagrangian: midpoint, force: midpoint}", "lagrangian: {galerkin: lobatto, degree: 2}, force: simpson}")
    return re.sub(r"(?m)^name: .*$", f"name: {name}", base) + TIME_INITIAL


def triangle_w(name: str) -> str:
    """The Gauss degree-2 triangle at h = 0.0025 with the consensus gain w = 0.6 at run time."""
    text = TRIANGLE.replace("step: 0.005", "step: 0.0025").replace("gain: 1.0", "gain: 0.6")
    return galerkin_text(text, "gauss", 2, name) + "runtime: [w]\n"


def capped(name: str) -> str:
    return galerkin_text(TRIANGLE, "gauss", 2, name).replace("  start: legendre",
                                                             "  start: legendre\n  newton: {max_iterations: 1}")


SPECS_TEXT = {
    "g15_gauss2": lambda: galerkin_text(TRIANGLE, "gauss", 2, "g15_gauss2"),
    "g15_gauss1": lambda: galerkin_text(TRIANGLE, "gauss", 1, "g15_gauss1"),
    "g15_lob3": lambda: galerkin_text(TRIANGLE, "lobatto", 3, "g15_lob3"),
    "g15_tet": lambda: galerkin_text((SPECS / "tetra3d.yaml").read_text(), "gauss", 2, "g15_tet"),
    "g15_time": lambda: time_text("g15_time"),
    "g15_w": lambda: triangle_w("g15_w"),
    "g15_cap": lambda: capped("g15_cap"),
}


class Built:
    """The Galerkin folders of this module, each built once (on first use; the build's own self
    check compares the C with the Python module first)."""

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
    return Built(tmp_path_factory.mktemp("g15"))


def _both(folder: Path) -> tuple[Any, Any]:
    return vigen.load(folder, backend="python"), vigen.load(folder, backend="c")


def _rel(a: Any, b: Any, scale: Any) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) / (1.0 + float(np.max(np.abs(scale))))


# ----------------------------------------------------------------- against the Python module


def _agreement(folder: Path, steps: int = 10, points: tuple[int, ...] = (1, 2, 9)) -> dict[str, float]:
    """The worst disagreement of every entry point along the Python trajectory, the position form
    (step, momentum, residual: a momentum iteration each) at ``points`` (``t0`` = 0.3 for a
    time-dependent model, so that every time is off zero)."""
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    t0 = 0.3 if py.TIME_DEPENDENT else 0.0
    at = (lambda k: {"t": t0 + k * py.STEP}) if py.TIME_DEPENDENT else (lambda k: {})
    when = {"t0": t0} if py.TIME_DEPENDENT else {}
    tp = py.simulate(q0, v0, steps, **when)
    worst = {"simulate": _rel(c.simulate(q0, v0, steps, **when), tp, tp),
             "start": _rel(c.start(q0, v0, **at(0)), py.start(q0, v0, **at(0)), tp)}
    for k in range(1, steps):
        kw = at(k)
        now = {}
        if k in points:
            p = py.momentum(tp[k - 1], tp[k], **kw)
            off = tp[k + 1] + 1e-3
            now = {"step": _rel(c.step(tp[k - 1], tp[k], **kw), tp[k + 1], tp),
                   "momentum": _rel(c.momentum(tp[k - 1], tp[k], **kw), p, p),
                   "residual": _rel(c.residual(tp[k - 1], tp[k], tp[k + 1], **kw),
                                    py.residual(tp[k - 1], tp[k], tp[k + 1], **kw), p),
                   "residual_off": _rel(c.residual(tp[k - 1], tp[k], off, **kw),
                                        py.residual(tp[k - 1], tp[k], off, **kw), p)}
        for e in ("energy", "energy_discrete", "energy_paper"):
            expect = getattr(py, e)(tp[k], tp[k + 1], **kw)
            now[e] = _rel(getattr(c, e)(tp[k], tp[k + 1], **kw), expect, expect)
        for key, value in now.items():
            worst[key] = max(worst.get(key, 0.0), value)
    return worst


def _assert_agrees(worst: dict[str, float]) -> None:
    assert len(worst) == 9
    for key, value in worst.items():
        assert value < TIGHT, (key, value, worst)


@pytest.mark.parametrize("name", ["g15_gauss2", "g15_gauss1"])
def test_c_agrees_with_python_per_step(built: Built, name: str) -> None:
    """Gauss degree 2 (one inner control point) and degree 1 (none: z = q): every entry point."""
    _assert_agrees(_agreement(built(name)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["g15_lob3", "g15_tet", "g15_time", "g15_w"])
def test_c_agrees_with_python_per_step_more(built: Built, name: str) -> None:
    """Lobatto degree 3 (two inner points), a 3-D formation, a force in time under Simpson's force
    rule (the stage at its own time), and a run-time gain."""
    _assert_agrees(_agreement(built(name)))


def test_the_momenta_carry_the_total_momentum(built: Built) -> None:
    """The node's momentum p_k^+ = G_r: without external forces its total is m v_0's, in C too."""
    folder = built("g15_gauss2")
    c = vigen.load(folder, backend="c")
    spec = load_spec(folder / "spec.yaml")
    q0, v0 = initial_data(spec)
    tr = c.simulate(q0, v0, 60)
    total = np.array([c.momentum(tr[k - 1], tr[k]).sum(axis=0) for k in (1, 30, 60)])
    expect = (np.asarray(spec.masses)[:, None] * v0).sum(axis=0)
    assert np.max(np.abs(total - expect)) < 1e-11 * (1 + np.max(np.abs(expect)))


# ----------------------------------------------------------------- header and facade


def test_header_says_what_the_stepper_is(built: Built) -> None:
    folder = built("g15_gauss2")
    facts = header_facts(folder / "g15_gauss2.h", "g15_gauss2")
    assert facts["dimension"] == 2 and facts["agents"] == 3 and facts["order"] == 4
    assert facts["galerkin"] == "gauss" and facts["galerkin_degree"] == 2 and facts["composition"] is None
    assert facts["stages"] == 1 and facts["derivatives"] == 0 and facts["scheme"] == "implicit"
    assert facts["params"] == (("h", "step", "positive"),) and facts["sweep_lanes"] is None
    text = (folder / "g15_gauss2.h").read_text()
    assert '#define G15_GAUSS2_COMPOSITION ""' in text and "G15_GAUSS2_BASE_ORDER" not in text
    base = header_facts(folder / "g15_gauss2_base.h", "g15_gauss2_base")
    assert base["dimension"] == 4 and base["galerkin"] is None and base["order"] == 4  # r n, the augmented states
    py, c = _both(folder)
    for attr in ("DIM", "AGENTS", "ORDER", "SCHEME", "STEP", "PARAMS", "GALERKIN", "GALERKIN_DEGREE", "COMPOSITION",
                 "DERIVATIVES", "DERIVATIVES_SKIPPED"):
        assert getattr(c.module, attr) == getattr(py.module, attr), attr
    assert c.DIM == py.DIM == 2 and read_manifest(folder).dimension == 2
    assert set(read_manifest(folder).backend_files("c")) == {"g15_gauss2.c", "g15_gauss2.h", "g15_gauss2_base.c",
                                                             "g15_gauss2_base.h"}
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    for call in (lambda: c.jacobian(q0, q0), lambda: c.start_jacobian(q0, v0)):
        with pytest.raises(ValueError, match="a Galerkin stepper: the derivatives of its step are not generated"):
            call()
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):  # the nodes' shape, not the augmented one
        c.start(np.zeros((3, 4)), np.zeros((3, 4)))


# ----------------------------------------------------------------- run-time parameters


def test_with_params_equals_a_folded_build(built: Built) -> None:
    """with_params(h, w) re-initializes the base at the new step and gain: g15_w (h = 0.0025, w = 0.6)
    moved to h = 0.005, w = 1 gives the trajectory of g15_gauss2, which has them in its spec, and the
    Python module's."""
    py, c = _both(built("g15_w"))
    folded = vigen.load(built("g15_gauss2"), backend="c")
    q0, v0 = initial_data(load_spec(built("g15_w") / "spec.yaml"))
    other = c.with_params(h=0.005, w=1.0)
    assert other.STEP == 0.005 and c.STEP == 0.0025 and folded.PARAMS == ("h",)
    a, b = other.simulate(q0, v0, 40), folded.simulate(q0, v0, 40)
    assert _rel(a, b, b) < TIGHT and _rel(c.simulate(q0, v0, 40), b, b) > 1e-3
    assert _rel(a, py.with_params(h=0.005, w=1.0).simulate(q0, v0, 40), b) < TIGHT
    for k in (1, 30):
        assert _rel(other.step(b[k - 1], b[k]), folded.step(b[k - 1], b[k]), b) < TIGHT
        p = folded.momentum(b[k - 1], b[k])
        assert _rel(other.momentum(b[k - 1], b[k]), p, p) < TIGHT


def test_simulate_batch_with_params_agrees_with_python(built: Built) -> None:
    folder = built("g15_gauss2")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    q0s, v0s = np.stack([q0, q0 + 0.3, q0 - 0.2]), np.stack([v0, 0.5 * v0, v0 + 0.1])
    hs = np.array([0.005, 0.0025, 0.008])
    got = c.simulate_batch(q0s, v0s, 20, params={"h": hs})
    assert got.shape == (3, 3, 2)
    assert _rel(got, py.simulate_batch(q0s, v0s, 20, params={"h": hs}), got) < TIGHT
    for b in range(3):  # run b as one run at its own step, bit for bit
        assert np.array_equal(got[b], c.with_params(h=hs[b]).simulate(q0s[b], v0s[b], 20)[-1])
    plain = c.simulate_batch(q0s, v0s, 20)
    assert np.array_equal(plain[0], c.simulate(q0, v0, 20)[-1])
    assert _rel(plain, py.simulate_batch(q0s, v0s, 20), plain) < TIGHT


@pytest.mark.slow
def test_time_dependent_batch_from_t0(built: Built) -> None:
    """A force in time: simulate_batch from t0 and with per-run steps agree with Python; the time matters."""
    folder = built("g15_time")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    q0s, v0s = np.stack([q0, q0 + 0.1]), np.stack([v0, -v0])
    hs = np.array([0.01, 0.007])
    for t0 in (0.0, 0.45):
        a = c.simulate_batch(q0s, v0s, 10, params={"h": hs}, t0=t0)
        assert _rel(a, py.simulate_batch(q0s, v0s, 10, params={"h": hs}, t0=t0), a) < TIGHT
    assert _rel(c.simulate(q0, v0, 10, t0=0.45), c.simulate(q0, v0, 10), q0) > 1e-6


# ----------------------------------------------------------------- failures


def test_a_capped_newton_fails_where_python_fails(built: Built) -> None:
    """newton.max_iterations 1 cannot solve the stage equations: simulate fails at q_1 in both,
    NOT_CONVERGED from the C; start and step fail too."""
    folder = built("g15_cap")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    failures = []
    for s in (py, c):
        with pytest.raises(StepFailure) as err:
            s.simulate(q0, v0, 3)
        failures.append(err.value)
    assert failures[0].step == failures[1].step == 1
    before = failures[1].trajectory  # type: ignore[attr-defined]
    assert len(before) == 1 and np.array_equal(before[0], q0)
    raw = load_c(folder, {"name": "g15_cap"})
    traj, failed = np.empty((4, 3, 2)), ctypes.c_long(-1)
    q0c, v0c = np.ascontiguousarray(q0), np.ascontiguousarray(v0)
    status = raw._simulate(*raw._pre, raw._ptr(q0c), raw._ptr(v0c), 3, raw._ptr(traj), ctypes.byref(failed))
    assert status == NOT_CONVERGED and failed.value == 1
    out = np.empty_like(q0c)
    assert raw._start(*raw._pre, raw._ptr(q0c), raw._ptr(v0c), raw._ptr(out)) == NOT_CONVERGED
    steps = []
    for s in (py, c):  # the position form: its momentum iteration's stages fail alike
        with pytest.raises(StepFailure) as err:
            s.step(q0, q0 + 0.01 * v0)
        steps.append(err.value.step)
    assert steps[0] == steps[1] == -1


def test_non_finite_states_fail_where_python_fails(built: Built) -> None:
    folder = built("g15_gauss2")
    py, c = _both(folder)
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))
    fails = []
    for s in (py, c):
        with pytest.raises(StepFailure) as err:
            s.simulate(q0, v0 * 1e155, 4)
        fails.append(err.value)
    assert fails[0].step == fails[1].step >= 1
    assert np.array_equal(fails[0].trajectory, fails[1].trajectory)  # type: ignore[attr-defined]
    with pytest.raises(StepFailure):
        c.step(q0, q0 * 1e300)


# ----------------------------------------------------------------- the C itself


def _strict(folder: Path, tmp_path: Path) -> None:
    """<name>.c (which includes the base) at -O2, and the base alone (its own translation unit)."""
    name = folder.name
    for source, flags in ((f"{name}.c", ["-O2", "-c"]), (f"{name}_base.c", ["-fsyntax-only"])):
        proc = subprocess.run([GCC, *STRICT, *flags, str(folder / source), "-o", str(tmp_path / "x.o")],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, (source, proc.stderr)


@pytest.mark.parametrize("name", ["g15_gauss2", "g15_gauss1"])
def test_galerkin_c_compiles_warning_free(built: Built, name: str, tmp_path: Path) -> None:
    """Degree 2, and degree 1, whose agents have no inner control points (empty loops)."""
    _strict(built(name), tmp_path)


@pytest.mark.slow
def test_time_dependent_galerkin_c_compiles_warning_free(built: Built, tmp_path: Path) -> None:
    for name in ("g15_time", "g15_lob3"):
        _strict(built(name), tmp_path)


SANITIZED_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "{name}.h"

#define N ({NAME}_AGENTS * {NAME}_DIM)

/* Every entry point once, under the sanitizers: the work (malloc'd to its size, scratch last). */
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
    st |= {name}_simulate_status(w, q0, v0, 10, traj, &fs);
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


@pytest.mark.slow
def test_every_entry_point_is_clean_under_the_sanitizers(built: Built, tmp_path: Path) -> None:
    """Called from C, compiled with ASan and UBSan: no access outside the work (its scratch is
    sized for the augmented states), the final state the Python module's."""
    folder = built("g15_lob3")
    name = folder.name
    q0, v0 = initial_data(load_spec(folder / "spec.yaml"))

    def literal(x: np.ndarray) -> str:  # a C99 compound literal
        return "((const double[]){" + ", ".join(repr(float(v)) for v in x.ravel()) + "})"

    (tmp_path / "main.c").write_text(SANITIZED_MAIN.format(name=name, NAME=name.upper(), q0=literal(q0),
                                                           v0=literal(v0)), encoding="utf-8")
    exe = tmp_path / "main"
    proc = subprocess.run([GCC, "-std=c99", "-g", "-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                           f"-I{folder}", str(tmp_path / "main.c"), str(folder / f"{name}.c"), "-o", str(exe), "-lm"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and not run.stderr, (run.stdout, run.stderr)
    status, final, last = run.stdout.split()
    assert status == "0" and float(final) == float(last)
    expect = vigen.load(folder, backend="python").simulate(q0, v0, 10)[-1]
    assert abs(float(final) - expect.ravel()[0]) < TIGHT * (1 + np.max(np.abs(expect)))


def test_vigen_check_passes_on_the_c_backend(built: Built) -> None:
    """vigen check regenerates the folder (the same bytes) and verifies the C stepper against the
    Galerkin reference; a Galerkin stepper has no sweep kernel, and the check skips its sweep test
    (vigen/sweep_verify.py), as it does a composition's."""
    result = check_folder(built("g15_gauss2"), ("c",), steps=20)
    assert result.ok, (result.diffs, result.failures)
    assert any("[c]" in r.line() for r in result.reports), [r.line() for r in result.reports]
