"""``vigen estimate``: EKF with the VI and with RK4 prediction (docs/estimation.md).

The truth against an independent DOP853 run, the measurement and model Jacobians against
finite differences, the VI filter's RMSE against the RK4 filter's, the npz keys and shapes,
determinism by seed, refusals (exit 2, nothing written).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.integrate import solve_ivp

from tests.helpers import EXAMPLES
from vigen import reference as ref
from vigen.errors import UserError
from vigen.estimation import (
    MeasurementModel,
    default_anchors,
    errors_of,
    estimate,
    parse_anchors,
    unobservable,
)
from vigen.estimation_models import BuiltinDynamics, ExpressionDynamics, dynamics_for, rk4_tangent
from vigen.simulate import continuous_model
from vigen.spec import load_spec

SPEC = EXAMPLES / "paper_triangle.yaml"
SPECS = Path(__file__).parent / "specs"
STEPS = 100  # 0.5 s of the paper's triangle at h = 0.005: the violent transient, where models differ


def _cli():  # type: ignore[no-untyped-def]
    from vigen.cli import main

    return main


def _fd(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central differences of f (array -> array) at x, columns over x.ravel()."""
    cols = []
    for j in range(x.size):
        e = np.zeros(x.size)
        e[j] = eps
        e = e.reshape(x.shape)
        cols.append((np.ravel(f(x + e)) - np.ravel(f(x - e))) / (2 * eps))
    return np.array(cols).T


# ---------------------------------------------------------------- measurements


@pytest.mark.parametrize("kind", ["positions", "relative", "distances"])
@pytest.mark.parametrize("anchors", [(), (0,), (0, 2)])
def test_measurement_jacobian_is_the_derivative(kind: str, anchors: tuple[int, ...]) -> None:
    rng = np.random.default_rng(3)
    edges = np.array([[0, 1], [1, 2], [0, 2], [2, 3]])
    meas = MeasurementModel(kind, 4, 2, edges, anchors, 0.1)
    q = rng.normal(size=(4, 2)) * 5
    H = meas.jacobian(q)
    assert H.shape == (meas.size, 8)
    assert np.allclose(H, _fd(meas, q), atol=1e-8)
    y = meas(q)
    r = q[edges[:, 0]] - q[edges[:, 1]]
    main = {"positions": q.ravel(), "relative": r.ravel(), "distances": np.linalg.norm(r, axis=1)}[kind]
    assert np.array_equal(y, np.concatenate([main, q[list(anchors)].ravel()]))


def test_measurement_rows_of_an_agent() -> None:
    edges = np.array([[0, 1], [1, 2], [0, 2], [2, 3]])
    dist = MeasurementModel("distances", 4, 2, edges, (1,), 0.1)
    assert list(dist.rows_of(3)) == [3]
    assert list(dist.rows_of(1)) == [0, 1, 4, 5]  # edges (0, 1), (1, 2), its own anchor position
    rel = MeasurementModel("relative", 4, 2, edges, (), 0.1)
    assert list(rel.rows_of(0)) == [0, 1, 4, 5]
    pos = MeasurementModel("positions", 4, 2, edges, (), 0.1)
    assert list(pos.rows_of(2)) == [4, 5]


def test_anchors_and_what_the_measurements_cannot_see() -> None:
    assert default_anchors("positions", 2) == ()
    assert default_anchors("relative", 3) == (0,)
    assert default_anchors("distances", 3) == (0, 1, 2)
    assert parse_anchors(None, "distances", 3, 2) == (0, 1)
    assert parse_anchors("none", "relative", 3, 2) == ()
    assert parse_anchors("2,0", "relative", 3, 2) == (2, 0)
    for bad in ("3", "0,0", "a", "-1"):
        with pytest.raises(UserError, match="--anchors"):
            parse_anchors(bad, "relative", 3, 2)
    q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert unobservable("positions", (), q) is None
    assert "translation" in str(unobservable("relative", (), q))
    assert unobservable("relative", (3,), q) is None
    assert "rotations" in str(unobservable("distances", (), q))
    assert "span only a line" in str(unobservable("distances", (0, 1, 2), q))
    assert "line through the anchor" in str(unobservable("distances", (0, 3), q))
    assert unobservable("distances", (0, 1, 3), q) is None


# ------------------------------------------------------------ continuous model


@pytest.mark.parametrize("path", [SPEC, EXAMPLES / "barrier_triangle.yaml", SPECS / "pentagon_local.yaml",
                                  SPECS / "tetra3d.yaml"])
def test_model_jacobians_and_rk4_tangent(path: Path) -> None:
    spec = load_spec(path)
    dyn = dynamics_for(spec)
    truth_model = continuous_model(spec)
    rng = np.random.default_rng(7)
    q = np.array(spec.initial.positions) if spec.initial else rng.normal(size=(spec.agents, spec.dimension)) * 3
    v = rng.normal(size=q.shape)
    a = truth_model.acceleration(q, v)
    assert np.allclose(dyn.acceleration(q, v), a, rtol=1e-12, atol=1e-12 * np.max(np.abs(a)))
    a_q, a_v = dyn.jacobian(q, v)
    scale = max(1.0, float(np.max(np.abs(a_q))))
    assert np.allclose(a_q, _fd(lambda x: truth_model.acceleration(x, v), q), atol=1e-6 * scale)
    assert np.allclose(a_v, _fd(lambda x: truth_model.acceleration(q, x), v), atol=1e-6 * scale)
    if isinstance(dyn, BuiltinDynamics):  # the symbolic path gives the hand-written numbers
        sym = ExpressionDynamics(spec)
        assert np.allclose(sym.jacobian(q, v)[0], a_q, rtol=1e-12, atol=1e-10)
        assert np.allclose(sym.jacobian(q, v)[1], a_v, rtol=1e-12, atol=1e-12)
    h = 0.005
    st = rk4_tangent(dyn, h, q, v)
    qr, vr = ref.rk4(truth_model, h, q, v, 1, return_velocities=True)
    assert np.allclose(st.q, qr[1], rtol=1e-13, atol=1e-12) and np.allclose(st.v, vr[1], rtol=1e-13, atol=1e-10)
    N = q.size

    def step(y: np.ndarray) -> np.ndarray:
        r = rk4_tangent(dyn, h, y[:N].reshape(q.shape), y[N:].reshape(q.shape))
        return np.concatenate([r.q.ravel(), r.v.ravel()])

    y = np.concatenate([q.ravel(), v.ravel()])
    assert np.allclose(st.phi, _fd(step, y), atol=1e-6 * max(1.0, float(np.max(np.abs(st.phi)))))


def test_custom_lagrangian_is_refused() -> None:
    with pytest.raises(UserError, match="lagrangian"):
        dynamics_for(load_spec(SPECS / "readme_expr.yaml"))


# ------------------------------------------------------------------- the run


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One output folder for the module: every run of a spec writes OUT/<name>/ there and reuses
    the stepper the previous run left (no rebuild); fixtures keep what they check in memory."""
    return tmp_path_factory.mktemp("est")


def _load(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "estimate.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def run(shared: Path) -> tuple[list[str], dict[str, np.ndarray], dict]:  # type: ignore[type-arg]
    res = estimate(SPEC, shared, steps=STEPS, seed=5)
    assert res.folder == shared / "paper_triangle"
    listing = sorted(p.name for p in res.folder.iterdir())
    png = (res.folder / "errors.png").read_bytes()[:8]
    return [*listing, png.hex()], _load(res.folder), json.loads((res.folder / "estimate.json").read_text())


def test_npz_keys_shapes_and_json(run: tuple[list[str], dict[str, np.ndarray], dict]) -> None:  # type: ignore[type-arg]
    listing, d, summary = run
    assert listing == ["errors.png", "estimate.json", "estimate.npz", "stepper", b"\x89PNG\r\n\x1a\n".hex()]
    K, s, n = STEPS, 3, 2
    assert np.allclose(d["t"], 0.005 * np.arange(K + 1))
    for key in ("truth", "estimate_vi", "estimate_rk4"):
        assert d[key].shape == (K + 1, s, n)
    for key in ("rmse_vi", "rmse_rk4", "seconds_vi", "seconds_rk4", "us_per_step_vi", "us_per_step_rk4"):
        assert d[key].shape == () and np.isfinite(d[key]) and d[key] > 0
    assert d["measurements"].shape == (K, 3 + 2 * 2)  # 3 distances, 2 anchors in the plane
    assert list(d["anchors"]) == [0, 1] and str(d["measure"]) == "distances"
    # both filters start from the same estimate q0_hat at t_0
    assert np.array_equal(d["estimate_vi"][0], d["q0_hat"]) and np.array_equal(d["estimate_rk4"][0], d["q0_hat"])
    for m in ("vi", "rk4"):
        e, rmse = errors_of(d[f"estimate_{m}"], d["truth"])
        assert np.array_equal(e, d[f"error_{m}"]) and rmse == float(d[f"rmse_{m}"])
        assert summary["filters"][m]["rmse"] == pytest.approx(rmse)
        assert summary["filters"][m]["us_per_step"] == pytest.approx(float(d[f"us_per_step_{m}"]), rel=1e-3)
    assert summary["settings"]["seed"] == 5 and summary["settings"]["anchors"] == [0, 1]
    assert summary["measurement"]["unobservable"] is None and summary["measurement"]["rank_at_t0"] == 6
    assert summary["scheme"] == "explicit-global" and summary["versions"]["vigen"]


def test_truth_is_an_independent_dop853_run(run: tuple[Path, dict[str, np.ndarray], dict]) -> None:  # type: ignore[type-arg]
    _, d, _ = run
    edges = np.array([[0, 1], [1, 2], [0, 2]])

    def rhs(t: float, y: np.ndarray) -> np.ndarray:  # m qddot_i = -sum (|r|^2 - 100) r - sum (v_i - v_j)
        q, v = y[:6].reshape(3, 2), y[6:].reshape(3, 2)
        acc = np.zeros((3, 2))
        for a, b in edges:
            r, dv = q[a] - q[b], v[a] - v[b]
            f = -(r @ r - 100.0) * r - dv
            acc[a] += f
            acc[b] -= f
        return np.concatenate([v.ravel(), acc.ravel()])

    spec = load_spec(SPEC)
    y0 = np.concatenate([np.ravel(spec.initial.positions), np.ravel(spec.initial.velocities)])
    t = d["t"]
    sol = solve_ivp(rhs, (0.0, t[-1]), y0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=t)
    mine = sol.y[:6].T.reshape(-1, 3, 2)
    assert np.max(np.abs(mine - d["truth"])) < 1e-9 * max(1.0, float(np.max(np.abs(mine))))


def test_vi_filter_rmse_within_ten_percent_of_rk4(run: tuple[Path, dict[str, np.ndarray], dict]) -> None:  # type: ignore[type-arg]
    _, d, _ = run
    assert d["rmse_vi"] <= 1.1 * d["rmse_rk4"]
    # and the filter does its job: well below the initial error, near the noise level
    assert d["rmse_vi"] < 0.15 and d["error_vi"][-1] < 0.1


@pytest.mark.parametrize("measure", ["positions", "relative"])
def test_other_measurements(shared: Path, measure: str) -> None:
    res = estimate(SPEC, shared, steps=50, measure=measure, pictures=False)
    d = res.arrays
    assert d["measurements"].shape == (50, 6 if measure == "positions" else 3 * 2 + 2)
    assert list(d["anchors"]) == ([] if measure == "positions" else [0])
    assert d["rmse_vi"] <= 1.1 * d["rmse_rk4"]


def test_determinism_by_seed(shared: Path, run: tuple[Path, dict[str, np.ndarray], dict]) -> None:  # type: ignore[type-arg]
    _, first, _ = run
    again = estimate(SPEC, shared, steps=STEPS, seed=5, pictures=False).arrays
    timing = {k for k in first if k.startswith(("seconds_", "us_per_step_"))}
    for key in set(first) - timing:
        assert np.array_equal(first[key], again[key]), key
    other = estimate(SPEC, shared, steps=20, seed=6, pictures=False).arrays
    assert not np.array_equal(other["measurements"], first["measurements"][:20])
    assert not np.array_equal(other["q0_hat"], first["q0_hat"])
    assert np.allclose(other["truth"], first["truth"][:21], rtol=0, atol=1e-9)  # DOP853 to another end


def test_unobservable_directions_are_said(shared: Path) -> None:
    said: list[str] = []
    res = estimate(SPEC, shared, steps=20, measure="relative", anchors="none", pictures=False,
                   warn=said.append)
    assert len(said) == 1 and "common translation" in said[0]
    assert "translation" in res.summary["measurement"]["unobservable"]
    assert res.summary["measurement"]["rank_at_t0"] == 4


# ------------------------------------------------------------------ refusals


@pytest.mark.parametrize("args", [
    ["--noise", "0"], ["--noise", "nan"], ["--anchors", "0,9"], ["--steps", "0"], ["--measure", "angles"],
    ["--process-noise", "-1"], ["--q0-sigma", "inf"], ["--seed", "-3"], ["--backend", "fortran"],
    ["--filter", "decentralized"],  # the paper's triangle is explicit-global
])
def test_bad_options_exit_2_and_write_nothing(tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "out"
    r = CliRunner().invoke(_cli(), ["estimate", str(SPEC), "-o", str(out), *args])
    assert r.exit_code == 2, r.output
    assert not out.exists()
    assert "Traceback" not in r.output


@pytest.mark.parametrize("case", ["lagrangian", "no initial", "no horizon"])
def test_bad_specs_exit_2(tmp_path: Path, case: str) -> None:
    if case == "lagrangian":  # a custom Lagrangian: no continuous truth
        spec, extra = SPECS / "readme_expr.yaml", ["--steps", "5"]
    else:
        text = SPEC.read_text()
        cut = "initial:" if case == "no initial" else "horizon:"
        spec, extra = tmp_path / "spec.yaml", []
        spec.write_text("\n".join(line for line in text.splitlines() if not line.startswith(cut)
                                  and not (case == "no initial" and line.startswith("  ") and "ities" in line
                                           or case == "no initial" and line.startswith("  positions"))) + "\n")
    r = CliRunner().invoke(_cli(), ["estimate", str(spec), "-o", str(tmp_path / "out"), *extra])
    assert r.exit_code == 2, r.output
    assert {"lagrangian": "lagrangian", "no initial": "initial", "no horizon": "--steps"}[case] in r.output
    assert not (tmp_path / "out").exists()


def test_a_foreign_folder_is_not_replaced(tmp_path: Path) -> None:
    target = tmp_path / "paper_triangle"
    target.mkdir()
    (target / "notes.txt").write_text("mine")
    r = CliRunner().invoke(_cli(), ["estimate", str(SPEC), "-o", str(tmp_path), "--steps", "5"])
    assert r.exit_code == 2 and "notes.txt" in r.output
    assert sorted(p.name for p in target.iterdir()) == ["notes.txt"]


def test_cli_summary_line(shared: Path) -> None:
    r = CliRunner().invoke(_cli(), ["estimate", str(SPEC), "-o", str(shared), "--steps", "10",
                                    "--no-pictures", "--measure", "positions"])
    assert r.exit_code == 0, r.output
    assert "vi RMSE" in r.output and "rk4 RMSE" in r.output
    assert not (shared / "paper_triangle" / "errors.png").exists()


# --------------------------------------------------------- the decentralized filter

LOCAL = SPECS / "pentagon_local.yaml"  # explicit-local (trapezoidal / right); agent 0 neighbours all


@pytest.fixture(scope="module")
def dec_run(shared: Path):  # type: ignore[no-untyped-def]
    return estimate(LOCAL, shared, steps=30, measure="positions", filter="decentralized", pictures=False)


@pytest.fixture(scope="module")
def local_stepper(dec_run):  # type: ignore[no-untyped-def]
    import vigen

    return load_spec(LOCAL), vigen.load(dec_run.folder / "stepper")


def test_local_prediction_of_an_agent_that_knows_everyone_is_the_centralized_one(local_stepper) -> None:  # type: ignore[no-untyped-def]
    from vigen.estimation import DecentralizedVIFilter, VIFilter

    spec, st = local_stepper
    assert st.SCHEME == "explicit-local" and set(st.NEIGHBOURS[0]) == {1, 2, 3, 4}
    meas = MeasurementModel("relative", 5, 2, np.asarray(spec.edges), (0,), 0.1)
    masses = np.asarray(spec.masses)
    h = st.STEP
    q0 = np.asarray(spec.initial.positions, float)
    v0 = np.asarray(spec.initial.velocities, float)
    rng = np.random.default_rng(2)
    A = rng.normal(size=(20, 20))
    P0 = A @ A.T / 20 + 0.1 * np.eye(20)
    cen = VIFilter(st, masses, h, 0.7, meas)
    dec = DecentralizedVIFilter(st, masses, h, 0.7, 10.0, meas)
    for f in (cen, dec):
        f.initialize(q0, v0, P0)
        f.predict()
        f.predict()
    mine = dec.locals[0]
    assert mine.members == (0, 1, 2, 3, 4) and int(mine.unseen.sum()) == 0
    assert np.allclose(mine.x, cen.x, rtol=1e-13, atol=1e-12)
    assert np.allclose(mine.P, cen.P, rtol=1e-10, atol=1e-12 * np.max(np.abs(cen.P)))
    # agent 1 knows 0 and 2; 0's neighbours 3, 4 and 2's neighbour 3 it cannot see
    assert dec.locals[1].members == (0, 1, 2) and list(dec.locals[1].unseen) == [2, 0, 1]


def test_vi_prediction_is_f_p_ft_plus_g_sigma_gt(local_stepper) -> None:  # type: ignore[no-untyped-def]
    from vigen.estimation import VIFilter

    spec, st = local_stepper
    meas = MeasurementModel("positions", 5, 2, np.asarray(spec.edges), (), 0.1)
    masses = np.asarray(spec.masses)
    f = VIFilter(st, masses, st.STEP, 0.7, meas)
    q0 = np.asarray(spec.initial.positions, float)
    f.initialize(q0, np.asarray(spec.initial.velocities, float), np.eye(20) * 0.3)
    x, P = f.x.copy(), f.P.copy()
    f.predict()
    J = st.jacobian(x[:10].reshape(5, 2), x[10:].reshape(5, 2))
    F = np.block([[np.zeros((10, 10)), np.eye(10)], [J[0], J[1]]])
    G = np.vstack([np.zeros((10, 10)), J.impulse])
    sigma = np.diag(np.repeat(masses ** 2 * 0.7 ** 2 * st.STEP, 2))  # m_i^2 sigma_a^2 h
    assert np.allclose(f.P, F @ P @ F.T + G @ sigma @ G.T, rtol=1e-12, atol=1e-14)
    assert np.array_equal(f.x, np.concatenate([x[10:], np.ravel(J.q_next)]))


def test_an_unseen_neighbour_drops_the_interaction_value_and_derivative(local_stepper, shared: Path) -> None:  # type: ignore[no-untyped-def]
    # agent 1 with neighbour 2 put on top of it is agent 1 of the formation without edge (1, 2)
    import vigen
    from vigen.build import generate
    from vigen.fsio import write_folder

    spec, st = local_stepper
    text = LOCAL.read_text()
    for old, new in (("name: pentagon_local", "name: pentagon_cut"), ("[[0, 1], [1, 2], ", "[[0, 1], "),
                     ("[5.0, 4.0, ", "[5.0, "), ("[1.0, 0.5, ", "[1.0, ")):
        assert old in text
        text = text.replace(old, new)
    cut_path = shared / "pentagon_cut.yaml"
    cut_path.write_text(text)
    write_folder(shared / "cut" / "pentagon_cut", dict(generate(load_spec(cut_path)).files))
    cut = vigen.load(shared / "cut" / "pentagon_cut")
    assert st.NEIGHBOURS[1] == (0, 2) and cut.NEIGHBOURS[1] == (0,)
    rng = np.random.default_rng(4)
    qp, qc = rng.normal(size=(5, 2)) * 3, rng.normal(size=(5, 2)) * 3
    full = st.agent_step(1, qp[1], qc[1], np.array([qp[0], qp[1]]), np.array([qc[0], qc[1]]))
    alone = cut.agent_step(1, qp[1], qc[1], qp[[0]], qc[[0]])
    assert np.allclose(full.q_next, alone.q_next, rtol=1e-13, atol=1e-13)
    # the phantom's blocks added to agent 1's own: the derivatives without the edge
    assert np.allclose(full.d_q_prev + full.d_q_prev_nb[1], alone.d_q_prev, rtol=1e-12, atol=1e-13)
    assert np.allclose(full.d_q + full.d_q_nb[1], alone.d_q, rtol=1e-12, atol=1e-13)
    assert np.allclose(full.d_q_nb[0], alone.d_q_nb[0], rtol=1e-12, atol=1e-13)
    assert not np.allclose(full.d_q, alone.d_q)  # without the phantom's blocks it would be wrong


def test_decentralized_run(dec_run) -> None:  # type: ignore[no-untyped-def]
    d = dec_run.arrays
    assert list(d["filters"]) == ["vi", "rk4", "dec"]
    assert d["estimate_dec"].shape == (31, 5, 2) and np.all(np.isfinite(d["estimate_dec"]))
    assert d["rmse_dec"] < 0.2 and d["rmse_vi"] <= 1.1 * d["rmse_rk4"]
    assert np.isfinite(d["rmse_relative_dec"]) and d["error_relative_dec"].shape == (31,)
    info = dec_run.summary["filters"]["dec"]
    assert info["unseen_interactions"] > 0 and len(info["local_sizes"]) == 5


def test_decentralized_refusals(tmp_path: Path) -> None:
    from vigen.estimation import contact_force_vanishes

    assert contact_force_vanishes(load_spec(LOCAL))
    barrier = tmp_path / "barrier_local.yaml"
    barrier.write_text((EXAMPLES / "barrier_triangle.yaml").read_text().replace("force: trapezoidal", "force: right")
                       .replace("name: barrier_triangle", "name: barrier_local"))
    r = CliRunner().invoke(_cli(), ["estimate", str(barrier), "-o", str(tmp_path / "out"), "--steps", "5",
                                    "--filter", "decentralized"])
    assert r.exit_code == 2 and "barrier" in r.output, r.output  # k / |r|^2 does not vanish where agents meet
    assert not (tmp_path / "out").exists()
