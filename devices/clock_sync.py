"""Map a device's own clock onto the session clock: the one mapper every device clock uses.

Two kinds of observation feed it:

* **Round trips** (:meth:`DeviceClockMap.add_exchange`; :meth:`~DeviceClockMap.add` for
  a wrapping 32-bit µs counter): the request left at session time ``sent``, the device
  stamped it ``device_rx`` on arrival and ``device_tx`` when it answered (the same stamp
  for a device that reports one), the reply arrived at ``received``. As in NTP, the
  device clock read ``(device_rx + device_tx) / 2`` at session time ``(sent + received) /
  2``, to within half the round trip less the device's own processing time. Queueing
  delays only ever add, so fast exchanges are the accurate ones; but a device clock drifts
  (crystals: tens of ppm), so an old exchange loses accuracy with age. Of the recent
  exchanges the map uses the one with the smallest bound ``rtt / 2 + age * max_drift``,
  which is also the error bound it reports. Used by the cuff controller, the robot server
  and the BrainFlow board.
* **Arrivals** (:meth:`DeviceClockMap.add_arrival`): a report stamped ``device_t`` that
  arrived at ``received``, with no request (an RTDE state stream, camera frames). Its
  delay is unknown but never negative, so the sample with the smallest delay (the largest
  ``device - session`` offset) is the estimate, aged by the same drift allowance (a newer
  one replaces it once it is as good as the aged one); frame-to-frame jitter drops out.
  Used by the RTDE controller and GenICam
  cameras.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from errloop.devices.cuffs.cuff_protocol import unwrap_u32

__all__ = ["ClockSample", "DeviceClockMap"]


@dataclass(frozen=True)
class ClockSample:
    sent: float  # session time the request left (an arrival: when it arrived)
    received: float  # session time the reply (or the report) arrived
    device_s: float  # the device clock in seconds (unwrapped) at the sample's midpoint
    processing: float = 0.0  # device time between its receive and send stamps
    one_way: bool = False  # an arrival: no request, the delay is unknown

    @property
    def rtt(self) -> float:
        return self.received - self.sent - self.processing

    @property
    def midpoint(self) -> float:
        return (self.sent + self.received) / 2

    @property
    def offset(self) -> float:
        """device seconds minus session seconds."""
        return self.device_s - self.midpoint


class DeviceClockMap:
    """Session time of a device's timestamps; thread-safe."""

    def __init__(self, window: int = 16, max_drift_ppm: float = 100.0) -> None:
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._lock = threading.Lock()
        self.max_drift = max_drift_ppm * 1e-6
        self._latest: ClockSample | None = None
        #: arrivals: the one with the smallest delay so far, aged (O(1) per report, for
        #: streams of hundreds a second)
        self._arrival: ClockSample | None = None
        self._offset: float | None = None  # :attr:`offset` until the next sample

    @property
    def synced(self) -> bool:
        return self._latest is not None

    def _bound(self, sample: ClockSample, t: float) -> float:
        return sample.rtt / 2 + abs(t - sample.midpoint) * self.max_drift

    def _aged(self, sample: ClockSample, t: float) -> float:
        """An arrival's offset less the drift allowance since: the larger, the better."""
        return sample.offset - abs(t - sample.midpoint) * self.max_drift

    def _best(self, t: float) -> ClockSample | None:
        with self._lock:
            return self._best_locked(t)

    def _best_locked(self, t: float) -> ClockSample | None:
        if self._arrival is not None:
            return self._arrival
        if not self._samples:
            return None
        return min(self._samples, key=lambda s: self._bound(s, t))

    def uncertainty_at(self, t: float) -> float:
        """Bound on the mapping error (s) for a timestamp taken at session time ``t``
        (infinite without round trips: an arrival's delay is not known)."""
        best = self._best(t)
        return float("inf") if best is None or best.one_way else self._bound(best, t)

    @property
    def uncertainty(self) -> float:
        """The error bound as of the latest sample."""
        latest = self._latest
        return float("inf") if latest is None else self.uncertainty_at(latest.received)

    @property
    def offset(self) -> float:
        """Device seconds minus session seconds, as of the latest sample (0 before any).

        Kept until the next sample: a driver maps every report of a 125 Hz stream with it.
        """
        with self._lock:
            if self._offset is None:
                latest = self._latest
                best = None if latest is None else self._best_locked(latest.received)
                self._offset = 0.0 if best is None else best.offset
            return self._offset

    def reset(self) -> None:
        """Forget the device's clock (it may have rebooted after a reconnect)."""
        with self._lock:
            self._samples.clear()
            self._latest = self._arrival = None
            self._offset = None

    def _add(self, sample: ClockSample) -> ClockSample:
        if sample.received < sample.sent:
            raise ValueError(f"reply received ({sample.received}) before the request was "
                             f"sent ({sample.sent})")
        with self._lock:
            latest = self._latest
            if latest is not None and latest.one_way != sample.one_way:
                raise ValueError("a clock map takes round trips or arrivals, not both")
            if not sample.one_way:
                self._samples.append(sample)
            elif self._arrival is None or (sample.offset
                                           >= self._aged(self._arrival, sample.received)):
                self._arrival = sample
            self._latest = sample
            self._offset = None
        return sample

    # -- seconds ---------------------------------------------------------------------

    def add_exchange(
        self, sent: float, received: float, device_rx: float, device_tx: float | None = None
    ) -> ClockSample:
        """One round trip; device stamps in seconds (``device_tx``: when it answered)."""
        device_tx = device_rx if device_tx is None else device_tx
        return self._add(ClockSample(sent, received, (device_rx + device_tx) / 2,
                                     max(0.0, device_tx - device_rx)))

    def add_arrival(self, device_t: float, received: float) -> float:
        """A report stamped ``device_t`` arrived at ``received``; returns its session time."""
        self._add(ClockSample(received, received, device_t, one_way=True))
        return self.session_time(device_t, received)

    def session_time(self, device_t: float, near_session_t: float) -> float:
        """Session time of the device time ``device_t`` (seconds) taken near
        ``near_session_t``."""
        best = self._best(near_session_t)
        if best is None:
            raise RuntimeError("the device clock is not synchronised yet (no sample)")
        return device_t - best.offset

    # -- wrapping 32-bit µs counters --------------------------------------------------

    def unwrap(self, raw_us: int, at_session_t: float) -> int:
        """Unwrap a raw 32-bit device timestamp taken at about ``at_session_t``."""
        latest = self._latest
        if latest is None:
            return raw_us
        expected = round((at_session_t + latest.offset) * 1e6)
        return unwrap_u32(raw_us, expected)

    def add(self, sent: float, received: float, raw_us: int) -> ClockSample:
        """One round trip stamped by a wrapping 32-bit µs counter."""
        if received < sent:
            raise ValueError(f"reply received ({received}) before the request was sent ({sent})")
        return self.add_exchange(sent, received,
                                 self.unwrap(raw_us, (sent + received) / 2) * 1e-6)

    def to_session(self, raw_us: int, near_session_t: float) -> float:
        """Session time of the device timestamp ``raw_us`` taken near ``near_session_t``."""
        if self._best(near_session_t) is None:
            raise RuntimeError("the device clock is not synchronised yet (no round trip)")
        return self.session_time(self.unwrap(raw_us, near_session_t) * 1e-6, near_session_t)
