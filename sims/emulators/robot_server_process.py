"""``errloop robot-server`` in a process of its own, as on the robot PC: for tests,
benchmarks and rehearsals that need a real server they can stall, kill or flood.

:func:`robot_server_process` starts it on a free loopback port and yields the process and
the port (its log goes to ``robot-server.log`` beside the key file); :func:`closing_counts`
stops it and parses its closing line (commands executed,
watchdog stops, datagrams accepted and rejected by reason).
"""

from __future__ import annotations

import contextlib
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ServerCounts", "closing_counts", "robot_server_process"]

_LISTENING = "robot server listening on 127.0.0.1:"
_CLOSING = re.compile(r"executed (\d+) commands; watchdog stops (\d+); accepted: (.*); "
                      r"rejected: (.*)")


@dataclass(frozen=True)
class ServerCounts:
    executed: int
    watchdog_stops: int
    accepted: dict[str, int]
    rejected: dict[str, int]


@contextlib.contextmanager
def robot_server_process(key_file: Path, *args: str,
                         timeout: float = 30.0) -> Iterator[tuple[subprocess.Popen, int]]:
    """A kinematic robot server on ``127.0.0.1:0`` with the key in ``key_file``."""
    log_path = key_file.with_name("robot-server.log")
    with log_path.open("w") as log:  # a file, not a pipe nobody drains: logging never blocks
        proc = subprocess.Popen(
            [sys.executable, "-m", "errloop.cli", "robot-server", "--bind", "127.0.0.1:0",
             "--key-file", str(key_file), "--kinematic", *args],
            stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout is not None else ""
        if not line.startswith(_LISTENING):
            raise RuntimeError(f"robot server did not start: {line!r}")
        yield proc, int(line.split()[4].rsplit(":", 1)[1])
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=timeout)


def closing_counts(proc: subprocess.Popen, timeout: float = 30.0) -> ServerCounts:
    """Stop the server (SIGTERM) and read what it did from its closing line."""
    proc.terminate()
    out, _ = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"robot server exited with {proc.returncode} (see robot-server.log)")
    match = _CLOSING.search(out)
    if match is None:
        raise RuntimeError(f"no closing line from the robot server: {out!r}")

    def counts(text: str) -> dict[str, int]:
        return {k: int(v) for k, v in (part.rsplit(" ", 1) for part in text.split(", ")
                                       if part != "none")}

    return ServerCounts(int(match.group(1)), int(match.group(2)), counts(match.group(3)),
                        counts(match.group(4)))
