"""Simulated manipulator: a kinematic end effector moving between grid cells in session time.

The tool follows a minimum-jerk path from cell to cell; onset and arrival events are
published through clock timers at the times they happen, so the same code runs in
virtual and in real time.
"""

from __future__ import annotations

from typing import Self

import numpy as np

from errloop.core.events import ArrivalEvent, MovementOnset
from errloop.devices.base import (
    DeviceContext,
    DeviceError,
    Manipulator,
    ManipulatorState,
    SafetyState,
)
from errloop.devices.url import DeviceURL

__all__ = ["SimManipulator"]

Cell = tuple[int, int]


class SimManipulator(Manipulator):
    scheme = "sim"
    summary = "kinematic end effector in session time (sim://?move_s=1.0&latency_s=0.05)"

    def __init__(
        self,
        context: DeviceContext,
        move_duration: float = 1.0,
        onset_latency: float = 0.05,
        spacing: float = 0.05,
        name: str = "sim-manipulator",
    ) -> None:
        super().__init__(context, name)
        self.move_duration = move_duration
        self.onset_latency = onset_latency
        self.spacing = spacing
        self._origin = np.array([0.45, 0.0, 0.3])
        self._from = self._to = self._origin.copy()
        self._t_start = self._t_end = 0.0
        self._cell: Cell | None = (0, 0)
        self._arrived = context.clock.new_event()
        self._arrived.set()

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"move_s", "latency_s", "spacing"})
        move = url.param("move_s", float, 1.0)
        latency = url.param("latency_s", float, 0.05)
        if not 0.05 <= move <= 10:
            raise url.error(f"parameter 'move_s'={move}: expected 0.05-10 s")
        if not 0 <= latency <= 1:
            raise url.error(f"parameter 'latency_s'={latency}: expected 0-1 s")
        return cls(context, move, latency, url.param("spacing", float, 0.05))

    def _open(self, timeout: float) -> None:
        pass

    def _close(self) -> None:
        self.stop()

    def cell_position(self, cell: Cell) -> np.ndarray:
        return self._origin + self.spacing * np.array([0.0, cell[0], cell[1]])

    def _position(self, t: float) -> np.ndarray:
        if t <= self._t_start:
            return self._from
        if t >= self._t_end:
            return self._to
        s = (t - self._t_start) / (self._t_end - self._t_start)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        return self._from + s * (self._to - self._from)

    def move_to_cell(self, cell: Cell, trial: int = 0) -> None:
        self._require_open()
        clock, bus = self.context.clock, self.context.bus
        now = clock.now()
        if now < self._t_end:
            raise DeviceError(f"{self.name}: move to {cell} commanded while still moving")
        self._from = self._position(now)
        self._to = self.cell_position(cell)
        self._t_start = now + self.onset_latency
        self._t_end = self._t_start + self.move_duration
        self._cell = None
        self._arrived.clear()
        t_start, t_end = self._t_start, self._t_end

        def arrive() -> None:
            self._cell = cell
            self._arrived.set()
            bus.publish(ArrivalEvent(t=t_end, trial=trial, cell=cell))

        clock.call_at(
            t_start, lambda: bus.publish(MovementOnset(t=t_start, trial=trial, cell=cell))
        )
        clock.call_at(t_end, arrive)

    def stop(self) -> None:
        now = self.context.clock.now()
        if now < self._t_end:
            self._from = self._to = self._position(now)
            self._t_start = self._t_end = now

    def state(self) -> ManipulatorState:
        t = self.context.clock.now()
        return ManipulatorState(
            t=t,
            joint_positions=(),
            tool_position=tuple(float(v) for v in self._position(t)),
            moving=self._t_start <= t < self._t_end,
            safety=SafetyState.NORMAL,
            cell=self._cell,
        )

    def wait_until_arrived(self, timeout: float) -> bool:
        return self.context.clock.wait(self._arrived, timeout)
