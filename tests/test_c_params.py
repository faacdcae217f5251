"""Run-time parameters in the generated C (docs/contract.md section 4.2): the work struct.

A 6-agent ring with chords is built twice per scheme (explicit-global, explicit-local,
implicit midpoint): once with ``runtime: [...]`` and once with other values folded in.
The C stepper bound to those values with ``with_params`` must give the folded stepper's
trajectory (1e-12 relative); ``<name>_init`` must refuse bad values with the right status
(called through ctypes, bypassing the wrapper's checks); the per-run batch must equal one
run per set of values; the generated files must compile under the strict flags.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vigen.backends.c.compile import BAD_ARGUMENT, OK, SINGULAR
from vigen.backends.c.runtime import CStepper, header_facts, load_c
from vigen.build import build

GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
REL = 1e-12
RING = 6
EDGES = [[i, (i + 1) % RING] for i in range(RING)] + [[0, 3], [1, 4]]
SCHEMES = {
    "global": "{step: %(h)r, lagrangian: trapezoidal, force: trapezoidal}",
    "local": "{step: %(h)r, lagrangian: trapezoidal, force: right}",
    "implicit": "{step: %(h)r, lagrangian: midpoint, force: midpoint}",
}
RUNTIME = ["d", "w", "m", "h"]
NEW = {"d": [1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8], "w": [0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6],
       "m": [1.0, 2.0, 0.5, 1.5, 1.0, 3.0], "h": 0.02}


def spec_text(name: str, scheme: str, d: object = 1.5, w: object = 0.7, m: list[float] | None = None,
              h: float = 0.01, runtime: list[str] | None = None) -> str:
    agents = f"{RING}" if m is None else "[" + ", ".join(f"{{mass: {x!r}}}" for x in m) + "]"
    text = (f"name: {name}\ndimension: 2\nagents: {agents}\ngraph:\n  edges: {EDGES}\n"
            f"potential: {{type: distance, distance: {d}}}\nforce: {{type: consensus, gain: {w}}}\n"
            f"discretization: {SCHEMES[scheme] % {'h': h}}\n")
    if runtime:
        text += f"runtime: [{', '.join(runtime)}]\n"
    return text


def built(tmp: Path, text: str, name: str) -> Path:
    spec = tmp / f"{name}.yaml"
    spec.write_text(text, encoding="utf-8")
    build(spec, tmp / "out")
    return tmp / "out" / name


def c_stepper(folder: Path) -> CStepper:
    return load_c(folder, {"name": folder.name})


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("cparams")
    out: dict[str, Path] = {}
    for scheme in SCHEMES:
        out[scheme] = built(tmp, spec_text(f"cr_{scheme}", scheme, runtime=RUNTIME), f"cr_{scheme}")
        out["folded_" + scheme] = built(tmp, spec_text(f"cf_{scheme}", scheme, d=NEW["d"], w=NEW["w"],
                                                       m=NEW["m"], h=NEW["h"]), f"cf_{scheme}")  # type: ignore[arg-type]
    return out


def start_state() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    ang = np.linspace(0, 2 * np.pi, RING, endpoint=False)
    q0 = np.stack([np.cos(ang), np.sin(ang)], axis=1) * 1.2 + 0.1 * rng.normal(size=(RING, 2))
    return q0, 0.3 * rng.normal(size=(RING, 2))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def test_header_declares_the_work_api(folders: dict[str, Path]) -> None:
    for scheme in SCHEMES:
        folder = folders[scheme]
        name = folder.name
        facts = header_facts(folder / f"{name}.h", name)
        assert facts["has_work"] == 1 and facts["work_bytes"] > 0
        assert facts["params"] == (("d", "edge", "positive"), ("w", "edge", "nonnegative"),
                                   ("m", "agent", "positive"), ("h", "step", "positive"))
        assert facts["params_size"] == 2 * len(EDGES) + RING + 1
        header = (folder / f"{name}.h").read_text()
        for decl in (f"}} {name}_params;", f"}} {name}_work;",
                     f"int {name}_init(const {name}_params *p, {name}_work *w);",
                     f"void {name}_default_params({name}_params *p);", f"int {name}_init_default({name}_work *w);",
                     f"#define {name.upper()}_SINGULAR 4"):
            assert decl in header, decl
        const = "const " if scheme != "implicit" else ""
        assert f"int {name}_step({const}{name}_work *w, const double *q_prev" in header
        folded = folders["folded_" + scheme]
        facts = header_facts(folded / f"{folded.name}.h", folded.name)
        assert (facts["has_work"], facts["work_bytes"], facts["params"], facts["params_size"]) == (0, 0, (), 0)
        assert f"{folded.name}_work *w" not in (folded / f"{folded.name}.h").read_text()


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_generated_c_compiles_under_the_strict_flags(folders: dict[str, Path], scheme: str, tmp_path: Path) -> None:
    for key in (scheme, "folded_" + scheme):
        folder = folders[key]
        proc = subprocess.run([GCC, *STRICT, "-O2", "-c", str(folder / f"{folder.name}.c"), "-o",
                               str(tmp_path / f"{key}.o")], capture_output=True, text=True, check=False)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_with_params_equals_the_folded_build(folders: dict[str, Path], scheme: str) -> None:
    q0, v0 = start_state()
    st = c_stepper(folders[scheme])
    assert st.PARAMS == tuple(RUNTIME) and st.STEP == 0.01
    defaults = st.params()
    assert defaults["d"].tolist() == [1.5] * len(EDGES) and defaults["w"].tolist() == [0.7] * len(EDGES)
    assert defaults["m"].tolist() == [1.0] * RING and defaults["h"] == 0.01
    bound = st.with_params(NEW)
    folded = c_stepper(folders["folded_" + scheme])
    assert bound.STEP == NEW["h"] == folded.STEP
    got, want = bound.simulate(q0, v0, 150), folded.simulate(q0, v0, 150)
    assert rel(got, want) <= REL
    for fn in ("momentum", "energy", "energy_paper"):
        assert rel(getattr(bound, fn)(got[-2], got[-1]), getattr(folded, fn)(want[-2], want[-1])) <= 1e-10
    # The first stepper is unchanged; only the values given change.
    assert rel(st.simulate(q0, v0, 20), c_stepper(folders[scheme]).simulate(q0, v0, 20)) == 0.0
    assert st.params()["w"].tolist() == [0.7] * len(EDGES)
    half = bound.with_params({"h": 0.01})
    assert half.params()["m"].tolist() == NEW["m"] and half.STEP == 0.01


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_per_run_batch_equals_per_run_simulate(folders: dict[str, Path], scheme: str) -> None:
    q0, v0 = start_state()
    st = c_stepper(folders[scheme])
    count = 3
    q0s = np.stack([q0 + 0.01 * b for b in range(count)])
    v0s = np.stack([v0] * count)
    params = {"w": np.array([0.5, 1.0, 2.0]), "m": np.array([[1.0] * RING, [2.0] * RING, NEW["m"]]),
              "h": np.array([0.01, 0.02, 0.005])}
    got = st.simulate_batch(q0s, v0s, 40, params=params)
    for b in range(count):
        one = st.with_params({"w": params["w"][b], "m": params["m"][b], "h": params["h"][b]})
        assert np.array_equal(got[b], one.simulate(q0s[b], v0s[b], 40)[-1])
    # Without params: the stepper's own values for every run.
    plain = st.simulate_batch(q0s, v0s, 40)
    for b in range(count):
        assert np.array_equal(plain[b], st.simulate(q0s[b], v0s[b], 40)[-1])
    with pytest.raises(ValueError, match="leading axis of length 3"):
        st.simulate_batch(q0s, v0s, 40, params={"w": np.array([0.5, 1.0])})
    with pytest.raises(ValueError, match=r"run 1.*expected a finite number > 0"):
        st.simulate_batch(q0s, v0s, 40, params={"h": np.array([0.01, -1.0, 0.01])})
    with pytest.raises(TypeError, match="not a run-time parameter"):
        st.simulate_batch(q0s, v0s, 40, params={"k": np.array([0.01, 1.0, 0.01])})


def _raw_init(st: CStepper, values: dict[str, object]) -> int:
    """``<name>_init`` on these values as they are (no Python-side check)."""
    packed = np.empty(st.params_size)
    at = 0
    for name, kind, _ in st.fields:
        count = {"agent": st.AGENTS, "edge": st.EDGES, "step": 1}[kind]
        packed[at:at + count] = values.get(name, st.params()[name])
        at += count
    work = ctypes.create_string_buffer(st.WORK_BYTES)
    fn = getattr(st.library, f"{st.NAME}_init")
    fn.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return int(fn(packed.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), ctypes.cast(work, ctypes.c_void_p)))


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_init_refuses_bad_values_with_the_right_status(folders: dict[str, Path], scheme: str) -> None:
    st = c_stepper(folders[scheme])
    assert _raw_init(st, {}) == OK
    bad: list[dict[str, object]] = [
        {"m": [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]}, {"m": -1.0}, {"h": 0.0}, {"h": -0.01}, {"h": float("nan")},
        {"h": float("inf")}, {"d": 0.0}, {"d": float("nan")}, {"w": -0.5}, {"w": float("inf")},
    ]
    for values in bad:
        assert _raw_init(st, values) == BAD_ARGUMENT, values
    assert _raw_init(st, {"w": 0.0}) == OK   # nonnegative: 0 is allowed
    # The wrapper refuses the same values before C sees them, naming the parameter.
    with pytest.raises(ValueError, match=r"m\[2\] = 0.0; expected a finite number > 0"):
        st.with_params({"m": [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]})
    with pytest.raises(TypeError, match="not a run-time parameter"):
        st.with_params({"k": 1.0})


def test_init_reports_a_singular_b(folders: dict[str, Path]) -> None:
    """Masses tiny against the gains: B = M/h + (Laplacian terms) is numerically the
    singular Laplacian, and the pivot test refuses it (SINGULAR, a ValueError)."""
    st = c_stepper(folders["global"])
    assert _raw_init(st, {"m": 1e-300}) == SINGULAR
    with pytest.raises(ValueError, match="cannot be factored"):
        st.with_params({"m": 1e-300})
    q0, v0 = start_state()
    with pytest.raises(ValueError, match="run 1 of the batch.*cannot be factored"):
        st.simulate_batch(np.stack([q0] * 2), np.stack([v0] * 2), 5, params={"m": np.array([1.0, 1e-300])})
