"""Training phase (paper §2): pre-programmed moves on the 1-D grid, 25% of them wrong.

An iteration starts at the middle cell with a random end target and ends on the target;
the return to the middle is not a trial. Trials are split into sub-sessions whose grid
orientation alternates (horizontal, vertical, ...), so all four directions appear. An
error move that would leave the grid is drawn again as a correct move.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from errloop.core.clock import Clock
from errloop.core.config import FeedbackConfig, TrainingConfig
from errloop.core.events import CursorShown, EventBus, IterationEnded, MoveCommanded, TrialStarted
from errloop.core.grids import Cell, Grid, line_grid
from errloop.devices.base import DeviceError

from .devices import DeviceSet
from .machine import StateMachine, Transition

__all__ = ["TRAINING_TRANSITIONS", "TrainingProtocol", "TrainingTrial"]

PHASE = "training"

TRAINING_TRANSITIONS = (
    Transition("idle", "start", "ready", "first sub-session begins"),
    Transition("ready", "command", "moving", "cursor (and vibration) at command time"),
    Transition("moving", "arrived", "waiting", "robot reached the commanded cell"),
    Transition("waiting", "interval_elapsed", "ready", "next move of the iteration"),
    Transition("waiting", "target_reached", "returning", "iteration over: back to the middle"),
    Transition("returning", "at_start", "ready", "back at the middle (not a trial)"),
    Transition("waiting", "trials_done", "done", "all trials made"),
)


@dataclass(frozen=True)
class TrainingTrial:
    trial: int
    subsession: int
    orientation: str
    from_cell: Cell
    to_cell: Cell
    target: Cell
    is_error: bool
    t: float  # command time


def plan_move(
    grid: Grid, cell: Cell, target: Cell, error_rate: float, rng: np.random.Generator
) -> Cell:
    """The pre-programmed next cell: away from the target with ``error_rate``, else towards.

    An error that would leave the grid is drawn again as a correct move (spec resolution).
    """
    towards = [n for n in grid.neighbours(cell) if not grid.is_error(cell, n, target)]
    away = [n for n in grid.neighbours(cell) if grid.is_error(cell, n, target)]
    if rng.random() < error_rate and away:
        return away[int(rng.integers(len(away)))]
    return towards[int(rng.integers(len(towards)))]


class TrainingProtocol:
    """Runs the training phase on the session's devices; returns the trials it made."""

    def __init__(
        self,
        config: TrainingConfig,
        feedback: FeedbackConfig,
        condition: str,
        devices: DeviceSet,
        clock: Clock,
        bus: EventBus,
        rng: np.random.Generator,
        on_trial: Callable[[TrainingTrial], None] | None = None,
    ) -> None:
        self.config, self.feedback, self.condition = config, feedback, condition
        self.devices, self.clock, self.bus, self.rng = devices, clock, bus, rng
        self.on_trial = on_trial
        self.machine = StateMachine(PHASE, TRAINING_TRANSITIONS, "idle", clock, bus)
        self.trials: list[TrainingTrial] = []
        self._iteration = 0

    def subsession_sizes(self) -> list[int]:
        k = len(self.config.orientations)
        base, extra = divmod(self.config.trials, k)
        return [base + (1 if i < extra else 0) for i in range(k)]

    def run(self) -> list[TrainingTrial]:
        self.machine.fire("start")
        for sub, (orientation, n_trials) in enumerate(
            zip(self.config.orientations, self.subsession_sizes(), strict=True), start=1
        ):
            grid = line_grid(self.config.grid_length, orientation)
            made = 0
            while made < n_trials:
                made += self._iteration_run(grid, sub, orientation, n_trials - made)
        self.machine.fire("trials_done")
        return self.trials

    def _iteration_run(self, grid: Grid, sub: int, orientation: str, budget: int) -> int:
        """One iteration from the middle to a random end (or until ``budget`` trials)."""
        self._iteration += 1
        target = grid.target_pairs[0][int(self.rng.integers(2))]
        cell, steps = grid.start, 0
        while cell != target and steps < budget:
            if self.machine.state == "waiting":
                self.machine.fire("interval_elapsed")
            nxt = plan_move(grid, cell, target, self.config.error_rate, self.rng)
            self._trial(sub, orientation, grid, cell, nxt, target)
            cell, steps = nxt, steps + 1
        self.bus.publish(
            IterationEnded(t=self.clock.now(), phase=PHASE, iteration=self._iteration,
                           steps=steps, target=target)
        )
        if len(self.trials) < self.config.trials:
            self.machine.fire("target_reached")
            self._return_to_start(grid)
            self.machine.fire("at_start")
        return steps

    def _trial(
        self, sub: int, orientation: str, grid: Grid, cell: Cell, nxt: Cell, target: Cell
    ) -> None:
        trial = len(self.trials) + 1
        t = self.clock.now()
        direction = grid.direction(cell, nxt)
        record = TrainingTrial(trial, sub, orientation, cell, nxt, target,
                               grid.is_error(cell, nxt, target), t)
        self.bus.publish(TrialStarted(t=t, phase=PHASE, trial=trial, iteration=self._iteration))
        self.bus.publish(MoveCommanded(t=t, phase=PHASE, trial=trial, from_cell=cell, to_cell=nxt,
                                       direction=direction, target=target,
                                       is_error=record.is_error))
        self.bus.publish(CursorShown(t=t, trial=trial, cell=nxt))
        if self.condition == "VT" and self.devices.vibrotactile is not None:
            self.devices.vibrotactile.vibrate_direction(
                direction, self.feedback.vibration_s, self.feedback.intensity, trial
            )
        self.machine.fire("command")
        self._move(nxt, trial)
        self.machine.fire("arrived")
        self.trials.append(record)
        if self.on_trial is not None:
            self.on_trial(record)
        self.clock.sleep_until(t + self.config.inter_move_s)

    def _move(self, cell: Cell, trial: int) -> None:
        manipulator = self.devices.manipulator
        manipulator.move_to_cell(cell, trial)
        timeout = self.config.inter_move_s + 5.0
        if not manipulator.wait_until_arrived(timeout):
            raise DeviceError(f"{manipulator.name} did not reach {cell} within {timeout} s")

    def _return_to_start(self, grid: Grid) -> None:
        t = self.clock.now()
        self._move(grid.start, trial=0)
        self.clock.sleep_until(t + self.config.inter_move_s)
