"""Training phase (paper §2): pre-programmed moves on the 1-D grid, 25% of them wrong.

An iteration starts at the middle cell with a random end target and ends on the target;
the return to the middle is not a trial. Trials are split into sub-sessions whose grid
orientation alternates (horizontal, vertical, ...), so all four directions appear. An
error move that would leave the grid is drawn again as a correct move.

The phase keeps its progress in :class:`TrainingState` (JSON-ready), saved after every
trial, so a resumed session continues from the last completed trial.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from errloop.core.learning.grids import Cell, Grid, line_grid
from errloop.core.learning.move_plan import plan_move
from errloop.core.runtime.config import TrainingConfig
from errloop.core.runtime.events import IterationEnded
from errloop.core.runtime.phases import Machine
from errloop.protocol.machine import StateMachine, Transition
from errloop.protocol.steps import StepContext, execute_move, return_to_start

__all__ = ["TRAINING_TRANSITIONS", "TrainingProtocol", "TrainingState", "TrainingTrial"]

PHASE = Machine.TRAINING

TRAINING_TRANSITIONS = (
    Transition("idle", "start", "ready", "first sub-session begins (or resume)"),
    Transition("ready", "command", "moving", "cursor (and VT vibration) at command time"),
    Transition("moving", "arrived", "waiting", "robot reached the commanded cell"),
    Transition("waiting", "interval_elapsed", "ready", "2.5 s after the command: next move"),
    Transition("waiting", "target_reached", "returning", "iteration over: back to the middle"),
    Transition("returning", "at_start", "ready", "back at the middle (not a trial)"),
    Transition("waiting", "trials_done", "done", "all trials made"),
    Transition("ready", "return", "returning", "resumed just before a return move"),
    Transition("ready", "trials_done", "done", "resumed with every trial made"),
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


@dataclass
class TrainingState:
    """Where the phase is; after a trial, what happens next and when."""

    trials_done: int = 0
    subsession: int = 0  # index into the orientations
    made_in_subsession: int = 0
    iteration: int = 0
    steps: int = 0  # trials of the current iteration
    cell: Cell = (0, 0)
    target: Cell | None = None  # None: the next trial starts a new iteration
    next_t: float = 0.0  # session time of the next command (or return move)
    returning: bool = False  # the next action is the return to the middle

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingState:
        d = dict(data)
        d["cell"] = tuple(d["cell"])
        d["target"] = tuple(d["target"]) if d["target"] is not None else None
        return cls(**d)


class TrainingProtocol:
    """Runs (or continues) the training phase; ``on_trial`` sees every completed trial."""

    def __init__(
        self,
        config: TrainingConfig,
        ctx: StepContext,
        rng: np.random.Generator,
        state: TrainingState | None = None,
        on_trial: Callable[[TrainingTrial, TrainingState], None] | None = None,
    ) -> None:
        self.config, self.ctx, self.rng = config, ctx, rng
        self.state = state or TrainingState(next_t=ctx.clock.now())
        self.on_trial = on_trial
        self.machine = StateMachine(Machine.TRAINING, TRAINING_TRANSITIONS, "idle", ctx.clock,
                                    ctx.bus)
        self.trials: list[TrainingTrial] = []

    def subsession_sizes(self) -> list[int]:
        k = len(self.config.orientations)
        base, extra = divmod(self.config.trials, k)
        return [base + (1 if i < extra else 0) for i in range(k)]

    def grid(self) -> Grid:
        return line_grid(self.config.grid_length, self.config.orientations[self.state.subsession])

    def run(self) -> list[TrainingTrial]:
        st, clock, sizes = self.state, self.ctx.clock, self.subsession_sizes()
        timeout = self.config.inter_move_s + 5.0
        self.machine.fire("start")
        while st.trials_done < self.config.trials:
            clock.sleep_until(st.next_t)
            if st.returning:
                return_to_start(self.ctx, self.machine, st, self.grid().start,
                                self.config.inter_move_s, timeout)
            elif self.machine.state == "waiting":
                self.machine.fire("interval_elapsed")
            grid = self.grid()
            if st.target is None:
                st.iteration += 1
                st.target = grid.target_pairs[0][int(self.rng.integers(2))]
                st.cell, st.steps = grid.start, 0
            nxt = plan_move(grid, st.cell, st.target, self.config.error_rate, self.rng)
            trial = st.trials_done + 1
            self.machine.fire("command")
            t = execute_move(self.ctx, PHASE, trial, st.iteration, grid, st.cell, nxt,
                             st.target, timeout)
            self.machine.fire("arrived")
            record = TrainingTrial(trial, st.subsession + 1, grid.name.split("-")[-1], st.cell,
                                   nxt, st.target, grid.is_error(st.cell, nxt, st.target), t)
            self.trials.append(record)
            st.trials_done, st.made_in_subsession, st.cell = trial, st.made_in_subsession + 1, nxt
            st.steps += 1
            st.next_t = t + self.config.inter_move_s
            sub_over = st.made_in_subsession >= sizes[st.subsession]
            if nxt == st.target or sub_over:
                self.ctx.bus.publish(IterationEnded(t=clock.now(), phase=PHASE,
                                                    iteration=st.iteration, steps=st.steps,
                                                    target=st.target))
                st.target = None
                st.returning = st.trials_done < self.config.trials
                if sub_over and st.subsession + 1 < len(sizes):
                    st.subsession, st.made_in_subsession = st.subsession + 1, 0
            if self.on_trial is not None:
                self.on_trial(record, st)
        clock.sleep_until(st.next_t)
        self.machine.fire("trials_done")
        return self.trials
