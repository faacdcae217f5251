"""vigen: a symbolic generator of forced variational integrators for multi-agent systems.

``vigen.load(folder, backend="python" | "c")`` returns a generated stepper.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .runtime import load  # noqa: E402

__all__ = ["__version__", "load"]
