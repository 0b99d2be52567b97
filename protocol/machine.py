"""A small explicit state machine: states, triggers, transitions, and the events they emit.

Protocols declare their transition table up front, so it can be printed in the docs
(:meth:`StateMachine.table`) and an illegal step fails loudly instead of drifting.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from errloop.core.runtime.clock import Clock
from errloop.core.runtime.errors import SessionError
from errloop.core.runtime.events import EventBus, PhaseChanged
from errloop.core.runtime.phases import Machine, MachineState

__all__ = ["InvalidTransition", "StateMachine", "Transition"]


class InvalidTransition(SessionError):
    """A trigger that the current state does not accept."""


@dataclass(frozen=True)
class Transition:
    source: str
    trigger: str
    target: str
    note: str = ""


class StateMachine:
    def __init__(
        self,
        name: Machine,
        transitions: Iterable[Transition],
        initial: str,
        clock: Clock,
        bus: EventBus,
    ) -> None:
        self.name = name
        self.transitions = tuple(transitions)
        self._table = {(t.source, t.trigger): t for t in self.transitions}
        if len(self._table) != len(self.transitions):
            raise ValueError(f"{name}: a (state, trigger) pair is listed twice")
        self.states = sorted(
            {t.source for t in self.transitions} | {t.target for t in self.transitions}
        )
        if initial not in self.states:
            raise ValueError(f"{name}: initial state {initial!r} is not in the table")
        self.state = initial
        self.history: list[tuple[float, str]] = [(clock.now(), initial)]
        self._clock, self._bus = clock, bus

    def can(self, trigger: str) -> bool:
        return (self.state, trigger) in self._table

    def fire(self, trigger: str) -> str:
        """Take the transition for ``trigger``; publishes a :class:`PhaseChanged`."""
        transition = self._table.get((self.state, trigger))
        if transition is None:
            accepted = sorted(t for (s, t) in self._table if s == self.state)
            raise InvalidTransition(
                f"{self.name}: {trigger!r} is not accepted in state {self.state!r} "
                f"(accepted: {', '.join(accepted) or 'none'})"
            )
        previous, self.state = self.state, transition.target
        now = self._clock.now()
        self.history.append((now, self.state))
        if previous != self.state:
            self._bus.publish(
                PhaseChanged(t=now, phase=MachineState(self.name, self.state),
                             previous=MachineState(self.name, previous))
            )
        return self.state

    def table(self) -> str:
        """The transition table as Markdown."""
        rows = ["| state | trigger | next state | note |", "|---|---|---|---|"]
        rows += [f"| {t.source} | {t.trigger} | {t.target} | {t.note} |" for t in self.transitions]
        return "\n".join(rows)
