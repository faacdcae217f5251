"""vigen: a symbolic generator of forced variational integrators for multi-agent systems.

``vigen.load(folder, backend="python" | "c")`` returns a generated stepper;
``vigen.sweep(spec, out, ...)`` runs a region-of-attraction sweep (:mod:`vigen.sweeper`).
"""

from __future__ import annotations

__version__ = "0.1.0"

from .runtime import load  # noqa: E402



def sweep(spec, out=None, **options):  # type: ignore[no-untyped-def]
    """Run a sweep of ``spec``: :func:`vigen.sweeper.sweep` (same arguments, same result)."""
    from .sweeper import sweep as run

    return run(spec, out, **options)


__all__ = ["__version__", "load", "sweep"]
