"""The bench: one device under test, the events it published, and waits on the session clock.

Every wait is bounded and waits on the clock (a published event wakes it), so the same
checks run on the wall clock and on a :class:`~errloop.core.runtime.clock.VirtualClock`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import pytest

from errloop.core.runtime.events import Condition, DeviceCondition, Event, EventBus, EventLog
from errloop.devices.base import Device, DeviceError
from errloop.testing.rig import Rig

__all__ = ["Bench"]

E = TypeVar("E", bound=Event)
#: How often polled state (not announced by an event) is looked at again.
POLL_S = 0.01
#: Threads the kit does not hold against a device: the wall clock's own timer thread.
_CLOCK_THREADS = ("errloop-wallclock-timers",)


class Bench:
    """The device a rig builds, on its own clock and bus, with everything it publishes."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.clock = rig.make_clock()
        self.bus = EventBus()
        self.log = EventLog(self.bus)
        self._news = self.clock.new_event()
        self.bus.subscribe(Event, lambda _event: self._news.set())
        self.threads_before = set(threading.enumerate())
        self.context = rig.make_context(self.clock, self.bus)
        self.device: Device = rig.build(self.context)

    # ------------------------------------------------------------------------ timing

    @contextmanager
    def timed(self, limit: float, what: str) -> Iterator[None]:
        """Assert that the block returns (or raises) within ``limit`` + the rig's slack."""
        t0 = self.clock.now()
        try:
            yield
        finally:
            took = self.clock.now() - t0
            bound = limit + self.rig.slack_s
            assert took <= bound, f"{what} took {took:.3f} s, more than its {bound:.3f} s"

    @contextmanager
    def refuses(self, limit: float, what: str) -> Iterator[None]:
        """Assert that the block raises ``DeviceError`` within ``limit`` + the rig's slack."""
        with self.timed(limit, what), pytest.raises(DeviceError):
            yield

    def assert_near_now(self, t: float, what: str, age: float = 0.0) -> None:
        """``t`` is on the session clock: within the tolerance of now, or ``age`` older."""
        now, tol = self.clock.now(), self.rig.clock_tolerance_s
        assert now - tol - age <= t <= now + tol, (
            f"{what} at {t:.4f} is not on the session clock (now {now:.4f}, tolerance {tol} s"
            f"{f', {age} s old at most' if age else ''})")

    # ----------------------------------------------------------------------- waiting

    def wait_for(self, event_type: type[E], where: Callable[[E], bool] = lambda _e: True,
                 timeout: float | None = None, since: int = 0) -> E:
        """The first ``event_type`` event (from the ``since``-th event on) that matches."""
        limit = self.rig.detect_s if timeout is None else timeout
        deadline = self.clock.now() + limit
        while True:
            self._news.clear()
            if (event := self.find(event_type, where, since)) is not None:
                return event
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                seen = [type(e).__name__ for e in self.log.events[since:]]
                raise AssertionError(f"no matching {event_type.__name__} within {limit} s; "
                                     f"published since: {seen}")
            self.clock.wait(self._news, min(remaining, POLL_S))

    def find(self, event_type: type[E], where: Callable[[E], bool] = lambda _e: True,
             since: int = 0) -> E | None:
        """The first ``event_type`` event published so far (from ``since`` on) that matches."""
        for event in self.log.events[since:]:
            if isinstance(event, event_type) and where(event):
                return event
        return None

    def wait_for_condition(self, healthy: bool, since: int = 0,
                           timeout: float | None = None) -> DeviceCondition:
        """The device's next "ok" (``healthy``) or non-"ok" condition."""
        return self.wait_for(
            DeviceCondition,
            lambda e: e.device == self.device.name and (e.condition is Condition.OK) == healthy,
            timeout, since)

    def poll_until(self, predicate: Callable[[], Any], what: str,
                   timeout: float | None = None) -> Any:
        """Look at polled state until ``predicate`` holds; fail naming ``what`` otherwise."""
        limit = self.rig.detect_s if timeout is None else timeout
        deadline = self.clock.now() + limit
        while not (result := predicate()):
            if self.clock.now() > deadline:
                raise AssertionError(f"{what}: not within {limit} s")
            self._news.clear()
            self.clock.wait(self._news, POLL_S)
        return result

    def mark(self) -> int:
        """A position in the event log, for waits on what is published from now on."""
        return len(self.log.events)

    def after(self, event: Event) -> int:
        """The position just after ``event`` in the event log."""
        return self.log.events.index(event) + 1

    def events(self, event_type: type[E], since: int = 0) -> list[E]:
        return [e for e in self.log.events[since:] if isinstance(e, event_type)]

    # ----------------------------------------------------------------------- threads

    def leftover_threads(self) -> list[threading.Thread]:
        """Threads started since the bench was made that are still running."""
        return [t for t in threading.enumerate()
                if t not in self.threads_before and t.is_alive() and t.name not in _CLOCK_THREADS]

    def close(self) -> None:
        self.device.close()
        self.log.close()
