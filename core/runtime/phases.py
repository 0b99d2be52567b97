"""Where a session is: its phase, a protocol machine's state, or the operator's control state.

A :class:`~errloop.core.runtime.events.PhaseChanged` carries one of three typed values, so
a listener asks ``isinstance(phase, ControlState)`` instead of splitting a string. The
recording keeps the words it always had ("training", "testing.listening",
"control.paused"): :func:`phase_label` writes them and :func:`parse_phase` is the one place
that reads them back.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["ControlState", "Machine", "MachineState", "Phase", "SessionPhase", "parse_phase",
           "phase_label"]


class SessionPhase(enum.StrEnum):
    """The session's phases, in the order they come."""

    TRAINING = "training"
    CALIBRATION = "calibration"
    ROUTE_LEARNING = "route_learning"
    TARGET_LEARNING = "target_learning"
    DONE = "done"


class ControlState(enum.StrEnum):
    """The operator's (or a fault policy's) control over a running session."""

    RUNNING = "running"
    PAUSED = "paused"
    ABORTED = "aborted"


class Machine(enum.StrEnum):
    """The protocol's state machines."""

    TRAINING = "training"
    TESTING = "testing"


@dataclass(frozen=True)
class MachineState:
    """A state of one protocol machine (its states are the names in its transition table)."""

    machine: Machine
    state: str

    def __str__(self) -> str:
        return f"{self.machine.value}.{self.state}"


Phase = SessionPhase | ControlState | MachineState

_CONTROL = "control"


def phase_label(phase: Phase) -> str:
    """The word a recording holds for ``phase``."""
    if isinstance(phase, ControlState):
        return f"{_CONTROL}.{phase.value}"
    return str(phase)


def parse_phase(label: str | Phase) -> Phase:
    """The phase of a recorded word (a phase passes through); ``ValueError`` names an
    unknown one."""
    if isinstance(label, SessionPhase | ControlState | MachineState):
        return label
    head, dot, tail = str(label).partition(".")
    try:
        if not dot:
            return SessionPhase(head)
        if head == _CONTROL:
            return ControlState(tail)
        if tail:
            return MachineState(Machine(head), tail)
    except ValueError:
        pass
    raise ValueError(f"unknown phase {label!r}")
