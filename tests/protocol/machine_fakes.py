"""Small fake devices on a VirtualClock, to run one protocol state machine by itself.

The fake arm reaches a cell ``move_s`` after the command (or never, for the cells it is told
to stall on); the fake decoder answers each move's window as the protocol waits for it (a
decision, or a lost window). No simulator, no session runner: what a test sees is the
machine's own behaviour.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Self, TypeVar

from errloop.core.learning.grids import Cell
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import FeedbackConfig
from errloop.core.runtime.events import (
    ArrivalEvent,
    ErrPDecision,
    ErrPWindowLost,
    EventBus,
    EventLog,
    MoveCommanded,
    PhaseChanged,
)
from errloop.core.runtime.phases import MachineState
from errloop.devices.base import (
    Amplifier,
    DeviceContext,
    Manipulator,
    ManipulatorState,
    SafetyState,
    SampleChunk,
)
from errloop.devices.url import DeviceURL
from errloop.protocol.control import SessionControl
from errloop.protocol.devices import DeviceSet
from errloop.protocol.steps import StepContext

T = TypeVar("T")


class _NoLink:
    """A fake's lifecycle: nothing to connect to."""

    scheme = "fake"

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        return cls(context)  # type: ignore[call-arg]

    def _open(self, timeout: float) -> None:
        pass

    def _close(self) -> None:
        pass


class FakeArm(_NoLink, Manipulator):
    """Arrives ``move_s`` after each command; never arrives at a cell in ``stall_on``."""

    def __init__(self, context: DeviceContext, move_s: float = 0.5,
                 stall_on: Iterable[Cell] = ()) -> None:
        super().__init__(context, "arm")
        self.move_s, self.stall_on = move_s, set(stall_on)
        self.cell: Cell | None = None
        self.commands: list[tuple[float, Cell, int]] = []
        self.stops = 0
        self._arrived = context.clock.new_event()
        self._arrived.set()
        self._move = 0

    def move_to_cell(self, cell: Cell, trial: int = 0) -> None:
        clock = self.context.clock
        self.commands.append((clock.now(), cell, trial))
        self._move += 1
        self._arrived.clear()
        if cell not in self.stall_on:
            clock.call_later(self.move_s, lambda move=self._move: self._arrive(move, cell, trial))

    def _arrive(self, move: int, cell: Cell, trial: int) -> None:
        if move != self._move:  # a later command (or a stop) superseded this move
            return
        self.cell = cell
        self.context.bus.publish(ArrivalEvent(t=self.context.clock.now(), trial=trial,
                                              cell=cell))
        self._arrived.set()

    def stop(self) -> None:
        self.stops += 1
        self._move += 1

    def state(self) -> ManipulatorState:
        return ManipulatorState(t=self.context.clock.now(), joint_positions=(0.0,) * 6,
                                tool_position=(0.0, 0.0, 0.0), moving=not self._arrived.is_set(),
                                safety=SafetyState.NORMAL, cell=self.cell)

    def wait_until_arrived(self, timeout: float) -> bool:
        return self.context.clock.wait(self._arrived, timeout)


class IdleAmplifier(_NoLink, Amplifier):
    """An amplifier the state machines never read (the decoder fake stands in for the EEG)."""

    @property
    def channel_names(self) -> tuple[str, ...]:
        return ("Cz",)

    @property
    def sampling_rate(self) -> float:
        return 100.0

    def read(self, timeout: float) -> SampleChunk:
        raise AssertionError("a state machine read the EEG itself")


@dataclass
class WindowModel:
    """The part of an ErrP model the testing machine reads: where a move's window ends."""

    sampling_rate: float = 100.0
    start_sample: int = 20
    window_samples: int = 50


class FakeDecoder:
    """Answers each testing move after its window: ``answer(trial, is_error)`` is the
    decoded ErrP, or None for a lost window."""

    def __init__(self, ctx: StepContext, model: WindowModel,
                 answer: Callable[[int, bool], bool | None] = lambda trial, err: err) -> None:
        self.ctx, self.model, self.answer = ctx, model, answer
        self.close = ctx.bus.subscribe(MoveCommanded, self._on_move)

    def _on_move(self, move: MoveCommanded) -> None:
        m = self.model
        end = move.t + (m.start_sample + m.window_samples) / m.sampling_rate
        self.ctx.clock.call_at(end, lambda: self._answer(move))

    def _answer(self, move: MoveCommanded) -> None:
        decided = self.answer(move.trial, move.is_error)
        now, bus = self.ctx.clock.now(), self.ctx.bus
        if decided is None:
            bus.publish(ErrPWindowLost(t=now, trial=move.trial, reason="gap in the EEG"))
        else:
            bus.publish(ErrPDecision(t=now, trial=move.trial, is_error=decided,
                                     score=1.0 if decided else 0.0, delay=0.2))


@dataclass
class Rig:
    """A step context on a virtual clock, with its arm, control and event log."""

    clock: VirtualClock
    bus: EventBus
    arm: FakeArm
    control: SessionControl
    ctx: StepContext
    log: EventLog = field(repr=False)

    @classmethod
    def build(cls, move_s: float = 0.5, stall_on: Iterable[Cell] = ()) -> Rig:
        clock, bus = VirtualClock(), EventBus()
        log = EventLog(bus)
        context = DeviceContext(clock, bus)
        arm = FakeArm(context, move_s, stall_on)
        devices = DeviceSet(amplifier=IdleAmplifier(context, "amp"), manipulator=arm,
                            vibrotactile=None, camera=None)
        control = SessionControl(clock, bus)
        ctx = StepContext(devices=devices, clock=clock, bus=bus, control=control,
                          feedback=FeedbackConfig(), condition="V")
        return cls(clock, bus, arm, control, ctx, log)

    def run(self, step: Callable[[], T]) -> T:
        """Run ``step`` as the clock's participant (virtual time passes while it waits)."""
        with self.clock.participant():
            return step()

    def states(self, machine: str) -> list[str]:
        """The states the machine went through, in order (from its PhaseChanged events)."""
        return [e.phase.state for e in self.log.of_type(PhaseChanged)
                if isinstance(e.phase, MachineState) and e.phase.machine == machine]
