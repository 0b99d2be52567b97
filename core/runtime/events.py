"""Typed, timestamped session events and a small publish/subscribe bus.

Every event carries ``t``: when the thing *happened* on the session clock (the EEG's
clock), not when it was published. Recorders, the decoder, the GUI and the simulated
person all listen on the same :class:`EventBus`.
"""

from __future__ import annotations

import dataclasses
import enum
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from errloop.core.learning.grids import Cell
from errloop.core.runtime.phases import Phase, parse_phase, phase_label

__all__ = [
    "ArrivalEvent",
    "Condition",
    "CursorShown",
    "DecoderUpdated",
    "DeviceCondition",
    "ErrPDecision",
    "ErrPWindowLost",
    "Event",
    "EventBus",
    "EventLog",
    "FeedbackModeChanged",
    "IterationEnded",
    "MoveCommanded",
    "MovementOnset",
    "PhaseChanged",
    "SessionResumed",
    "CalibrationFinished",
    "StimulusPerceived",
    "TrialStarted",
    "VibrationStarted",
    "event_from_dict",
]



@dataclass(frozen=True, kw_only=True)
class Event:
    """Base of all events; ``t`` is the session-clock time it happened."""

    t: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict with the event type under ``"type"``."""
        out: dict[str, Any] = {"type": type(self).__name__}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


@dataclass(frozen=True, kw_only=True)
class PhaseChanged(Event):
    """The session entered a phase, a protocol machine a state, or the control a state.

    Recorded as its words ("training", "testing.listening", "control.paused"); given as a
    word (an event read back from a recording) it is held as its typed :data:`Phase`."""

    phase: Phase
    previous: Phase | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "phase", parse_phase(self.phase))
        if self.previous is not None:
            object.__setattr__(self, "previous", parse_phase(self.previous))

    def to_dict(self) -> dict[str, Any]:
        previous = None if self.previous is None else phase_label(self.previous)
        return {**super().to_dict(), "phase": phase_label(self.phase), "previous": previous}


@dataclass(frozen=True, kw_only=True)
class TrialStarted(Event):
    phase: str
    trial: int  # 1-based within the phase
    iteration: int


@dataclass(frozen=True, kw_only=True)
class MoveCommanded(Event):
    """The control side issued a move (time zero of the ErrP epoch)."""

    phase: str
    trial: int
    from_cell: Cell
    to_cell: Cell
    direction: str  # "left" | "right" | "up" | "down"
    target: Cell  # the person's target (known to the protocol and the simulated person)
    is_error: bool  # the move increases the distance to ``target``


@dataclass(frozen=True, kw_only=True)
class CursorShown(Event):
    trial: int
    cell: Cell
    source: str = "protocol"  # "protocol" (command time) or "display" (reported draw time)


@dataclass(frozen=True, kw_only=True)
class VibrationStarted(Event):
    trial: int
    sites: tuple[str, ...]
    duration: float
    sent_t: float  # when the command was sent; ``t`` is when the controller started it


@dataclass(frozen=True, kw_only=True)
class MovementOnset(Event):
    trial: int
    cell: Cell


@dataclass(frozen=True, kw_only=True)
class ArrivalEvent(Event):
    trial: int
    cell: Cell


@dataclass(frozen=True, kw_only=True)
class ErrPDecision(Event):
    trial: int
    is_error: bool
    score: float
    delay: float
    latency: float = 0.0  # seconds from the window's end to the decision


@dataclass(frozen=True, kw_only=True)
class ErrPWindowLost(Event):
    """No decision for ``trial``: its EEG window was incomplete or overlapped a stream gap."""

    trial: int
    reason: str


@dataclass(frozen=True, kw_only=True)
class DecoderUpdated(Event):
    """The adaptive decoder learned from ``trial``'s window (after its decision): ``kind``
    "supervised" (``label`` from the task logic) or "unsupervised" (``label`` None); ``size``
    is the hinge loss of the decision's score or the re-centring shift; ``updates`` counts
    them so far; ``offset_s`` is how much later than the calibrated delay the decisions look
    from now on: the tracked offsets' mean under their weights (latency tracking; 0 without)."""

    trial: int
    kind: str
    label: bool | None
    size: float
    updates: int
    offset_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class IterationEnded(Event):
    phase: str
    iteration: int
    steps: int
    target: Cell


class Condition(enum.StrEnum):
    """A device's health as it reports it; the values are the recorded vocabulary."""

    OK = "ok"
    STREAM_LOST = "stream_lost"  # the EEG stream stalled or vanished
    LINK_LOST = "link_lost"
    FEEDBACK_LOST = "feedback_lost"  # the robot's state feedback stopped
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    COMMAND_REJECTED = "command_rejected"
    MOVE_TIMEOUT = "move_timeout"
    WATCHDOG_STOP = "watchdog_stop"  # the robot's own watchdog stopped the arm (heartbeat late)
    MOTOR_FAULT = "motor_fault"
    MONTAGE_MISMATCH = "montage_mismatch"
    BAD_SAMPLES = "bad_samples"  # non-finite samples
    OVERFLOW = "overflow"  # samples overwritten before they were read
    ENDED = "ended"  # a played-back recording reached its end
    FAILED = "failed"  # the driver's own thread failed


@dataclass(frozen=True, kw_only=True)
class DeviceCondition(Event):
    """A device reports a change of health (stream lost/restored, link lost, ...).

    ``condition`` may be given as its recorded string; it is held as a :class:`Condition`
    (an unknown one is a ``ValueError`` naming it)."""

    device: str
    condition: Condition
    detail: str = ""

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "condition", Condition(self.condition))
        except ValueError:
            known = ", ".join(c.value for c in Condition)
            raise ValueError(f"{self.device}: unknown device condition {self.condition!r} "
                             f"(one of {known})") from None


@dataclass(frozen=True, kw_only=True)
class SessionResumed(Event):
    """A session continues from a checkpoint; recorded events from ``from_t`` on are superseded."""

    from_t: float
    phase: str
    trial: int  # trials of ``phase`` already completed


@dataclass(frozen=True, kw_only=True)
class CalibrationFinished(Event):
    delay: float
    auc: float
    c: float
    e: float
    accepted: bool


@dataclass(frozen=True, kw_only=True)
class StimulusPerceived(Event):
    """A (simulated) person perceived a move; ``t`` is when, on the session clock."""

    trial: int
    is_error: bool  # the truth for the person's target
    judged_error: bool  # what the brain signals (an ErrP follows it when attended)
    attended: bool  # False: an attention lapse, no ErrP


@dataclass(frozen=True, kw_only=True)
class FeedbackModeChanged(Event):
    """The feedback given from now on changed (e.g. cuffs lost: visual only)."""

    mode: str  # "visual" | "visuotactile"
    reason: str = ""


_EVENT_TYPES: dict[str, type[Event]] = {}


def _register_types() -> None:
    stack = [Event]
    while stack:
        cls = stack.pop()
        _EVENT_TYPES[cls.__name__] = cls
        stack.extend(cls.__subclasses__())


def event_from_dict(data: dict[str, Any]) -> Event:
    """Inverse of :meth:`Event.to_dict` (lists become tuples again)."""
    if not _EVENT_TYPES or data.get("type") not in _EVENT_TYPES:
        _register_types()
    name = data.get("type")
    cls = _EVENT_TYPES.get(str(name))
    if cls is None:
        raise ValueError(f"unknown event type {name!r}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            value = data[f.name]
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


E = TypeVar("E", bound=Event)
Handler = Callable[[Any], None]


class EventBus:
    """Synchronous publish/subscribe by event type (subclasses match their bases).

    Handlers run in the publisher's thread, in subscription order; an exception in a
    handler propagates to the publisher so that nothing fails unseen.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[tuple[type[Event], Handler]] = []

    def subscribe(self, event_type: type[E], handler: Callable[[E], None]) -> Callable[[], None]:
        """Call ``handler`` for every published ``event_type``; returns an unsubscribe function."""
        entry = (event_type, handler)
        with self._lock:
            self._subscribers.append(entry)

        def unsubscribe() -> None:
            with self._lock:
                if entry in self._subscribers:
                    self._subscribers.remove(entry)

        return unsubscribe

    def publish(self, event: Event) -> None:
        with self._lock:
            handlers = [h for cls, h in self._subscribers if isinstance(event, cls)]
        for handler in handlers:
            handler(event)


class EventLog:
    """Collects every event published on a bus (for tests, reports and recordings)."""

    def __init__(self, bus: EventBus, event_type: type[Event] = Event) -> None:
        self.events: list[Event] = []
        self._lock = threading.Lock()
        self.close = bus.subscribe(event_type, self._append)

    def _append(self, event: Event) -> None:
        with self._lock:
            self.events.append(event)

    def of_type(self, event_type: type[E]) -> list[E]:
        with self._lock:
            return [e for e in self.events if isinstance(e, event_type)]
