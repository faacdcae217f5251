"""What the outside try of the mismatch, leader and time features found (each at its root)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vigen
from tests.helpers import run_vigen
from vigen.errors import SpecError, SpecErrors
from vigen.spec import parse_spec_text

LEADER_1D = """\
name: p1
dimension: 1
agents: [{{mass: 1.0, prescribed: {{path: ["{path}"]}}}}, {{mass: 1.0}}]
graph: {{edges: [[0, 1]]}}
potential: {{type: distance, distance: 1.0}}
force: {{type: consensus, gain: 1.0}}
discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal, start: legendre}}
"""


@pytest.mark.parametrize("path", ["log(t)", "t**-1", "sqrt(t - 1)"])
def test_a_path_undefined_at_t0_is_a_spec_error(path: str) -> None:
    from vigen.model import build_model

    text = LEADER_1D.format(path=path) + "initial: {positions: [[0.0], [1.0]], velocities: [[0.0], [0.0]]}\n"
    for spec_text in (text, LEADER_1D.format(path=path)):
        with pytest.raises(SpecError, match=r"a.yaml:3: agents\[0\].prescribed.path\[0\]: the path is .* at t = 0, "
                                            "not a finite real number"):
            build_model(parse_spec_text(spec_text, "a.yaml"))


def test_build_and_check_agree_on_a_stepper_they_cannot_exercise(tmp_path: Path) -> None:
    """The first steps from the initial data fail (a 1e308 velocity): the build writes the
    stepper with a note, and vigen check says the same note and passes (bytes fresh), never a
    folder the build wrote that check then fails."""
    spec = tmp_path / "v.yaml"
    spec.write_text(LEADER_1D.format(path="0*t").replace('path: ["0*t"]', "velocity: [1e308]"))
    run = run_vigen("build", str(spec), "-o", str(tmp_path / "out"))
    assert run.returncode == 0, run.stdout + run.stderr
    words = "not verified: from the check's own initial data (the spec has no initial:) the first steps fail"
    assert f"note: self check {words}" in run.stderr
    check = run_vigen("check", str(tmp_path / "out"))
    assert check.returncode == 0, check.stdout + check.stderr
    assert f"note: [python] {words}" in check.stderr and f"note: [c] {words}" in check.stderr
    assert "fresh and verified" in check.stdout


def test_exp_of_one_in_every_backend(tmp_path: Path) -> None:
    text = LEADER_1D.format(path="exp(1)*t") + 'agent_force: {type: expression, expr: "-exp(1)*v"}\n'
    text = text.replace('path: ["exp(1)*t"]', 'path: ["exp(1)*t"]')
    spec = tmp_path / "e.yaml"
    spec.write_text(text)
    run = run_vigen("build", str(spec), "-o", str(tmp_path / "out"))
    assert run.returncode == 0, run.stderr
    q0, v0 = np.array([[0.0], [1.0]]), np.array([[np.e], [0.0]])
    trajs = [vigen.load(tmp_path / "out" / "p1", b).simulate(q0, v0, 50) for b in ("python", "c", "casadi")]
    assert np.allclose(trajs[0][:, 0, 0], np.e * 0.01 * np.arange(51), rtol=0, atol=1e-13)
    for other in trajs[1:]:
        assert np.max(np.abs(other - trajs[0])) < 1e-13


def test_simulate_refuses_a_path_not_twice_differentiable(tmp_path: Path) -> None:
    spec = tmp_path / "s.yaml"
    spec.write_text(LEADER_1D.format(path="t**0.5") + "initial: {positions: [[0.0], [1.0]], velocities: "
                                                      "[[0.0], [0.0]]}\nhorizon: 0.1\n")
    run = run_vigen("simulate", str(spec), "-o", str(tmp_path / "sim"), "--quiet")
    assert run.returncode == 2, run.stderr
    assert "agents[0].prescribed.path: the path, its velocity or its acceleration is not finite at t = 0.0" \
        in run.stderr
    assert not (tmp_path / "sim" / "p1").exists()


def test_simulate_in_one_dimension(tmp_path: Path) -> None:
    spec = tmp_path / "one.yaml"
    spec.write_text("name: plain1d\ndimension: 1\nagents: 2\ngraph: {edges: [[0, 1]]}\n"
                    "potential: {type: distance, distance: 1}\nforce: {type: consensus, gain: 1}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n"
                    "initial: {positions: [[0.0], [1.5]], velocities: [[0.3], [-0.1]]}\nhorizon: 1.0\n")
    run = run_vigen("simulate", str(spec), "-o", str(tmp_path / "sim"), "--quiet")
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "sim" / "plain1d" / "trajectories.png").stat().st_size > 1000


MM = """\
name: mm
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 10, mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}}
force: {type: consensus, gain: 1}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
"""


@pytest.mark.parametrize(("old", "new", "words"), [
    ("discretization:", "runtime: [d]\ndiscretization:", "runtime[0]: 'd' with potential.mismatch"),
    ("gain: 1}", "gain: {ij: 1.0, ji: 0.0}}", "force.gain.ji: got 0.0; expected a value > 0\n"),
    ("mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}", "mismatch: 0.1",
     "potential.mismatch: got number 0.1; expected a mismatch per edge end, {ij: ..., ji: ...}"),
    ("gain: 1}", 'gain: 1}\nagent_force: {type: expression, expr: "-b*v", parameters: {b: {ij: 0.1, ji: 0.2}}}',
     "agent_force.parameters.b: got values per edge end ({ij: ..., ji: ...}); expected one number, a list with "
     "one per agent"),
])
def test_clear_words_for_directed_values(old: str, new: str, words: str) -> None:
    text = MM.replace(old, new)
    assert text != MM
    with pytest.raises((SpecError, SpecErrors)) as info:
        parse_spec_text(text, "a.yaml")
    assert words in str(info.value) + "\n"
    assert "> 0 > 0" not in str(info.value)


def test_no_floating_point_warnings_from_a_build(tmp_path: Path) -> None:
    spec = tmp_path / "w.yaml"
    spec.write_text(LEADER_1D.format(path="exp(1000*t) - 1"))
    run = run_vigen("build", str(spec), "-o", str(tmp_path / "out"))
    assert "RuntimeWarning" not in run.stderr
    assert run.returncode in (0, 2)


def test_an_interrupt_while_the_program_starts_is_one_line() -> None:
    """KeyboardInterrupt while vigen.cli is imported (a Ctrl-C in the first second): exit 130,
    one line, no traceback. A finder makes the import raise it, deterministically."""
    code = (
        "import sys\n"
        "class Stop:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'vigen.cli':\n"
        "            raise KeyboardInterrupt\n"
        "sys.meta_path.insert(0, Stop())\n"
        "from vigen._main import entry\n"
        "entry()\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 130
    assert run.stderr == "vigen: interrupted; nothing was changed\n"


BLOW = """\
name: {name}
dimension: 2
agents: [{{mass: 1.0, prescribed: {{path: ["{path}", "0"]}}}}, {{mass: 1.0}}, {{mass: 1.0}}]
graph: {{edges: [[0, 1], [1, 2], [0, 2]]}}
potential: {{type: distance, distance: 3}}
force: {{type: consensus, gain: 1}}
discretization: {{step: 0.01, lagrangian: trapezoidal, force: trapezoidal}}
{extra}"""


@pytest.mark.slow
@pytest.mark.parametrize(("path", "extra"), [
    ("1/(1 - t)", ""),                                              # a pole of the path at t = 1
    ("0*t", 'agent_force: {type: expression, expr: "-v/(t - 1)"}\n'),  # of a force, under Newton
])
def test_a_model_that_blows_up_later_is_checked_before_it(tmp_path: Path, path: str, extra: str) -> None:
    """The build's 12 steps pass, the check's 200 would cross the pole: both the stepper and the
    reference stop there, and vigen check verifies the steps before it on every backend."""
    spec = tmp_path / "b.yaml"
    spec.write_text(BLOW.format(name="b", path=path, extra=extra))
    assert run_vigen("build", str(spec), "-o", str(tmp_path / "out")).returncode == 0
    check = run_vigen("check", str(tmp_path / "out"))
    assert check.returncode == 0, check.stdout + check.stderr
    for backend in ("python", "c", "casadi"):
        line = next(x for x in check.stdout.splitlines() if x.startswith(f"ok    b [{backend}]:"))
        assert 90 <= int(line.split(": ")[1].split()[0]) < 200, line   # steps verified: before t = 1


def test_casadi_refuses_a_nonfinite_momentum_balance(tmp_path: Path) -> None:
    """-v/(t - 1) is infinite at t = 1: Newton's right-hand side is not finite, a StepFailure on
    every backend (CasADi's relative stopping test passed on inf <= tol * inf)."""
    from tests.test_mismatch_leaders import _folder
    from vigen.errors import StepFailure
    from vigen.spec import load_spec

    path = tmp_path / "b.yaml"
    path.write_text(BLOW.format(name="b", path="0*t", extra='agent_force: {type: expression, expr: "-v/(t - 1)"}\n'))
    folder = _folder(path, tmp_path)
    from vigen.verify import initial_data

    q0, v0 = initial_data(load_spec(path))
    for backend in ("python", "c", "casadi"):
        with pytest.raises(StepFailure, match="q_101"):
            vigen.load(folder, backend).simulate(q0, v0, 150)


def test_one_folder_failing_unexpectedly_does_not_stop_the_check(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from vigen import check

    def broken(*args: object, **kwargs: object) -> None:
        raise ZeroDivisionError("two\nlines")

    monkeypatch.setattr(check, "_check_folder", broken)
    res = check.check_folder(tmp_path)
    assert not res.ok and res.failures == ["internal error: ZeroDivisionError: two lines"]


def test_a_potential_parameter_t_with_a_force_expression() -> None:
    """t in a force is the time: a potential's parameter t is not visible there, and builds."""
    from vigen.model import TIME, build_model

    old = "potential: {type: distance, distance: 10, mismatch: {ij: [0.1, 0.0, 0.0], ji: [0.0, 0.0, -0.05]}}"
    text = MM.replace(old, 'potential: {type: expression, expr: "(dot(r, r) - t)**2", parameters: {t: 9.0}}')
    text = text.replace("force: {type: consensus, gain: 1}", 'force: {type: expression, expr: "-(v_i - v_j)*t"}')
    model = build_model(parse_spec_text(text, "a.yaml"))
    assert TIME in model.edge.force_i[0].free_symbols
    assert TIME not in model.edge.potential.free_symbols


def test_simulate_refuses_a_path_with_a_kink(tmp_path: Path) -> None:
    spec = tmp_path / "k.yaml"
    spec.write_text(BLOW.format(name="k", path="sqrt(t*t)", extra="initial: {positions: [[0, 0], [3, 0], [1.5, 2.6]], "
                                "velocities: [[0, 0], [0, 0], [0, 0]]}\nhorizon: 0.5\n"))
    run = run_vigen("simulate", str(spec), "-o", str(tmp_path / "sim"), "--quiet")
    assert run.returncode == 2 and "is not finite at t = 0.0" in run.stderr, run.stderr
