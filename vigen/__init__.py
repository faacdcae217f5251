"""vigen: a symbolic generator of forced variational integrators for multi-agent systems.

``vigen.load(folder, backend="python" | "c")`` returns a generated stepper;
``vigen.sweep(spec, out, ...)`` runs a region-of-attraction sweep (:mod:`vigen.sweeper`).
"""

from __future__ import annotations

from typing import Any

from ._version import __version__
from .runtime import load


def sweep(spec: Any, out: Any = None, **options: Any) -> Any:
    """Run a sweep of ``spec``: :func:`vigen.sweeper.sweep` (same arguments, same result).

    Imported on first use: ``import vigen`` stays as light as it was.
    """
    from .sweeper import sweep as run

    return run(spec, out, **options)


__all__ = ["__version__", "load", "sweep"]
