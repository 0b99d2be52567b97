"""Test-wide set-up: LSL stays on loopback (the project's own config) before any LSL call;
tests marked ``system_packages("NAME", ...)`` skip (or fail, in CI) while a package is missing.

A few tests drive a simulated controller's real-time loop (500 Hz RTDE, a 250 ms robot
watchdog) on the wall clock, in the test process, against a client in another; a long pause of
the test process (a full garbage collection of a large heap, a busy machine) makes them miss
cycles. They are marked ``flaky(reruns=2)`` (pytest-rerunfailures): a failure is re-run and
still reported (``-raR`` lists the reruns); one that fails three times fails the suite.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest
import system_packages

ROOT = Path(__file__).resolve().parent.parent
os.environ["LSLAPICFG"] = str(ROOT / "configs" / "lsl_api.cfg")
os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "system_packages(*names): needs these Debian packages "
        "(tests/system-packages.txt); skipped while one is missing")


@functools.cache
def _missing() -> frozenset[str]:
    return frozenset(system_packages.missing(system_packages.required()) or ())


def pytest_runtest_setup(item: pytest.Item) -> None:
    needed = [n for mark in item.iter_markers("system_packages") for n in mark.args]
    unknown = set(needed) - set(system_packages.required())
    if unknown:
        pytest.fail(f"{sorted(unknown)} not in tests/system-packages.txt")
    absent = [n for n in needed if n in _missing()]
    if absent:
        reason = system_packages.skip_reason(absent)
        if os.environ.get(system_packages.REQUIRE_ENV):
            pytest.fail(reason)
        pytest.skip(reason)
