"""The ``vigen`` program's entry point ([project.scripts]): the command line is imported here,
inside the interrupt handling, so a Ctrl-C while it starts is one line and exit status 130."""

from __future__ import annotations

import sys


def entry() -> None:
    """Import :mod:`vigen.cli` and run it (:func:`vigen.cli.entry`)."""
    try:
        from .cli import entry as run
    except KeyboardInterrupt:
        sys.stderr.write("vigen: interrupted; nothing was changed\n")
        sys.exit(130)
    run()
