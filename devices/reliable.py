"""The reliable-request engine of the robot link and the cuff link: one, with parameters.

Both links send a command with a sequence number and send it again until the other side
acknowledges it; the other side executes each sequence number once and answers a
retransmission from its duplicate cache (:class:`ReplyCache`). What differs is a
parameter:

* ``rto_s`` and the give-up rule: the UDP robot link retransmits every 20 ms until
  ``deadline_s`` (1 s) has passed; the cuff link waits ``ack_timeout`` per attempt and
  makes ``attempts`` of them.
* what a retransmission is, decided by the link's ``transmit`` callback: the UDP link
  re-encodes it with a *fresh send time* (the robot server drops datagrams that are not
  fresh, as a replay defence, and the ACK's echoed time gives the round trip of the copy
  that got through); the cuff link re-sends *identical bytes* (the firmware recognises a
  retry by its sequence number and a round trip of a retry is not used for the clock map).
* ``serialize``: the robot link has at most one command in flight, so a STOP never
  overtakes the MOVE before it; the cuff link lets requests overlap (the reader's
  keep-alive pings go alongside the session's commands).

Every wait goes through the session :class:`~errloop.core.runtime.clock.Clock`
(``new_event``/``wait``), so the engine runs on the wall clock against hardware and on the
virtual clock against emulators. Keep-alive requests (``on_reply`` set) are never waited
for: the link's reader expires them (:meth:`RequestEngine.expire`) and counts the misses
(the link decides when misses or silence mean ``link_lost``).
"""

from __future__ import annotations

import collections
import itertools
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from errloop.core.runtime.clock import Clock, ClockEvent
from errloop.core.runtime.errors import DeviceError

__all__ = ["ClockLock", "Pending", "ReplyCache", "RequestEngine", "RequestTimeout", "counter"]


class RequestTimeout(DeviceError, TimeoutError):
    """No acknowledgement: ``sends`` copies went out over ``elapsed`` seconds."""

    def __init__(self, pending: Pending, elapsed: float) -> None:
        super().__init__(f"seq {pending.seq}: no acknowledgement after {pending.attempts} sends")
        self.pending, self.sends, self.elapsed = pending, pending.attempts, elapsed


@dataclass
class Pending:
    """One request in flight."""

    seq: int
    command: Any
    done: ClockEvent
    sent: float = 0.0  # session time the latest copy left
    first_sent: float = 0.0
    attempts: int = 0
    reply: Any = None
    received: float = 0.0  # session time the reply arrived
    error: BaseException | None = None
    #: keep-alive requests: called by the reader with the answered request, never waited for
    on_reply: Callable[[Pending], None] | None = field(default=None, repr=False)


class ClockLock:
    """A mutex whose waiting goes through the session clock (a participant that waits for
    it lets the virtual clock run the holder)."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._guard = threading.Lock()
        self._held = False
        self._free = clock.new_event()

    def acquire(self, timeout: float) -> bool:
        deadline = self._clock.now() + timeout
        while True:
            with self._guard:
                if not self._held:
                    self._held = True
                    return True
                self._free.clear()
            remaining = deadline - self._clock.now()
            if remaining <= 0:
                return False
            self._clock.wait(self._free, remaining)

    def release(self) -> None:
        with self._guard:
            self._held = False
            self._free.set()


class RequestEngine:
    """Requests by sequence number, retransmitted until acknowledged (see the module doc)."""

    def __init__(
        self,
        clock: Clock,
        rto_s: float,
        sequence: Iterator[int],
        deadline_s: float | None = None,
        attempts: int | None = None,
        serialize: bool = False,
    ) -> None:
        if deadline_s is None and attempts is None:
            raise ValueError("give a deadline, a number of attempts, or both")
        self.clock, self.rto_s = clock, rto_s
        self.deadline_s, self.attempts = deadline_s, attempts
        self._sequence = sequence
        self._lock = threading.Lock()
        self._pending: dict[int, Pending] = {}
        self._serial = ClockLock(clock) if serialize else None
        #: copies sent beyond the first, over every request
        self.retransmissions = 0

    def next_seq(self) -> int:
        """A sequence number not in flight."""
        with self._lock:
            seq = next(self._sequence)
            while seq in self._pending:
                seq = next(self._sequence)
            return seq

    def register(self, command: Any, seq: int | None = None,
                 on_reply: Callable[[Pending], None] | None = None) -> Pending:
        pending = Pending(self.next_seq() if seq is None else seq, command,
                          self.clock.new_event(), on_reply=on_reply)
        with self._lock:
            self._pending[pending.seq] = pending
        return pending

    def discard(self, pending: Pending) -> None:
        with self._lock:
            if self._pending.get(pending.seq) is pending:
                del self._pending[pending.seq]

    def call(self, pending: Pending, transmit: Callable[[Pending], float],
             attempts: int | None = None) -> Pending:
        """Send ``pending`` (``transmit`` sends one copy and returns when it left) until
        answered; raises :class:`RequestTimeout`, or what ``transmit`` or a
        :meth:`fail_all` raised. The request is out of the engine when this returns.
        ``attempts`` overrides the engine's for this request."""
        clock = self.clock
        attempts = self.attempts if attempts is None else attempts
        if self._serial is not None and not self._serial.acquire(
                self.deadline_s or self.rto_s * (attempts or 1)):
            self.discard(pending)
            raise RequestTimeout(pending, 0.0)
        try:
            start = clock.now()
            deadline = start + self.deadline_s if self.deadline_s is not None else None
            while True:
                pending.sent = transmit(pending)
                if not pending.attempts:
                    pending.first_sent = pending.sent
                pending.attempts += 1
                wait = self.rto_s if deadline is None else min(
                    self.rto_s, max(0.0, deadline - clock.now()))
                if clock.wait(pending.done, wait):
                    break
                if (deadline is not None and clock.now() >= deadline) or (
                        attempts is not None and pending.attempts >= attempts):
                    raise RequestTimeout(pending, clock.now() - start)
            self.retransmissions += pending.attempts - 1
        finally:
            self.discard(pending)
            if self._serial is not None:
                self._serial.release()
        if pending.error is not None:
            raise pending.error
        return pending

    def deliver(self, seq: int, reply: Any, received: float,
                matches: Callable[[Pending, Any], bool] = lambda p, r: True) -> Pending | None:
        """Hand a reply to its request; None when nothing waits for it (a late duplicate)."""
        with self._lock:
            pending = self._pending.get(seq)
            if pending is None or pending.reply is not None or not matches(pending, reply):
                return None
            pending.reply, pending.received = reply, received
            if pending.on_reply is not None:
                del self._pending[seq]
        if pending.on_reply is not None:
            pending.on_reply(pending)
        pending.done.set()
        return pending

    def expire(self, now: float) -> list[Pending]:
        """Keep-alive requests unanswered for longer than ``rto_s``, out of the engine."""
        with self._lock:
            expired = [p for p in self._pending.values()
                       if p.on_reply is not None and now - p.sent > self.rto_s]
            for p in expired:
                del self._pending[p.seq]
        return expired

    def next_expiry(self) -> float | None:
        """When the oldest keep-alive request in flight expires; None when none is."""
        with self._lock:
            sent = [p.sent for p in self._pending.values() if p.on_reply is not None]
        return min(sent) + self.rto_s if sent else None

    def fail_all(self, error: BaseException) -> None:
        """Every waiting request raises ``error`` (the link was lost or closed)."""
        with self._lock:
            pendings = list(self._pending.values())
        for p in pendings:
            p.error = p.error or error
            p.done.set()


class ReplyCache:
    """The answering side's duplicate cache: the reply to each of the last ``size``
    sequence numbers, sent again for a retransmission instead of executing it twice."""

    def __init__(self, size: int = 1024) -> None:
        self.size = size
        self._replies: collections.OrderedDict[int, bytes] = collections.OrderedDict()

    def get(self, seq: int) -> bytes | None:
        return self._replies.get(seq)

    def put(self, seq: int, reply: bytes) -> None:
        self._replies[seq] = reply
        while len(self._replies) > self.size:
            self._replies.popitem(last=False)


def counter(start: int = 1, wrap: int | None = None) -> Iterator[int]:
    """Sequence numbers from ``start``; with ``wrap``, cycling below it (an 8-bit field)."""
    return itertools.cycle(range(start, wrap)) if wrap is not None else itertools.count(start)
