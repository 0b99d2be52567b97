"""Connect simulated devices that need to know about the task (the simulated person)."""

from __future__ import annotations

from collections.abc import Callable

from errloop.core.events import EventBus
from errloop.devices.base import Amplifier

from .amplifier import SimAmplifier
from .person import SimulatedPerson

__all__ = ["attach_simulations"]


def attach_simulations(amplifier: Amplifier, bus: EventBus) -> list[Callable[[], None]]:
    """Wire a simulated person to a simulated amplifier; returns the detach functions."""
    if isinstance(amplifier, SimAmplifier):
        return [SimulatedPerson(bus, amplifier).close]
    return []
