"""``vigen check``'s test of a stepper's derivatives (docs/math.md section 9, contract §3.7).

At the spec's initial data (or :func:`vigen.verify.initial_data`'s fixed configuration)
``(q_0, q_1 = start(q_0, v_0))`` and a state two steps on, in a few seeded directions ``d``:

- the blocks ``B``, ``dR/dq_{k-1}``, ``dR/dq_k`` of ``jacobian_terms`` against central
  differences of the stepper's own ``residual`` (an explicit function of the three states,
  so there is no Newton noise in the difference): ``dR/dx d`` and ``-B d`` (any size:
  matrix-vector products only);
- where the dense Jacobian is affordable, ``J d = B^{-1} (dR/dx d)`` (the backend's solve)
  and, for explicit schemes, ``J d`` against central differences of ``step`` itself;
- for a controlled stepper, the input columns against differences of ``step`` (the inputs
  enter linearly, so a large difference is exact).

Each comparison takes the best of four difference steps ``eps = 1e-4 h |q|, ..., 1e-7 h |q|``:
a kinetic term nonlinear in ``v = (q_{k+1} - q_k)/h`` varies on the scale of ``h``, and no
single step suits every model, while a wrong derivative disagrees at every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .jacobians import Csr
from .spec_model import Spec
from .verify import at, initial_data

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


def _difference(stepper: Any, states: list[list[Array]], inputs: list[Any], eps: float, t: float) -> Array:
    """``(step(states[0], inputs[0]) - step(states[1], inputs[1])) / (2 eps)``, flattened; a
    single ``inputs`` pair serves both sides; ``t`` the time of q."""
    sides = inputs if isinstance(inputs[0], list) else [inputs, inputs]
    ends = [np.asarray(stepper.step(*x, *v, **at(stepper, t))).ravel() for x, v in zip(states, sides, strict=True)]
    return (ends[0] - ends[1]) / (2 * eps)


def _residual_difference(stepper: Any, states: tuple[Array, Array, Array], which: int, d: Array,
                         eps: float, t: float) -> Array:
    """Central difference of ``residual`` in state ``which`` (0: q_{k-1}, 1: q_k, 2: q_{k+1})."""
    plus, minus = list(states), list(states)
    plus[which] = states[which] + eps * d
    minus[which] = states[which] - eps * d
    return (np.asarray(stepper.residual(*plus, **at(stepper, t))).ravel()
            - np.asarray(stepper.residual(*minus, **at(stepper, t))).ravel()) / (2 * eps)


def _best(got: Array, differences: Any) -> float:
    """The smallest gap of ``got`` to any of the ``differences`` (one per difference step)."""
    return min(_gap(got, want) for want in differences)


def derivative_report(stepper: Any, spec: Spec, directions: int = 3, seed: int = 5) -> DerivativeReport | None:
    """The report (module docstring), or None for a stepper built without derivatives."""
    if getattr(stepper.module, "DERIVATIVES", True) is False:
        return None
    q0, v0 = initial_data(spec)
    rng = np.random.default_rng(seed)
    controlled = stepper.CONTROL is not None
    shape = q0.shape
    size = q0.size
    explicit = stepper.SCHEME != "implicit"
    h = float(stepper.STEP)
    q1 = stepper.start(q0, v0)
    q2 = stepper.step(q0, q1, **at(stepper, h))
    worst, checks = 0.0, 0
    for t, (q_prev, q) in ((h, (q0, q1)), (2 * h, (q1, q2))):  # t: the time of q
        u_prev = rng.normal(size=shape) if controlled else None
        u = rng.normal(size=shape) if controlled else None
        terms = stepper.jacobian_terms(q_prev, q, u_prev, u, **at(stepper, t))
        q_next = terms.q_next
        dense = stepper.jacobian(q_prev, q, u_prev, u, **at(stepper, t)) if size <= DENSE_CHECK_MAX else None
        b = terms.b.toarray() if dense is not None else None
        base = float(stepper.STEP) * max(1.0, float(np.max(np.abs(q))))
        steps = [base * 10.0 ** -k for k in range(4, 8)]
        for _ in range(directions):
            d = rng.normal(size=shape)
            flat = d.ravel()
            for which, matrix, sign in ((0, terms.a_prev, 1.0), (1, terms.a_cur, 1.0), (2, terms.b, -1.0)):
                got = sign * _matvec(matrix, flat)
                worst = max(worst, _best(got, (_residual_difference(stepper, (q_prev, q, q_next), which, d, e, t)
                                               for e in steps)))
                checks += 1
                if dense is not None and b is not None and which < 2:
                    worst = max(worst, _gap(dense[which] @ flat, np.linalg.solve(b, got)))
                    if explicit:  # the step is then a closed-form function: difference it too
                        worst = max(worst, _best(dense[which] @ flat, (_difference(
                            stepper, [[q_prev + t * d, q] if which == 0 else [q_prev, q + t * d] for t in (e, -e)],
                            [u_prev, u], e, t) for e in steps)))
            if u_prev is not None and u is not None and dense is not None:
                for k, jac in enumerate((dense.u_prev, dense.u)):
                    pushed = [[u_prev + t * d, u] if k == 0 else [u_prev, u + t * d] for t in (1e-2, -1e-2)]
                    delta = _difference(stepper, [[q_prev, q]] * 2, pushed, 1e-2, t)  # linear in the inputs
                    worst = max(worst, _gap(jac @ flat, delta) if np.any(jac) else float(np.max(np.abs(delta))))
                    checks += 1
    return DerivativeReport(stepper.NAME, stepper.backend, worst, checks)
