"""Expected failures -> one line on stderr and an exit code (the CLI's only such mapping).

An expected failure is one the user can act on: an
:class:`~errloop.core.runtime.errors.ErrloopError` of a branch in :data:`EXIT_CODES`, a file
in the way or an unwritable output (``OSError``), end of input at the operator prompt, Ctrl-C.
Anything else is a bug and keeps its traceback. A failure inside a background task
(:class:`~errloop.core.runtime.clock.TaskFailed`) is described by its cause.
"""

from __future__ import annotations

from dataclasses import dataclass

from errloop.cli.main import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, CliError
from errloop.core.runtime.errors import (
    ConfigError,
    DeviceError,
    ErrloopError,
    ModelFileError,
    RecordingError,
    SessionError,
)

__all__ = ["EXIT_CODES", "Failure", "describe", "exit_code_table"]

#: Error branch -> exit code; the first branch a failure belongs to decides.
EXIT_CODES: tuple[tuple[type[ErrloopError], int, str], ...] = (
    (ConfigError, EXIT_USAGE, "a config file, device URL or setting that cannot be used"),
    (DeviceError, EXIT_FAILURE, "a device unreachable, refusing, or breaking its protocol"),
    (ModelFileError, EXIT_FAILURE, "a file that is not a readable ErrP model"),
    (RecordingError, EXIT_FAILURE, "a recording that cannot be read, written or exported"),
    (SessionError, EXIT_FAILURE, "the session aborted or cannot go on"),
)


@dataclass(frozen=True)
class Failure:
    lines: tuple[str, ...]
    code: int


def exit_code_table() -> str:
    """The exit codes as ``--help`` shows them."""
    rows = [(EXIT_OK, "success")]
    rows += [(code, f"{branch.__name__}: {what}") for branch, code, what in EXIT_CODES]
    rows += [(EXIT_FAILURE, "a file in the way, an unwritable output; end of input"),
             (EXIT_USAGE, "bad command-line usage"),
             (EXIT_INTERRUPTED, "Ctrl-C (128 + its number for another signal)")]
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {what}" for code, what in rows)


def _os_error(exc: OSError) -> str:
    if exc.filename is None:
        return str(exc)
    where = str(exc.filename)
    if exc.filename2 is not None:
        where += f" -> {exc.filename2}"
    return f"{where}: {exc.strerror or exc}"


def _branch_code(exc: ErrloopError) -> int | None:
    return next((code for branch, code, _ in EXIT_CODES if isinstance(exc, branch)), None)


def describe(exc: BaseException) -> Failure | None:
    """The message and exit code of an expected failure; None for anything else."""
    from errloop.core.runtime.clock import TaskFailed

    if isinstance(exc, TaskFailed) and exc.__cause__ is not None:
        return describe(exc.__cause__)
    if isinstance(exc, KeyboardInterrupt):
        return Failure(("interrupted",), EXIT_INTERRUPTED)
    if isinstance(exc, CliError):
        return Failure((str(exc),), exc.code)
    if type(exc) is ConfigError:  # the problems of a config file, one per line
        if len(exc.problems) == 1:
            return Failure((f"invalid config: {exc.problems[0]}",), EXIT_USAGE)
        return Failure(("invalid config:", *(f"  {p}" for p in exc.problems)), EXIT_USAGE)
    if isinstance(exc, ErrloopError) and (code := _branch_code(exc)) is not None:
        return Failure((str(exc),), code)
    if isinstance(exc, EOFError):
        return Failure(("end of input at the prompt (stdin closed)",), EXIT_FAILURE)
    if isinstance(exc, OSError):
        return Failure((_os_error(exc),), EXIT_FAILURE)
    return None
