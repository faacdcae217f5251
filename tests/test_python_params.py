"""The generated Python module's run-time parameters and its data file, on the module itself.

- ``set_params`` with d, w, m, h gives the trajectory of a module built with those values
  folded in (1e-12 relative), on an explicit-global, an explicit-local and an implicit
  (midpoint, Newton) 6-agent ring with chords;
- bad values are clear errors (TypeError for an unknown name, ValueError otherwise, and a
  B that cannot be factored) and change nothing;
- ``simulate_batch(..., params=)`` run b equals ``simulate`` with sample b, and the module's
  own values are restored afterwards, also after a failing run;
- a large formation's tables go in ``<name>.npz``: the same bytes twice, the same numbers as
  the literal module, and a changed or missing data file is refused.

Modules are printed by :func:`vigen.backends.python.files.files` from the plan (the Python
backend alone: no C compiler involved) and loaded with :func:`vigen.runtime.load_python_module`.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from vigen.backends.python import files as python_files
from vigen.errors import StepFailure
from vigen.plan import Plan, plan_for
from vigen.runtime import load_python_module
from vigen.spec import load_spec
from vigen.spec_model import Spec

REL = 1e-12
RING = 6
EDGES = [[i, (i + 1) % RING] for i in range(RING)] + [[0, 3], [1, 4]]
SCHEMES = {
    "global": "{step: %(h)s, lagrangian: trapezoidal, force: trapezoidal}",
    "local": "{step: %(h)s, lagrangian: trapezoidal, force: right}",
    "implicit": "{step: %(h)s, lagrangian: midpoint, force: midpoint}",
}
RUNTIME = ["d", "w", "m", "h"]
VALUES: dict[str, Any] = {"d": np.linspace(1.2, 1.8, len(EDGES)), "w": np.linspace(0.3, 0.9, len(EDGES)),
                          "m": np.linspace(0.8, 1.6, RING), "h": 0.007}


def _list(v: object) -> object:
    return [float(x) for x in v] if isinstance(v, (list, tuple, np.ndarray)) else v


def spec_text(name: str, scheme: str, *, d: object = 1.5, w: object = 0.7, m: object = None, h: float = 0.01,
              runtime: list[str] | None = None, agents: int = RING, edges: list[list[int]] | None = None) -> str:
    masses = f"{agents}" if m is None else "[" + ", ".join(f"{{mass: {float(x)!r}}}" for x in m) + "]"  # type: ignore[attr-defined]
    text = (f"name: {name}\ndimension: 2\nagents: {masses}\ngraph:\n  edges: {edges or EDGES}\n"
            f"potential: {{type: distance, distance: {_list(d)}}}\n"
            f"force: {{type: consensus, gain: {_list(w)}}}\n"
            f"discretization: {SCHEMES[scheme] % {'h': repr(h)}}\n")
    if runtime:
        text += f"runtime: [{', '.join(runtime)}]\n"
    return text


def spec_of(text: str, folder: Path) -> Spec:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "spec.yaml").write_text(text)
    return load_spec(folder / "spec.yaml")


def printed(spec: Spec) -> tuple[Plan, dict[str, bytes]]:
    plan = plan_for(spec)
    d = spec.discretization
    return plan, python_files.files(plan, "test", float(d.newton.tolerance), int(d.newton.max_iterations))


def write(folder: Path, out: dict[str, bytes]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in out.items():
        (folder / name).write_bytes(data)


def load(folder: Path, name: str) -> ModuleType:
    return load_python_module(folder / f"{name}.py")


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    """Per scheme: the folder of the run-time module and of the one with VALUES folded in."""
    root = tmp_path_factory.mktemp("params")
    out = {}
    for scheme in SCHEMES:
        base = spec_of(spec_text("rt", scheme, runtime=RUNTIME), root / f"{scheme}_spec")
        write(root / f"{scheme}_rt", printed(base)[1])
        fold = spec_of(spec_text("rt", scheme, **VALUES), root / f"{scheme}_fold_spec")
        write(root / f"{scheme}_fold", printed(fold)[1])
        out[scheme] = (root / f"{scheme}_rt", root / f"{scheme}_fold")
    return out


def initial() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    angles = 2 * np.pi * np.arange(RING) / RING
    q0 = 1.4 * np.stack([np.cos(angles), np.sin(angles)], axis=1) + 0.05 * rng.standard_normal((RING, 2))
    return q0, 0.1 * rng.standard_normal((RING, 2))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def same_params(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_set_params_gives_the_folded_in_trajectory(scheme: str, built: dict[str, tuple[Path, Path]]) -> None:
    rt_folder, fold_folder = built[scheme]
    rt, fold = load(rt_folder, "rt"), load(fold_folder, "rt")
    assert rt.PARAMS == tuple(RUNTIME) and fold.PARAMS == ()
    defaults = rt.params()
    assert defaults["h"] == 0.01 and isinstance(defaults["h"], float)
    assert np.array_equal(defaults["d"], np.full(len(EDGES), 1.5))
    assert np.array_equal(defaults["m"], np.ones(RING))
    q0, v0 = initial()
    rt.set_params(**VALUES)
    assert rt.STEP == VALUES["h"]
    got = rt.params()
    for k, v in VALUES.items():
        assert np.array_equal(got[k], v), k
    got["d"][0] = 99.0  # a copy: changing it changes nothing
    assert rt.params()["d"][0] == VALUES["d"][0]
    a, b = rt.simulate(q0, v0, 300), fold.simulate(q0, v0, 300)
    assert rel(a, b) < REL
    assert rel(rt.momentum(a[-2], a[-1]), fold.momentum(b[-2], b[-1])) < REL
    assert rel(rt.energy(a[-2], a[-1]), fold.energy(b[-2], b[-1])) < REL
    # Back to the defaults by value: the build's trajectory again.
    rt.set_params(**defaults)
    plain = load(rt_folder, "rt")
    assert rel(rt.simulate(q0, v0, 50), plain.simulate(q0, v0, 50)) < REL


def test_one_parameter_at_a_time_and_scalars_broadcast(built: dict[str, tuple[Path, Path]]) -> None:
    rt = load(built["global"][0], "rt")
    rt.set_params(w=0.25)
    got = rt.params()
    assert np.array_equal(got["w"], np.full(len(EDGES), 0.25))
    assert np.array_equal(got["d"], np.full(len(EDGES), 1.5)) and got["h"] == 0.01
    rt.set_params()  # nothing to set: nothing changes
    assert same_params(rt.params(), got)


BAD: list[tuple[dict[str, Any], type[Exception], str]] = [
    ({"d": np.ones(3)}, ValueError, "shape"),
    ({"m": np.ones((RING, 1))}, ValueError, "shape"),
    ({"h": np.array([0.01, 0.02])}, ValueError, "one number"),
    ({"d": float("nan")}, ValueError, "expected a finite number > 0"),
    ({"w": [0.1] * 7 + [float("inf")]}, ValueError, r"w\[7\]"),
    ({"m": 0.0}, ValueError, r"m\[0\] = 0.0"),
    ({"m": -1.0}, ValueError, "> 0"),
    ({"h": 0.0}, ValueError, "h = 0.0"),
    ({"h": -0.01}, ValueError, "> 0"),
    ({"d": 0.0}, ValueError, "> 0"),
    ({"w": -0.5}, ValueError, ">= 0"),
    ({"d": "far"}, ValueError, "number"),
    ({"w": True}, ValueError, "number"),
    ({"k": 1.0}, TypeError, "not a run-time parameter"),
    ({"STEP": 1.0}, TypeError, "not a run-time parameter"),
    # Valid one by one, but B = diag(m/h) is subnormal: no factor (explicit schemes only).
    ({"m": 1e-300, "h": 1e10, "w": 0.0}, ValueError, "cannot be factored"),
]


@pytest.mark.parametrize("scheme", ["global", "local"])
@pytest.mark.parametrize(("values", "error", "match"), BAD, ids=lambda v: str(v)[:30])
def test_bad_values_are_clear_errors_and_change_nothing(scheme: str, values: dict[str, Any], error: type,
                                                       match: str, built: dict[str, tuple[Path, Path]]) -> None:
    rt = load(built[scheme][0], "rt")
    rt.set_params(d=1.6)  # not the defaults: a failed call must keep these
    before = rt.params()
    q0, v0 = initial()
    traj = rt.simulate(q0, v0, 20)
    with pytest.raises(error, match=match):
        rt.set_params(**({"d": 1.7, "h": 0.009} | values))  # good values with a bad one: none is taken
    assert same_params(rt.params(), before)
    assert rt.STEP == before["h"]
    assert np.array_equal(rt.simulate(q0, v0, 20), traj)


def test_bad_values_on_the_implicit_module(built: dict[str, tuple[Path, Path]]) -> None:
    rt = load(built["implicit"][0], "rt")
    before = rt.params()
    for values, error, match in BAD[:-1]:
        with pytest.raises(error, match=match):
            rt.set_params(**values)
        assert same_params(rt.params(), before)


def test_a_module_without_runtime_takes_no_names(built: dict[str, tuple[Path, Path]]) -> None:
    fold = load(built["global"][1], "rt")
    assert fold.PARAMS == () and fold.params() == {}
    fold.set_params()
    with pytest.raises(TypeError, match="none"):
        fold.set_params(d=1.0)
    q0, v0 = initial()
    with pytest.raises(TypeError, match="not a run-time parameter"):
        fold.simulate_batch(q0[None], v0[None], 3, params={"d": [1.0]})


@pytest.mark.parametrize("scheme", list(SCHEMES))
def test_simulate_batch_takes_one_sample_per_run(scheme: str, built: dict[str, tuple[Path, Path]]) -> None:
    rt = load(built[scheme][0], "rt")
    rt.set_params(w=0.5)
    own = rt.params()
    q0, v0 = initial()
    count, steps = 3, 40
    q0s = np.stack([q0 + 0.01 * b for b in range(count)])
    v0s = np.stack([v0 * (1 + 0.1 * b) for b in range(count)])
    params = {"d": np.stack([np.linspace(1.3, 1.7, len(EDGES)) + 0.05 * b for b in range(count)]),
              "h": np.array([0.01, 0.008, 0.012]), "m": np.array([1.0, 1.2, 0.9])}
    got = rt.simulate_batch(q0s, v0s, steps, params=params)
    assert same_params(rt.params(), own)  # the module's own values are back
    for b in range(count):
        one = load(built[scheme][0], "rt")
        one.set_params(w=0.5, d=params["d"][b], h=float(params["h"][b]), m=float(params["m"][b]))
        assert np.array_equal(got[b], one.simulate(q0s[b], v0s[b], steps)[-1]), b
    # Without params: the module's own values for every run.
    plain = rt.simulate_batch(q0s, v0s, steps)
    assert np.array_equal(plain[1], rt.simulate(q0s[1], v0s[1], steps)[-1])


def test_simulate_batch_restores_the_values_after_a_failure(built: dict[str, tuple[Path, Path]]) -> None:
    rt = load(built["global"][0], "rt")
    own = rt.params()
    q0, v0 = initial()
    q0s, v0s = np.stack([q0, q0]), np.stack([v0, v0])
    # Run 1 takes a step so large that the formation blows up.
    with pytest.raises(StepFailure) as info:
        rt.simulate_batch(q0s, v0s, 400, params={"h": [0.01, 5.0]})
    assert info.value.batch_index == 1  # type: ignore[attr-defined]
    assert same_params(rt.params(), own) and rt.STEP == own["h"]
    # Bad samples are refused before any run, naming the run; nothing changes.
    for params, error, match in [({"h": [0.01, -1.0]}, ValueError, "run 1"),
                                 ({"h": [0.01]}, ValueError, "leading batch axis"),
                                 ({"d": np.ones((2, 3))}, ValueError, "shape"),
                                 ({"q": [1.0, 1.0]}, TypeError, "not a run-time parameter")]:
        with pytest.raises(error, match=match):
            rt.simulate_batch(q0s, v0s, 5, params=params)
        assert same_params(rt.params(), own)


# ------------------------------------------------------------------ the data file of a large formation

BIG = 3000


def big_target() -> np.ndarray:
    angles = 2 * np.pi * np.arange(BIG) / BIG
    return 20.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def big_initial() -> tuple[np.ndarray, np.ndarray]:
    angles = 2 * np.pi * np.arange(BIG) / BIG
    q0 = big_target() + 0.01 * np.stack([np.cos(7 * angles), np.sin(4 * angles)], axis=1)
    return q0, 0.01 * np.stack([np.sin(3 * angles), np.cos(5 * angles)], axis=1)


def big_text(runtime: list[str] | None = None) -> str:
    """A ring of BIG agents with chords across, its target shape the circle (chords every 50)."""
    edges = [[i, (i + 1) % BIG] for i in range(BIG)] + [[i, i + BIG // 2] for i in range(0, BIG // 2, 50)]
    target = [[round(float(x), 9), round(float(y), 9)] for x, y in big_target()]
    text = (f"name: big\ndimension: 2\nagents: {BIG}\ngraph:\n  edges: {edges}\n"
            f"potential: {{type: distance, target: {target}}}\nforce: {{type: consensus, gain: 0.5}}\n"
            f"discretization: {SCHEMES['global'] % {'h': '0.01'}}\n")
    q0, v0 = big_initial()
    text += f"initial:\n  positions: {q0.round(9).tolist()}\n  velocities: {v0.round(9).tolist()}\n"
    if runtime:
        text += f"runtime: [{', '.join(runtime)}]\n"
    return text


@pytest.fixture(scope="module")
def big(tmp_path_factory: pytest.TempPathFactory) -> tuple[Spec, Plan, dict[str, bytes]]:
    spec = spec_of(big_text(["w", "m"]), tmp_path_factory.mktemp("big"))
    plan, out = printed(spec)
    return spec, plan, out


@pytest.mark.slow
def test_a_large_formation_loads_its_tables_from_the_data_file(tmp_path: Path, big: Any) -> None:
    spec, plan, out = big
    assert sorted(out) == ["big.npz", "big.py"]
    assert python_files.uses_data_file(plan)
    sha = hashlib.sha256(out["big.npz"]).hexdigest()
    assert sha.encode() in out["big.py"]
    assert len(out["big.py"]) < 100_000  # the tables are not in the module
    write(tmp_path / "data", out)
    from_data = load(tmp_path / "data", "big")
    # The same plan with every table a literal.
    (tmp_path / "literal").mkdir()
    (tmp_path / "literal" / "big.py").write_text(python_files.module(plan, "test", 1e-12, 50))
    literal = load(tmp_path / "literal", "big")
    q0, v0 = big_initial()
    a, b = from_data.simulate(q0, v0, 30), literal.simulate(q0, v0, 30)
    assert np.array_equal(a, b)
    assert np.all(np.isfinite(a)) and np.max(np.abs(a[-1] - a[0])) > 0
    from_data.set_params(w=0.3, m=np.linspace(1.0, 2.0, BIG))
    literal.set_params(w=0.3, m=np.linspace(1.0, 2.0, BIG))
    assert np.array_equal(from_data.simulate(q0, v0, 10), literal.simulate(q0, v0, 10))


@pytest.mark.slow
def test_a_changed_or_missing_data_file_is_refused(tmp_path: Path, big: Any) -> None:
    _, _, out = big
    write(tmp_path, out)
    data = bytearray(out["big.npz"])
    data[len(data) // 2] ^= 1
    (tmp_path / "big.npz").write_bytes(bytes(data))
    with pytest.raises(ImportError, match="not the one this module was generated with"):
        load(tmp_path, "big")
    (tmp_path / "big.npz").unlink()
    with pytest.raises(ImportError, match="cannot read its data file"):
        load(tmp_path, "big")


@pytest.mark.slow
def test_the_data_file_is_deterministic(tmp_path: Path, big: Any) -> None:
    spec, plan, out = big
    again = printed(spec_of(big_text(["w", "m"]), tmp_path))[1]
    assert again == out
    assert python_files.data_file(plan) == out["big.npz"]
    with np.load(io.BytesIO(out["big.npz"]), allow_pickle=False) as z:
        assert z.files == sorted(z.files)
        assert z["_EDGE_LIST"].dtype == np.dtype("<i8") and z["_LU_L"].dtype == np.dtype("<f8")


def test_a_small_formation_keeps_one_module_with_literals(tmp_path: Path) -> None:
    spec = spec_of(spec_text("small", "global", runtime=["w"]), tmp_path)
    plan, out = printed(spec)
    assert list(out) == ["small.py"]
    assert out["small.py"].decode() == python_files.module(plan, "test", float(spec.discretization.newton.tolerance),
                                                           int(spec.discretization.newton.max_iterations))
    assert b"_DATA_SHA256" not in out["small.py"]


@pytest.mark.slow
def test_the_data_file_through_a_loader_and_the_self_check(tmp_path: Path, big: Any) -> None:
    """A loader may hand the module its verified data bytes (``__vigen_data__``), checked the
    same way; the build's self check runs a module with a data file from its files."""
    import importlib.util

    from vigen.selfcheck import self_check

    spec, _, out = big
    write(tmp_path, {"big.py": out["big.py"]})  # no data file on disk

    def run(data: bytes) -> ModuleType:
        found = importlib.util.spec_from_loader("big_loaded", loader=None)
        assert found is not None
        module = importlib.util.module_from_spec(found)
        module.__file__ = str(tmp_path / "big.py")
        module.__dict__["__vigen_data__"] = data
        exec(compile(out["big.py"], module.__file__, "exec"), module.__dict__)
        return module

    module = run(out["big.npz"])
    assert module.AGENTS == BIG and "__vigen_data__" not in module.__dict__
    with pytest.raises(ImportError, match="not the one"):
        run(out["big.npz"][:-1] + bytes([out["big.npz"][-1] ^ 1]))
    assert self_check(spec, out) == []
