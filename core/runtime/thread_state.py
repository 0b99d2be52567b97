"""Whether another thread of this process is making progress, and where it is.

A virtual clock stops when the participant holding its baton waits on something outside
the clock (an OS lock, a queue, a socket): time only moves when that participant gives the
baton back, and nothing on the clock can wake it. The clock's stall watch
(:class:`~errloop.core.runtime.clock.VirtualClock`) tells such a thread from one that
computes for a long time by the thread's own CPU time, which only a blocked thread does not
spend (POSIX thread CPU clocks; where there are none, nothing is reported).
"""

from __future__ import annotations

import sys
import time
import traceback
from pathlib import Path

__all__ = ["cpu_time", "where"]


def cpu_time(ident: int) -> float | None:
    """CPU seconds thread ``ident`` has used, None where that cannot be known (no thread
    CPU clocks on this platform, or the thread is gone)."""
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(ident))
    except (AttributeError, OSError, OverflowError):
        return None


def where(ident: int, depth: int = 4) -> str:
    """The innermost ``depth`` frames of thread ``ident``, innermost first, on one line."""
    frame = sys._current_frames().get(ident)
    if frame is None:
        return "(no Python frame)"
    stack = traceback.extract_stack(frame)[-depth:]
    return " <- ".join(f"{Path(f.filename).name}:{f.lineno} in {f.name}"
                       for f in reversed(stack))
