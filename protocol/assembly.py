"""One session assembler: a config becomes a clock, a bus, the devices and the controls.

``errloop run`` (and its rehearsal), the GUI demo and the overlay calibration all start
here, so each gets the same devices with the same explicit settings; the devices are built
(cheap, no I/O) but not opened.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from errloop.core.runtime.clock import Clock, VirtualClock, WallClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.settings import DeviceSettings
from errloop.devices.transport import Network
from errloop.protocol.control import SessionControl
from errloop.protocol.devices import DeviceSet
from errloop.protocol.steps import StepContext
from errloop.protocol.tactile import TactileFeedback

__all__ = ["SessionRig", "assemble"]


@dataclass
class SessionRig:
    """A session's clock, bus, devices and controls, assembled from its config."""

    config: SessionConfig
    clock: Clock
    bus: EventBus
    devices: DeviceSet
    control: SessionControl
    #: Where the drivers get their transports; closed after the devices.
    network: Network

    def step_context(self) -> StepContext:
        """What the phases run on; a VT session with cuffs gets its tactile feedback
        (``ctx.tactile``, which the caller closes)."""
        config = self.config
        ctx = StepContext(self.devices, self.clock, self.bus, self.control, config.feedback,
                          config.session.condition)
        if config.session.condition == "VT" and self.devices.vibrotactile is not None:
            ctx.tactile = TactileFeedback(self.devices.vibrotactile, config.feedback,
                                          self.clock, self.bus, self.control)
        return ctx


def assemble(config: SessionConfig, *, realtime: bool,
             network: Callable[[Clock], Network] | None = None) -> SessionRig:
    """The session ``config`` describes, on the wall clock (``realtime``) or a virtual one.

    ``network`` gives the drivers their transports on the session's clock (default: the real
    ones), e.g. a :class:`~errloop.devices.transport.MemoryNetwork` with emulators in it.
    """
    clock: Clock = WallClock() if realtime else VirtualClock()
    bus = EventBus()
    context = DeviceContext(clock=clock, bus=bus, settings=DeviceSettings.from_config(config))
    if network is not None:
        context.network = network(clock)
    devices = DeviceSet.from_config(config.devices, context)
    return SessionRig(config, clock, bus, devices, SessionControl(clock, bus), context.network)
