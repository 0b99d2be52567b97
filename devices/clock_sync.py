"""Map a device's own clock onto the session clock from request/reply round trips.

Each round trip gives ``(sent, received)`` on the session clock and the device's
timestamp taken in between. Assuming the reply took as long as the request, the device's
clock read ``device_t`` at session time ``(sent + received) / 2``, with an error of at most
half the round trip. The estimate uses the round trip with the smallest delay among the
most recent ones (as NTP does): queueing delays only ever add, so the fastest exchange is
the most accurate, and keeping only recent ones follows a slowly drifting device clock.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from .cuff_protocol import unwrap_u32

__all__ = ["ClockSample", "DeviceClockMap"]


@dataclass(frozen=True)
class ClockSample:
    sent: float  # session time the request left
    received: float  # session time the reply arrived
    device_us: int  # the device clock in µs, unwrapped

    @property
    def rtt(self) -> float:
        return self.received - self.sent

    @property
    def offset(self) -> float:
        """device seconds minus session seconds."""
        return self.device_us * 1e-6 - (self.sent + self.received) / 2


class DeviceClockMap:
    """Session time of a device's (wrapping, 32-bit µs) timestamps; thread-safe."""

    def __init__(self, window: int = 16) -> None:
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._lock = threading.Lock()
        self._best: ClockSample | None = None

    @property
    def synced(self) -> bool:
        return self._best is not None

    @property
    def uncertainty(self) -> float:
        """Half the round trip of the sample in use: the bound on the mapping error (s)."""
        best = self._best
        return float("inf") if best is None else best.rtt / 2

    def reset(self) -> None:
        """Forget the device's clock (it may have rebooted after a reconnect)."""
        with self._lock:
            self._samples.clear()
            self._best = None

    def unwrap(self, raw_us: int, at_session_t: float) -> int:
        """Unwrap a raw 32-bit device timestamp taken at about ``at_session_t``."""
        best = self._best
        if best is None:
            return raw_us
        expected = round((at_session_t + best.offset) * 1e6)
        return unwrap_u32(raw_us, expected)

    def add(self, sent: float, received: float, raw_us: int) -> ClockSample:
        if received < sent:
            raise ValueError(f"reply received ({received}) before the request was sent ({sent})")
        sample = ClockSample(sent, received, self.unwrap(raw_us, (sent + received) / 2))
        with self._lock:
            self._samples.append(sample)
            self._best = min(self._samples, key=lambda s: s.rtt)
        return sample

    def to_session(self, raw_us: int, near_session_t: float) -> float:
        """Session time of the device timestamp ``raw_us`` taken near ``near_session_t``."""
        best = self._best
        if best is None:
            raise RuntimeError("the device clock is not synchronised yet (no round trip)")
        return self.unwrap(raw_us, near_session_t) * 1e-6 - best.offset
