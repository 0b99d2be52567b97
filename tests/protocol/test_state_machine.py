"""The generic state machine: its table, its events, and a loud illegal step."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus, EventLog, PhaseChanged
from errloop.core.runtime.phases import Machine, MachineState
from errloop.protocol.machine import InvalidTransition, StateMachine, Transition
from errloop.protocol.testing import TESTING_TRANSITIONS
from errloop.protocol.training import TRAINING_TRANSITIONS

TABLES = {Machine.TRAINING: TRAINING_TRANSITIONS, Machine.TESTING: TESTING_TRANSITIONS}


def _machine(name: Machine = Machine.TRAINING) -> tuple[StateMachine, EventLog, VirtualClock]:
    clock, bus = VirtualClock(), EventBus()
    return StateMachine(name, TABLES[name], "idle", clock, bus), EventLog(bus), clock


@given(st.sampled_from(list(Machine)), st.lists(st.text("abcdefghijklmnopqrstuvwxyz_",
                                                        min_size=1, max_size=16), max_size=40))
def test_any_trigger_sequence_follows_the_table_or_fails_naming_the_state(name, triggers):
    machine, log, _ = _machine(name)
    table = {(t.source, t.trigger): t.target for t in TABLES[name]}
    triggers += [t.trigger for t in TABLES[name]]  # also the real ones, in table order
    for trigger in triggers:
        before = machine.state
        if (before, trigger) in table:
            assert machine.fire(trigger) == table[before, trigger]
        else:
            with pytest.raises(InvalidTransition, match=f"not accepted in state {before!r}"):
                machine.fire(trigger)
            assert machine.state == before
    published = [(e.previous, e.phase) for e in log.of_type(PhaseChanged)]
    visited = [s for _, s in machine.history]
    assert published == [(MachineState(name, a), MachineState(name, b))
                         for a, b in zip(visited, visited[1:], strict=False) if a != b]


def test_the_error_lists_what_the_state_accepts():
    machine, _, _ = _machine()
    with pytest.raises(InvalidTransition, match=r"accepted: start\)"):
        machine.fire("command")


def test_history_carries_the_session_time_of_each_step():
    machine, _, clock = _machine()
    with clock.participant():
        clock.sleep(1.5)
        machine.fire("start")
        clock.sleep(2.0)
        machine.fire("command")
    assert machine.history == [(0.0, "idle"), (1.5, "ready"), (3.5, "moving")]


def test_a_table_listing_a_pair_twice_or_lacking_its_initial_state_is_refused():
    clock, bus = VirtualClock(), EventBus()
    twice = [Transition("a", "go", "b"), Transition("a", "go", "c")]
    with pytest.raises(ValueError, match="listed twice"):
        StateMachine(Machine.TRAINING, twice, "a", clock, bus)
    with pytest.raises(ValueError, match="initial state 'z'"):
        StateMachine(Machine.TRAINING, [Transition("a", "go", "b")], "z", clock, bus)


def test_the_table_prints_as_markdown():
    machine, _, _ = _machine(Machine.TESTING)
    rows = machine.table().splitlines()
    assert rows[0] == "| state | trigger | next state | note |"
    assert len(rows) == 2 + len(TESTING_TRANSITIONS)
