"""Map a device's own clock onto the session clock from request/reply round trips.

Each round trip gives ``(sent, received)`` on the session clock and the device's
timestamp taken in between. Assuming the reply took as long as the request, the device's
clock read ``device_t`` at session time ``(sent + received) / 2``, with an error of at most
half the round trip. Queueing delays only ever add, so fast exchanges are the accurate
ones (as in NTP); but a device clock drifts (crystals: tens of ppm), so an old exchange
loses accuracy with age. Of the recent exchanges the map uses the one with the smallest
bound ``rtt / 2 + age * max_drift``, which is also the error bound it reports.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from errloop.devices.cuffs.cuff_protocol import unwrap_u32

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

    def __init__(self, window: int = 16, max_drift_ppm: float = 100.0) -> None:
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._lock = threading.Lock()
        self.max_drift = max_drift_ppm * 1e-6
        self._latest: ClockSample | None = None

    @property
    def synced(self) -> bool:
        return self._latest is not None

    def _bound(self, sample: ClockSample, t: float) -> float:
        return sample.rtt / 2 + abs(t - (sample.sent + sample.received) / 2) * self.max_drift

    def _best(self, t: float) -> ClockSample | None:
        with self._lock:
            if not self._samples:
                return None
            return min(self._samples, key=lambda s: self._bound(s, t))

    def uncertainty_at(self, t: float) -> float:
        """Bound on the mapping error (s) for a timestamp taken at session time ``t``."""
        best = self._best(t)
        return float("inf") if best is None else self._bound(best, t)

    @property
    def uncertainty(self) -> float:
        """The error bound as of the latest round trip."""
        latest = self._latest
        return float("inf") if latest is None else self.uncertainty_at(latest.received)

    def reset(self) -> None:
        """Forget the device's clock (it may have rebooted after a reconnect)."""
        with self._lock:
            self._samples.clear()
            self._latest = None

    def unwrap(self, raw_us: int, at_session_t: float) -> int:
        """Unwrap a raw 32-bit device timestamp taken at about ``at_session_t``."""
        latest = self._latest
        if latest is None:
            return raw_us
        expected = round((at_session_t + latest.offset) * 1e6)
        return unwrap_u32(raw_us, expected)

    def add(self, sent: float, received: float, raw_us: int) -> ClockSample:
        if received < sent:
            raise ValueError(f"reply received ({received}) before the request was sent ({sent})")
        sample = ClockSample(sent, received, self.unwrap(raw_us, (sent + received) / 2))
        with self._lock:
            self._samples.append(sample)
            self._latest = sample
        return sample

    def to_session(self, raw_us: int, near_session_t: float) -> float:
        """Session time of the device timestamp ``raw_us`` taken near ``near_session_t``."""
        best = self._best(near_session_t)
        if best is None:
            raise RuntimeError("the device clock is not synchronised yet (no round trip)")
        return self.unwrap(raw_us, near_session_t) * 1e-6 - best.offset
