"""Simulated person: watches the task through events and produces brain responses.

On every stimulus the person perceives (the cursor jump at command time), they judge
the move against their own target and the EEG source gets a response time-locked to
that perception: an ErrP for an error move, a smaller evoked response otherwise.
"""

from __future__ import annotations

from errloop.core.events import CursorShown, EventBus, MoveCommanded

from .amplifier import SimAmplifier

__all__ = ["SimulatedPerson"]


class SimulatedPerson:
    def __init__(self, bus: EventBus, amplifier: SimAmplifier, perception_delay: float = 0.0):
        self.amplifier = amplifier
        self.perception_delay = perception_delay
        self._pending: dict[int, bool] = {}
        self._unsubscribe = [
            bus.subscribe(MoveCommanded, self._on_move),
            bus.subscribe(CursorShown, self._on_cursor),
        ]

    def _on_move(self, event: MoveCommanded) -> None:
        self._pending[event.trial] = event.is_error

    def _on_cursor(self, event: CursorShown) -> None:
        is_error = self._pending.pop(event.trial, None)
        if is_error is not None:
            self.amplifier.add_response(event.t + self.perception_delay, is_error)

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()
