"""Device faults -> safe state: stop the robot and the cuffs, pause (or abort), recover.

Devices report health as :class:`DeviceCondition` events. Any condition other than ``ok``
stops the arm and the motors and pauses the protocol through :class:`SessionControl`
(policy ``abort`` ends the session instead). The cuffs are the exception: their loss is
handled by :class:`~errloop.protocol.tactile.TactileFeedback` (``feedback.on_cuffs_lost``:
pause, or continue visual-only). When every faulted device reports ``ok`` again, the
session resumes by itself (``recovery = "auto"``) or waits for the operator; a fault that
lasts longer than ``max_pause_s`` aborts.
"""

from __future__ import annotations

from errloop.core.config import FaultsConfig
from errloop.core.events import DeviceCondition

from .steps import StepContext

__all__ = ["FaultMonitor"]


class FaultMonitor:
    def __init__(self, config: FaultsConfig, ctx: StepContext) -> None:
        self.config, self.ctx = config, ctx
        self.faulted: dict[str, str] = {}
        self.history: list[DeviceCondition] = []
        self._unsubscribe = ctx.bus.subscribe(DeviceCondition, self._on_condition)

    def _is_cuffs(self, device: str) -> bool:
        cuffs = self.ctx.devices.vibrotactile
        return cuffs is not None and device == cuffs.name

    def _on_condition(self, event: DeviceCondition) -> None:
        self.history.append(event)
        ctx = self.ctx
        if self._is_cuffs(event.device):
            return  # the tactile feedback's lost-cuffs policy decides
        if event.condition == "ok":
            if self.faulted.pop(event.device, None) is None:
                return
            if not self.faulted and self.config.recovery == "auto":
                ctx.control.resume(f"{event.device} recovered")
            return
        self.faulted[event.device] = event.condition
        self._safe_state()
        detail = f" ({event.detail})" if event.detail else ""
        reason = f"{event.device}: {event.condition}{detail}"
        if self.config.policy == "abort":
            ctx.control.abort(reason)
            return
        ctx.control.pause(reason)
        ctx.clock.call_later(self.config.max_pause_s, lambda: self._expire(event.device))

    def _expire(self, device: str) -> None:
        if device in self.faulted:
            self.ctx.control.abort(
                f"{device} still faulted ({self.faulted[device]}) "
                f"after {self.config.max_pause_s} s")

    def _safe_state(self) -> None:
        """Robot stopped, motors off; a failure of the first does not skip the second."""
        devices = self.ctx.devices
        try:
            devices.manipulator.stop()
        finally:
            if devices.vibrotactile is not None and devices.vibrotactile.is_open:
                devices.vibrotactile.stop_all()

    def close(self) -> None:
        self._unsubscribe()
