"""The project's error tree: one root, one branch per kind of failure the user acts on.

Every exception errloop raises derives from :class:`ErrloopError`, through one branch:

- :class:`DeviceError`: a device failed, refused, or sent what its protocol forbids;
- :class:`ConfigError`: a config file, device URL or setting that cannot be used;
- :class:`ModelFileError`: a file that is not a readable ErrP model;
- :class:`RecordingError`: a recording that cannot be read, written or exported;
- :class:`SessionError`: the experiment protocol cannot go on (abort, resume, transition).

The branches keep their builtin bases (a config problem is a ``ValueError``, a device
failure a ``RuntimeError``) so code that catches the builtin still works. The CLI maps a
branch to an exit code (:mod:`errloop.cli.failures`). The specific classes live next to
the code that raises them and subclass a branch; one shared by several layers
(:class:`MontageMismatchError`) lives here.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "ConfigError",
    "DeviceError",
    "ErrloopError",
    "ModelFileError",
    "MontageMismatchError",
    "RecordingError",
    "SessionError",
]


class ErrloopError(Exception):
    """The root of every errloop exception."""


class DeviceError(ErrloopError, RuntimeError):
    """A device failed in a way the caller should hear about."""


class ConfigError(ErrloopError, ValueError):
    """One or more problems in what the user configured; ``problems`` lists them one per line."""

    def __init__(self, problems: str | Sequence[str]) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


class ModelFileError(ErrloopError, ValueError):
    """The file is not a readable errloop ErrP model; the message says why."""


class RecordingError(ErrloopError):
    """A recording (or external data set) cannot be read, written or exported as asked."""


class SessionError(ErrloopError, RuntimeError):
    """The experiment protocol cannot go on as asked (aborted, not resumable, bad trigger)."""


class MontageMismatchError(DeviceError, ValueError):
    """The EEG stream's channels, units or rate differ from the montage or model expected."""
