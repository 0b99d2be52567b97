"""A bounded hand-over of frames from a camera's grabber thread to its reader.

The grabber never blocks: when the reader is slower, the oldest frame goes and is counted
(``dropped``), so the video stays live. A grabber failure or the end of a stream is
stored and raised to the reader, never swallowed.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable

from errloop.devices.base import DeviceError, Frame

__all__ = ["FrameQueue", "start_grabber", "stop_grabber"]


class FrameQueue:
    def __init__(self, name: str, maxlen: int = 4) -> None:
        if maxlen < 1:
            raise ValueError("a frame queue holds at least one frame")
        self.name = name
        self._frames: deque[Frame] = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self._error: BaseException | None = None
        self._end: str | None = None
        self.dropped = 0
        self.delivered = 0

    def reset(self) -> None:
        with self._cond:
            self._frames.clear()
            self._error, self._end, self.dropped, self.delivered = None, None, 0, 0

    def put(self, frame: Frame) -> None:
        with self._cond:
            if len(self._frames) == self._frames.maxlen:
                self.dropped += 1
            self._frames.append(frame)
            self._cond.notify_all()

    def fail(self, error: BaseException) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def end(self, message: str) -> None:
        with self._cond:
            self._end = message
            self._cond.notify_all()

    def wait_first(self, timeout: float) -> None:
        """Block until a frame is there; raise for a failure, an empty stream or a timeout."""
        with self._cond:
            if not self._cond.wait_for(self._ready, timeout):
                raise DeviceError(f"{self.name}: no frame within {timeout} s")
            if not self._frames:
                self._raise()

    def _ready(self) -> bool:
        return bool(self._frames) or self._error is not None or self._end is not None

    def _raise(self) -> None:
        if self._error is not None:
            raise DeviceError(f"{self.name}: capture failed: {self._error}") from self._error
        raise DeviceError(f"{self.name}: {self._end}")

    def get(self, timeout: float) -> Frame:
        """The oldest undelivered frame; ``meta["dropped"]`` counts frames lost so far."""
        with self._cond:
            if not self._cond.wait_for(self._ready, timeout):
                raise TimeoutError(f"{self.name}: no frame within {timeout} s")
            if not self._frames:
                self._raise()
            frame = self._frames.popleft()
            self.delivered += 1
        return Frame(frame.image, frame.t, frame.index, {**frame.meta, "dropped": self.dropped})


def start_grabber(
    target: Callable[[], None], name: str, stop: threading.Event, queue: FrameQueue
) -> threading.Thread:
    """Start a camera's grabber thread on a fresh queue (``stop`` cleared)."""
    stop.clear()
    queue.reset()
    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    return thread


def stop_grabber(
    thread: threading.Thread | None, stop: threading.Event, timeout: float = 5.0
) -> None:
    """Ask the grabber to stop and join it; a thread that will not stop is an error."""
    stop.set()
    if thread is None:
        return
    thread.join(timeout)
    if thread.is_alive():
        raise DeviceError(f"{thread.name} did not stop within {timeout} s")
