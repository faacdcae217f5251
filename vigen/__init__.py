"""vigen: a symbolic generator of forced variational integrators for multi-agent systems.

``vigen.load(folder, backend="python" | "c")`` returns a generated stepper (``vigen.load_rigid``
one of rigid agents);
``vigen.sweep(spec, out, ...)`` runs a region-of-attraction sweep (:mod:`vigen.sweeper`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ._version import __version__

if TYPE_CHECKING:
    from .runtime import load, load_rigid


def __getattr__(name: str) -> Any:
    """``vigen.load`` on first use: ``import vigen`` (and so the ``vigen`` program, before it can
    catch a Ctrl-C) loads no numpy, SymPy or CasADi."""
    if name == "load":
        from .runtime import load

        return load
    if name == "load_rigid":
        from .runtime import load_rigid

        return load_rigid
    raise AttributeError(f"module 'vigen' has no attribute {name!r}")


def sweep(spec: Any, out: Any = None, **options: Any) -> Any:
    """Run a sweep of ``spec``: :func:`vigen.sweeper.sweep` (same arguments, same result).

    Imported on first use: ``import vigen`` stays as light as it was.
    """
    from .sweeper import sweep as run

    return run(spec, out, **options)


__all__ = ["__version__", "load", "load_rigid", "sweep"]
