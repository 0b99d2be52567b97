"""Registry: device URL scheme -> implementation, per device kind.

In-tree devices are listed in :data:`BUILTIN_DEVICES` as import paths, so importing the
registry stays cheap and a broken optional driver does not break the others. Third-party
packages add devices through the ``errloop.devices`` entry-point group; each entry point
names a :class:`~errloop.devices.base.Device` subclass whose ``kind`` and ``scheme`` say
where it goes::

    [project.entry-points."errloop.devices"]
    myamp = "my_package.amp:MyAmplifier"   # MyAmplifier.kind == "amplifier", scheme == "myamp"

A plugin that fails to import or to register is set aside (:func:`broken_plugins`): only a
config naming its scheme fails, with the reason.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib.metadata import entry_points

from errloop.devices.base import Device, DeviceContext
from errloop.devices.url import DeviceURL, DeviceURLError

__all__ = [
    "BUILTIN_DEVICES",
    "BrokenPlugin",
    "DEVICE_KINDS",
    "ENTRY_POINT_GROUP",
    "DeviceEntry",
    "available_devices",
    "broken_plugins",
    "create_device",
    "resolve",
]

ENTRY_POINT_GROUP = "errloop.devices"
DEVICE_KINDS = ("amplifier", "manipulator", "vibrotactile", "camera")

#: (kind, scheme) -> "module:Class" of the in-tree implementations.
BUILTIN_DEVICES: dict[tuple[str, str], str] = {
    ("amplifier", "sim"): "errloop.sims.devices.amplifier:SimAmplifier",
    ("amplifier", "lsl"): "errloop.devices.amplifiers.lsl_amplifier:LSLAmplifier",
    ("amplifier", "playback"): "errloop.devices.amplifiers.playback:PlaybackAmplifier",
    ("amplifier", "brainflow"): "errloop.devices.amplifiers.brainflow_amplifier:BrainFlowAmplifier",
    ("manipulator", "sim"): "errloop.sims.devices.manipulator:SimManipulator",
    ("manipulator", "ur5+rtde"): "errloop.devices.ur.ur5_rtde:UR5RTDE",
    ("manipulator", "ur5+udp"): "errloop.devices.ur.ur5_udp:UR5UDPManipulator",
    ("vibrotactile", "sim"): "errloop.sims.devices.cuffs:SimCuffs",
    ("vibrotactile", "serial"): "errloop.devices.cuffs.serial_cuffs:SerialCuffs",
    ("vibrotactile", "can"): "errloop.devices.cuffs.can_cuffs:CanCuffs",
    ("camera", "genicam"): "errloop.devices.cameras.camera_genicam:GenICamCamera",
    ("camera", "opencv"): "errloop.devices.cameras.camera_opencv:OpenCVCamera",
    ("camera", "sim"): "errloop.sims.devices.camera:SimCamera",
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


@dataclass(frozen=True)
class BrokenPlugin:
    """An ``errloop.devices`` entry point that cannot be used, and why."""

    name: str  # the entry point's name: by convention the scheme it provides
    target: str
    origin: str
    reason: str


def _plugins(taken: set[tuple[str, str]]) -> tuple[list[DeviceEntry], list[BrokenPlugin]]:
    """Usable plugin entries and broken ones; a broken plugin never hides the others."""
    entries, broken = [], []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist is not None else "unknown distribution"
        try:
            cls = DeviceEntry(kind="?", scheme=ep.name, target=ep.value, origin=dist).load()
        except Exception as exc:  # whatever a third-party import raises
            broken.append(BrokenPlugin(ep.name, ep.value, dist, _reason(exc)))
            continue
        kind, scheme = getattr(cls, "kind", None), getattr(cls, "scheme", None)
        if kind not in DEVICE_KINDS or not isinstance(scheme, str) or not scheme:
            broken.append(BrokenPlugin(ep.name, ep.value, dist, (
                f"needs a kind in {DEVICE_KINDS} and a non-empty scheme "
                f"(got kind={kind!r}, scheme={scheme!r})")))
            continue
        entry = DeviceEntry(kind=kind, scheme=scheme.lower(), target=ep.value, origin=dist)
        if (entry.kind, entry.scheme) in taken:
            broken.append(BrokenPlugin(ep.name, ep.value, dist,
                                       f"{kind} scheme {entry.scheme!r} is already taken"))
            continue
        taken.add((entry.kind, entry.scheme))
        entries.append(entry)
    return entries, broken


def _reason(exc: BaseException) -> str:
    cause = exc.__cause__ if isinstance(exc, DeviceURLError) and exc.__cause__ else exc
    return f"{type(cause).__name__}: {cause}"


def _builtins() -> list[DeviceEntry]:
    return [DeviceEntry(kind=k, scheme=s, target=t, origin="builtin")
            for (k, s), t in BUILTIN_DEVICES.items()]


def available_devices() -> list[DeviceEntry]:
    """Every usable registered device, builtins first; a plugin may not shadow a builtin."""
    entries = _builtins()
    return entries + _plugins({(e.kind, e.scheme) for e in entries})[0]


def broken_plugins() -> list[BrokenPlugin]:
    """The entry points that failed to load or to register, with the reason."""
    return _plugins({(e.kind, e.scheme) for e in _builtins()})[1]


def resolve(kind: str, url: str | DeviceURL) -> tuple[type[Device], DeviceURL]:
    """The implementation class for ``url`` as a ``kind`` device."""
    if kind not in DEVICE_KINDS:
        raise ValueError(f"unknown device kind {kind!r}; expected one of {DEVICE_KINDS}")
    parsed = url if isinstance(url, DeviceURL) else DeviceURL.parse(url)
    builtins = _builtins()
    plugins, broken = _plugins({(e.kind, e.scheme) for e in builtins})
    entries = [e for e in builtins + plugins if e.kind == kind]
    for entry in entries:
        if entry.scheme == parsed.scheme:
            return entry.load(), parsed
    for plugin in broken:
        if plugin.name.lower() == parsed.scheme:
            raise parsed.error(f"the plugin for scheme {parsed.scheme!r} ({plugin.target}, "
                               f"{plugin.origin}) is broken: {plugin.reason}")
    known = ", ".join(f"{e.scheme}://" for e in entries) or "none"
    raise parsed.error(f"no {kind} is registered for scheme {parsed.scheme!r}; known: {known}")


def create_device(kind: str, url: str | DeviceURL, context: DeviceContext) -> Device:
    """Build (not open) the ``kind`` device that ``url`` names."""
    cls, parsed = resolve(kind, url)
    return cls.from_url(parsed, context)
