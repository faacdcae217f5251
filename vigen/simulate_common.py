"""What ``vigen simulate`` shares between point masses (:mod:`vigen.simulate`) and rigid agents
(:mod:`vigen.simulate_rigid`): the progress bar, vectorized SymPy kernels, the run length, the
``--compare`` list, the output folder's checks and the reuse of a fresh stepper."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Container, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import sympy as sp
from numpy.typing import NDArray

from .errors import SpecError, UserError, VigenError
from .spec_model import Spec

Array = NDArray[np.float64]
METHODS = ("euler", "rk4", "exact")
"""Comparisons ``--compare`` accepts (the VI always runs)."""


CHUNK = 2000
"""Steps between progress updates."""


class Progress:
    """A one-line text progress bar on stderr, shown only for runs longer than ``delay`` s.

    ``advance(units, label)`` adds work done; the bar redraws at most ten times a second.
    Silent when ``quiet``.
    """

    def __init__(self, total: int, quiet: bool, stream: IO[str] | None = None, delay: float = 1.0,
                 width: int = 30) -> None:
        self.total = max(1, total)
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.delay = delay
        self.width = width
        self.done = 0
        self.t0 = time.perf_counter()
        self.last = -1.0
        self.shown = False

    def advance(self, units: int, label: str) -> None:
        self.done = min(self.total, self.done + units)
        if self.quiet:
            return
        now = time.perf_counter()
        if now - self.t0 < self.delay or (now - self.last < 0.1 and self.done < self.total):
            return
        self.last = now
        frac = self.done / self.total
        fill = int(round(frac * self.width))
        bar = "#" * fill + "." * (self.width - fill)
        self.stream.write(f"\r[{bar}] {100 * frac:5.1f}% {label:<8s} {now - self.t0:6.1f}s")
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown and not self.quiet:
            self.stream.write("\n")
            self.stream.flush()


def lambdified(exprs: Sequence[sp.Expr], args: Sequence[sp.Symbol]) -> Callable[..., list[Array]]:
    """numpy function of ``args`` returning one array per expression, broadcast to the
    arguments' common shape (SymPy's printing of expressions built by vigen.expr)."""
    fn = sp.lambdify(list(args), list(exprs), modules="numpy")

    def call(*values: Any) -> list[Array]:
        shape = np.broadcast_shapes(*(np.shape(v) for v in values))
        return [np.broadcast_to(np.asarray(r, dtype=np.float64), shape) for r in fn(*values)]

    return call


def edge_length_errors(traj: Array, edges: NDArray[np.integer[Any]], distances: Array) -> Array:
    """``| |q_i - q_j| - d_ij |`` per step and edge, shape (K, E)."""
    r = traj[:, edges[:, 0]] - traj[:, edges[:, 1]]
    out: Array = np.abs(np.linalg.norm(r, axis=-1) - distances[None, :])
    return out


def missing_initial(spec_path: Path, command: str = "vigen simulate") -> SpecError:
    from .yamlio import line_of, load_yaml

    try:
        line = line_of(load_yaml(spec_path), ("initial",))
    except VigenError:
        line = None
    return SpecError(str(spec_path), line, "initial",
                     f"missing; `{command}` needs initial: {{positions: [[...], ...], "
                     "velocities: [[...], ...]} (one row per agent)")


def steps_for(spec: Spec, horizon: float | None) -> tuple[int, float]:
    """``(N, T)``: the number of steps ``N = round(T/h)`` for the horizon, and T itself."""
    from .limits import limits_from_env

    T = horizon if horizon is not None else spec.horizon
    if T is None:
        raise UserError(f"{spec.source}: no horizon: set `horizon:` in the spec or pass --horizon T")
    if not (math.isfinite(T) and T > 0):
        raise UserError(f"--horizon: got {T!r}; expected a positive number")
    h = float(spec.discretization.step)
    steps = max(1, int(round(T / h)))
    limit = limits_from_env().steps
    if steps > limit:
        raise UserError(f"horizon {T!r} needs {steps} steps of {h!r}, above the limit {limit} "
                        "(raise it with VIGEN_MAX_STEPS)")
    return steps, T


def parse_compare(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"euler,rk4,exact"`` -> ``("euler", "rk4", "exact")``; ``"none"`` or ``""`` -> ``()``."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for raw in items:
        m = raw.strip().lower()
        if m in ("", "none"):
            continue
        if m == "vi":
            continue
        if m not in METHODS:
            raise UserError(f"--compare: unknown method {raw.strip()!r}; expected a comma-separated "
                            f"list of {', '.join(METHODS)} (or none)")
        if m not in out:
            out.append(m)
    return tuple(out)


def foreign_entries(names: list[str], known: Container[str], command: str) -> str | None:
    """Why an existing ``OUT/<name>/`` holding ``names`` must not be replaced by ``command``,
    which writes only ``known`` (None: it may). Hidden ``.stepper.*`` entries are the lock and
    leftovers of older vigen versions."""
    unknown = [n for n in names if n not in known and not n.startswith(".stepper.")]
    if not unknown:
        return None
    more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
    return (f"holds {', '.join(unknown[:3])}{more}, which {command} does not write; expected a folder "
            f"written by {command}, or nothing (give another -o)")


def _fresh_stepper(files: dict[str, bytes] | None, spec: Spec) -> bool:
    """Whether ``files`` (a stepper folder's contents) is the stepper of ``spec``: its
    ``spec.yaml`` is the normalized spec, its ``manifest.json`` was written by the same
    versions of vigen, sympy and casadi and lists exactly the other files, with their sha256."""
    import hashlib
    import json

    from ._version import tool_versions
    from .spec import normalized_yaml

    if files is None or files.get("spec.yaml") != normalized_yaml(spec).encode():
        return False
    try:
        manifest = json.loads(files["manifest.json"])
        listed = manifest["files"]
        return (manifest["tools"] == tool_versions() and set(listed) | {"manifest.json"} == set(files)
                and all(hashlib.sha256(files[n]).hexdigest() == h for n, h in listed.items()))
    except (KeyError, ValueError, TypeError, AttributeError):
        return False
