"""Step Jacobians, control inputs and one agent's own step in the generated C (issue 13).

The C stepper must give the Python stepper's numbers (1e-12 relative) for ``jacobian``,
``start_jacobian``, ``jacobian_params``, ``jacobian_blocks`` (through ``jacobian_terms``) and the
controlled ``step``/``start``/``simulate``/``momentum``; its Jacobians must equal central
differences of its own step (~1e-7 relative); zero input must give the uncontrolled C numbers
bit for bit; ``<name>_agent_step`` run for every agent must give the C step and its Jacobian
blocks; the generated files must compile under the strict flags. One build per spec (module
fixture): explicit-global with the unrolled step, explicit-local with run-time masses and
gains, implicit with and without a work struct, an uncontrolled implicit Euler start, and two
agents in 3D without edges.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import vigen
from vigen.build import generate, write_folder
from vigen.errors import StepFailure
from vigen.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "tests" / "specs"
CONTROLLED = ("control_global", "control_local", "control_implicit", "control_runtime_implicit")
PLAIN = "c_jac_plain"
PLAIN_SPEC = f"""name: {PLAIN}
dimension: 2
agents: 3
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {{type: distance, distance: 1.0}}
force: {{type: consensus, gain: 1.0}}
discretization: {{lagrangian: midpoint, force: midpoint, step: 0.01, start: euler}}
"""
ALONE = "c_jac_alone"
ALONE_SPEC = f"""name: {ALONE}
dimension: 3
agents: 2
graph: {{edges: []}}
potential: {{type: distance, distance: 1.0}}
force: {{type: consensus, gain: 1.0}}
discretization: {{lagrangian: trapezoidal, force: right, step: 0.01}}
control: {{type: force}}
runtime: [m]
"""
INLINE = {PLAIN: PLAIN_SPEC, ALONE: ALONE_SPEC}
NAMES = (*CONTROLLED, PLAIN, ALONE)
REL = 1e-12
GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("cjac")
    for name, text in INLINE.items():
        (out / f"{name}.yaml").write_text(text, encoding="utf-8")
    got = {}
    for name in NAMES:
        path = out / f"{name}.yaml" if name in INLINE else SPECS / f"{name}.yaml"
        art = generate(load_spec(path))  # the build without its self-check: these tests check more
        write_folder(out / name, art.files)
        got[name] = out / name
    return got


@pytest.fixture(scope="module")
def pairs(folders: dict[str, Path]) -> dict[str, tuple[Any, Any]]:
    """name -> (Python stepper, C stepper)."""
    return {name: (vigen.load(folder), vigen.load(folder, backend="c")) for name, folder in folders.items()}


def _rel(got: Any, ref: Any) -> float:
    got, ref = np.asarray(got), np.asarray(ref)
    assert got.shape == ref.shape
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    return float(np.max(np.abs(got - ref))) / scale if scale > 0 else float(np.max(np.abs(got), initial=0.0))


def _state(st: Any, seed: int) -> tuple[np.ndarray, ...]:
    """q0, v0, q1 = start(q0, v0, u0) and the inputs (u0 = u_prev, u; None without control)."""
    rng = np.random.default_rng(seed)
    scale = 5.0 if st.AGENTS == 5 else 1.0
    q0 = scale * rng.normal(size=(st.AGENTS, st.DIM))
    v0 = 0.3 * rng.normal(size=q0.shape)
    up, u = rng.normal(size=q0.shape), rng.normal(size=q0.shape)
    if st.CONTROL is None:
        return q0, v0, st.start(q0, v0), None, None
    return q0, v0, st.start(q0, v0, up), up, u


def _fd(f: Any, x: np.ndarray, eps: float) -> np.ndarray:
    cols = []
    for k in range(x.size):
        d = np.zeros(x.size)
        d[k] = eps
        cols.append(((f((x.ravel() + d).reshape(x.shape)) - f((x.ravel() - d).reshape(x.shape))) / (2 * eps)).ravel())
    return np.array(cols).T


@pytest.mark.parametrize("name", NAMES)
def test_c_equals_python(pairs: dict[str, tuple[Any, Any]], name: str) -> None:
    py, c = pairs[name]
    assert c.CONTROL == py.CONTROL
    q0, v0, q1, up, u = _state(py, 1)
    assert _rel(c.start(q0, v0, up), q1) <= REL
    assert _rel(c.step(q0, q1, up, u), py.step(q0, q1, up, u)) <= REL
    assert _rel(c.momentum(q0, q1, up), py.momentum(q0, q1, up)) <= REL
    inputs = None if py.CONTROL is None else np.random.default_rng(2).normal(size=(25, py.AGENTS, py.DIM))
    assert _rel(c.simulate(q0, v0, 25, inputs), py.simulate(q0, v0, 25, inputs)) <= REL
    jp, jc = py.jacobian(q0, q1, up, u), c.jacobian(q0, q1, up, u)
    for a, b in ((jc[0], jp[0]), (jc[1], jp[1]), (jc.impulse, jp.impulse), (jc.q_next, jp.q_next)):
        assert _rel(a, b) <= REL
    if py.CONTROL is not None:
        assert _rel(jc.u, jp.u) <= REL and _rel(jc.u_prev, jp.u_prev) <= REL
    sp, sc = py.start_jacobian(q0, v0, up), c.start_jacobian(q0, v0, up)
    for a, b in ((sc[0], sp[0]), (sc[1], sp[1]), (sc.impulse, sp.impulse), (sc.q_next, sp.q_next)):
        assert _rel(a, b) <= REL
    pp, pc = py.jacobian_params(q0, q1, up, u), c.jacobian_params(q0, q1, up, u)
    assert pc.keys() == pp.keys() == set(py.PARAMS)
    for key in pp:
        assert _rel(pc[key], pp[key]) <= REL, key
    tp, tc = py.jacobian_terms(q0, q1, up, u), c.jacobian_terms(q0, q1, up, u)
    for part in ("b", "a_prev", "a_cur"):
        a, b = getattr(tc, part), getattr(tp, part)
        assert np.array_equal(a.indices, b.indices) and np.array_equal(a.indptr, b.indptr)
        assert _rel(a.data, b.data) <= REL, part
    # the same blocks, and None for the same matrices (no edge part)
    bp = py.module.jacobian_blocks(q0, q1, up, u) if py.CONTROL else py.module.jacobian_blocks(q0, q1)
    bc = c.module.jacobian_blocks(q0, q1, up, u)
    for (ap, ep), (ac, ec) in zip(bp[:3], bc[:3], strict=True):
        assert _rel(ac, ap) <= REL
        assert (ep is None) == (ec is None)
        if ep is not None:
            assert _rel(ec, ep) <= REL
    assert np.array_equal(c.module.EDGE_LIST, np.asarray(py.module._EDGE_LIST).reshape(-1, 2))
    assert c.module.NEIGHBOURS == py.NEIGHBOURS


@pytest.mark.parametrize("name", NAMES)
def test_c_jacobians_equal_central_differences(pairs: dict[str, tuple[Any, Any]], name: str) -> None:
    _, c = pairs[name]
    q0, v0, q1, up, u = _state(c, 3)
    jac = c.jacobian(q0, q1, up, u)
    # steps of 1e-5 (the states are O(1..5)): truncation ~1e-10, round-off ~1e-10 relative
    assert _rel(jac[0], _fd(lambda x: c.step(x, q1, up, u), q0, 1e-5)) <= 1e-7
    assert _rel(jac[1], _fd(lambda x: c.step(q0, x, up, u), q1, 1e-5)) <= 1e-7
    st = c.start_jacobian(q0, v0, up)
    assert _rel(st[0], _fd(lambda x: c.start(x, v0, up), q0, 1e-5)) <= 1e-7
    assert _rel(st[1], _fd(lambda x: c.start(q0, x, up), v0, 1e-4)) <= 1e-7  # dq_1/dv_0 ~ h: a larger step
    if c.CONTROL is not None:
        # q_{k+1} moves by ~h^2 u: (nearly) affine in u, so a large step
        assert _rel(jac.u, _fd(lambda x: c.step(q0, q1, up, x), u, 1e-2)) <= 1e-7
        assert _rel(jac.u_prev, _fd(lambda x: c.step(q0, q1, x, u), up, 1e-2)) <= 1e-7
        assert _rel(st.u, _fd(lambda x: c.start(q0, v0, x), up, 1e-2)) <= 1e-7
    # run-time parameters: central differences through with_params (the same library), the best of
    # three steps (h = 0.01 next to masses of 1..3: no one step suits every parameter)
    base = c.params
    for key, got in c.jacobian_params(q0, q1, up, u).items():
        value = np.atleast_1d(np.asarray(base[key], dtype=float))

        def moved(x: np.ndarray, key: str = key) -> np.ndarray:
            other = c.with_params(**{key: float(x[0]) if isinstance(base[key], float) else x})
            return other.step(q0, q1, up, u)

        scale = float(np.max(np.abs(value)))
        errors = []
        for eps in (1e-3, 1e-4, 1e-5):
            ref = _fd(moved, value, eps * scale)
            errors.append(_rel(got.reshape(ref.shape), ref))
        assert min(errors) <= 1e-7, (key, errors)


@pytest.mark.parametrize("name", [*CONTROLLED, ALONE])
def test_zero_input_is_the_uncontrolled_c_path(pairs: dict[str, tuple[Any, Any]], name: str) -> None:
    _, c = pairs[name]
    q0, v0, q1, _, _ = _state(c, 4)
    zero = np.zeros_like(q0)
    assert np.array_equal(c.start(q0, v0, zero), c.start(q0, v0))
    assert np.array_equal(c.step(q0, q1, zero, zero), c.step(q0, q1))
    assert np.array_equal(c.step(q0, q1, zero, None), c.step(q0, q1))
    assert np.array_equal(c.momentum(q0, q1, zero), c.momentum(q0, q1))
    assert np.array_equal(c.simulate(q0, v0, 12, np.zeros((12, *q0.shape))), c.simulate(q0, v0, 12))
    j0, j1 = c.jacobian(q0, q1, zero, zero), c.jacobian(q0, q1)
    assert all(np.array_equal(a, b) for a, b in zip((*j0, j0.impulse), (*j1, j1.impulse), strict=True))


@pytest.mark.parametrize("name", ["control_local", ALONE])
def test_agent_step_reproduces_the_c_step(pairs: dict[str, tuple[Any, Any]], name: str) -> None:
    py, c = pairs[name]
    assert c.SCHEME == "explicit-local" and c.module.NEIGHBOURS == py.NEIGHBOURS
    s, n = c.AGENTS, c.DIM
    q0, _, q1, up, u = _state(c, 5)
    for inputs in ((up, u), (None, u), (None, None)):
        full = c.step(q0, q1, *inputs)
        jac = c.jacobian(q0, q1, *inputs)
        j_prev, j_cur = (m.reshape(s, n, s, n) for m in jac)
        for i in range(s):
            nb = list(c.NEIGHBOURS[i])
            own = [None if x is None else x[i] for x in inputs]
            got = c.agent_step(i, q0[i], q1[i], q0[nb], q1[nb], *own)
            ref = py.agent_step(i, q0[i], q1[i], q0[nb], q1[nb], *own)
            assert np.max(np.abs(got.q_next - full[i])) <= 1e-15 * max(1.0, float(np.max(np.abs(full))))
            assert _rel(got.d_q_prev, j_prev[i, :, i]) <= REL and _rel(got.d_q, j_cur[i, :, i]) <= REL
            assert _rel(got.d_q_prev_nb, j_prev[i][:, nb].transpose(1, 0, 2)) <= REL
            assert _rel(got.d_q_nb, j_cur[i][:, nb].transpose(1, 0, 2)) <= REL
            for a, b in zip(got, ref, strict=True):
                assert _rel(a, b) <= REL


def _lib(c: Any) -> Any:
    return c.module.library


def test_c_refusals(pairs: dict[str, tuple[Any, Any]]) -> None:
    _, plain = pairs[PLAIN]
    q0, _, q1, _, _ = _state(plain, 6)
    assert plain.CONTROL is None and plain.module.CONTROL is None
    with pytest.raises(TypeError):
        plain.jacobian(q0, q1, q0, None)
    lib, size = _lib(plain), plain.AGENTS * plain.DIM
    dp = ctypes.POINTER(ctypes.c_double)
    fn = getattr(lib, f"{PLAIN}_jacobian")
    fn.restype = ctypes.c_int
    fn.argtypes = [dp] * 8
    mats = [np.empty(size * size) for _ in range(3)]
    q_next = np.empty(size)

    def ptr(a: np.ndarray) -> Any:
        return a.ctypes.data_as(dp)

    assert fn(ptr(q0), ptr(q1), ptr(q0), None, ptr(q_next), *map(ptr, mats)) == 3  # BAD_ARGUMENT: u without control
    assert fn(ptr(q0), ptr(q1), None, None, ptr(q_next), *map(ptr, mats)) == 0
    assert not hasattr(lib, f"{PLAIN}_step_u") and not hasattr(lib, f"{PLAIN}_agent_step")
    # a failing step is the step's failure (the backend object, past the facade's input checks)
    with pytest.raises(StepFailure):
        plain.module.jacobian(np.full_like(q0, np.nan), q1)
    _, local = pairs["control_local"]
    step = _lib(local).control_local_agent_step
    step.restype = ctypes.c_int
    step.argtypes = [ctypes.c_void_p, ctypes.c_int, *[dp] * 11]
    out = [np.empty(16) for _ in range(7)]
    assert step(local.module._pre[0], local.AGENTS, *map(ptr, out[:4]), None, None, *map(ptr, out[4:]),
                ptr(np.empty(64)), ptr(np.empty(64))) == 3  # BAD_ARGUMENT: no such agent
    with pytest.raises(ValueError, match="explicit-local"):
        plain.agent_step(0, q0[0], q1[0], q0[[1, 2]], q1[[1, 2]])


def _strict(folder: Path, extra: list[str]) -> None:
    name = folder.name
    res = subprocess.run([GCC, *STRICT, *extra, "-c", str(folder / f"{name}.c"), "-o", os.devnull],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("name", NAMES)
def test_strict_compile(folders: dict[str, Path], name: str) -> None:
    _strict(folders[name], [])


@pytest.mark.slow
def test_strict_compile_openmp_o3(folders: dict[str, Path]) -> None:
    for folder in folders.values():
        _strict(folder, ["-fopenmp", "-O3", "-march=native"])
