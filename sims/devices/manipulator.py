"""Simulated manipulator: the MuJoCo UR5 in-process, in session time (``sim://``).

A move is planned in joint space (inverse kinematics of the target cell, a quintic within
the joint limits). By default the arm follows the plan exactly and MuJoCo computes the
kinematics (a 1200-move session costs well under a second of arm simulation);
``physics=true`` executes the plan with the MuJoCo servo dynamics instead. The simulation
is advanced lazily, only up to the session time someone looks at (an event timer,
:meth:`state`), so it runs the same in virtual and in real time. Onset and arrival events
carry the simulator's ground-truth times: the tick the arm started moving and the tick it
arrived at the cell.

URL: ``sim://?move_s=1.0&latency_s=0.05&physics=false&lag_joint=-1&lag_factor=0.05``
(``move_s`` defaults to the session's ``feedback.move_duration_s``; ``latency_s``:
command-to-motion delay of the robot side; ``lag_joint``: index of a joint with a
weak servo, a simulated fault that needs ``physics``, which it turns on).
"""

from __future__ import annotations

from typing import Self

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpaceError
from errloop.core.runtime.events import ArrivalEvent, Condition, DeviceCondition, MovementOnset
from errloop.devices.base import (
    DeviceContext,
    DeviceError,
    Manipulator,
    ManipulatorState,
    SafetyState,
)
from errloop.devices.url import DeviceURL
from errloop.sims.arm.mujoco_ur5 import BackendError, MujocoUR5Backend

__all__ = ["SimManipulator"]

#: How often an unfinished move is checked again after its planned end (session seconds).
ARRIVAL_POLL_S = 0.02


class SimManipulator(Manipulator):
    scheme = "sim"
    summary = "MuJoCo UR5 in-process, session time (sim://?move_s=1.0&latency_s=0.05)"

    def __init__(
        self,
        context: DeviceContext,
        move_duration: float | None = None,
        onset_latency: float = 0.05,
        lag_joint: int = -1,
        lag_factor: float = 0.05,
        physics: bool = False,
        name: str = "sim-manipulator",
    ) -> None:
        super().__init__(context, name)
        settings = context.settings
        #: Seconds per move (default: the session's feedback.move_duration_s).
        self.move_duration = move_duration or settings.move_duration_s
        self.onset_latency = onset_latency
        self.space = settings.space
        #: The only cells a move may go to: those of the session's grids.
        self.cells: frozenset[Cell] = frozenset(settings.cells)
        # kinematic by default (a session of 1200 moves must take seconds); with physics,
        # 4 ms steps under the 125 Hz servo are as accurate as 2 ms here at half the cost
        self.backend = MujocoUR5Backend(
            self.space, cells=self.cells, physics_dt=0.004, physics=physics
        )
        if lag_joint >= 0:
            self.backend.lag_joint(lag_joint, lag_factor)
        self._t_base = 0.0
        self._cell: Cell | None = (0, 0)
        self._generation = 0
        self._busy = False
        self._aborted = False
        self._arrived = context.clock.new_event()
        self._arrived.set()

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"move_s", "latency_s", "lag_joint", "lag_factor", "physics"})
        move = url.param("move_s", float, None)
        latency = url.param("latency_s", float, 0.05)
        if move is not None and not 0.05 <= move <= 10:
            raise url.error(f"parameter 'move_s'={move}: expected 0.05-10 s")
        if not 0 <= latency <= 1:
            raise url.error(f"parameter 'latency_s'={latency}: expected 0-1 s")
        lag_joint = url.param("lag_joint", int, -1)
        if not -1 <= lag_joint <= 5:
            raise url.error(f"parameter 'lag_joint'={lag_joint}: expected a joint 0-5 (-1: none)")
        lag_factor = url.param("lag_factor", float, 0.05)
        if not 0 < lag_factor <= 1:
            raise url.error(f"parameter 'lag_factor'={lag_factor}: expected 0 < factor <= 1")
        return cls(
            context,
            move,
            latency,
            lag_joint=lag_joint,
            lag_factor=lag_factor,
            physics=url.param("physics", bool, False),
        )

    def _open(self, timeout: float) -> None:
        self._t_base = self.context.clock.now()

    def _close(self) -> None:
        self.stop()

    # -- time ---------------------------------------------------------------------------

    def _sync(self) -> None:
        """Bring the physics up to the session clock."""
        self.backend.advance_to(self.context.clock.now() - self._t_base)

    def _session_time(self, backend_t: float) -> float:
        return backend_t + self._t_base

    # -- commands -----------------------------------------------------------------------

    def cell_position(self, cell: Cell) -> np.ndarray:
        return self.space.cell_position(cell)

    def move_to_cell(self, cell: Cell, trial: int = 0) -> None:
        self._require_open()
        cell = (int(cell[0]), int(cell[1]))
        if cell not in self.cells:
            raise DeviceError(f"{self.name}: cell {cell} is not a configured grid cell")
        try:
            q = self.space.joints_for_cell(cell)
        except TaskSpaceError as exc:
            raise DeviceError(f"{self.name}: {exc}") from None
        self._start(q, trial, cell)

    def move_to_pose(self, position: tuple[float, float, float], trial: int = 0) -> None:
        """Move the tool to ``position`` (in the safety box); no onset/arrival events."""
        self._require_open()
        try:
            q = self.space.joints_for_position(position)
        except TaskSpaceError as exc:
            raise DeviceError(f"{self.name}: {exc}") from None
        self._start(q, trial, None)

    def _start(self, q: np.ndarray, trial: int, cell: Cell | None) -> None:
        clock, bus = self.context.clock, self.context.bus
        self._sync()
        if self.backend.safety_state() is not SafetyState.NORMAL:
            raise DeviceError(
                f"{self.name}: {self.backend.safety_state().value} "
                f"({self.backend.safety_reason}); rearm() first"
            )
        if self._busy:
            raise DeviceError(f"{self.name}: move to {cell} commanded while still moving")
        duration = self.space.move_duration(self.backend.target, q, self.move_duration)
        self._generation += 1
        generation = self._generation
        self._busy = True
        self._aborted = False
        self._cell = None
        self._arrived.clear()
        n_arrivals = len(self.backend.arrivals)

        def start() -> None:
            if generation != self._generation:
                return
            self._sync()
            n_starts = len(self.backend.motion_starts)
            try:
                self.backend.move_joints(q, duration)
            except BackendError as exc:
                self._finish(generation)
                bus.publish(
                    DeviceCondition(
                        t=clock.now(),
                        device=self.name,
                        condition=Condition.COMMAND_REJECTED,
                        detail=str(exc),
                    )
                )
                return
            if cell is not None and len(self.backend.motion_starts) > n_starts:
                t_onset = self._session_time(self.backend.motion_starts[-1])
                bus.publish(MovementOnset(t=t_onset, trial=trial, cell=cell))
            clock.call_at(clock.now() + duration, check)

        def check() -> None:
            if generation != self._generation:
                return
            self._sync()
            if len(self.backend.arrivals) > n_arrivals:
                t_arrival = self._session_time(self.backend.arrivals[-1])
                self._cell = cell
                self._finish(generation)
                if cell is not None:
                    bus.publish(ArrivalEvent(t=t_arrival, trial=trial, cell=cell))
            else:
                clock.call_at(clock.now() + ARRIVAL_POLL_S, check)

        clock.call_at(clock.now() + self.onset_latency, start)

    def _finish(self, generation: int) -> None:
        if generation == self._generation:
            self._busy = False
            self._arrived.set()

    def _abort(self) -> None:
        """The current move will not arrive: waiters return False now."""
        self._generation += 1
        self._busy = False
        self._aborted = True
        self._arrived.set()

    def stop(self) -> None:
        self._sync()
        was_busy = self._busy
        self.backend.stop()
        if was_busy:
            self._abort()

    def protective_stop(self, reason: str = "simulated protective stop") -> None:
        """Simulated fault: the arm stops; moves fail until :meth:`rearm`."""
        self._sync()
        self.backend.protective_stop(reason)
        if self._busy:
            self._abort()
        self.context.bus.publish(
            DeviceCondition(
                t=self.context.clock.now(),
                device=self.name,
                condition=Condition.PROTECTIVE_STOP,
                detail=reason,
            )
        )

    def rearm(self) -> None:
        self._sync()
        was = self.backend.safety_state()
        self.backend.rearm()
        if was is not SafetyState.NORMAL:
            self.context.bus.publish(
                DeviceCondition(
                    t=self.context.clock.now(), device=self.name, condition=Condition.OK,
                    detail="re-armed",
                )
            )

    def state(self) -> ManipulatorState:
        self._sync()
        pose = self.backend.tool_pose()
        return ManipulatorState(
            t=self.context.clock.now(),
            joint_positions=tuple(float(v) for v in self.backend.joint_positions()),
            tool_position=(float(pose[0]), float(pose[1]), float(pose[2])),
            moving=self._busy or self.backend.is_moving(),
            safety=self.backend.safety_state(),
            cell=self._cell,
        )

    def wait_until_arrived(self, timeout: float) -> bool:
        """True once the move arrived; False on timeout or when it was stopped."""
        return self.context.clock.wait(self._arrived, timeout) and not self._aborted
