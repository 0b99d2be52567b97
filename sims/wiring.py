"""Connect simulated devices that need to know about the task (the simulated person)."""

from __future__ import annotations

from collections.abc import Callable

from errloop.core.events import EventBus
from errloop.devices.base import Amplifier, Camera, Manipulator

from .amplifier import SimAmplifier
from .person import PersonModel, SimulatedPerson

__all__ = ["attach_camera", "attach_simulations"]


def attach_simulations(
    amplifier: Amplifier, bus: EventBus, person: PersonModel | None = None
) -> list[Callable[[], None]]:
    """Wire a simulated person (``person`` options, see :class:`PersonModel`) to a
    simulated amplifier; returns the detach functions. Real amplifiers get nothing. Unless
    ``person`` sets a seed, the person draws from the session's seed, like the amplifier."""
    if isinstance(amplifier, SimAmplifier):
        return [SimulatedPerson(bus, amplifier, person).close]
    return []


def attach_camera(camera: Camera | None, manipulator: Manipulator) -> None:
    """A simulated camera films the session's arm (real cameras film whatever is there)."""
    from .camera import SimCamera

    if isinstance(camera, SimCamera):
        camera.follow(manipulator)
