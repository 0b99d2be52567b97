"""The cuff controller board on the host: the firmware's own logic, on simulated motors.

:class:`CuffController` runs :class:`errloop.firmware.cuff_core.Controller` — the code
the board runs — with the board's parts stood in for: its µs ticks (MicroPython's 2**30
wrap) derived from the session clock with the board's own offset and drift, and motors
(:class:`FeltMotors`) that write what a person would feel into a
:class:`~errloop.sims.devices.cuffs.FeltLog`. :class:`Faults` says what to break: dropped acks and
corrupted replies (the emulator's transport applies those), stalled motors, motor driver
stages stuck on (they ignore every off).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

from errloop.core.runtime.clock import Clock
from errloop.devices.base import DEFAULT_SITES
from errloop.devices.cuffs.cuff_protocol import Message
from errloop.firmware import cuff_core
from errloop.sims.devices.cuffs import FeltLog
from errloop.sims.emulators.firmware_host import TICKS_PERIOD, ticks_diff

__all__ = ["FIRMWARE_VERSION", "CuffController", "Faults", "FeltMotors"]

FIRMWARE_VERSION = cuff_core.FIRMWARE_VERSION


@dataclass
class Faults:
    """Faults to inject; counters count down as they are used. Thread-safe."""

    drop_acks: int = 0  # execute the next n commands but send no reply
    corrupt_replies: int = 0  # flip a byte in the next n replies
    stuck: set[str] = field(default_factory=set)  # motors that stall (never start)
    stuck_on: set[str] = field(default_factory=set)  # motor drivers that ignore STOP_ALL
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def take(self, name: str) -> bool:
        """Use one of the ``name`` faults if any is left."""
        with self._lock:
            left = getattr(self, name)
            if left > 0:
                setattr(self, name, left - 1)
                return True
            return False


class FeltMotors:
    """The firmware's motors interface, felt instead of turning (on the session clock)."""

    def __init__(self, controller: CuffController) -> None:
        self._ctl = controller
        self.count = len(controller.sites)

    def on(self, index: int, intensity: int, duration_ms: int) -> bool:
        ctl = self._ctl
        site = ctl.sites[index]
        if site in ctl.faults.stuck:
            return False
        start = ctl.handling_t + ctl.start_latency_s
        ctl.felt.start(site, start, duration_ms / 1000, intensity / 255)
        return True

    def off(self, index: int) -> None:
        ctl = self._ctl
        site = ctl.sites[index]
        if site not in ctl.faults.stuck_on:
            ctl.felt.stop_all(ctl.handling_t, keep=set(ctl.sites) - {site})

    def running(self, index: int) -> bool:
        ctl = self._ctl
        return ctl.sites[index] in ctl.felt.active(ctl.handling_t)


class CuffController:
    """The board's firmware logic on the host; ``handle`` and ``poll`` are called by a
    transport front-end (:mod:`errloop.sims.emulators.cuff_emulator`)."""

    def __init__(
        self,
        clock: Clock,
        sites: Sequence[str] = DEFAULT_SITES,
        clock_offset_s: float = 1234.5,
        drift_ppm: float = 0.0,
        start_latency_s: float = 0.0,
        felt: FeltLog | None = None,
        link_timeout_s: float = cuff_core.LINK_TIMEOUT_MS / 1000,
    ) -> None:
        self.clock, self.sites = clock, tuple(sites)
        self.clock_offset_s, self.drift_ppm = clock_offset_s, drift_ppm
        self.start_latency_s, self.link_timeout_s = start_latency_s, link_timeout_s
        self.felt = felt if felt is not None else FeltLog()
        self.faults = Faults()
        self._boot = self.handling_t = clock.now()  # session time of the request in hand
        self._last_request_t = self._boot
        self._lock = threading.Lock()
        self.firmware = cuff_core.Controller(
            FeltMotors(self), self._board_clock(), round(start_latency_s * 1e6),
            round(link_timeout_s * 1000))

    @property
    def stats(self) -> cuff_core.ControllerStats:
        return self.firmware.stats

    def controller_us(self, session_t: float) -> int:
        """The board's clock (µs since its epoch, not wrapped) at session time ``session_t``."""
        elapsed = (session_t - self._boot) * (1.0 + self.drift_ppm * 1e-6)
        return round((self.clock_offset_s + elapsed) * 1e6)

    def _ticks_us(self) -> int:
        return self.controller_us(self.clock.now()) % TICKS_PERIOD

    def _board_clock(self) -> cuff_core.Clock32:
        return cuff_core.Clock32(self._ticks_us, ticks_diff,
                                 self.controller_us(self.clock.now()))

    def reboot(self, clock_offset_s: float = 0.0) -> None:
        """Power cycle: motors stop, the clock restarts, the retry cache is empty."""
        with self._lock:
            now = self.handling_t = self.clock.now()
            self.felt.stop_all(now)
            self._boot = self._last_request_t = now
            self.clock_offset_s = clock_offset_s
            self.firmware.clock = self._board_clock()
            self.firmware.reset()

    def handle(self, request: Message) -> Message | None:
        """The reply to ``request`` (None for messages that are themselves replies)."""
        with self._lock:
            self.handling_t = self.clock.now()
            reply = self.firmware.handle(request.seq, request.command, request.payload)
            if reply is not None:  # a request (replies get none): the host is heard
                self._last_request_t = self.handling_t
        return None if reply is None else Message(request.seq, *reply)

    def quiet_s(self, longest: float, shortest: float = 0.001) -> float:
        """How long the board may wait for the host before :meth:`poll` has work, within
        ``shortest``-``longest``: until the first vibration ends, or the host's silence
        would time the link out while one runs. A front-end on the session clock waits that
        long instead of waking at a fixed rate; ``shortest`` keeps time moving when the
        firmware's own µs clock (offset, drift) puts a deadline a little later."""
        now = self.clock.now()
        ends = [f.end for f in self.felt if f.end > now]
        if not ends:
            return longest
        due = min(min(ends), self._last_request_t + self.link_timeout_s)
        return min(longest, max(shortest, due - now))

    def poll(self) -> None:
        """Let the firmware end vibrations whose time is up and notice a quiet host."""
        with self._lock:
            self.handling_t = self.clock.now()
            self.firmware.poll()
