"""Findings of an outside try of `vigen estimate` (README and docs only), fixed at the root.

Each was an internal error (exit 1), a silent gap or a hang; now a clear refusal (exit 2,
nothing written) or a reported limitation.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from vigen.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "examples" / "paper_triangle.yaml"


def _estimate(args: list[str]) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["estimate", *args])
    assert "Traceback" not in r.output
    return r.exit_code, r.output


@pytest.mark.parametrize("args, said", [
    (["--noise", "1e160"], "at most 1e+100"),            # sigma**2 overflowed: OverflowError, exit 1
    (["--process-noise", "1e200"], "at most 1e+100"),
    (["--v0-sigma", "1e200"], "at most 1e+100"),
    (["--anchors", ""], "empty"),                        # was silently "none"
    (["--steps", "100000000"], "(K + 1) s n"),           # several GB per array: a hang, then MemoryError
])
def test_out_of_range_options_are_refused_before_any_work(tmp_path: Path, args: list[str], said: str) -> None:
    out = tmp_path / "out"
    code, text = _estimate([str(SPEC), "-o", str(out), *args])
    assert code == 2 and said in text, text
    assert not out.exists()   # not even a lock file


def test_agents_that_coincide_at_t0_are_refused_for_distances(tmp_path: Path) -> None:
    """Two agents at one point: the distance's derivative is undefined (was: SVD did not converge, exit 1)."""
    text = SPEC.read_text(encoding="utf-8")
    spec = tmp_path / "coinc.yaml"
    lines = []
    for line in text.splitlines():
        if line.strip().startswith("positions:"):
            line = "  positions:  [[5.03, -6.56], [5.03, -6.56], [-2.33, 12.28]]"
        lines.append(line)
    spec.write_text("\n".join(lines).replace("name: paper_triangle", "name: coinc") + "\n", encoding="utf-8")
    code, out = _estimate([str(spec), "-o", str(tmp_path / "out"), "--steps", "20"])
    assert code == 2 and "coincide" in out and "edge 0" in out, out
    assert not (tmp_path / "out").exists()


def test_a_formation_too_large_for_a_dense_covariance_is_refused(tmp_path: Path) -> None:
    agents = 300
    edges = ", ".join(f"[{i}, {i + 1}]" for i in range(agents - 1))
    positions = ", ".join(f"[{i}.0, 0.0]" for i in range(agents))
    velocities = ", ".join("[0.0, 0.0]" for _ in range(agents))
    spec = tmp_path / "line.yaml"
    spec.write_text(f"name: line\ndimension: 2\nagents: {agents}\ngraph: {{edges: [{edges}]}}\n"
                    "potential: {type: distance, distance: 1.0}\nforce: {type: consensus, gain: 1.0}\n"
                    "discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}\n"
                    f"initial: {{positions: [{positions}], velocities: [{velocities}]}}\nhorizon: 1.0\n",
                    encoding="utf-8")
    code, out = _estimate([str(spec), "-o", str(tmp_path / "out"), "--measure", "relative"])
    assert code == 2 and "s n <= 512" in out, out


def test_a_degenerate_placement_is_reported_as_unobservable(tmp_path: Path) -> None:
    """Anchors that span the space but an agent collinear with two others: rank 11 of 12 was not said."""
    code, out = _estimate([str(ROOT / "tests" / "specs" / "tetra_collinear.yaml"), "-o", str(tmp_path),
                           "--anchors", "0,1,3", "--steps", "5", "--no-pictures"])
    assert code == 0, out
    assert "rank 11 of 12" in out
