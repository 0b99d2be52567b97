"""A rig: what the conformance kit needs to know about one device and its far side.

The device author writes one :class:`Rig` subclass (or uses :class:`URLRig` for a device that
is already running somewhere). The kit builds the device through :meth:`Rig.build`, starts
and stops the far side around every test, and provokes faults through the hooks below.
A hook left as it is in :class:`Rig` means "this rig cannot do that": the checks that need
it skip, naming the hook to implement.
"""

from __future__ import annotations

from typing import ClassVar

from errloop.core.runtime.clock import Clock, WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import Device, DeviceContext
from errloop.devices.registry import DEVICE_KINDS, create_device

__all__ = ["FAULT_HOOKS", "Rig", "URLRig", "parse_device_option"]

#: Hook name -> what it does; a rig that does not override a hook lacks that capability.
FAULT_HOOKS: dict[str, str] = {
    "silence": "make the far side stop answering while the transport stays up",
    "resume": "let a silenced far side answer again",
    "lose": "take the far side away (stream gone, link down, cable pulled)",
    "restore": "bring a lost far side back",
    "protective_stop": "make the arm protective-stop (collision, torque limit)",
}


class Rig:
    """How to build one device and drive its far side; override what your device needs.

    Timing figures are the driver's own bounds given the URL the rig uses: the kit
    asserts that every blocking call returns within its timeout plus :attr:`slack_s`.
    """

    #: The device kind: "amplifier", "manipulator", "vibrotactile" or "camera".
    kind: ClassVar[str] = ""
    #: Longest time ``open`` may need when the far side is there.
    open_timeout_s: float = 10.0
    #: Longest time one blocking call may take when the far side is silent or lost
    #: (the driver's request timeout times its retries, for instance).
    call_timeout_s: float = 2.0
    #: How late a call may return beyond its timeout (scheduling on a loaded machine).
    slack_s: float = 0.5
    #: How far a timestamp may lie from ``clock.now()`` when it is read (transport latency).
    clock_tolerance_s: float = 0.25
    #: How long the driver may take to notice a loss or a recovery and publish it.
    detect_s: float = 5.0
    #: Whether ``open`` after ``close`` works on the same object.
    reopens: bool = True
    #: Manipulators: the cells moved to in order, and one that is not on the grid.
    cells: tuple[tuple[int, int], ...] = ((1, 0), (0, 0))
    off_grid_cell: tuple[int, int] = (99, 99)
    #: Manipulators: longest time a move to a neighbouring cell takes.
    move_timeout_s: float = 10.0
    #: Vibrotactile: longest time from sending a command to its acknowledged start.
    max_ack_latency_s: float = 0.25
    #: Cameras: how many frames the frame checks read.
    frames: int = 5
    #: Cameras: how old a frame may be when read (the driver's queue depth over its rate).
    frame_age_s: float = 1.0

    def url(self) -> str:
        """The device URL (called after :meth:`start`, so it may name a port just opened)."""
        raise NotImplementedError(f"{type(self).__name__} must give the device URL (Rig.url)")

    def make_clock(self) -> Clock:
        """The session clock the device runs on (a :class:`VirtualClock` for in-process sims)."""
        return WallClock()

    def make_context(self, clock: Clock, bus: EventBus) -> DeviceContext:
        return DeviceContext(clock, bus)

    def build(self, context: DeviceContext) -> Device:
        """The device, constructed but not open; by default through the registry."""
        return create_device(self.kind, self.url(), context)

    def start(self) -> None:
        """Start the far side (emulator, outlet, server); called before each check."""

    def stop(self) -> None:
        """Stop the far side; called after each check, also when it failed."""

    # ------------------------------------------------------------------ fault hooks

    def silence(self, device: Device) -> None:
        raise NotImplementedError

    def resume(self, device: Device) -> None:
        raise NotImplementedError

    def lose(self, device: Device) -> None:
        raise NotImplementedError

    def restore(self, device: Device) -> None:
        raise NotImplementedError

    def protective_stop(self, device: Device) -> None:
        raise NotImplementedError

    def missing(self, *hooks: str) -> str | None:
        """Why the checks needing ``hooks`` cannot run on this rig (None when they can)."""
        absent = [h for h in hooks if getattr(type(self), h) is getattr(Rig, h)]
        if not absent:
            return None
        wanted = "; ".join(f"{h}(): {FAULT_HOOKS[h]}" for h in absent)
        return f"{self!r} does not provide {wanted}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.kind})"


class URLRig(Rig):
    """A device whose far side already runs (hardware, an emulator started by hand)."""

    def __init__(self, kind: str, url: str) -> None:
        if kind not in DEVICE_KINDS:
            raise ValueError(f"unknown device kind {kind!r}; expected one of {DEVICE_KINDS}")
        self.kind = kind  # type: ignore[misc]
        self._url = url

    def url(self) -> str:
        return self._url

    def __repr__(self) -> str:
        return f"URLRig({self.kind}={self._url})"


def parse_device_option(value: str) -> URLRig:
    """``KIND=URL`` or a bare ``URL`` whose scheme only one device kind knows."""
    from errloop.devices.registry import available_devices
    from errloop.devices.url import DeviceURL

    kind, sep, url = value.partition("=")
    if sep and kind in DEVICE_KINDS and "://" in url:
        return URLRig(kind, url)
    scheme = DeviceURL.parse(value).scheme
    kinds = sorted({e.kind for e in available_devices() if e.scheme == scheme})
    if len(kinds) != 1:
        known = f"known as {', '.join(kinds)}" if kinds else "not registered"
        raise ValueError(f"--errloop-device {value!r}: scheme {scheme!r} is {known}; "
                         f"write KIND=URL, KIND one of {', '.join(DEVICE_KINDS)}")
    return URLRig(kinds[0], value)
