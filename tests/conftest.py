"""Builds in the suite skip the step's derivative kernels unless a test is about them.

Deriving and printing dR/dq_{k-1}, dR/dq_k (docs/math.md section 9) roughly doubles the
symbolic work of a build, and the suite builds several hundred steppers whose derivatives it
never calls: with them everywhere it took over 20 minutes. Tests of the derivatives (the
files below, and any test marked ``derivatives``) build with the default ceiling, and so do
the ones that compare a rebuild with ``generated/`` (built with derivatives, as a user's
build is); the others set ``VIGEN_MAX_DERIVATIVE_OPS=1`` (a documented ceiling, so the
builds they make are valid steppers that refuse the derivative calls, saying why).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

WITH_DERIVATIVES = frozenset({
    "test_jacobian.py", "test_c_jacobian.py", "test_casadi_jacobian.py", "test_estimation.py",
    "test_estimation_outside.py", "test_optimal_control.py", "test_casadi_time_leaders.py",
})


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "derivatives: build with the step's derivative kernels (the default)")
    # For the whole session, subprocesses and session-scoped fixtures included; the fixtures
    # below lift it for the derivative tests.
    os.environ["VIGEN_MAX_DERIVATIVE_OPS"] = "1"


@pytest.fixture(autouse=True, scope="module")
def _derivatives_in_their_own_tests(request: pytest.FixtureRequest) -> Iterator[None]:
    """Module-wide for the derivative test files (autouse fixtures come first in their scope, so
    the module's own module-scoped builds see it)."""
    with pytest.MonkeyPatch.context() as mp:
        if request.path.name in WITH_DERIVATIVES:
            mp.delenv("VIGEN_MAX_DERIVATIVE_OPS", raising=False)
        yield


@pytest.fixture(autouse=True)
def _derivatives_for_marked_tests(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """A test marked ``derivatives`` builds with the default ceiling wherever it is."""
    if request.node.get_closest_marker("derivatives") is not None:
        monkeypatch.delenv("VIGEN_MAX_DERIVATIVE_OPS", raising=False)
