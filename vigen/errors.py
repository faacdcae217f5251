"""Exception types shared by every stage of vigen.

Errors that come from the user's input (a spec, a command line) derive from
:class:`UserError` and turn into exit status 2 with one line of text; everything
else is an internal failure (exit status 1).
"""

from __future__ import annotations


class VigenError(Exception):
    """Base class of every error vigen raises on purpose."""


class UserError(VigenError):
    """Bad input from the user: exit status 2, one clear message, no traceback."""


class SpecError(UserError):
    """A problem in a spec file, located by file, line and field path.

    The message reads ``FILE:LINE: field.path: problem; expected ...``.
    """

    def __init__(self, file: str, line: int | None, path: str, problem: str) -> None:
        self.file = file
        self.line = line
        self.path = path
        self.problem = problem
        where = f"{file}:{line}" if line is not None else file
        field = f" {path}:" if path else ""
        super().__init__(f"{where}:{field} {problem}")


class SpecErrors(UserError):
    """Several spec problems found in one pass; each one is a :class:`SpecError`."""

    def __init__(self, errors: list[SpecError]) -> None:
        self.errors = errors
        super().__init__("\n".join(str(e) for e in errors))


class ImplicitNotSupported(UserError):
    """The requested backend cannot produce a stepper for this scheme class."""


class StepFailure(VigenError):
    """A generated stepper met a non-finite state or a Newton solve that did not converge.

    ``step`` is the index k of the state q_k that could not be computed.
    """

    def __init__(self, message: str, step: int, iterations: int | None = None,
                 residual: float | None = None) -> None:
        self.step = step
        self.iterations = iterations
        self.residual = residual
        super().__init__(message)


class CheckFailure(VigenError):
    """``vigen check`` found a stale or wrong generated stepper."""


class CompilerNotFound(VigenError):
    """No C compiler could be found to build the C backend."""


class Interrupted(KeyboardInterrupt):
    """An interrupt after which something was kept: the message says what and how to go on
    (``vigen sweep`` keeps its finished chunks for ``--resume``). Exit status 130."""
