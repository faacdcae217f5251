"""The optimal-control example (examples/optimal_control.py, issue 13).

Steering the paper's triangle to the target shape at rest with minimum effort: the VI's
forced DEL equations as the dynamics constraints (CasADi Opti + IPOPT) and the same problem
with RK4 must both converge; the VI's optimal inputs re-simulated by the generated Python
module must meet the terminal conditions; the two optimal costs must agree within a few
percent (h = 0.02, T = 6: both discretizations are close to the continuous optimum).
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from tests.helpers import EXAMPLES

pytestmark = pytest.mark.slow  # one build and two IPOPT solves: about 8 s


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("optimal_control_example", EXAMPLES / "optimal_control.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def solved(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    oc = _example()
    py, cs = oc.build_stepper(oc.SPEC, tmp_path_factory.mktemp("ocp"))
    problem = oc.problem_from_spec(oc.SPEC)
    result = oc.compare(problem, py, cs, exact=False)
    return {"oc": oc, "py": py, "problem": problem, "result": result}


def test_the_problem_is_the_papers(solved: dict[str, Any]) -> None:
    p = solved["problem"]
    assert p.q0.tolist() == [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
    assert p.v0.tolist() == [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
    assert (p.h, p.steps) == (0.02, 300) and p.distances.tolist() == [10.0] * 3
    assert solved["py"].CONTROL == "force"


def test_both_transcriptions_converge(solved: dict[str, Any]) -> None:
    r = solved["result"]
    for sol in (r["vi"], r["rk4"]):
        assert sol.success and sol.status == "Solve_Succeeded", sol.name
        assert sol.violation <= 1e-8 and 0 < sol.iterations < 100
        assert np.all(np.isfinite(sol.u))


def test_vi_optimum_resimulated_meets_the_terminal_conditions(solved: dict[str, Any]) -> None:
    r, py, p = solved["result"], solved["py"], solved["problem"]
    vi = r["vi"]
    traj = py.simulate(p.q0, p.v0, p.steps, u=vi.u)  # the generated Python module
    assert float(np.max(np.abs(traj - vi.q))) <= 1e-6
    assert solved["oc"].shape_error(p, traj[-1]) <= 1e-6
    assert float(np.max(np.abs(py.momentum(traj[-2], traj[-1], vi.u[-1])))) <= 1e-6  # p_N^+ = 0: at rest
    # at rest: with zero inputs afterwards the formation stays put (up to round-off)
    after = py.step(traj[-2], traj[-1], vi.u[-1], np.zeros_like(vi.u[-1]))
    assert float(np.max(np.abs(py.step(traj[-1], after) - traj[-1]))) <= 1e-9
    assert r["vi_check"]["rollout defect"] <= 1e-6 and r["rk4_check"]["rest: max|v_N|"] <= 1e-6
    assert r["rk4_check"]["shape error"] <= 1e-6


def test_optimal_costs_agree(solved: dict[str, Any]) -> None:
    r = solved["result"]
    assert r["cost_gap"] <= 0.03, (r["vi"].cost, r["rk4"].cost)
    # the total momentum (2.32, 0.84) must go: at least |P|^2 / (s T) for unit masses
    p = solved["problem"]
    total = p.v0.sum(axis=0)
    assert r["vi"].cost >= float(total @ total) / (3 * p.horizon) * (1 - 1e-9)
    table = solved["oc"].table(p, r)
    assert "IPOPT iterations" in table and "relative cost difference" in table
