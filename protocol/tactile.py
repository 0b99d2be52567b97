"""Vibrotactile feedback at command time, and the session's policy for lost cuffs.

The VT condition vibrates the cuffs of the commanded direction when a move is commanded.
If the cuffs' link is lost (a :class:`~errloop.core.runtime.events.DeviceCondition` ``link_lost``
from the driver, or a vibration that fails), ``feedback.on_cuffs_lost`` decides:

- ``"pause"``: pause the session (:class:`~errloop.protocol.control.SessionControl`); it
  resumes when the driver reports the link ``ok`` again. The protocol calls
  ``control.checkpoint()`` before each trial, so no trial runs without its vibration.
- ``"visual_only"``: go on without vibrations; a
  :class:`~errloop.core.runtime.events.FeedbackModeChanged` event marks in the recording from when
  to when the feedback was visual only.
"""

from __future__ import annotations

import threading

from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import FeedbackConfig
from errloop.core.runtime.events import Condition, DeviceCondition, EventBus, FeedbackModeChanged
from errloop.devices.base import DeviceError, Vibrotactile
from errloop.protocol.control import SessionControl

__all__ = ["TactileFeedback"]


class TactileFeedback:
    """Gives the command-time vibration and applies the lost-cuffs policy."""

    def __init__(
        self,
        cuffs: Vibrotactile,
        feedback: FeedbackConfig,
        clock: Clock,
        bus: EventBus,
        control: SessionControl | None = None,
    ) -> None:
        if feedback.on_cuffs_lost == "pause" and control is None:
            raise ValueError("on_cuffs_lost = 'pause' needs the session's SessionControl")
        self.cuffs, self.feedback, self.clock, self.bus = cuffs, feedback, clock, bus
        self.control = control
        self._lock = threading.Lock()
        self._lost = False
        self.close = bus.subscribe(DeviceCondition, self._on_condition)

    @property
    def tactile(self) -> bool:
        """True while vibrations are being given."""
        return not self._lost

    def on_command(self, direction: str, trial: int) -> float | None:
        """Vibrate for a commanded move; the start time, or None when none was given."""
        if self._lost:
            return None
        try:
            return self.cuffs.vibrate_direction(
                direction, self.feedback.vibration_s, self.feedback.intensity, trial
            )
        except DeviceError as exc:
            self._degrade(f"trial {trial}: {exc}")
            return None

    def _on_condition(self, event: DeviceCondition) -> None:
        if event.device != self.cuffs.name:
            return
        if event.condition is Condition.LINK_LOST:
            self._degrade(event.detail)
        elif event.condition is Condition.OK:
            self._restore(event.detail)

    def _degrade(self, reason: str) -> None:
        with self._lock:
            if self._lost:
                return
            self._lost = True
        if self.feedback.on_cuffs_lost == "pause":
            assert self.control is not None
            self.control.pause(f"{self.cuffs.name}: {reason}")
        else:
            self.bus.publish(FeedbackModeChanged(t=self.clock.now(), mode="visual",
                                                 reason=f"{self.cuffs.name}: {reason}"))

    def _restore(self, reason: str) -> None:
        with self._lock:
            if not self._lost:
                return
            self._lost = False
        if self.feedback.on_cuffs_lost == "pause":
            assert self.control is not None
            self.control.resume(f"{self.cuffs.name}: {reason}")
        else:
            self.bus.publish(FeedbackModeChanged(t=self.clock.now(), mode="visuotactile",
                                                 reason=f"{self.cuffs.name}: {reason}"))
