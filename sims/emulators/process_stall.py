"""A controller process frozen and let go again (SIGSTOP, then SIGCONT): what a hung robot
PC or controller box does to the driver talking to it, for rehearsals and tests."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

__all__ = ["stall_for", "stopped"]


@contextlib.contextmanager
def stopped(pid: int) -> Iterator[None]:
    """The process is stopped inside the block and continued however the block ends."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)


def stall_for(pid: int, length_s: float, after_s: float = 0.0) -> threading.Thread:
    """Stop the process for ``length_s`` of wall time, ``after_s`` from now (with no delay
    it is stopped before this returns); the rest runs on a thread of its own: join it to
    know the process runs again. Nothing is awaited but time: the delay and the length are
    the fault."""
    stop_now = after_s <= 0
    if stop_now:
        os.kill(pid, signal.SIGSTOP)

    def run() -> None:
        hold = threading.Event()
        if not stop_now:
            hold.wait(after_s)
            os.kill(pid, signal.SIGSTOP)
        try:
            hold.wait(length_s)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)

    thread = threading.Thread(target=run, name=f"stall-{pid}", daemon=True)
    thread.start()
    return thread
