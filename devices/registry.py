"""Registry: device URL scheme -> implementation, per device kind.

In-tree devices are listed in :data:`BUILTIN_DEVICES` as import paths, so importing the
registry stays cheap and a broken optional driver does not break the others. Third-party
packages add devices through the ``errloop.devices`` entry-point group; each entry point
names a :class:`~errloop.devices.base.Device` subclass whose ``kind`` and ``scheme`` say
where it goes::

    [project.entry-points."errloop.devices"]
    myamp = "my_package.amp:MyAmplifier"   # MyAmplifier.kind == "amplifier", scheme == "myamp"
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib.metadata import entry_points

from .base import Device, DeviceContext
from .url import DeviceURL, DeviceURLError

__all__ = [
    "BUILTIN_DEVICES",
    "DEVICE_KINDS",
    "ENTRY_POINT_GROUP",
    "DeviceEntry",
    "available_devices",
    "create_device",
    "resolve",
]

ENTRY_POINT_GROUP = "errloop.devices"
DEVICE_KINDS = ("amplifier", "manipulator", "vibrotactile", "camera")

#: (kind, scheme) -> "module:Class" of the in-tree implementations.
BUILTIN_DEVICES: dict[tuple[str, str], str] = {
    ("amplifier", "sim"): "errloop.sims.amplifier:SimAmplifier",
    ("amplifier", "lsl"): "errloop.devices.lsl_amplifier:LSLAmplifier",
    ("amplifier", "playback"): "errloop.devices.playback:PlaybackAmplifier",
    ("amplifier", "brainflow"): "errloop.devices.brainflow_amplifier:BrainFlowAmplifier",
    ("manipulator", "sim"): "errloop.sims.manipulator:SimManipulator",
    ("manipulator", "ur5+rtde"): "errloop.devices.ur5_rtde:UR5RTDE",
    ("manipulator", "ur5+udp"): "errloop.devices.ur5_udp:UR5UDPManipulator",
    ("vibrotactile", "sim"): "errloop.sims.cuffs:SimCuffs",
    ("vibrotactile", "serial"): "errloop.devices.serial_cuffs:SerialCuffs",
    ("vibrotactile", "can"): "errloop.devices.can_cuffs:CanCuffs",
    ("camera", "genicam"): "errloop.devices.camera_genicam:GenICamCamera",
    ("camera", "opencv"): "errloop.devices.camera_opencv:OpenCVCamera",
    ("camera", "sim"): "errloop.sims.camera:SimCamera",
}


@dataclass(frozen=True)
class DeviceEntry:
    kind: str
    scheme: str
    target: str  # "module:Class"
    origin: str  # "builtin" or the distribution that provides the entry point

    def load(self) -> type[Device]:
        module_name, _, attr = self.target.partition(":")
        try:
            cls = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as exc:
            raise DeviceURLError(
                f"{self.kind} scheme {self.scheme!r} ({self.target}, {self.origin}) "
                f"cannot be loaded: {exc}"
            ) from exc
        if not (isinstance(cls, type) and issubclass(cls, Device)):
            raise DeviceURLError(f"{self.target} ({self.origin}) is not an errloop Device class")
        return cls


def _plugin_entries() -> list[DeviceEntry]:
    entries = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist is not None else "unknown distribution"
        entry = DeviceEntry(kind="?", scheme=ep.name, target=ep.value, origin=dist)
        cls = entry.load()
        kind, scheme = getattr(cls, "kind", None), getattr(cls, "scheme", None)
        if kind not in DEVICE_KINDS or not isinstance(scheme, str) or not scheme:
            raise DeviceURLError(
                f"entry point {ep.name!r} of {dist}: {ep.value} needs a kind in "
                f"{DEVICE_KINDS} and a non-empty scheme (got kind={kind!r}, scheme={scheme!r})"
            )
        entries.append(DeviceEntry(kind=kind, scheme=scheme.lower(), target=ep.value, origin=dist))
    return entries


def available_devices() -> list[DeviceEntry]:
    """Every registered device, builtins first; a plugin may not shadow a builtin."""
    entries = [
        DeviceEntry(kind=k, scheme=s, target=t, origin="builtin")
        for (k, s), t in BUILTIN_DEVICES.items()
    ]
    taken = {(e.kind, e.scheme) for e in entries}
    for entry in _plugin_entries():
        if (entry.kind, entry.scheme) in taken:
            raise DeviceURLError(
                f"{entry.origin} registers {entry.kind} scheme {entry.scheme!r}, "
                "which is already taken"
            )
        taken.add((entry.kind, entry.scheme))
        entries.append(entry)
    return entries


def resolve(kind: str, url: str | DeviceURL) -> tuple[type[Device], DeviceURL]:
    """The implementation class for ``url`` as a ``kind`` device."""
    if kind not in DEVICE_KINDS:
        raise ValueError(f"unknown device kind {kind!r}; expected one of {DEVICE_KINDS}")
    parsed = url if isinstance(url, DeviceURL) else DeviceURL.parse(url)
    entries = [e for e in available_devices() if e.kind == kind]
    for entry in entries:
        if entry.scheme == parsed.scheme:
            return entry.load(), parsed
    known = ", ".join(f"{e.scheme}://" for e in entries) or "none"
    raise parsed.error(f"no {kind} is registered for scheme {parsed.scheme!r}; known: {known}")


def create_device(kind: str, url: str | DeviceURL, context: DeviceContext) -> Device:
    """Build (not open) the ``kind`` device that ``url`` names."""
    cls, parsed = resolve(kind, url)
    return cls.from_url(parsed, context)
