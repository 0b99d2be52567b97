"""The session's device set, built from the config's URLs through the registry.

Every device gets the same context (clock, bus, explicit settings); a camera's also names
the session's arm, so a device that films it (a simulated camera) follows it by itself.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from errloop.core.runtime.config import DevicesConfig
from errloop.devices.base import Amplifier, Camera, Device, DeviceContext, Manipulator, Vibrotactile
from errloop.devices.registry import create_device

__all__ = ["DeviceSet"]


@dataclass
class DeviceSet:
    amplifier: Amplifier
    manipulator: Manipulator
    vibrotactile: Vibrotactile | None
    camera: Camera | None

    @classmethod
    def from_config(cls, config: DevicesConfig, context: DeviceContext) -> DeviceSet:
        def build(kind: str, url: str, ctx: DeviceContext = context) -> Device | None:
            return create_device(kind, url, ctx) if url else None

        amplifier = build("amplifier", config.amplifier)
        manipulator = build("manipulator", config.manipulator)
        if amplifier is None or manipulator is None:
            raise ValueError("a session needs an amplifier and a manipulator URL")
        return cls(
            amplifier=amplifier,  # type: ignore[arg-type]
            manipulator=manipulator,  # type: ignore[arg-type]
            vibrotactile=build("vibrotactile", config.vibrotactile),  # type: ignore[arg-type]
            camera=build("camera", config.camera,  # type: ignore[arg-type]
                         replace(context, arm=manipulator)),
        )

    def all(self) -> list[Device]:
        devices = [self.amplifier, self.manipulator, self.vibrotactile, self.camera]
        return [d for d in devices if d is not None]

    def open(self, timeout: float = 10.0) -> None:
        opened: list[Device] = []
        try:
            for device in self.all():
                device.open(timeout)
                opened.append(device)
        except BaseException:
            for device in reversed(opened):
                device.close()
            raise

    def close(self) -> None:
        """Close in reverse order (robot and cuffs stop before the EEG goes)."""
        errors = []
        for device in reversed(self.all()):
            try:
                device.close()
            except Exception as exc:  # close every device, then report
                errors.append(f"{device.name}: {exc}")
        if errors:
            raise RuntimeError("closing devices failed: " + "; ".join(errors))
