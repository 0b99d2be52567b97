"""A bounded ring buffer of timestamped multichannel samples.

Used wherever the live stream is held for a few seconds (amplifier drivers, the online
decoder, the GUI): old samples fall out at a fixed capacity instead of piling up, and
windows are looked up by timestamp.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["SampleRingBuffer"]


class SampleRingBuffer:
    """Keeps the newest ``capacity`` samples of ``n_channels`` with their timestamps."""

    def __init__(self, capacity: int, n_channels: int, dtype: type = np.float64) -> None:
        if capacity < 1 or n_channels < 1:
            raise ValueError("capacity and n_channels must be >= 1")
        self.capacity = capacity
        self.n_channels = n_channels
        self._data = np.zeros((capacity, n_channels), dtype=dtype)
        self._t = np.full(capacity, np.nan)
        self._written = 0  # samples ever appended
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return min(self._written, self.capacity)

    @property
    def total_written(self) -> int:
        return self._written

    def append(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        data = np.asarray(data)
        timestamps = np.asarray(timestamps, dtype=float)
        if data.ndim != 2 or data.shape[1] != self.n_channels:
            raise ValueError(f"expected (n, {self.n_channels}) samples, got {data.shape}")
        if len(data) != len(timestamps):
            raise ValueError(f"{len(data)} samples but {len(timestamps)} timestamps")
        n_in = len(data)
        if n_in > self.capacity:
            data, timestamps = data[-self.capacity :], timestamps[-self.capacity :]
        with self._lock:
            n = len(data)
            start = (self._written + n_in - n) % self.capacity
            first = min(n, self.capacity - start)
            self._data[start : start + first] = data[:first]
            self._t[start : start + first] = timestamps[:first]
            self._data[: n - first] = data[first:]
            self._t[: n - first] = timestamps[first:]
            # the ring position follows every sample handed in, kept or not
            self._written += n_in

    def latest(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The newest ``min(n, len)`` samples, oldest first."""
        with self._lock:
            n = min(n, len(self))
            idx = (self._written - n + np.arange(n)) % self.capacity
            return self._data[idx].copy(), self._t[idx].copy()

    def since(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Every buffered sample with timestamp >= ``t``, oldest first."""
        data, stamps = self.latest(len(self))
        keep = stamps >= t
        return data[keep], stamps[keep]

    def last_timestamp(self) -> float | None:
        if self._written == 0:
            return None
        return float(self._t[(self._written - 1) % self.capacity])
