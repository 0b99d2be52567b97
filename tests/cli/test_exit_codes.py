"""The CLI maps each error branch to its exit code, and says so in --help."""

from __future__ import annotations

import subprocess
import sys

import pytest

from errloop.cli.failures import EXIT_CODES, describe
from errloop.cli.main import EXIT_FAILURE, EXIT_USAGE
from errloop.core.decoding.model_io import ModelFileError
from errloop.core.recording.xdf import XdfError
from errloop.core.robot.task_space import TaskSpaceError
from errloop.core.runtime.clock import DeadlockError, TaskFailed
from errloop.core.runtime.config import ConfigError
from errloop.core.runtime.errors import MontageMismatchError, SessionError
from errloop.devices.base import DeviceClosedError
from errloop.devices.cuffs.cuff_protocol import ProtocolError
from errloop.devices.url import DeviceURLError
from errloop.protocol.control import SessionAborted


@pytest.mark.parametrize(("exc", "code"), [
    (DeviceURLError("device URL 'x': no scheme"), EXIT_USAGE),
    (TaskSpaceError("cell (9, 9): out of reach"), EXIT_USAGE),
    (DeviceClosedError("cuffs: not open"), EXIT_FAILURE),
    (ProtocolError("bad CRC"), EXIT_FAILURE),
    (MontageMismatchError("stream has 8 channels, the model 16"), EXIT_FAILURE),
    (ModelFileError("m.npz: not a model"), EXIT_FAILURE),
    (XdfError("damaged at byte 12"), EXIT_FAILURE),
    (SessionAborted("operator aborted"), EXIT_FAILURE),
    (SessionError("cannot go on"), EXIT_FAILURE),
], ids=lambda v: type(v).__name__ if isinstance(v, BaseException) else str(v))
def test_each_branch_is_one_line_with_its_exit_code(exc, code):
    failure = describe(exc)
    assert failure is not None and failure.code == code and failure.lines == (str(exc),)


def test_a_config_files_problems_are_listed():
    assert describe(ConfigError(["a", "b"])).lines == ("invalid config:", "  a", "  b")
    assert describe(ConfigError(["a"])).lines == ("invalid config: a",)


def test_a_background_failure_is_described_by_its_cause():
    wrapped = TaskFailed("reader")
    wrapped.__cause__ = DeviceClosedError("amp: closed")
    assert describe(wrapped).lines == ("amp: closed",)


def test_a_bug_keeps_its_traceback():
    assert describe(DeadlockError("all wait")) is None
    assert describe(KeyError("x")) is None


def test_help_shows_the_exit_code_of_every_branch():
    out = subprocess.run([sys.executable, "-m", "errloop.cli", "--help"], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    for branch, code, _ in EXIT_CODES:
        assert any(line.split()[:2] == [str(code), f"{branch.__name__}:"]
                   for line in out.splitlines()), branch
