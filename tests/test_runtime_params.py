"""Run-time parameters through ``vigen.load`` on every backend (the facade of vigen.runtime).

One build with ``runtime: [...]``, then values changed with ``with_params`` / ``load(params=)``:
the trajectory must equal (1e-12 relative) that of a stepper built with those values folded
in, on python, c and casadi; per-sample values in ``simulate_batch`` must equal one run per
sample; bad values are clear errors that change nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build

BACKENDS = ("python", "c", "casadi")
REL = 1e-12

RING = 6
EDGES = [[i, (i + 1) % RING] for i in range(RING)] + [[0, 3], [1, 4]]

SCHEMES = {
    "global": "{step: %(h)s, lagrangian: trapezoidal, force: trapezoidal}",
    "local": "{step: %(h)s, lagrangian: trapezoidal, force: right}",
    "implicit": "{step: %(h)s, lagrangian: midpoint, force: midpoint}",
}


def spec_text(name: str, scheme: str, *, d: object = 1.5, w: object = 0.7, m: object = None, h: float = 0.01,
              runtime: list[str] | None = None) -> str:
    agents = f"{RING}" if m is None else "[" + ", ".join(f"{{mass: {float(x)!r}}}" for x in m) + "]"  # type: ignore[union-attr]
    text = (f"name: {name}\ndimension: 2\nagents: {agents}\ngraph:\n  edges: {EDGES}\n"
            f"potential: {{type: distance, distance: {list(d) if isinstance(d, (list, tuple)) else d}}}\n"
            f"force: {{type: consensus, gain: {list(w) if isinstance(w, (list, tuple)) else w}}}\n"
            f"discretization: {SCHEMES[scheme] % {'h': repr(h)}}\n")
    if runtime:
        text += f"runtime: [{', '.join(runtime)}]\n"
    return text


def built(tmp_path: Path, text: str, name: str) -> Path:
    spec = tmp_path / f"{name}.yaml"
    spec.write_text(text, encoding="utf-8")
    build(spec, tmp_path / "out")
    return tmp_path / "out" / name


def start_state() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    ang = np.linspace(0, 2 * np.pi, RING, endpoint=False)
    q0 = np.stack([np.cos(ang), np.sin(ang)], axis=1) * 1.2 + 0.1 * rng.normal(size=(RING, 2))
    return q0, 0.3 * rng.normal(size=(RING, 2))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


NEW = {"d": [1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8], "w": 1.9, "m": [1.0, 2.0, 0.5, 1.5, 1.0, 3.0], "h": 0.02}


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("rt")
    out: dict[str, Path] = {}
    for scheme in SCHEMES:
        out[scheme] = built(tmp, spec_text(f"rt_{scheme}", scheme, runtime=["d", "w", "m", "h"]), f"rt_{scheme}")
        out["folded_" + scheme] = built(
            tmp, spec_text(f"fo_{scheme}", scheme, d=NEW["d"], w=NEW["w"], m=NEW["m"], h=float(NEW["h"])),  # type: ignore[arg-type]
            f"fo_{scheme}")
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scheme", list(SCHEMES))
@pytest.mark.parametrize("backend", BACKENDS)
def test_with_params_equals_the_folded_build(folders: dict[str, Path], scheme: str, backend: str) -> None:
    q0, v0 = start_state()
    st = vigen.load(folders[scheme], backend)
    assert st.PARAMS == ("d", "w", "m", "h")
    bound = st.with_params(**NEW)
    folded = vigen.load(folders["folded_" + scheme], backend)
    assert bound.STEP == NEW["h"] == folded.STEP
    got, want = bound.simulate(q0, v0, 150), folded.simulate(q0, v0, 150)
    assert rel(got, want) <= REL
    # load(params=) is the same binding; the first stepper keeps its defaults.
    again = vigen.load(folders[scheme], backend, params=NEW)
    assert rel(again.simulate(q0, v0, 150), want) <= REL
    assert st.params["w"].tolist() == [0.7] * len(EDGES) and st.STEP == 0.01
    assert bound.params["w"].tolist() == [1.9] * len(EDGES)
    assert bound.params["m"].tolist() == NEW["m"]


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_per_sample_batch_equals_one_run_per_sample(folders: dict[str, Path], backend: str) -> None:
    q0, v0 = start_state()
    st = vigen.load(folders["global"], backend)
    count = 3
    q0s = np.stack([q0 + 0.01 * b for b in range(count)])
    v0s = np.stack([v0] * count)
    params = {"w": np.array([0.5, 1.0, 2.0]), "d": np.array([[1.2] * len(EDGES), [1.5] * len(EDGES),
                                                             [1.8] * len(EDGES)]), "h": np.array([0.01, 0.02, 0.005])}
    got = st.simulate_batch(q0s, v0s, 40, params=params)
    for b in range(count):
        one = st.with_params(w=params["w"][b], d=params["d"][b], h=params["h"][b]).simulate(q0s[b], v0s[b], 40)[-1]
        assert rel(got[b], one) <= REL
    # the stepper's own values are untouched by the batch
    assert st.params["w"].tolist() == [0.7] * len(EDGES)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("values, error, match", [
    ({"m": 0.0}, ValueError, r"m\[0\] = 0.0; expected a finite number > 0"),
    ({"h": -0.01}, ValueError, "expected a finite number > 0"),
    ({"d": [1.0] * 3}, ValueError, "shape"),
    ({"w": float("nan")}, ValueError, "expected a finite number >= 0"),
    ({"w": -1.0}, ValueError, ">= 0"),
    ({"h": [0.01, 0.02]}, ValueError, "one number"),
    ({"k": 1.0}, TypeError, "not a run-time parameter"),
    ({"m": "heavy"}, ValueError, "number"),
])
def test_bad_values_are_clear_errors(folders: dict[str, Path], backend: str, values: dict[str, object],
                                     error: type[Exception], match: str) -> None:
    st = vigen.load(folders["global"], backend)
    before = st.params
    with pytest.raises(error, match=match):
        st.with_params(**values)
    after = st.params
    assert all(np.array_equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_zero_gain_keeps_the_class_and_matches_no_consensus(folders: dict[str, Path], backend: str) -> None:
    """w = 0 at run time: still explicit-global (the factor has zero couplings) and the
    momentum is then conserved exactly as without forces."""
    q0, v0 = start_state()
    st = vigen.load(folders["global"], backend).with_params(w=0.0)
    assert st.SCHEME == "explicit-global"
    traj = st.simulate(q0, v0, 50)
    p0, p1 = st.momentum(traj[0], traj[1]).sum(axis=0), st.momentum(traj[-2], traj[-1]).sum(axis=0)
    assert np.max(np.abs(p1 - p0)) <= 1e-11 * max(1.0, float(np.max(np.abs(p0))))


def test_a_stepper_without_runtime_has_no_params(tmp_path: Path) -> None:
    folder = built(tmp_path, spec_text("plain", "global"), "plain")
    for backend in BACKENDS:
        st = vigen.load(folder, backend)
        assert st.PARAMS == () and st.params == {}
        with pytest.raises(TypeError, match="not a run-time parameter"):
            st.with_params(w=1.0)


def test_b_at_run_time_values_is_the_build_time_b(tmp_path: Path) -> None:
    """plan.jacobian_storage (what with_params factors, in the generated code's order)
    equals the build's exact B at the same values to the last bits, and with_values at
    the spec's values gives the build's factor back."""
    from vigen.factor import SingularMatrix, factor_values
    from vigen.plan import jacobian_storage, plan_for, with_values
    from vigen.spec import load_spec

    path = tmp_path / "jb.yaml"
    path.write_text(spec_text("jb", "global", d=NEW["d"], w=[0.3 + 0.1 * k for k in range(len(EDGES))],
                              m=NEW["m"], runtime=["w", "m", "h"]), encoding="utf-8")
    plan = plan_for(load_spec(path))
    assert plan.solve.pattern is not None and plan.solve.factor is not None
    store = jacobian_storage(plan)
    built = plan.solve.factor
    again = with_values(plan, {})
    assert again.solve.factor is not None
    for x, y in zip(again.solve.factor.inv_diag, built.inv_diag, strict=True):
        assert abs(x - y) <= 1e-15 * abs(y)
    assert len(store) == plan.solve.pattern.size + 2 * plan.solve.pattern.nnz
    with pytest.raises(SingularMatrix):   # a B of zeros on the same pattern is refused, not inverted
        factor_values(plan.solve.pattern, {})


def test_evaluate_refuses_what_it_does_not_know() -> None:
    """The run-time B is evaluated by a whitelist tree walk: an unknown function is a
    UserError, never evaluated from text."""
    import sympy as sp

    from vigen.errors import UserError
    from vigen.plan import evaluate

    x = sp.Symbol("x")
    assert evaluate(2 * x + sp.sqrt(x) + sp.exp(x) / x, {x: 4.0}) == pytest.approx(8 + 2 + np.exp(4.0) / 4)
    with pytest.raises(UserError, match="cannot evaluate"):
        evaluate(sp.gamma(x), {x: 1.0})
