"""`vigen check` verifies expression models, an agent Lagrangian with a potential included."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import SPECS
from vigen.build import build
from vigen.check import check_folder


@pytest.mark.slow
def test_readme_expression_example_checks(tmp_path: Path) -> None:
    art = build(SPECS / "readme_expr.yaml", tmp_path)
    res = check_folder(tmp_path / art.name, ("python",), steps=50)
    assert res.ok, (res.diffs, res.failures)
    assert res.reports[0].one_step < 1e-10 and res.reports[0].trajectory < 1e-8


@pytest.mark.slow
def test_wrong_gravity_is_caught(tmp_path: Path) -> None:
    """The reference sees the agent potential: a stepper built for other gravity fails the check."""
    from vigen import load
    from vigen.spec import parse_spec_text
    from vigen.verify import verify

    art = build(SPECS / "readme_expr.yaml", tmp_path)
    other = parse_spec_text((SPECS / "readme_expr.yaml").read_text().replace("g: 9.81", "g: 9.0"), "x.yaml")
    report = verify(load(tmp_path / art.name), other, steps=20)
    assert not report.ok()
