"""Defects an outside tester found in run-time parameters and large formations, kept fixed.

Each test names the finding it guards (the tester's note number) and what went wrong:

- N1: ``stepper.STEP`` went stale once the module's step changed (wrong answer, exit 0);
- N2: an upper-case run-time parameter (``K``) made every build fail (``no U1_PARAMS``);
- N3/N4: run-time parameters named ``int`` and ``int_`` (one C field twice) or
  ``math_errhandling`` (a <math.h> macro) broke the C compile: no user name is a C
  identifier now;
- N5: ``with_params`` took strings, bytes and complex numbers (dropping the imaginary part);
- N10: the C batch with per-run values crashed on NULL failure pointers;
- N11: ``vigen check`` failed a correct 2000-agent stepper: the momentum drift was scaled
  by one agent's momentum, not by the sum's;
- N12: ``vigen check`` of a 10^4-agent folder ran the reference's dense Newton (15.8 GB).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build
from vigen.spec import load_spec
from vigen.verify import REFERENCE_MAX_UNKNOWNS, verify

BACKENDS = ("python", "c", "casadi")


def _spec(tmp_path: Path, name: str, params: str, expr: str, runtime: str, agents: int = 3,
          edges: str = "[[0, 1], [1, 2], [0, 2]]") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"""name: {name}
dimension: 2
agents: {agents}
graph:
  edges: {edges}
potential:
  type: expression
  expr: "{expr}"
  parameters: {{{params}}}
force: {{type: consensus, gain: 1.0}}
discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}
runtime: [{runtime}]
""", encoding="utf-8")
    return path


def _states(s: int) -> tuple[np.ndarray, np.ndarray]:
    ang = np.linspace(0, 2 * np.pi, s, endpoint=False)
    q0 = 2.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return q0, 0.1 * np.stack([np.sin(3 * ang), np.cos(2 * ang)], axis=1)


def test_n1_step_follows_the_bound_value(tmp_path: Path) -> None:
    spec = _spec(tmp_path, "n1", "d: 2.0", "(dot(r, r) - d**2)**2/4", "d, h")
    build(spec, tmp_path / "out")
    for backend in BACKENDS:
        st = vigen.load(tmp_path / "out" / "n1", backend)
        assert st.STEP == 0.01
        assert st.with_params(h=0.02).STEP == 0.02
    st = vigen.load(tmp_path / "out" / "n1", "python")
    st.module.set_params(h=0.03)   # the module itself changed: the facade reads it, never a copy
    assert st.STEP == 0.03 == st.params["h"]


@pytest.mark.parametrize("names, params, expr", [
    ("K", "K: 2.0", "(dot(r, r) - K**2)**2/4"),
    ("int, int_, math_errhandling", "int: 2.0, int_: 1.0, math_errhandling: 3.0",
     "(dot(r, r) - int**2)**2/4 + int_*dot(r, r)/100 + math_errhandling/dot(r, r)"),
    ("errno, NAN, p0_K", "errno: 2.0, NAN: 0.1, p0_K: 0.0", "(dot(r, r) - errno**2)**2/4 + NAN*dot(r, r) + p0_K"),
], ids=["upper-case", "keyword-and-macro", "libc-names"])
def test_n2_n3_n4_user_names_never_become_c_identifiers(tmp_path: Path, names: str, params: str,
                                                        expr: str) -> None:
    spec = _spec(tmp_path, "nm", params, expr, names)
    build(spec, tmp_path / "out")
    q0, v0 = _states(3)
    first = names.split(", ")[0]
    c, py = vigen.load(tmp_path / "out" / "nm", "c"), vigen.load(tmp_path / "out" / "nm", "python")
    assert c.PARAMS == tuple(names.split(", "))
    a = c.with_params(**{first: 2.5}).simulate(q0, v0, 30)
    b = py.with_params(**{first: 2.5}).simulate(q0, v0, 30)
    assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b))
    header = (tmp_path / "out" / "nm" / "nm.h").read_text(encoding="utf-8")
    assert f"double p0_{first}[3];" in header


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("value", ["2.0", b"2.0", 2.0 + 1.0j, np.complex128(2.0), True, np.array(["1", "2", "3"]),
                                   [1.0, "x", 3.0], None, object()],
                         ids=["str", "bytes", "complex", "np-complex", "bool", "str-array", "mixed-list", "none",
                              "object"])
def test_n5_only_real_numbers_are_values(tmp_path: Path, backend: str, value: object) -> None:
    spec = _spec(tmp_path, "n5", "k: 2.0", "(dot(r, r) - k**2)**2/4", "k")
    build(spec, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "n5", backend)
    with pytest.raises(ValueError, match="must be a number or an array of real numbers"):
        st.with_params(k=value)
    assert st.params["k"].tolist() == [2.0, 2.0, 2.0]


def test_n10_c_batch_with_params_takes_null_failure_pointers(tmp_path: Path) -> None:
    spec = _spec(tmp_path, "n10", "k: 2.0", "(dot(r, r) - k**2)**2/4", "k")
    build(spec, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "n10", "c")
    lib = st.module._lib  # type: ignore[attr-defined]  # the loaded library itself
    fn = lib.n10_simulate_batch_params
    size = 3 * 2
    q0, v0 = _states(3)
    params = (ctypes.c_double * 3)(2.0, 2.0, 2.0)
    out = (ctypes.c_double * size)()
    work = ctypes.create_string_buffer(st.module._facts["work_bytes"])  # type: ignore[attr-defined]
    dq = (ctypes.c_double * size)(*q0.ravel())
    dv = (ctypes.c_double * size)(*v0.ravel())
    fn.restype = ctypes.c_int
    status = fn(ctypes.c_long(1), params, dq, dv, ctypes.c_long(10), out, work, None, None)
    assert status == 0
    want = vigen.load(tmp_path / "out" / "n10", "python").simulate(q0, v0, 10)[-1]
    assert np.max(np.abs(np.array(out[:]).reshape(3, 2) - want)) <= 1e-12 * np.max(np.abs(want))
    # a NULL params or work array is refused, not dereferenced
    assert fn(ctypes.c_long(1), None, dq, dv, ctypes.c_long(10), out, work, None, None) == 3
    assert fn(ctypes.c_long(1), params, dq, dv, ctypes.c_long(10), out, None, None, None) == 3


def _ring(tmp_path: Path, s: int) -> Path:
    edges = [[i, (i + 1) % s] for i in range(s)] + [[i, (i + 7) % s] for i in range(0, s, 3)]
    np.save(tmp_path / "edges.npy", np.array(sorted({(min(a, b), max(a, b)) for a, b in edges}), dtype=np.int64))
    path = tmp_path / f"ring{s}.yaml"
    path.write_text(f"name: ring{s}\ndimension: 2\nagents: {s}\ngraph: {{edges: edges.npy}}\n"
                    "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n", encoding="utf-8")
    return path


@pytest.mark.slow
def test_n11_n12_a_large_correct_stepper_verifies_without_dense_matrices(tmp_path: Path) -> None:
    """2000 agents (s n = 4000, above REFERENCE_MAX_UNKNOWNS): verify checks the reference's
    residual along the stepper and the momentum drift relative to the sum of |p|; a
    correct stepper passes, on C and Python."""
    s = 2000
    assert s * 2 > REFERENCE_MAX_UNKNOWNS
    spec_path = _ring(tmp_path, s)
    build(spec_path, tmp_path / "out")
    spec = load_spec(spec_path)
    for backend in ("c", "python"):
        report = verify(vigen.load(tmp_path / "out" / f"ring{s}", backend), spec, steps=60)
        assert report.backend.endswith("reference residual")
        assert report.ok(), report.line()
        assert report.one_step <= 1e-12 and report.momentum_drift is not None and report.momentum_drift <= 1e-13


def test_n12_a_wrong_large_stepper_fails_the_residual_check(tmp_path: Path) -> None:
    """The residual mode is a real check: a stepper bound to another distance than the
    spec's fails it (one_step is the reference's DEL residual along the trajectory)."""
    s = 700
    path = tmp_path / "wrong.yaml"
    edges = [[i, (i + 1) % s] for i in range(s)]
    np.save(tmp_path / "edges.npy", np.array(edges, dtype=np.int64))
    path.write_text(f"name: wrong\ndimension: 2\nagents: {s}\ngraph: {{edges: edges.npy}}\n"
                    "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\nruntime: [d]\n",
                    encoding="utf-8")
    build(path, tmp_path / "out")
    spec = load_spec(path)
    st = vigen.load(tmp_path / "out" / "wrong", "c")
    assert verify(st, spec, steps=20).ok()
    bad = verify(st.with_params(d=1.3), spec, steps=20)
    assert bad.backend.endswith("reference residual") and not bad.ok() and bad.one_step > 1e-6


def test_a_refused_init_leaves_the_work_as_it_was_and_singular_poisons_it(tmp_path: Path) -> None:
    """Outside finding: after an init refused with BAD_ARGUMENT the work held half-new
    values with a stale factor, and simulate returned OK with a trajectory of no parameter
    set. Now a refused init writes nothing, and a SINGULAR one poisons the work."""
    path = tmp_path / "pz.yaml"
    path.write_text("name: pz\ndimension: 2\nagents: [{mass: 1.0}, {mass: 2.0}, {mass: 0.5}]\n"
                    "graph: {edges: [[0, 1], [1, 2], [0, 2]]}\npotential: {type: distance, distance: 2.0}\n"
                    "force: {type: consensus, gain: 1.0}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\nruntime: [h, m]\n",
                    encoding="utf-8")
    build(path, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "pz", "c")
    lib, facts = st.module._lib, st.module._facts  # type: ignore[attr-defined]
    size = 6
    params = (ctypes.c_double * 4)()
    work = ctypes.create_string_buffer(facts["work_bytes"])
    q0, v0 = _states(3)
    dq, dv = (ctypes.c_double * size)(*q0.ravel()), (ctypes.c_double * size)(*v0.ravel())
    traj = (ctypes.c_double * (11 * size))()

    def run() -> tuple[int, np.ndarray]:
        status = lib.pz_simulate(work, dq, dv, ctypes.c_long(10), traj)
        return status, np.array(traj[:]).reshape(11, 3, 2)

    lib.pz_default_params(params)
    params[0] = 0.02                                   # h
    assert lib.pz_init(params, work) == 0
    status, good = run()
    assert status == 0
    want = st.with_params(h=0.02).simulate(q0, v0, 10)
    assert np.max(np.abs(good - want)) <= 1e-12 * np.max(np.abs(want))
    params[0], params[3] = 0.05, -1.0                  # a new h and a refused mass
    assert lib.pz_init(params, work) == 3              # BAD_ARGUMENT
    status, again = run()
    assert status == 0 and np.array_equal(again, good)  # w as it was: h = 0.02, the old masses
    params[1] = params[2] = params[3] = 1e-300         # admissible, but B = M/h + L/2 is then singular
    assert lib.pz_init(params, work) == 4              # SINGULAR
    assert run()[0] == 1                               # poisoned: NONFINITE, never a wrong OK
    out = (ctypes.c_double * size)()
    e = (ctypes.c_double * 3)()
    assert lib.pz_momentum(work, dq, dq, out) == 1     # every call that computes, not only the step
    assert lib.pz_energy(work, dq, dq, e) == 1
    assert lib.pz_start(work, dq, dv, out) == 1


def _triangle_with_mass_file(tmp_path: Path, mass_ref: str) -> Path:
    path = tmp_path / "hl.yaml"
    path.write_text(f"name: hl\ndimension: 2\nagents: {{mass: \"{mass_ref}\"}}\n"
                    "graph: {edges: [[0, 1], [1, 2], [0, 2]]}\npotential: {type: distance, distance: 2.0}\n"
                    "force: {type: consensus, gain: 1.0}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n", encoding="utf-8")
    return path


def test_a_hard_linked_data_file_is_refused_and_a_colon_is_a_name(tmp_path: Path) -> None:
    """A hard link can name a file outside the folder (its lines were quoted in errors):
    a data file must have one name. 'm:x.csv' is a relative name on POSIX, not a drive."""
    import os

    from click.testing import CliRunner

    from vigen.cli import main

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "secret.csv").write_text("root:x:0:0\n", encoding="utf-8")
    spec_dir = tmp_path / "spec"
    spec_dir.mkdir()
    os.link(outside / "secret.csv", spec_dir / "m.csv")
    result = CliRunner().invoke(main, ["build", str(_triangle_with_mass_file(spec_dir, "m.csv")), "-o",
                                       str(tmp_path / "out")])
    assert result.exit_code == 2 and "hard links" in result.output and "root:x" not in result.output
    (spec_dir / "m:x.csv").write_text("1.0\n2.0\n0.5\n", encoding="utf-8")
    result = CliRunner().invoke(main, ["build", str(_triangle_with_mass_file(spec_dir, "m:x.csv")), "-o",
                                       str(tmp_path / "out")])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_values_are_all_checked_before_any_run(tmp_path: Path, backend: str) -> None:
    """Outside finding: casadi ran run 1 (which blew up) before refusing run 2's h = -1;
    every backend now refuses the bad value first, with a ValueError."""
    spec = _spec(tmp_path, "bv", "k: 2.0", "(dot(r, r) - k**2)**2/4", "k, h")
    build(spec, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "bv", backend)
    q0, v0 = _states(3)
    qs, vs = np.stack([q0, q0 * 1e8, q0]), np.stack([v0, v0, v0])
    with pytest.raises(ValueError, match="h"):
        st.simulate_batch(qs, vs, 20, params={"h": np.array([0.02, 0.03, -1.0])})


class _Tampered:
    """A stepper whose step is right but one other entry point is wrong (the outside tester
    did this with a compiler wrapper that edited the C: check passed it)."""

    def __init__(self, inner: vigen.Stepper, what: str) -> None:
        self._inner, self._what = inner, what
        self.backend = inner.backend

    def __getattr__(self, name: str) -> object:
        return getattr(self._inner, name)

    def momentum(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        p = self._inner.momentum(a, b)
        return p * 1.01 if self._what == "momentum" else p

    def energy_discrete(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        e = self._inner.energy_discrete(a, b)
        return e * 2.0 if self._what == "energy" else e

    def residual(self, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        r = self._inner.residual(a, b, c)
        return 0.0 * r if self._what == "residual" else r


@pytest.mark.parametrize("agents", [3, 700], ids=["reference-integrator", "residual-mode"])
@pytest.mark.parametrize("what", ["momentum", "energy", "residual"])
def test_verify_fails_a_stepper_whose_other_functions_are_wrong(tmp_path: Path, agents: int, what: str) -> None:
    edges = [[i, (i + 1) % agents] for i in range(agents)]
    path = tmp_path / "tm.yaml"
    path.write_text(f"name: tm\ndimension: 2\nagents: {agents}\ngraph: {{edges: {edges}}}\n"
                    "potential: {type: distance, distance: 1.5}\nforce: {type: consensus, gain: 0.5}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n", encoding="utf-8")
    build(path, tmp_path / "out")
    spec = load_spec(path)
    st = vigen.load(tmp_path / "out" / "tm", "c")
    assert verify(st, spec, steps=12).ok()
    bad = verify(_Tampered(st, what), spec, steps=12)  # type: ignore[arg-type]
    assert not bad.ok(), bad.line()
    if agents > 100:
        assert "trajectory n/a" in bad.line()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("count", [0, 2])
def test_batch_params_are_checked_alike_for_every_count(tmp_path: Path, backend: str, count: int) -> None:
    """Outside finding: with count = 0 the C and CasADi backends accepted unknown names and
    wrong trailing shapes that Python refused; the facade now checks them first."""
    spec = _spec(tmp_path, "bc", "k: 2.0", "(dot(r, r) - k**2)**2/4", "k, h")
    build(spec, tmp_path / "out")
    st = vigen.load(tmp_path / "out" / "bc", backend)
    qs = np.zeros((count, 3, 2))
    with pytest.raises(TypeError, match="not a run-time parameter"):
        st.simulate_batch(qs, qs, 5, params={"z": np.zeros(count)})
    with pytest.raises(ValueError, match="takes one number or 3 per run"):
        st.simulate_batch(qs, qs, 5, params={"k": np.zeros((count, 7))})
    with pytest.raises(ValueError, match="takes one number per run"):
        st.simulate_batch(qs, qs, 5, params={"h": np.zeros((count, 3))})
    with pytest.raises(ValueError, match="real numbers"):
        st.simulate_batch(qs, qs, 5, params={"k": np.array(["1"] * count, dtype=str)})
    assert st.simulate_batch(qs, qs, 0, params={"k": np.full(count, 2.0)}).shape == (count, 3, 2)


def test_a_zero_gain_at_run_time_is_the_model_without_consensus(tmp_path: Path) -> None:
    """The spec refuses gain 0, so the folded comparison for with_params(w=0) is
    force: none: the same trajectory on every backend."""
    text = ("name: {name}\ndimension: 2\nagents: [{{mass: 1.0}}, {{mass: 2.0}}, {{mass: 0.5}}]\n"
            "graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}\npotential: {{type: distance, distance: 2.0}}\n"
            "force: {force}\ndiscretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}\n{rt}")
    (tmp_path / "wz.yaml").write_text(text.format(name="wz", force="{type: consensus, gain: 1.0}",
                                                  rt="runtime: [w]\n"), encoding="utf-8")
    (tmp_path / "nf.yaml").write_text(text.format(name="nf", force="{type: none}", rt=""), encoding="utf-8")
    build(tmp_path / "wz.yaml", tmp_path / "out")
    build(tmp_path / "nf.yaml", tmp_path / "out")
    q0, v0 = _states(3)
    for backend in BACKENDS:
        got = vigen.load(tmp_path / "out" / "wz", backend).with_params(w=0.0).simulate(q0, v0, 100)
        want = vigen.load(tmp_path / "out" / "nf", backend).simulate(q0, v0, 100)
        assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want)), backend


def test_the_build_checks_run_time_values_too(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The self check binds moved run-time values on both steppers: a C init that ignored
    them (faked here) is a wrong stepper, and nothing is written."""
    from vigen.backends.c.runtime import CStepper
    from vigen.errors import VigenError

    spec = _spec(tmp_path, "sc", "k: 2.0", "(dot(r, r) - k**2)**2/4", "k, h")
    build(spec, tmp_path / "good")
    monkeypatch.setattr(CStepper, "with_params", lambda self, values: self)
    monkeypatch.setenv("VIGEN_CACHE", str(tmp_path / "cache"))
    with pytest.raises(VigenError, match="at run-time values"):
        build(spec, tmp_path / "out")
    assert not (tmp_path / "out" / "sc").exists()


def test_one_name_in_agent_force_and_lagrangian_is_one_parameter(tmp_path: Path) -> None:
    """Outside finding: the same parameter in agent_force and lagrangian was refused with
    'clashes with a model variable' (no field). With equal values it is one parameter (as
    for potential and force), usable as a run-time parameter; with other values, an
    error naming the field."""
    from click.testing import CliRunner

    from vigen.cli import main

    base = ("name: {name}\ndimension: 2\nagents: 3\ngraph: {{edges: [[0, 1], [1, 2], [0, 2]]}}\n"
            "potential: {{type: distance, distance: 2.0}}\nforce: {{type: consensus, gain: 1.0}}\n"
            "agent_force: {{type: expression, expr: '-b*v', parameters: {{b: 0.3}}}}\n"
            "lagrangian: {{type: expression, expr: 'b*dot(v, v)/2 + m*dot(v, v)/2', parameters: {{b: {b}}}}}\n"
            "discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}\nruntime: [b]\n")
    (tmp_path / "same.yaml").write_text(base.format(name="same", b="0.3"), encoding="utf-8")
    build(tmp_path / "same.yaml", tmp_path / "out")
    q0, v0 = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.7]]), np.full((3, 2), 0.1)
    got = {b: vigen.load(tmp_path / "out" / "same", b).with_params(b=0.5).simulate(q0, v0, 20) for b in BACKENDS}
    assert max(float(np.max(np.abs(got[b] - got["python"]))) for b in BACKENDS) <= 1e-12
    (tmp_path / "other.yaml").write_text(base.format(name="other", b="0.4"), encoding="utf-8")
    result = CliRunner().invoke(main, ["build", str(tmp_path / "other.yaml"), "-o", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "agent_force.parameters.b: also a lagrangian parameter with other values" in result.output
