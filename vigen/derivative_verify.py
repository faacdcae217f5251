"""``vigen check``'s test of a stepper's derivatives (docs/math.md section 9, contract §3.7).

At the spec's initial data ``(q_0, q_1 = start(q_0, v_0))`` and a state two steps on, in a
few seeded directions ``d``: the central difference of the step,
``delta = (step(x + eps d) - step(x - eps d)) / (2 eps)``, must satisfy ``B delta = A d``
with the sparse ``B``, ``A = dR/dx`` of ``jacobian_terms`` (any size: matrix-vector products
only), and, where the dense Jacobian is affordable, ``J d = delta``. For a controlled stepper
the same for the inputs (they enter linearly). The derivatives are thus checked against the
stepper's own step, on every backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .jacobians import Csr
from .spec_model import Spec

Array = NDArray[np.float64]

DENSE_CHECK_MAX = 512
"""Largest AGENTS * DIM whose dense Jacobian the check also forms."""

TOLERANCE = 1e-6
"""Relative agreement required of a central difference (its error is about 1e-9 here)."""


@dataclass(frozen=True)
class DerivativeReport:
    name: str
    backend: str
    worst: float
    checks: int

    def ok(self) -> bool:
        return self.worst <= TOLERANCE

    def line(self) -> str:
        return (f"{self.name} [{self.backend} jacobian]: {self.checks} directional derivatives, worst relative "
                f"gap to central differences {self.worst:.1e}")


def _matvec(m: Csr, x: Array) -> Array:
    rows = np.repeat(np.arange(m.shape[0]), np.diff(m.indptr))
    return np.asarray(np.bincount(rows, weights=m.data * x[m.indices], minlength=m.shape[0]), dtype=np.float64)


def _gap(got: Array, want: Array) -> float:
    scale = max(float(np.max(np.abs(want))), 1e-12 * max(1.0, float(np.max(np.abs(got)))), 1e-300)
    return float(np.max(np.abs(got - want))) / scale


def _difference(stepper: Any, states: list[list[Array]], inputs: list[Any], eps: float) -> Array:
    """``(step(states[0], inputs[0]) - step(states[1], inputs[1])) / (2 eps)``, flattened; a
    single ``inputs`` pair serves both sides."""
    sides = inputs if isinstance(inputs[0], list) else [inputs, inputs]
    ends = [np.asarray(stepper.step(*x, *v)).ravel() for x, v in zip(states, sides, strict=True)]
    return (ends[0] - ends[1]) / (2 * eps)


def derivative_report(stepper: Any, spec: Spec, directions: int = 3, seed: int = 5) -> DerivativeReport | None:
    """The report, or None without initial data to take the states from."""
    if spec.initial is None:
        return None
    q0 = np.array(spec.initial.positions, dtype=np.float64)
    v0 = np.array(spec.initial.velocities, dtype=np.float64)
    rng = np.random.default_rng(seed)
    controlled = stepper.CONTROL is not None
    shape = q0.shape
    size = q0.size
    scale = max(1.0, float(np.max(np.abs(q0))))
    eps = 1e-6 * scale
    q1 = stepper.start(q0, v0)
    q2 = stepper.step(q0, q1)
    states = [(q0, q1), (q1, q2)]
    worst, checks = 0.0, 0
    for q_prev, q in states:
        u_prev = rng.normal(size=shape) if controlled else None
        u = rng.normal(size=shape) if controlled else None
        terms = stepper.jacobian_terms(q_prev, q, u_prev, u)
        dense = stepper.jacobian(q_prev, q, u_prev, u) if size <= DENSE_CHECK_MAX else None
        for _ in range(directions):
            d = rng.normal(size=shape)
            for k, a in enumerate((terms.a_prev, terms.a_cur)):
                moved = [[q_prev + t * d, q] if k == 0 else [q_prev, q + t * d] for t in (eps, -eps)]
                delta = _difference(stepper, moved, [u_prev, u], eps)
                worst = max(worst, _gap(_matvec(terms.b, delta), _matvec(a, d.ravel())))
                if dense is not None:
                    worst = max(worst, _gap(dense[k] @ d.ravel(), delta))
                checks += 1
            if u_prev is not None and u is not None and dense is not None:
                for k, jac in enumerate((dense.u_prev, dense.u)):
                    pushed = [[u_prev + t * d, u] if k == 0 else [u_prev, u + t * d] for t in (1e-2, -1e-2)]
                    delta = _difference(stepper, [[q_prev, q]] * 2, pushed, 1e-2)  # linear in the inputs
                    worst = max(worst, _gap(jac @ d.ravel(), delta) if np.any(jac) else float(np.max(np.abs(delta))))
                    checks += 1
    return DerivativeReport(stepper.NAME, stepper.backend, worst, checks)
