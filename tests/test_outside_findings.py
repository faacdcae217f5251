"""Defects an outside tester found, each kept as a test (see the closing notes of issue 9)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import vigen
from vigen.build import build
from vigen.check import check_folder
from vigen.errors import UserError, VigenError

ROOT = Path(__file__).resolve().parent.parent
TRI = (ROOT / "examples" / "paper_triangle.yaml").read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def triangle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("outside")
    build(ROOT / "examples" / "paper_triangle.yaml", out)
    return out / "paper_triangle"


@pytest.mark.parametrize(("key", "value"), [("agents", 4), ("step", 0.01), ("scheme", "implicit"),
                                            ("dimension", 3), ("edges", 2), ("start", "euler"), ("energy", "paper")])
@pytest.mark.parametrize("backend", ["python", "c", "casadi"])
def test_a_manifest_lying_about_sizes_is_refused(triangle: Path, tmp_path: Path, key: str, value: object,
                                                 backend: str) -> None:
    """The C stepper read AGENTS from manifest.json and returned 6.9e-310 garbage for 4 agents."""
    folder = tmp_path / "paper_triangle"
    shutil.copytree(triangle, folder)
    m = folder / "manifest.json"
    data = json.loads(m.read_text(encoding="utf-8"))
    data[key] = value
    m.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    with pytest.raises((VigenError, UserError)):
        vigen.load(folder, backend)


@pytest.mark.derivatives  # vigen check verifies them too: a kinetic term nonlinear in v
@pytest.mark.parametrize("lagrangian", ["exp(v[0]) + v[1]**2", "dot(v, v)/2 + v[0]**4/12"])
def test_a_kinetic_term_with_constant_hessian_entries_builds_and_checks(tmp_path: Path, lagrangian: str) -> None:
    """A Hessian entry that is the same for every agent (2/h) broke np.column_stack: exit 1."""
    text = TRI.replace("discretization:", f'lagrangian: {{type: expression, expr: "{lagrangian}"}}\ndiscretization:', 1)
    spec = tmp_path / "k.yaml"
    spec.write_text(text.replace("name: paper_triangle", "name: kin"), encoding="utf-8")
    build(spec, tmp_path / "out")
    res = check_folder(tmp_path / "out" / "kin", ("python", "c"), steps=20)
    assert res.ok, res.failures + res.diffs
    py, c = vigen.load(tmp_path / "out" / "kin", "python"), vigen.load(tmp_path / "out" / "kin", "c")
    # Near the target shape (side 10), so that exp(v) stays a valid momentum.
    q0 = np.array([[0.0, 0.0], [10.2, 0.0], [5.0, 8.5]])
    v0 = np.array([[0.2, -0.1], [0.1, 0.2], [-0.1, 0.1]])
    a, b = py.simulate(q0, v0, 50), c.simulate(q0, v0, 50)
    assert np.max(np.abs(a - b)) < 1e-10 * np.max(np.abs(a))


@pytest.mark.parametrize(("old", "new", "field"), [("step: 0.005", "step: 1e200", "discretization"),
                                                   ("gain: 1.0", "gain: 1e308", "discretization"),
                                                   ("distance: 10.0", "distance: 1e200", "k.yaml")])
def test_extreme_numbers_name_the_file(tmp_path: Path, old: str, new: str, field: str) -> None:
    spec = tmp_path / "k.yaml"
    spec.write_text(TRI.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(UserError) as info:
        build(spec, tmp_path / "out")
    assert str(spec) in str(info.value) and field in str(info.value)
    assert not (tmp_path / "out" / "paper_triangle").exists()


def test_an_overflow_names_the_extreme_fields(tmp_path: Path) -> None:
    spec = tmp_path / "k.yaml"
    spec.write_text(TRI.replace("distance: 10.0", "distance: [1e300, 10.0, 10.0]", 1), encoding="utf-8")
    with pytest.raises(UserError, match=r"potential\.distance\[0\] = 1e\+300"):
        build(spec, tmp_path / "out")
