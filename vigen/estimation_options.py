"""The choices and defaults of ``vigen estimate`` (docs/estimation.md), apart from
:mod:`vigen.estimation` so that the command line can show them without importing numpy,
SciPy or SymPy (a Ctrl-C while the ``vigen`` program starts then stays one line)."""

from __future__ import annotations

MEASURES = ("positions", "relative", "distances")
"""What ``--measure`` accepts."""
FILTERS = ("centralized", "decentralized")
"""What ``--filter`` accepts: the VI and RK4 filters, or those and the decentralized VI filter."""
OUTPUT_FILES = frozenset({"stepper", "estimate.npz", "estimate.json", "errors.png"})
"""What ``OUT/<name>/`` holds after ``vigen estimate`` (``stepper/`` is a folder)."""
DEFAULT_NOISE = 0.1
DEFAULT_PROCESS_NOISE = 1.0
DEFAULT_Q0_SIGMA = 0.5
DEFAULT_V0_SIGMA = 0.5
DEFAULT_UNSEEN_NOISE = 10.0
"""sigma_u of the decentralized filter: the acceleration noise of one interaction an agent cannot see."""
