"""Expected failures -> one line on stderr and an exit code (the CLI's only such mapping).

An expected failure is one the user can act on: a bad config or URL (exit 2), a device that
is unreachable or refuses, a bad model or recording, a file in the way, an unwritable
output, an abort or end of input at the operator prompt (exit 1), Ctrl-C (exit 130).
Anything else is a bug and keeps its traceback. A failure inside a background task
(:class:`~errloop.core.runtime.clock.TaskFailed`) is described by its cause.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Failure", "describe"]


@dataclass(frozen=True)
class Failure:
    lines: tuple[str, ...]
    code: int


def _os_error(exc: OSError) -> str:
    if exc.filename is None:
        return str(exc)
    where = str(exc.filename)
    if exc.filename2 is not None:
        where += f" -> {exc.filename2}"
    return f"{where}: {exc.strerror or exc}"


def describe(exc: BaseException) -> Failure | None:
    """The message and exit code of an expected failure; None for anything else."""
    from errloop.cli.main import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, CliError
    from errloop.core.decoding.model import MontageMismatchError
    from errloop.core.decoding.model_io import ModelFileError
    from errloop.core.recording.datasets import DatasetError
    from errloop.core.recording.xdf import XdfError
    from errloop.core.robot.task_space import TaskSpaceError
    from errloop.core.runtime.clock import TaskFailed
    from errloop.core.runtime.config import ConfigError
    from errloop.devices.base import DeviceError
    from errloop.devices.url import DeviceURLError
    from errloop.protocol.control import SessionAborted

    if isinstance(exc, TaskFailed) and exc.__cause__ is not None:
        return describe(exc.__cause__)
    if isinstance(exc, KeyboardInterrupt):
        return Failure(("interrupted",), EXIT_INTERRUPTED)
    if isinstance(exc, CliError):
        return Failure((str(exc),), exc.code)
    if isinstance(exc, ConfigError):
        if len(exc.problems) == 1:
            return Failure((f"invalid config: {exc.problems[0]}",), EXIT_USAGE)
        return Failure(("invalid config:", *(f"  {p}" for p in exc.problems)), EXIT_USAGE)
    if isinstance(exc, DeviceURLError | DatasetError | TaskSpaceError):
        return Failure((str(exc),), EXIT_USAGE)
    if isinstance(exc, EOFError):
        return Failure(("end of input at the prompt (stdin closed)",), EXIT_FAILURE)
    if isinstance(exc, DeviceError | XdfError | ModelFileError | MontageMismatchError
                  | SessionAborted):
        return Failure((str(exc),), EXIT_FAILURE)
    if isinstance(exc, OSError):
        return Failure((_os_error(exc),), EXIT_FAILURE)
    return None
