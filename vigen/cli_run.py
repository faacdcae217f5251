"""How every ``vigen`` command runs: exit status and messages, shared by the command modules.

Exit status: 0 on success, 2 on bad input (a spec, a usage error: one message, no
traceback), 1 on any other failure, 130 on an interrupt. ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import signal
import sys
import traceback
from collections.abc import Callable
from functools import wraps
from typing import Any, TypeVar

import click

from .errors import Interrupted, SpecError, SpecErrors, UserError, VigenError

F = TypeVar("F", bound=Callable[..., Any])


STANDALONE = False
"""Set by the ``vigen`` program itself (:func:`vigen.cli.entry`), not when a caller runs a
command in its own process (click's test runner): only then is the process about to end."""


def _settled() -> None:
    """The command's outcome is decided: a Ctrl-C from now on changes nothing, so in the
    ``vigen`` program it must not turn a finished run into a traceback from interpreter
    shutdown (or a wrong "nothing was changed")."""
    if STANDALONE:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run(debug: bool, fn: Callable[[], int | None]) -> None:
    try:
        code = fn() or 0
        _settled()
    except UserError as exc:
        _settled()
        if debug:
            traceback.print_exc()
        # Spec errors already start with FILE:LINE; other input errors get a prefix.
        click.echo(str(exc) if isinstance(exc, (SpecError, SpecErrors)) else f"vigen: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt as exc:
        _settled()
        said = str(exc) if isinstance(exc, Interrupted) else ""
        click.echo(f"vigen: {said or 'interrupted; nothing was changed'}", err=True)
        sys.exit(130)
    except VigenError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"vigen: {exc}", err=True)
        sys.exit(1)
    except Exception as exc:  # an internal failure: still one line unless --debug
        if debug:
            traceback.print_exc()
        click.echo(f"vigen: internal error: {type(exc).__name__}: {exc} (run with --debug for details)",
                   err=True)
        sys.exit(1)
    sys.exit(code)


def guarded(fn: F) -> F:
    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        debug = bool(click.get_current_context().find_root().params.get("debug"))
        _run(debug, lambda: fn(*args, **kwargs))

    return wrapper  # type: ignore[return-value]
