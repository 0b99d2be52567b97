"""Operator control of a running session: pause, resume, abort — from any thread.

The GUI, the terminal and device-fault handling all talk to the protocol through one
:class:`SessionControl`; protocol code calls :meth:`SessionControl.checkpoint` between
steps, which returns at once while running, waits while paused, and raises
:class:`SessionAborted` after an abort.
"""

from __future__ import annotations

import threading

from errloop.core.runtime.clock import Clock
from errloop.core.runtime.errors import SessionError
from errloop.core.runtime.events import EventBus, PhaseChanged
from errloop.core.runtime.phases import ControlState

__all__ = ["ControlState", "SessionAborted", "SessionControl", "SessionInterrupted"]


class SessionAborted(SessionError):
    """The operator (or a fault policy) aborted the session."""


class SessionInterrupted(SessionAborted):
    """A stop was requested from outside (a signal); ``reason`` names it (``"SIGINT"``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"session stopped by {reason}")
        self.reason = reason


class SessionControl:
    """Thread-safe pause/resume/abort; state changes are published as PhaseChanged events."""

    #: How often a paused protocol re-checks (session time); bounds every wait.
    POLL_S = 0.05

    def __init__(self, clock: Clock, bus: EventBus) -> None:
        self._clock, self._bus = clock, bus
        self._lock = threading.Lock()
        self._state = ControlState.RUNNING
        self.reason = ""
        self._stop_request: str | None = None
        #: Pauses so far: a step tells from it whether a fault paused it, however briefly.
        self.pauses = 0

    @property
    def clock(self) -> Clock:
        """The session clock (for whatever must act at a session time)."""
        return self._clock

    @property
    def bus(self) -> EventBus:
        """The session's event bus (what the session's stimuli and conditions go through)."""
        return self._bus

    @property
    def state(self) -> ControlState:
        return self._state

    def _set(self, state: ControlState, reason: str) -> None:
        with self._lock:
            if self._state is ControlState.ABORTED or self._state is state:
                return
            previous, self._state, self.reason = self._state, state, reason
            self.pauses += state is ControlState.PAUSED
        self._bus.publish(
            PhaseChanged(t=self._clock.now(), phase=state, previous=previous)
        )

    def pause(self, reason: str = "operator") -> None:
        self._set(ControlState.PAUSED, reason)

    def resume(self, reason: str = "operator") -> None:
        if self._state is ControlState.PAUSED:
            self._set(ControlState.RUNNING, reason)

    def abort(self, reason: str = "operator") -> None:
        self._set(ControlState.ABORTED, reason)

    def request_stop(self, reason: str) -> None:
        """Stop at the next checkpoint (:class:`SessionInterrupted`).

        Safe in a signal handler: it only sets a flag, so it never re-enters the bus, the
        recording or the clock in the middle of whatever the interrupted thread was doing.
        """
        self._stop_request = reason

    def check_aborted(self) -> None:
        """Raise if the session was aborted or a stop was requested; never waits."""
        if self._stop_request is not None:
            self.abort(self._stop_request)
            raise SessionInterrupted(self._stop_request)
        if self._state is ControlState.ABORTED:
            raise SessionAborted(f"session aborted: {self.reason}")

    def checkpoint(self, max_wait: float | None = None) -> None:
        """Return while running; wait while paused (up to ``max_wait``); raise if aborted."""
        waited = 0.0
        while self._state is ControlState.PAUSED and self._stop_request is None:
            if max_wait is not None and waited >= max_wait:
                raise TimeoutError(f"session still paused after {max_wait} s ({self.reason})")
            self._clock.sleep(self.POLL_S)
            waited += self.POLL_S
        self.check_aborted()
