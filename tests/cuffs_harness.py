"""Shared set-up for the cuff tests: a real driver against an emulator on a pty or CAN bus."""

from __future__ import annotations

import queue
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import DeviceCondition, EventBus, EventLog
from errloop.devices.base import DeviceContext
from errloop.devices.cuffs.cuff_link import CuffLink
from errloop.devices.registry import create_device
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import CanCuffEmulator, CuffEmulator, PtyCuffEmulator

#: Short timeouts so that loss and recovery happen within a test's patience.
FAST = "timeout_s=0.1&retries=3&keepalive_s=0.05&reconnect_s=0.05"
WAIT_S = 5.0


class Conditions:
    """DeviceCondition events as a queue, to wait for one without sleeping."""

    def __init__(self, bus: EventBus) -> None:
        self._queue: queue.Queue[DeviceCondition] = queue.Queue()
        self.seen: list[DeviceCondition] = []
        bus.subscribe(DeviceCondition, self._queue.put)

    def wait_for(self, condition: str, timeout: float = WAIT_S) -> DeviceCondition:
        while True:
            try:
                event = self._queue.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(
                    f"no {condition!r} condition within {timeout} s; saw "
                    f"{[e.condition for e in self.seen]}"
                ) from None
            self.seen.append(event)
            if event.condition == condition:
                return event


@dataclass
class Rig:
    clock: WallClock
    bus: EventBus
    log: EventLog
    conditions: Conditions
    controller: CuffController
    emulator: CuffEmulator
    cuffs: CuffLink


@contextmanager
def rig(
    transport: str, tmp_path: Path, params: str = FAST, open_driver: bool = True, **controller
) -> Iterator[Rig]:
    """Emulator + driver on ``transport`` ("serial" over a pty, or "can" on the virtual bus)."""
    clock, bus = WallClock(), EventBus()
    log, conditions = EventLog(bus), Conditions(bus)
    controller.setdefault("drift_ppm", 150.0)
    ctl = CuffController(clock, **controller)
    if transport == "serial":
        emulator: CuffEmulator = PtyCuffEmulator(ctl, tmp_path)
        url = f"serial://{emulator.port}?baud=115200&{params}"
    else:
        channel = f"test-{uuid.uuid4().hex[:8]}"
        emulator = CanCuffEmulator(ctl, channel, node=5)
        url = f"can://virtual/{channel}?node=5&{params}"
    emulator.start()
    try:
        cuffs = create_device("vibrotactile", url, DeviceContext(clock, bus))
        assert isinstance(cuffs, CuffLink)
        if open_driver:
            cuffs.open(timeout=5.0)
        try:
            yield Rig(clock, bus, log, conditions, ctl, emulator, cuffs)
        finally:
            cuffs.close()
    finally:
        emulator.close()
