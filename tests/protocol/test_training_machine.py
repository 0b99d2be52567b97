"""The training machine by itself: a fake arm on a virtual clock, no session runner."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.runtime.config import TrainingConfig
from errloop.core.runtime.errors import DeviceError
from errloop.core.runtime.events import Condition, DeviceCondition, IterationEnded, MoveCommanded
from errloop.core.runtime.phases import Machine
from errloop.protocol.control import SessionAborted, SessionControl
from errloop.protocol.machine import InvalidTransition
from errloop.protocol.training import TRAINING_TRANSITIONS, TrainingProtocol, TrainingState
from tests.protocol.machine_fakes import Rig

ALLOWED = {(t.source, t.target) for t in TRAINING_TRANSITIONS}


def _training(rig: Rig, seed: int = 1, state: TrainingState | None = None,
              **config) -> TrainingProtocol:
    cfg = TrainingConfig(**{"trials": 12, "grid_length": 5, "inter_move_s": 2.5, **config})
    return TrainingProtocol(cfg, rig.ctx, np.random.default_rng(seed), state=state)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), trials=st.integers(1, 30),
       error_rate=st.sampled_from([0.0, 0.25, 1.0]),
       orientations=st.sampled_from([["horizontal"], ["horizontal", "vertical"]]))
def test_every_run_follows_the_table_and_ends_done(seed, trials, error_rate, orientations):
    rig = Rig.build()
    training = _training(rig, seed, trials=trials, error_rate=error_rate,
                         orientations=orientations)
    made = rig.run(training.run)
    states = ["idle", *rig.states(Machine.TRAINING)]
    assert all(pair in ALLOWED for pair in zip(states, states[1:], strict=False)), states
    assert states[-1] == "done" and training.machine.state == "done"
    assert [t.trial for t in made] == list(range(1, trials + 1))
    moves = rig.log.of_type(MoveCommanded)
    assert [m.trial for m in moves] == list(range(1, trials + 1))
    gaps = np.diff([m.t for m in moves])
    assert np.all(gaps >= 2.5 - 1e-9)  # one move per inter-move interval, never sooner
    if error_rate == 0.0:
        assert not any(m.is_error for m in moves)
    for ended in rig.log.of_type(IterationEnded):  # an iteration ends on its target or with
        last = next(m for m in reversed(moves) if m.t <= ended.t)  # its sub-session
        assert last.to_cell == ended.target or last.trial in _subsession_ends(training)


def _subsession_ends(training: TrainingProtocol) -> set[int]:
    return set(np.cumsum(training.subsession_sizes()).tolist())


def test_a_move_that_never_arrives_times_out_with_a_condition():
    rig = Rig.build(stall_on=[(1, 0), (-1, 0)])  # the middle's neighbours on the line
    training = _training(rig, orientations=["horizontal"])
    with pytest.raises(DeviceError, match="did not reach"):
        rig.run(training.run)
    timeouts = [e for e in rig.log.of_type(DeviceCondition)
                if e.condition is Condition.MOVE_TIMEOUT]
    assert len(timeouts) == 1 and rig.arm.stops == 1
    assert timeouts[0].t == pytest.approx(2.5 + 5.0)  # the move's timeout: interval + 5 s
    assert training.machine.state == "moving"


def test_a_pause_holds_the_next_command_until_resumed():
    rig = Rig.build()
    training = _training(rig, trials=4, grid_length=7, orientations=["horizontal"])
    rig.clock.call_at(3.0, lambda: rig.control.pause("test"))  # after trial 2's command
    rig.clock.call_at(30.0, lambda: rig.control.resume("test"))
    rig.run(training.run)
    times = [m.t for m in rig.log.of_type(MoveCommanded)]
    assert times[:2] == pytest.approx([0.0, 2.5])
    # held while paused, then at once (the pause is polled every POLL_S of session time)
    assert times[2] == pytest.approx(30.0, abs=SessionControl.POLL_S)


def test_an_abort_ends_the_run_before_the_next_command():
    rig = Rig.build()
    training = _training(rig, trials=10, grid_length=7, orientations=["horizontal"])
    rig.clock.call_at(6.0, lambda: rig.control.abort("operator"))
    with pytest.raises(SessionAborted, match="operator"):
        rig.run(training.run)
    assert [m.trial for m in rig.log.of_type(MoveCommanded)] == [1, 2, 3]
    assert training.state.trials_done == 3


def test_a_resumed_state_before_a_return_takes_the_return_transition():
    rig = Rig.build()
    state = TrainingState(trials_done=3, iteration=1, cell=(2, 0), returning=True, next_t=0.0)
    training = _training(rig, state=state, trials=5, orientations=["horizontal"])
    rig.run(training.run)
    states = rig.states(Machine.TRAINING)
    assert states[:3] == ["ready", "returning", "ready"]
    assert rig.arm.commands[0][1:] == ((0, 0), 0)  # back to the middle: not a trial
    assert [m.trial for m in rig.log.of_type(MoveCommanded)] == [4, 5]


def test_a_resumed_finished_state_goes_straight_to_done():
    rig = Rig.build()
    training = _training(rig, state=TrainingState(trials_done=12), trials=12)
    assert rig.run(training.run) == []
    assert rig.states(Machine.TRAINING) == ["ready", "done"]
    with pytest.raises(InvalidTransition, match="'start' is not accepted in state 'done'"):
        training.machine.fire("start")
