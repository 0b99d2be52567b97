"""Device faults -> safe state: stop the robot and the cuffs, pause (or abort), recover.

Devices report health as :class:`DeviceCondition` events. Any condition other than ``ok``
stops the arm and the motors and pauses the protocol through :class:`SessionControl`
(policy ``abort`` ends the session instead). The cuffs are the exception: their loss is
handled by :class:`~errloop.protocol.tactile.TactileFeedback` (``feedback.on_cuffs_lost``:
pause, or continue visual-only). When every faulted device reports ``ok`` again, the
session resumes by itself (``recovery = "auto"``) or waits for the operator; a fault that
lasts longer than ``max_pause_s`` aborts.

A condition usually comes from a driver's own I/O task, and the safe state needs that very
task (``stop()`` waits for an acknowledgement it reads): so the protocol is paused at once,
from any task, and the rest — stopping the devices, resuming — runs in order on the
session's ``faults`` task, on either clock (the real drivers run in virtual time too; there
the faults task is one more participant, deterministic per seed).
"""

from __future__ import annotations

import collections
import logging
import threading

from errloop.core.runtime.clock import Task
from errloop.core.runtime.config import FaultsConfig
from errloop.core.runtime.events import Condition, DeviceCondition
from errloop.devices.base import DeviceError
from errloop.protocol.steps import StepContext

__all__ = ["FaultMonitor"]

log = logging.getLogger("errloop.faults")

_IDLE_WAIT_S = 1.0  # how long the faults task waits for work before looking again


class FaultMonitor:
    def __init__(self, config: FaultsConfig, ctx: StepContext) -> None:
        self.config, self.ctx = config, ctx
        self.faulted: dict[str, Condition] = {}
        self.history: list[DeviceCondition] = []
        self._pending: collections.deque[DeviceCondition] = collections.deque()
        self._lock = threading.Lock()
        self._wake = ctx.clock.new_event()
        self._closing = False
        self._task: Task | None = ctx.clock.spawn(self._work, "faults")
        self._unsubscribe = ctx.bus.subscribe(DeviceCondition, self._on_condition)

    def _is_cuffs(self, device: str) -> bool:
        cuffs = self.ctx.devices.vibrotactile
        return cuffs is not None and device == cuffs.name

    def _on_condition(self, event: DeviceCondition) -> None:
        self.history.append(event)
        if self._is_cuffs(event.device):
            return  # the tactile feedback's lost-cuffs policy decides
        if self._task is None:
            self._handle(event)
            return
        if self._task.done:
            self._task.join(0.0)  # the faults task failed: say so here, not never
        if event.condition is not Condition.OK and self.config.policy != "abort":
            self.ctx.control.pause(self._reason(event))  # no new command starts meanwhile
        with self._lock:
            self._pending.append(event)
        self._wake.set()

    def _work(self) -> None:
        """The faults task: handle queued conditions in order, never on a driver's thread."""
        while True:
            self.ctx.clock.wait(self._wake, _IDLE_WAIT_S)
            self._wake.clear()
            while True:
                with self._lock:
                    if not self._pending:
                        break
                    event = self._pending.popleft()
                self._handle(event)
            if self._closing:
                return

    @staticmethod
    def _reason(event: DeviceCondition) -> str:
        detail = f" ({event.detail})" if event.detail else ""
        return f"{event.device}: {event.condition}{detail}"

    def _handle(self, event: DeviceCondition) -> None:
        ctx = self.ctx
        if event.condition is Condition.OK:
            if self.faulted.pop(event.device, None) is None:
                return
            if not self.faulted and self.config.recovery == "auto":
                ctx.control.resume(f"{event.device} recovered")
            return
        self.faulted[event.device] = event.condition
        self._safe_state()
        reason = self._reason(event)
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
        """Robot stopped, motors off; a failure of the first does not skip the second.

        A device that refuses the stop because its link is down stops itself: the robot
        server's watchdog stops the arm, the cuff controller its motors at its own link
        timeout. So the refusal is logged, and the session stays paused until the faulted
        device reports back (a second fault of the cuffs during a fault of the arm — the
        cable pulled while the robot link drops — must not end the session)."""
        devices = self.ctx.devices
        stops = [devices.manipulator.stop]
        if devices.vibrotactile is not None and devices.vibrotactile.is_open:
            stops.append(devices.vibrotactile.stop_all)
        for stop in stops:
            try:
                stop()
            except DeviceError as exc:
                log.warning("safe state: %s", exc)

    def close(self) -> None:
        """Stop listening and end the faults task (its failure is logged: the session's
        other clean-up — recording, devices — must still run)."""
        self._unsubscribe()
        if self._task is not None:
            self._closing = True
            self._wake.set()
            try:
                self.ctx.clock.join(self._task, timeout=10.0)
            except Exception:
                log.exception("the faults task failed")
