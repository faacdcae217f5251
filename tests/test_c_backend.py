"""The C backend: generated C compiled and run against the Python backend and the
hand-written reference, strict-flag and sanitizer builds, failure status, determinism."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vigen import reference as ref
from vigen.build import build
from vigen.runtime import load

ROOT = Path(__file__).resolve().parent.parent
# A C compiler is part of the test environment (the README's install says so): its
# absence fails these tests instead of skipping them.
GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]

TRIANGLE_Q0 = np.array([[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]])
TRIANGLE_V0 = np.array([[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]])

SPECS = {
    "tetra3d": """
name: tetra3d
dimension: 3
agents: 4
graph:
  edges: [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
potential: {type: distance, distance: 4.0}
force: {type: consensus, gain: 0.7}
discretization: {step: 0.004, lagrangian: trapezoidal, force: trapezoidal, start: legendre}
""",
    "uneven": """
name: uneven
dimension: 2
agents: [{mass: 1.0}, {mass: 2.5}, {mass: 0.5}, {mass: 1.5}, {mass: 3.0}]
graph:
  edges: [[0, 1], [1, 2], [2, 3], [3, 4], [0, 4], [1, 3]]
potential: {type: distance, distance: [3.0, 4.0, 2.5, 3.5, 5.0, 4.5]}
force: {type: consensus, gain: [0.5, 1.5, 2.0, 0.25, 1.0, 3.0]}
discretization: {step: 0.003, lagrangian: trapezoidal, force: trapezoidal, start: legendre}
""",
    "local_right": """
name: local_right
dimension: 2
agents: [{mass: 1.0}, {mass: 2.0}, {mass: 0.5}, {mass: 1.0}]
graph:
  edges: [[0, 1], [1, 2], [2, 3], [0, 3]]
potential: {type: distance, distance: [3.0, 4.0, 3.0, 4.0]}
force: {type: consensus, gain: [1.0, 0.5, 2.0, 1.5]}
discretization: {step: 0.004, lagrangian: trapezoidal, force: right, start: legendre}
""",
    # Large enough for the looped kernels and the envelope solve (not unrolled).
    "ring40": """
name: ring40
dimension: 2
agents: 40
graph:
  edges: [EDGES]
potential: {type: distance, distance: 2.0}
force: {type: consensus, gain: [GAINS]}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal, start: legendre}
""".replace("EDGES", ", ".join([f"[{i}, {(i + 1) % 40}]" for i in range(40)]
                               + [f"[{i}, {(i + 17) % 40}]" for i in range(0, 40, 5)]))
       .replace("GAINS", ", ".join(str(0.5 + (k % 4) * 0.25) for k in range(48))),
    "mid": """
name: mid
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential: {type: distance, distance: 10.0}
force: {type: consensus, gain: 1.0}
discretization: {step: 0.005, lagrangian: midpoint, force: midpoint, start: legendre}
""",
}


@pytest.fixture(scope="session")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("gen")
    specs = tmp_path_factory.mktemp("specs")
    os.environ.setdefault("VIGEN_CACHE", str(tmp_path_factory.mktemp("cache")))
    folders = {"paper_triangle": build(ROOT / "examples" / "paper_triangle.yaml", out) and out / "paper_triangle"}
    for name, text in SPECS.items():
        path = specs / f"{name}.yaml"
        path.write_text(text.lstrip(), encoding="utf-8")
        build(path, out)
        folders[name] = out / name
    return folders


def _initial(name: str, s: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    if name == "paper_triangle":
        return TRIANGLE_Q0, TRIANGLE_V0
    rng = np.random.default_rng(7)
    angles = 2 * np.pi * np.arange(s) / s
    q0 = np.zeros((s, n))
    q0[:, 0] = 3 * np.cos(angles)
    q0[:, 1] = 3 * np.sin(angles)
    if n > 2:
        q0[:, 2] = rng.normal(size=s)
    return q0 + 0.3 * rng.normal(size=(s, n)), rng.normal(size=(s, n))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_triangle", "tetra3d", "uneven", "local_right", "ring40", "mid"])
def test_c_matches_python(built: dict[str, Path], name: str) -> None:
    py, c = load(built[name]), load(built[name], backend="c")
    assert (c.AGENTS, c.DIM, c.STEP) == (py.AGENTS, py.DIM, py.STEP)
    q0, v0 = _initial(name, py.AGENTS, py.DIM)
    steps = 400
    tp = py.simulate(q0, v0, steps)
    tc = c.simulate(q0, v0, steps)
    assert tc.shape == (steps + 1, py.AGENTS, py.DIM)
    # One step at a time along the Python trajectory: round-off is not amplified.
    assert _rel(c.start(q0, v0), tp[1]) < 1e-12
    for k in range(2, steps + 1):
        assert _rel(c.step(tp[k - 2], tp[k - 1]), tp[k]) < 1e-12, k
    assert _rel(tc, tp) < 1e-9
    assert _rel(c.momentum(tp[10], tp[11]), py.momentum(tp[10], tp[11])) < 1e-12
    e = c.energy(tp[10], tp[11])
    assert e.shape == (py.AGENTS,)
    # The discrete energy expression cancels terms of size m |q|^2 / h^2: looser.
    assert _rel(e, py.energy(tp[10], tp[11])) < 1e-10
    batch = c.simulate_batch(np.stack([q0, q0 + 0.1]), np.stack([v0, -v0]), 50)
    assert batch.shape == (2, py.AGENTS, py.DIM)
    assert _rel(batch[0], tc[50]) == 0.0
    assert _rel(batch[1], py.simulate(q0 + 0.1, -v0, 50)[50]) < 1e-9


def test_paper_triangle_full_run_and_reference(built: dict[str, Path]) -> None:
    c = load(built["paper_triangle"], backend="c")
    py = load(built["paper_triangle"])
    steps = 2000  # T = 10, through the violent transient
    tc = c.simulate(TRIANGLE_Q0, TRIANGLE_V0, steps)
    tp = py.simulate(TRIANGLE_Q0, TRIANGLE_V0, steps)
    assert _rel(tc, tp) < 1e-9
    formation, q0, v0 = ref.paper_triangle()
    tr = ref.vi_trapezoidal(formation, 0.005, q0, v0, steps)
    assert _rel(tc, tr) < 1e-8
    for k in range(2, steps + 1, 37):
        assert _rel(c.step(tr[k - 2], tr[k - 1]), tr[k]) < 1e-12


def _formation(name: str) -> ref.Formation:
    if name == "uneven":
        return ref.Formation.build([1.0, 2.5, 0.5, 1.5, 3.0], [[0, 1], [1, 2], [2, 3], [3, 4], [0, 4], [1, 3]],
                                   [3.0, 4.0, 2.5, 3.5, 5.0, 4.5], [0.5, 1.5, 2.0, 0.25, 1.0, 3.0], 2)
    if name == "tetra3d":
        return ref.Formation.build([1.0] * 4, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], 4.0, 0.7, 3)
    return ref.Formation.build([1.0, 2.0, 0.5, 1.0], [[0, 1], [1, 2], [2, 3], [0, 3]],
                               [3.0, 4.0, 3.0, 4.0], [1.0, 0.5, 2.0, 1.5], 2)


@pytest.mark.parametrize("name,h,scheme", [("tetra3d", 0.004, "trapezoidal"), ("uneven", 0.003, "trapezoidal"),
                                           ("local_right", 0.004, "right")])
def test_c_matches_reference(built: dict[str, Path], name: str, h: float, scheme: str) -> None:
    c = load(built[name], backend="c")
    formation = _formation(name)
    q0, v0 = _initial(name, c.AGENTS, c.DIM)
    steps = 300
    if scheme == "trapezoidal":
        tr = ref.vi_trapezoidal(formation, h, q0, v0, steps)
    else:
        tr = ref.vi_trapezoidal_right(formation, h, q0, v0, steps)
    tc = c.simulate(q0, v0, steps)
    assert _rel(tc, tr) < 1e-9
    for k in range(2, steps + 1, 7):
        assert _rel(c.step(tr[k - 2], tr[k - 1]), tr[k]) < 1e-11


def test_nonfinite_status_and_partial_trajectory(built: dict[str, Path]) -> None:
    from vigen.errors import StepFailure

    c = load(built["paper_triangle"], backend="c")
    bad_v = TRIANGLE_V0.copy()
    bad_v[1, 0] = np.nan
    with pytest.raises(StepFailure) as info:
        c.simulate(TRIANGLE_Q0, bad_v, 10)
    assert info.value.step == 1
    assert np.array_equal(info.value.trajectory, TRIANGLE_Q0[None])  # type: ignore[attr-defined]
    # Blow up later: a huge state overflows within a few steps.
    big = TRIANGLE_Q0 * 1e60
    with pytest.raises(StepFailure) as info:
        c.simulate(big, TRIANGLE_V0, 50)
    k = info.value.step
    traj = info.value.trajectory  # type: ignore[attr-defined]
    assert k >= 1 and traj.shape[0] == k and np.all(np.isfinite(traj))
    with pytest.raises(StepFailure):
        c.step(TRIANGLE_Q0, np.full((3, 2), np.inf))
    with pytest.raises(StepFailure):
        c.simulate_batch(np.stack([TRIANGLE_Q0, TRIANGLE_Q0]), np.stack([TRIANGLE_V0, bad_v]), 5)
    with pytest.raises(ValueError):
        c.step(np.zeros((2, 2)), np.zeros((3, 2)))


def test_generated_c_is_self_contained(built: dict[str, Path]) -> None:
    for name, folder in built.items():
        for suffix in (".c", ".h"):
            text = (folder / f"{name}{suffix}").read_text(encoding="utf-8")
            assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", text), name
            assert "casadi" not in text.replace("CasADi", ""), name
            includes = set(re.findall(r"#include\s*[<\"]([^>\"]+)[>\"]", text))
            assert includes <= {"math.h", f"{name}.h", "omp.h"}, includes
            # OpenMP only where the sweep library is compiled with it (-fopenmp defines _OPENMP)
            assert "omp.h" not in includes or "#ifdef _OPENMP\n#include <omp.h>\n#endif" in text
            assert "\r" not in text
        c_text = (folder / f"{name}.c").read_text(encoding="utf-8")
        # No mutable file-scope state: every file-scope object is static const.
        for line in c_text.splitlines():
            if re.match(r"^(static\s+)?(double|int|long)\s+\w+\s*(\[|=|;)", line):
                pytest.fail(f"{name}: mutable global: {line}")


@pytest.mark.slow
@pytest.mark.parametrize("opt", ["-O0", "-O2", "-O3"])
def test_strict_flags(built: dict[str, Path], tmp_path: Path, opt: str) -> None:
    for name, folder in built.items():
        proc = subprocess.run([GCC, *STRICT, opt, "-c", str(folder / f"{name}.c"), "-o", str(tmp_path / f"{name}.o")],
                              capture_output=True, text=True, check=False)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr


SANITIZER_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "paper_triangle.h"
#include "ring40.h"
#include "mid.h"

#define RUN(P, NAME)                                                                  \
    do {                                                                             \
        enum { N = P##_AGENTS * P##_DIM, STEPS = 200 };                              \
        static double q0[N], v0[N], traj[(STEPS + 1) * N], qf[2 * N], q0s[2 * N], v0s[2 * N]; \
        double e[P##_AGENTS], p[N];                                                  \
        long k, failed, fi;                                                          \
        int st;                                                                      \
        srand(3);                                                                    \
        for (k = 0; k < N; ++k) {                                                    \
            q0[k] = 10.0 * rand() / RAND_MAX - 5.0;                                  \
            v0[k] = 2.0 * rand() / RAND_MAX - 1.0;                                   \
            q0s[k] = q0s[N + k] = q0[k];                                             \
            v0s[k] = v0s[N + k] = v0[k];                                             \
        }                                                                            \
        st = NAME##_simulate(q0, v0, STEPS, traj);                                   \
        if (st != 0) { printf(#NAME " random: status %d\n", st); return 1; }         \
        if (NAME##_momentum(traj, traj + N, p) || NAME##_energy(traj, traj + N, e)) return 2; \
        if (NAME##_simulate_batch(2, q0s, v0s, STEPS, qf) != 0) return 3;            \
        for (k = 0; k < N; ++k) if (qf[k] != traj[STEPS * N + k]) return 4;          \
        v0[N - 1] = NAN;                                                             \
        st = NAME##_simulate_status(q0, v0, STEPS, traj, &failed);                   \
        if (st == 0 || failed != 1) { printf(#NAME " nan: %d %ld\n", st, failed); return 5; } \
        v0s[2 * N - 1] = NAN;                                                        \
        st = NAME##_simulate_batch_status(2, q0s, v0s, STEPS, qf, &fi, &failed);     \
        if (st == 0 || fi != 1 || failed != 1) return 6;                             \
        if (NAME##_simulate(q0, v0, -1, traj) == 0) return 7;                        \
    } while (0)

int main(void) {
    RUN(PAPER_TRIANGLE, paper_triangle);
    RUN(RING40, ring40);
    RUN(MID, mid);
    printf("ok\n");
    return 0;
}
"""


@pytest.mark.slow
def test_sanitizers_and_linking_two_steppers(built: dict[str, Path], tmp_path: Path) -> None:
    main = tmp_path / "main.c"
    main.write_text(SANITIZER_MAIN, encoding="utf-8")
    names = ("paper_triangle", "ring40", "mid")
    exe = tmp_path / "san"
    cmd = [GCC, "-std=c99", "-g", "-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
           "-fno-omit-frame-pointer", *[f"-I{built[n]}" for n in names], str(main),
           *[str(built[n] / f"{n}.c") for n in names], "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, check=False, timeout=120,
                         env={**os.environ, "ASAN_OPTIONS": "detect_leaks=1", "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.strip() == "ok"
    assert run.stderr == ""


def test_implicit_newton_matches_python(built: dict[str, Path]) -> None:
    py, c = load(built["mid"]), load(built["mid"], backend="c")
    assert c.SCHEME == "implicit"
    tp = py.simulate(TRIANGLE_Q0, TRIANGLE_V0, 300)
    tc = c.simulate(TRIANGLE_Q0, TRIANGLE_V0, 300)
    assert _rel(tc, tp) < 1e-9


@pytest.mark.slow
def test_deterministic_bytes_across_hash_seeds(tmp_path: Path) -> None:
    spec = tmp_path / "uneven.yaml"
    spec.write_text(SPECS["uneven"].lstrip(), encoding="utf-8")
    outs = []
    for seed in ("0", "12345"):
        out = tmp_path / f"out{seed}"
        code = f"from vigen.build import build; build({str(spec)!r}, {str(out)!r})"
        env = {**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=300)
        outs.append(out / "uneven")
    for f in ("uneven.c", "uneven.h"):
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes()


def test_cache_detects_corrupt_entry(built: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from vigen.backends.c import compile as c_runtime

    monkeypatch.setenv("VIGEN_CACHE", str(tmp_path / "cache"))
    lib = c_runtime.shared_library(built["paper_triangle"], "paper_triangle")
    assert c_runtime.shared_library(built["paper_triangle"], "paper_triangle") == lib
    mtime = lib.stat().st_mtime_ns
    lib.write_bytes(lib.read_bytes()[:100])  # a half-written entry
    again = c_runtime.shared_library(built["paper_triangle"], "paper_triangle")
    assert again == lib and lib.stat().st_size > 100 and lib.stat().st_mtime_ns != mtime
    c = load(built["paper_triangle"], backend="c")
    assert c.simulate(TRIANGLE_Q0, TRIANGLE_V0, 3).shape == (4, 3, 2)


def test_compiler_not_found(built: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    from vigen.backends.c import compile as c_runtime
    from vigen.errors import CompilerNotFound

    monkeypatch.setenv("CC", "no-such-compiler-vigen")
    with pytest.raises(CompilerNotFound):
        c_runtime.shared_library(built["paper_triangle"], "paper_triangle")
