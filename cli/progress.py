"""The one progress mechanism of every long command (run, study, calibrate, ...).

On a terminal it is one live line, rewritten in place at most every ``min_interval`` s. When
stderr is not a terminal (a log file, a batch job) it writes a plain line every ``every_s``
seconds and a last one at the end, never a ``\\r``. With ``--quiet`` it writes nothing.
Commands build it with :meth:`Progress.for_args` and give it a text per update; the ETA is
computed here, from the done/total counts.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """Reports ``done`` of ``total`` with a text, a rate-based ETA and the elapsed time."""

    def __init__(self, label: str, stream: TextIO | None = None, *, quiet: bool = False,
                 live: bool | None = None, min_interval: float = 0.1, every_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.label, self.quiet, self._clock = label, quiet, clock
        self.stream = stream if stream is not None else sys.stderr
        self.live = self._isatty() if live is None else live
        self.interval = min_interval if self.live else every_s
        self._start = clock()
        self._origin: dict[str, tuple[float, int]] = {}
        self._last_write = -float("inf")
        self._pending: str | None = None
        self._width = 0
        self.text = ""

    @classmethod
    def for_args(cls, label: str, args: argparse.Namespace, **kwargs) -> Progress:
        """The reporter of a command: quiet with ``--quiet``."""
        return cls(label, quiet=bool(getattr(args, "quiet", False)), **kwargs)

    def _isatty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def update(self, done: int, total: int, text: str = "", *, group: str = "") -> None:
        """``done`` of ``total``; ``group`` restarts the rate (a new phase of other speed)."""
        now = self._clock()
        start_t, start_n = self._origin.setdefault(group, (now, done - 1))
        rate = (done - start_n) / max(now - start_t, 1e-9)
        eta = (total - done) / rate if rate > 0 and total else float("nan")
        body = f"{text}  " if text else ""
        self.text = (f"{self.label}: {body}{done}/{total}  "
                     f"{now - self._start:.0f} s, ETA {eta:.0f} s")
        if now - self._last_write >= self.interval or done >= total:
            self._write(self.text)
            self._last_write = now
        else:
            self._pending = self.text

    def callback(self, text: str = "") -> Callable[[int, int], None]:
        """``update`` as a plain ``(done, total)`` callback for library code."""
        return lambda done, total: self.update(done, total, text)

    def close(self) -> None:
        """End the live line; in plain mode write the last state if it was not written."""
        if self.quiet:
            return
        if self.live:
            if self._width:
                self.stream.write("\n")
        elif self._pending is not None:
            self.stream.write(self._pending + "\n")
        self._pending = None
        self._width = 0
        self.stream.flush()

    def _write(self, text: str) -> None:
        self._pending = None
        if self.quiet:
            return
        if self.live:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = max(self._width, len(text))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
