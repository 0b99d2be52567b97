"""The simulations' own bus: stimuli in from the session, the simulated brain's events out.

A simulated device that watches the task (the simulated person behind a simulated
amplifier) listens on a bus of its own, fed with the session's stimulus events. That lets a
resumed session replay the recorded stimulus history to it first, so the simulation
continues in exactly the state the interrupted run left it in (random draws, response
counts), without anything of the replay reaching the protocol or the recording.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from errloop.core.runtime.events import (
    CursorShown,
    Event,
    EventBus,
    MoveCommanded,
    VibrationStarted,
)

__all__ = ["STIMULI", "StimulusLink"]

#: What the simulations perceive of the task.
STIMULI: tuple[type[Event], ...] = (MoveCommanded, CursorShown, VibrationStarted)


class StimulusLink:
    """Forwards the session's stimuli to :attr:`bus` and everything else published there
    back to the session, once connected."""

    def __init__(self, session_bus: EventBus) -> None:
        self.session_bus = session_bus
        self.bus = EventBus()
        self._forward_out = True
        self._unsubscribe: list[Callable[[], None]] = []

    def connect(self) -> None:
        """Start forwarding; the simulation subscribes to :attr:`bus` before, so it handles
        each stimulus before its reaction goes out."""
        self._unsubscribe += [self.session_bus.subscribe(kind, self.bus.publish)
                              for kind in STIMULI]
        self._unsubscribe.append(self.bus.subscribe(Event, self._out))

    def _out(self, event: Event) -> None:
        if self._forward_out and not isinstance(event, STIMULI):
            self.session_bus.publish(event)

    def replay(self, recorded: Iterable[Event]) -> int:
        """Feed recorded stimulus events to the simulation only; returns how many."""
        self._forward_out = False
        n = 0
        try:
            for event in recorded:
                if isinstance(event, STIMULI):
                    self.bus.publish(event)
                    n += 1
        finally:
            self._forward_out = True
        return n

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()
        self._unsubscribe.clear()
