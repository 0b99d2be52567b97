"""One error root: every exception errloop defines is an ErrloopError of one branch."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import errloop
from errloop.core.runtime.errors import (
    ConfigError,
    DeviceError,
    ErrloopError,
    ModelFileError,
    MontageMismatchError,
    RecordingError,
    SessionError,
)

ROOT = Path(errloop.__file__).resolve().parent.parent
BRANCHES = (ConfigError, DeviceError, ModelFileError, RecordingError, SessionError)


def _project_exceptions() -> list[type[BaseException]]:
    """Every exception class defined at the top level of a package module."""
    found = []
    for folder in ("core", "devices", "protocol", "sims", "ui", "cli"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__main__":
                continue
            dotted = ".".join(("errloop", *parts)).removesuffix(".__init__")
            module = importlib.import_module(dotted)
            for node in ast.parse(path.read_text(encoding="utf-8")).body:
                cls = getattr(module, node.name, None) if isinstance(node, ast.ClassDef) else None
                if isinstance(cls, type) and issubclass(cls, BaseException):
                    found.append(cls)
    return found


PROJECT_EXCEPTIONS = _project_exceptions()
#: Exceptions rooted directly at ErrloopError: failures of the machinery itself (a bug, a
#: background task's failure wrapping its cause, the CLI's own message carrier).
ROOT_ONLY = {"ErrloopError", "DeadlockError", "TaskFailed", "CliError"}


def test_the_scan_finds_the_project_exceptions():
    names = {cls.__name__ for cls in PROJECT_EXCEPTIONS}
    assert {"DeviceClosedError", "ResumeError", "XdfError", "DeviceURLError"} <= names
    assert len(PROJECT_EXCEPTIONS) > 25


@pytest.mark.parametrize("cls", PROJECT_EXCEPTIONS, ids=lambda c: f"{c.__module__}.{c.__name__}")
def test_every_project_exception_has_the_one_root_and_one_branch(cls):
    if cls.__name__.startswith("_"):  # the URScript interpreter's control flow, not errors
        assert cls.__module__.endswith("urscript.interpreter")
        return
    assert issubclass(cls, ErrloopError)
    branches = [b for b in BRANCHES if issubclass(cls, b)]
    assert len(branches) == (0 if cls.__name__ in ROOT_ONLY else 1), branches


def test_one_montage_mismatch_for_the_amplifier_and_the_model():
    classes = [c for c in PROJECT_EXCEPTIONS if "montage" in c.__name__.lower()]
    assert classes == [MontageMismatchError]
    from errloop.core.decoding import model
    from errloop.devices.amplifiers import lsl_amplifier

    assert model.MontageMismatchError is MontageMismatchError
    assert not hasattr(lsl_amplifier, "MontageMismatch")


@pytest.mark.parametrize(("dotted", "builtin"), [
    ("errloop.core.runtime.config.ConfigError", ValueError),
    ("errloop.devices.url.DeviceURLError", ValueError),
    ("errloop.core.robot.task_space.TaskSpaceError", ValueError),
    ("errloop.devices.base.DeviceError", RuntimeError),
    ("errloop.devices.ur.ur5_rtde.CommandRejected", ValueError),
    ("errloop.core.decoding.model_io.ModelFileError", ValueError),
    ("errloop.core.recording.xdf.XdfError", RuntimeError),
    ("errloop.core.recording.datasets.DatasetError", ValueError),
    ("errloop.protocol.control.SessionAborted", RuntimeError),
    ("errloop.sims.arm.ur5_model.MenagerieError", FileNotFoundError),
    ("errloop.core.runtime.errors.MontageMismatchError", ValueError),
])
def test_builtin_bases_callers_catch_are_kept(dotted, builtin):
    module, name = dotted.rsplit(".", 1)
    assert issubclass(getattr(importlib.import_module(module), name), builtin)


@pytest.mark.parametrize("problems", ["one problem", ["first", "second"]])
def test_a_config_error_lists_its_problems(problems):
    exc = ConfigError(problems)
    expected = [problems] if isinstance(problems, str) else problems
    assert exc.problems == expected and str(exc) == "\n".join(expected)
