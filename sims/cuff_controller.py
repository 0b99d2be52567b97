"""The cuff controller board's firmware logic, in Python, for the emulators to run.

:class:`CuffController` turns a request :class:`~errloop.devices.cuff_protocol.Message`
into its reply exactly as ``docs/cuff-protocol.md`` specifies: it runs the motors (into a
:class:`~errloop.sims.cuffs.FeltLog`), stamps replies with its own microsecond clock
(which has its own offset and drift against the session clock, like a real board), and
answers a repeated sequence number with the cached reply instead of acting twice.
:class:`Faults` says what to break: dropped acks, corrupted replies, stuck motors (stalled,
or stuck on: they ignore STOP_ALL).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

from errloop.core.clock import Clock
from errloop.devices.base import DEFAULT_SITES
from errloop.devices.cuff_protocol import (
    ACK_FLAG,
    Command,
    ErrorCode,
    Message,
    ProtocolError,
    decode_vibrate,
    encode_ack,
    encode_error,
    mask_to_sites,
    sites_to_mask,
)

from .cuffs import FeltLog

__all__ = ["FIRMWARE_VERSION", "ControllerStats", "CuffController", "Faults"]

FIRMWARE_VERSION = (1, 0)
_DUPLICATE_WINDOW = 16  # recent sequence numbers whose replies are kept for retries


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


@dataclass
class ControllerStats:
    commands: int = 0  # executed (duplicates not counted)
    duplicates: int = 0  # retries answered from the cache
    errors: int = 0  # error replies sent
    vibrations: int = 0


class CuffController:
    """Stateful controller logic; ``handle`` is called by a transport front-end."""

    def __init__(
        self,
        clock: Clock,
        sites: Sequence[str] = DEFAULT_SITES,
        clock_offset_s: float = 1234.5,
        drift_ppm: float = 0.0,
        start_latency_s: float = 0.0,
        felt: FeltLog | None = None,
    ) -> None:
        self.clock, self.sites = clock, tuple(sites)
        self.clock_offset_s, self.drift_ppm = clock_offset_s, drift_ppm
        self.start_latency_s = start_latency_s
        self.felt = felt if felt is not None else FeltLog()
        self.faults = Faults()
        self.stats = ControllerStats()
        self._boot = clock.now()
        self._recent: OrderedDict[int, tuple[Message, Message]] = OrderedDict()
        self._lock = threading.Lock()

    def controller_us(self, session_t: float) -> int:
        """The board's clock (µs since its epoch, not wrapped) at session time ``session_t``."""
        elapsed = (session_t - self._boot) * (1.0 + self.drift_ppm * 1e-6)
        return round((self.clock_offset_s + elapsed) * 1e6)

    def reboot(self, clock_offset_s: float = 0.0) -> None:
        """Power cycle: motors stop, the clock restarts, the retry cache is empty."""
        now = self.clock.now()
        self.felt.stop_all(now)
        with self._lock:
            self._recent.clear()
        self._boot, self.clock_offset_s = now, clock_offset_s

    def handle(self, request: Message) -> Message | None:
        """The reply to ``request`` (None for messages that are themselves replies)."""
        if request.is_reply:
            return None
        with self._lock:
            cached = self._recent.get(request.seq)
            if cached is not None and cached[0] == request:
                self.stats.duplicates += 1
                return cached[1]
            now = self.clock.now()
            reply = self._execute(request, now)
            self._recent[request.seq] = (request, reply)
            self._recent.move_to_end(request.seq)
            while len(self._recent) > _DUPLICATE_WINDOW:
                self._recent.popitem(last=False)
        return reply

    def _execute(self, request: Message, now: float) -> Message:
        self.stats.commands += 1
        try:
            command = Command(request.command)
        except ValueError:
            return self._error(request, now, ErrorCode.UNKNOWN_COMMAND)
        if command is Command.ERROR:
            return self._error(request, now, ErrorCode.UNKNOWN_COMMAND)
        if command is not Command.VIBRATE and request.payload:
            return self._error(request, now, ErrorCode.BAD_LENGTH)
        data = b""
        stamp = now
        if command is Command.VIBRATE:
            try:
                vib = decode_vibrate(request.payload)
            except ProtocolError:
                return self._error(request, now, ErrorCode.BAD_LENGTH)
            if vib.mask == 0 or vib.mask >> len(self.sites):
                return self._error(request, now, ErrorCode.BAD_SITE)
            if vib.duration_ms == 0:
                return self._error(request, now, ErrorCode.BAD_ARGUMENT)
            wanted = mask_to_sites(vib.mask, self.sites)
            started = [s for s in wanted if s not in self.faults.stuck]
            if not started:
                return self._error(request, now, ErrorCode.MOTOR_FAULT)
            stamp = now + self.start_latency_s
            for site in started:
                self.felt.start(site, stamp, vib.duration_ms / 1000, vib.intensity / 255)
            self.stats.vibrations += 1
            data = bytes((sites_to_mask(started, self.sites),))
        elif command is Command.STOP_ALL:
            self.felt.stop_all(now, keep=set(self.faults.stuck_on))
        elif command is Command.STATUS:
            active = sites_to_mask(self.felt.active(now), self.sites)
            stuck = sites_to_mask(sorted(self.faults.stuck & set(self.sites)), self.sites)
            data = bytes((active, stuck))
        elif command is Command.VERSION:
            data = bytes(FIRMWARE_VERSION)
        payload = encode_ack(self.controller_us(stamp), data)
        return Message(request.seq, request.command | ACK_FLAG, payload)

    def _error(self, request: Message, now: float, code: ErrorCode) -> Message:
        self.stats.errors += 1
        payload = encode_error(self.controller_us(now), request.command, code)
        return Message(request.seq, Command.ERROR, payload)
