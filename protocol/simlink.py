"""The simulations' own bus: stimuli in from the session, the simulated brain's events out.

Simulated devices that watch the task (the simulated person) listen on a bus of their own,
which the session feeds with the stimulus events. That lets a resumed session replay the
recorded stimulus history to them first, so the simulation continues in exactly the state
the interrupted run left it in (random draws, response counts), without anything of the
replay reaching the protocol or the recording.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from errloop.core.runtime.events import (
    CursorShown,
    Event,
    EventBus,
    MoveCommanded,
    VibrationStarted,
    event_from_dict,
)
from errloop.devices.base import Amplifier
from errloop.sims.devices.wiring import attach_simulations

__all__ = ["STIMULI", "SimulationLink"]

#: What the simulations perceive of the task.
STIMULI: tuple[type[Event], ...] = (MoveCommanded, CursorShown, VibrationStarted)


class SimulationLink:
    def __init__(self, amplifier: Amplifier, bus: EventBus) -> None:
        self.session_bus = bus
        self.sim_bus = EventBus()
        self._forward_out = False
        self._detach = attach_simulations(amplifier, self.sim_bus)
        self._unsubscribe = [bus.subscribe(kind, self.sim_bus.publish) for kind in STIMULI]
        self._unsubscribe.append(self.sim_bus.subscribe(Event, self._out))
        self._forward_out = True

    @property
    def active(self) -> bool:
        return bool(self._detach)

    def _out(self, event: Event) -> None:
        if self._forward_out and not isinstance(event, STIMULI):
            self.session_bus.publish(event)

    def replay(self, recorded: Iterable[dict[str, Any]]) -> int:
        """Feed recorded stimulus events to the simulations only; returns how many."""
        names = {kind.__name__ for kind in STIMULI}
        self._forward_out = False
        n = 0
        try:
            for data in recorded:
                if data.get("type") in names:
                    clean = {k: v for k, v in data.items() if k != "run"}
                    self.sim_bus.publish(event_from_dict(clean))
                    n += 1
        finally:
            self._forward_out = True
        return n

    def close(self) -> None:
        for u in self._unsubscribe:
            u()
        for d in self._detach:
            d()
