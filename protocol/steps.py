"""One robot step, shared by training and testing: command -> cursor (and vibration) -> move.

The command time is time zero of the ErrP epoch: the cursor jumps to the commanded cell and,
in the VT condition, the cuffs vibrate the direction, at that instant; then the robot moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from errloop.core.learning.grids import Cell, Grid
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import FeedbackConfig
from errloop.core.runtime.events import (
    Condition,
    CursorShown,
    DeviceCondition,
    EventBus,
    MoveCommanded,
    TrialStarted,
)
from errloop.devices.base import DeviceError
from errloop.protocol.control import ControlState, SessionControl
from errloop.protocol.devices import DeviceSet
from errloop.protocol.machine import StateMachine
from errloop.protocol.tactile import TactileFeedback

__all__ = ["PhaseProgress", "StepContext", "execute_move", "reposition", "return_to_start"]


@dataclass
class StepContext:
    """What a phase needs to move the robot and give feedback."""

    devices: DeviceSet
    clock: Clock
    bus: EventBus
    control: SessionControl
    feedback: FeedbackConfig
    condition: str
    #: The VT vibration and the lost-cuffs policy (None: condition V or no cuffs).
    tactile: TactileFeedback | None = None


def _paused_since(ctx: StepContext, pauses: int) -> bool:
    """Paused now, or a pause came and went since ``pauses`` was read (a watchdog stop the
    robot side clears itself as soon as it hears the control side again)."""
    return ctx.control.state is ControlState.PAUSED or ctx.control.pauses != pauses


def _command_move(ctx: StepContext, cell: Cell, trial: int) -> None:
    """Command the move; one that failed because a fault paused the session meanwhile (the
    link went down with the command in flight) is commanded again after the resume."""
    while True:
        pauses = ctx.control.pauses
        try:
            ctx.devices.manipulator.move_to_cell(cell, trial)
            return
        except DeviceError:
            ctx.control.check_aborted()  # an abort meanwhile is the session's end, not this
            if not _paused_since(ctx, pauses):
                raise
        ctx.control.checkpoint()


def _move_and_wait(ctx: StepContext, cell: Cell, trial: int, timeout: float) -> None:
    """Move to ``cell``; a move cut short by a fault pause is re-issued after the resume."""
    manipulator = ctx.devices.manipulator
    pauses = ctx.control.pauses
    _command_move(ctx, cell, trial)
    while not manipulator.wait_until_arrived(timeout) or manipulator.state().cell != cell:
        ctx.control.check_aborted()  # aborted meanwhile (say, during a fault): say so
        if _paused_since(ctx, pauses):
            ctx.control.checkpoint()
            pauses = ctx.control.pauses
            _command_move(ctx, cell, trial)
            continue
        manipulator.stop()
        ctx.bus.publish(DeviceCondition(t=ctx.clock.now(), device=manipulator.name,
                                        condition=Condition.MOVE_TIMEOUT,
                                        detail=f"did not reach {cell} within {timeout} s"))
        raise DeviceError(f"{manipulator.name} did not reach {cell} within {timeout} s")


def execute_move(ctx: StepContext, phase: str, trial: int, iteration: int, grid: Grid,
                 cell: Cell, nxt: Cell, target: Cell, timeout: float) -> float:
    """Issue the move (cursor, vibration, robot) and wait for arrival; returns the command time."""
    ctx.control.checkpoint()
    t = ctx.clock.now()
    direction = grid.direction(cell, nxt)
    bus = ctx.bus
    bus.publish(TrialStarted(t=t, phase=phase, trial=trial, iteration=iteration))
    bus.publish(MoveCommanded(t=t, phase=phase, trial=trial, from_cell=cell, to_cell=nxt,
                              direction=direction, target=target,
                              is_error=grid.is_error(cell, nxt, target)))
    bus.publish(CursorShown(t=t, trial=trial, cell=nxt))
    if ctx.tactile is not None:
        ctx.tactile.on_command(direction, trial)
    _move_and_wait(ctx, nxt, trial, timeout)
    return t


def reposition(ctx: StepContext, cell: Cell, timeout: float) -> None:
    """Move without a trial (back to the start, or to the resume position)."""
    _move_and_wait(ctx, cell, 0, timeout)


class PhaseProgress(Protocol):
    """The part of a phase's saved state that the return move updates."""

    cell: Cell
    next_t: float
    returning: bool


def return_to_start(
    ctx: StepContext, machine: StateMachine, state: PhaseProgress, start: Cell,
    interval_s: float, timeout: float,
) -> None:
    """The move back to the start between iterations (not a trial), then the usual interval."""
    machine.fire("return" if machine.state == "ready" else "target_reached")
    ctx.control.checkpoint()
    reposition(ctx, start, timeout)
    state.returning, state.cell = False, start
    state.next_t += interval_s
    machine.fire("at_start")
    ctx.clock.sleep_until(state.next_t)
