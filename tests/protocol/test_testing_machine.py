"""The testing machine by itself: a fake arm and a fake decoder on a virtual clock."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.runtime import config as cfgs
from errloop.core.runtime.errors import DeviceError
from errloop.core.runtime.events import ErrPWindowLost, MoveCommanded, PhaseChanged
from errloop.core.runtime.phases import Machine, MachineState, SessionPhase
from errloop.protocol import testing as phase
from errloop.protocol.control import SessionAborted
from tests.protocol.machine_fakes import FakeDecoder, Rig, WindowModel

ALLOWED = {(t.source, t.target) for t in phase.TESTING_TRANSITIONS}
MODEL = WindowModel()


def _testing(rig: Rig, seed: int = 3, **config) -> phase.TestingProtocol:
    cfg = cfgs.TestingConfig(**{"trials": 10, "route_trials": 6, "grid_radius": 2, **config})
    return phase.TestingProtocol(cfg, cfgs.LearningConfig(), rig.ctx,
                                 MODEL,  # type: ignore[arg-type]
                           np.random.default_rng(seed), np.random.default_rng(seed + 1))


def _session_phases(rig: Rig) -> list[SessionPhase]:
    return [e.phase for e in rig.log.of_type(PhaseChanged) if isinstance(e.phase, SessionPhase)]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), trials=st.integers(1, 16), data=st.data(),
       lose=st.sampled_from([frozenset(), frozenset({1}), frozenset(range(1, 17, 2))]))
def test_every_run_follows_the_table_and_learns_from_each_answer(seed, trials, data, lose):
    route_trials = data.draw(st.integers(0, trials))
    rig = Rig.build()
    decoder = FakeDecoder(rig.ctx, MODEL, lambda trial, err: None if trial in lose else err)
    testing = _testing(rig, seed, trials=trials, route_trials=route_trials)
    steps = rig.run(testing.run)
    decoder.close()
    states = ["idle", *rig.states(Machine.TESTING)]
    assert all(pair in ALLOWED for pair in zip(states, states[1:], strict=False)), states
    assert states[-1] == "done"
    assert [s.trial for s in steps] == list(range(1, trials + 1))
    modes = ["route"] * route_trials + ["target"] * (trials - route_trials)
    assert [s.mode for s in steps] == modes
    for s in steps:  # a lost window is no decision; otherwise the decoder's answer
        assert s.decision == (None if s.trial in lose else s.is_error)
    assert testing.state.windows_lost == len(lose & set(range(1, trials + 1)))
    assert states.count("deciding") == trials - testing.state.windows_lost
    expected = [SessionPhase.ROUTE_LEARNING] if route_trials else []
    if route_trials < trials:
        expected.append(SessionPhase.TARGET_LEARNING)
    assert _session_phases(rig) == expected


def test_a_window_never_answered_is_given_up_after_the_grace():
    rig = Rig.build()
    testing = _testing(rig, trials=1, route_trials=1)  # no decoder answers at all
    (step,) = rig.run(testing.run)
    assert step.decision is None and testing.state.windows_lost == 1
    window_end = (MODEL.start_sample + MODEL.window_samples - 1) / MODEL.sampling_rate
    assert rig.states(Machine.TESTING)[3:5] == ["learning", "waiting"]
    moved = rig.log.of_type(MoveCommanded)[0].t
    learning_at = next(e.t for e in rig.log.of_type(PhaseChanged)
                       if e.phase == MachineState(Machine.TESTING, "learning"))
    assert learning_at == pytest.approx(moved + window_end + phase.TestingProtocol.EEG_GRACE_S)
    assert not rig.log.of_type(ErrPWindowLost)  # the machine's own give-up, not the decoder's


def test_an_abort_while_listening_leaves_the_trial_undone():
    rig = Rig.build()
    FakeDecoder(rig.ctx, MODEL, lambda trial, err: None)
    testing = _testing(rig, trials=4)
    rig.clock.call_at(2.5 + 0.6, lambda: rig.control.abort("cap off"))  # trial 2's window
    with pytest.raises(SessionAborted, match="cap off"):
        rig.run(testing.run)
    assert [s.trial for s in testing.steps] == [1]
    assert testing.machine.state == "listening"


def test_an_arm_that_never_arrives_fails_the_step():
    rig = Rig.build(stall_on=[(0, 1), (0, -1), (1, 0), (-1, 0)])  # every first step
    testing = _testing(rig)
    with pytest.raises(DeviceError, match="did not reach"):
        rig.run(testing.run)
    assert testing.steps == [] and testing.machine.state == "moving"
