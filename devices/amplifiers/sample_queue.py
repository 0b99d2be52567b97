"""The hand-over of EEG samples from an amplifier driver's reader thread to ``read()``.

Bounded (a :class:`~errloop.core.decoding.buffer.SampleRingBuffer`): when the reader falls behind,
the oldest samples go, are counted (``lost_samples``) and the next chunk is marked as
following a gap. Gaps the driver found in the stream (a skipped sample counter, a
reconnect) are marked too, and a chunk never spans one, so ``SampleChunk.gap_before``
is exact. A failure of the reader thread is stored and raised by ``read()``. ``read()``
waits on the session clock, so the hand-over works in virtual time as on the wall clock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.runtime.clock import Clock
from errloop.devices.base import DeviceError, SampleChunk
from errloop.devices.url import DeviceURL

__all__ = ["SampleQueue", "stream_params"]


def stream_params(url: DeviceURL, stall_default: float) -> tuple[float, float]:
    """A streaming amplifier URL's ``stall_s`` (silence reported as a lost stream) and
    ``buffer_s`` (this queue's length), checked."""
    stall = url.param("stall_s", float, stall_default)
    buffer_s = url.param("buffer_s", float, 30.0)
    if not 0.05 <= stall <= 10:
        raise url.error(f"parameter 'stall_s'={stall}: expected 0.05-10 s")
    if not 1 <= buffer_s <= 3600:
        raise url.error(f"parameter 'buffer_s'={buffer_s}: expected 1-3600 s")
    return stall, buffer_s


class SampleQueue:
    def __init__(self, name: str, capacity: int, n_channels: int, clock: Clock,
                 on_overflow: Callable[[int], None] | None = None, thread: str = "reader") -> None:
        self.name = name
        self.thread = thread  # what the producer thread is called in errors
        self._buffer = SampleRingBuffer(max(1, capacity), n_channels)
        self._clock = clock
        self._lock = threading.Lock()
        self._ready = clock.new_event()  # set when samples or a failure came
        self._gaps: list[int] = []  # absolute sample positions preceded by a gap
        self._read_total = 0
        self._error: BaseException | None = None
        self._on_overflow = on_overflow
        self.lost_samples = 0  # overwritten before they were read

    @property
    def n_channels(self) -> int:
        return self._buffer.n_channels

    @property
    def total_written(self) -> int:
        """Samples ever handed over."""
        return self._buffer.total_written

    def mark_gap(self) -> None:
        """Samples are missing before the next ones handed over (e.g. after a reconnect)."""
        with self._lock:
            self._gaps.append(self._buffer.total_written)

    def put(self, data: np.ndarray, timestamps: np.ndarray, gap_before: bool = False) -> None:
        """Hand over samples (reader thread); ``gap_before``: samples are missing before them."""
        if not len(timestamps):
            return
        with self._lock:
            if gap_before:
                self._gaps.append(self._buffer.total_written)
            self._buffer.append(data, timestamps)
            self._ready.set()

    @property
    def failed(self) -> bool:
        return self._error is not None

    def fail(self, error: BaseException) -> None:
        """The reader thread died: every later ``read()`` raises it."""
        with self._lock:
            self._error = error
            self._ready.set()

    def read(self, timeout: float) -> SampleChunk:
        """Samples since the last read, up to the next gap; waits up to ``timeout`` s."""
        deadline = self._clock.now() + max(0.0, timeout)
        while True:
            with self._lock:
                if self._error is not None:
                    raise DeviceError(f"{self.name}: the {self.thread} thread failed: "
                                      f"{self._error!r}") from self._error
                if self._buffer.total_written > self._read_total:
                    break
                self._ready.clear()
            remaining = deadline - self._clock.now()
            if remaining <= 0:
                return SampleChunk(np.empty((0, self.n_channels)), np.empty(0))
            self._clock.wait(self._ready, remaining)
        with self._lock:
            total = self._buffer.total_written
            new, gap, overflow = total - self._read_total, False, 0
            if new > self._buffer.capacity:  # the reader fell behind: the oldest are gone
                overflow = new - self._buffer.capacity
                self.lost_samples += overflow
                self._read_total = total - self._buffer.capacity
                new, gap = self._buffer.capacity, True
            self._gaps = [g for g in self._gaps if g >= self._read_total]
            if self._gaps and self._gaps[0] == self._read_total:
                gap = True
                self._gaps.pop(0)
            if self._gaps:
                new = min(new, self._gaps[0] - self._read_total)
            data, stamps = self._buffer.latest(total - self._read_total)
            self._read_total += new
        if overflow and self._on_overflow is not None:
            self._on_overflow(self.lost_samples)
        return SampleChunk(data=data[:new], timestamps=stamps[:new], gap_before=gap)
