"""Typed phases: listeners never split strings, and recordings keep their words."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from errloop.core.runtime.events import PhaseChanged, event_from_dict
from errloop.core.runtime.phases import (
    ControlState,
    Machine,
    MachineState,
    SessionPhase,
    parse_phase,
    phase_label,
)

PHASES = st.one_of(
    st.sampled_from([*SessionPhase, *ControlState]),
    st.builds(MachineState, st.sampled_from(list(Machine)),
              st.from_regex(r"[a-z_]{1,12}", fullmatch=True)))


@given(PHASES)
def test_a_phase_reads_back_from_its_recorded_word(phase):
    assert parse_phase(phase_label(phase)) == phase
    assert parse_phase(phase) is phase


@given(PHASES, st.one_of(st.none(), PHASES))
def test_a_phase_change_round_trips_through_the_recording(phase, previous):
    event = PhaseChanged(t=2.5, phase=phase, previous=previous)
    recorded = json.loads(json.dumps(event.to_dict()))
    assert recorded["phase"] == phase_label(phase)
    assert event_from_dict(recorded) == event


@pytest.mark.parametrize(("phase", "word"), [
    (SessionPhase.TRAINING, "training"),
    (SessionPhase.ROUTE_LEARNING, "route_learning"),
    (MachineState(Machine.TESTING, "listening"), "testing.listening"),
    (MachineState(Machine.TRAINING, "ready"), "training.ready"),
    (ControlState.PAUSED, "control.paused"),
])
def test_the_recorded_words_are_the_ones_recordings_always_held(phase, word):
    assert phase_label(phase) == word
    assert PhaseChanged(t=0.0, phase=phase).to_dict()["phase"] == word


@pytest.mark.parametrize("word", ["", "weird", "control.", "control.sleeping", "arm.moving",
                                  "testing."])
def test_an_unknown_phase_word_is_named(word):
    with pytest.raises(ValueError, match="unknown phase"):
        parse_phase(word)
