"""Measured convergence order of every pair of built-in rules (Legendre start).

For each (Lagrangian rule, force rule) pair the paper's triangle (docs/math.md section 1,
its initial data) is integrated on ``[0, T]`` with ``h = T/N`` for a few ``N`` doubling,
and the max position error over the run against DOP853 (``rtol = atol = 1e-12``,
:func:`vigen.reference.exact_solution`) gives the order ``log2(e(h)/e(h/2))`` of the
last halving. The short default horizon ``T = 0.5`` stays inside the initial transient
but in the asymptotic regime; at ``T = 10`` the first-order pairs need much smaller
steps before their error ratios settle.

The scheme is derived once per pair (:func:`vigen.build.derive`, h stays symbolic) and
run for every h with the CasADi backend (:class:`vigen.backends.casadi.runtime.CasadiStepper`),
which is the same derived equations with the numeric h substituted. The expected order
is the manifest's ``order`` field (``vigen.build.generate``).

    python benchmarks/order_table.py [--horizon 0.5] [--steps 250,500,1000,2000]

prints a markdown table: pair, scheme class, expected order, errors, measured order.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from vigen import reference as ref  # noqa: E402
from vigen.backends.casadi.runtime import CasadiStepper  # noqa: E402
from vigen.build import generate  # noqa: E402
from vigen.plan import make_plan  # noqa: E402
from vigen.spec import parse_spec_text  # noqa: E402

Array = NDArray[np.float64]
RULES = ("left", "right", "midpoint", "trapezoidal", "simpson")
BASE_SPEC = ROOT / "examples" / "paper_triangle.yaml"


def pair_spec_text(base: str, lagrangian: str, force: str, name: str) -> str:
    """``base`` (a spec's text) with the two rules and the name replaced."""
    text = re.sub(r"(?m)^name: .*$", f"name: {name}", base)
    text = re.sub(r"(?m)^  lagrangian: .*$", f"  lagrangian: {lagrangian}", text)
    text = re.sub(r"(?m)^  force: .*$", f"  force: {force}", text)
    return text


@dataclass(frozen=True)
class OrderRow:
    """One pair: the errors for each h and the order of each halving."""

    lagrangian: str
    force: str
    scheme: str
    expected: int
    steps: tuple[int, ...]
    errors: tuple[float, ...]

    @property
    def orders(self) -> tuple[float, ...]:
        return tuple(float(np.log2(a / b)) for a, b in zip(self.errors, self.errors[1:]))

    @property
    def measured(self) -> float:
        """The order of the last halving."""
        return self.orders[-1]


def errors_for(base: CasadiStepper, q0: Array, v0: Array, exact: Callable[[Array], Array], horizon: float,
               steps: Sequence[int]) -> tuple[float, ...]:
    """Max position error over ``[0, horizon]`` for each number of steps (CasADi backend,
    the scheme of ``base`` planned at each step with the Legendre start)."""
    out = []
    for n_steps in steps:
        h = horizon / n_steps
        stepper = base.at_step(h, "legendre")
        traj = stepper.simulate(q0, v0, n_steps)
        times: Array = h * np.arange(n_steps + 1, dtype=np.float64)
        truth: Array = np.asarray(exact(times), dtype=np.float64)
        out.append(float(np.max(np.abs(traj - truth))))
    return tuple(out)


def order_row(lagrangian: str, force: str, horizon: float, steps: Sequence[int],
              exact: Callable[[Array], Array] | None = None, base: str | None = None) -> OrderRow:
    """Derive the pair's scheme on the paper triangle and measure its errors."""
    formation, q0, v0 = ref.paper_triangle()
    if exact is None:
        exact = ref.exact_solution(formation, q0, v0, horizon)
    text = pair_spec_text(base if base is not None else BASE_SPEC.read_text(encoding="utf-8"),
                          lagrangian, force, "order_pair")
    spec = parse_spec_text(text, "order_pair.yaml")
    art = generate(spec)
    manifest = json.loads(art.files["manifest.json"])
    base_stepper = CasadiStepper(make_plan(spec, art.scheme), 1e-12, 50)
    base_stepper.spec, base_stepper.scheme = spec, art.scheme
    errs = errors_for(base_stepper, q0, v0, exact, horizon, steps)
    return OrderRow(lagrangian, force, str(manifest["scheme"]), int(manifest["order"]), tuple(steps), errs)


def markdown(rows: Sequence[OrderRow], horizon: float) -> str:
    steps = rows[0].steps
    hs = " | ".join(f"h = {horizon / n:g}" for n in steps)
    lines = [f"| lagrangian / force | scheme | expected order | {hs} | measured order |",
             "|---|---|---|" + "---|" * len(steps) + "---|"]
    for r in rows:
        errs = " | ".join(f"{e:.3g}" for e in r.errors)
        lines.append(f"| {r.lagrangian} / {r.force} | {r.scheme} | {r.expected} | {errs} | {r.measured:.2f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizon", type=float, default=0.5, help="T, simulated time (default 0.5)")
    parser.add_argument("--steps", default="250,500,1000,2000", help="comma-separated numbers of steps N, h = T/N")
    args = parser.parse_args(argv)
    steps = [int(x) for x in args.steps.split(",")]
    formation, q0, v0 = ref.paper_triangle()
    exact = ref.exact_solution(formation, q0, v0, args.horizon)
    rows = [order_row(lag, frc, args.horizon, steps, exact) for lag in RULES for frc in RULES]
    print(f"Paper triangle, T = {args.horizon:g}, legendre start, max position error vs DOP853; "
          "measured order = log2 of the last error ratio.\n")
    print(markdown(rows, args.horizon))
    bad = [r for r in rows if abs(r.measured - r.expected) > 0.3]
    for r in bad:
        print(f"MISMATCH: {r.lagrangian} / {r.force}: measured {r.measured:.2f}, expected {r.expected}",
              file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
