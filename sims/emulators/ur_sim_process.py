"""``errloop ur-sim`` (the simulated UR controller) in a process of its own, as the robot's
controller box is: for rehearsals and tests that stall it (SIGSTOP) or kill it while a
driver talks to it, without the driver's own process feeling the freeze.

:func:`ur_sim_process` starts it on free loopback ports and yields a :class:`URSimProcess`
(the process, its RTDE and dashboard ports); it is ended (resumed first if stalled) on exit.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["URSimProcess", "ur_sim_process"]

_INTERFACES = ("dashboard", "primary", "secondary", "realtime")


@dataclass(frozen=True)
class URSimProcess:
    process: subprocess.Popen
    host: str
    rtde_port: int
    dashboard_port: int


def _first_line(proc: subprocess.Popen, timeout: float) -> str:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise RuntimeError(f"the simulated UR controller did not start within {timeout:g} s")
    return proc.stdout.readline()


def _end(proc: subprocess.Popen, timeout: float) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGCONT)  # a stalled process cannot end
        proc.terminate()
    try:
        proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=timeout)


@contextlib.contextmanager
def ur_sim_process(*args: str, host: str = "127.0.0.1",
                   timeout: float = 60.0) -> Iterator[URSimProcess]:
    """A controller on ``host`` (any free ports); ``timeout`` covers MuJoCo's import."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "errloop.cli", "ur-sim", "--host", host, "--port", "0",
         *(arg for name in _INTERFACES for arg in (f"--{name}-port", "0")), *args],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = _first_line(proc, timeout)
        if not line.startswith("RTDE on "):
            raise RuntimeError(f"the simulated UR controller did not start: {line!r}")
        rtde, dashboard = (int(part.split(" on ")[1].rsplit(":", 1)[1])
                           for part in line.split(", ")[:2])
        yield URSimProcess(proc, host, rtde, dashboard)
    finally:
        _end(proc, 10.0)
