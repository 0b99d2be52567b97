"""The 1-D -> 2-D task change of the simulated person's ErrP at the first testing move."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import CursorShown, EventBus, MoveCommanded
from errloop.devices.base import DeviceContext
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.eeg import (
    _ERRP_CENTRE,
    _ERRP_SIGMA,
    PAPER_MONTAGE,
    ResponseModel,
    SyntheticEEG,
    TaskChange,
    _topography,
)
from errloop.sims.subjects.person import TESTING_TASK_CHANGE, PersonModel, SimulatedPerson
from errloop.sims.subjects.presets import subject_eeg

FS = 250.0  # 0.1 s = 25 samples exactly
STEADY = ResponseModel(amplitude_cv=0.0, jitter_s=0.0, lapse_rate=0.0, theta_gain=0.0)
FCZ = PAPER_MONTAGE.index("FCz")


def _errp(change: TaskChange | None, onset_s: float, change_s: float = 0.0) -> np.ndarray:
    """An attended error's ErrP alone (the response minus background and evoked part)."""
    out = []
    for is_error in (True, False):
        gen = SyntheticEEG(PAPER_MONTAGE, FS, 3, response=STEADY)
        if change is not None:
            gen.change_task(change_s * FS, change)
        gen.add_response(onset_s * FS, is_error)
        start, n = int(onset_s * FS), int(2.0 * FS)
        out.append(gen.samples(start, n) - gen.background_samples(start, n))
    return out[0] - out[1]


@settings(max_examples=15, deadline=None)
@given(factor=st.floats(0.2, 1.5), rate=st.floats(-0.9, 0.5), hours=st.floats(0.0, 1.0))
def test_amplitude_changes_by_the_factor_then_drifts_at_the_documented_rate(factor, rate, hours):
    change = TaskChange(amplitude_factor=factor, amplitude_drift_per_h=rate)
    got = _errp(change, 100.0 + hours * 3600, change_s=100.0)
    expected = _errp(None, 100.0 + hours * 3600) * factor * max(0.0, 1 + rate * hours)
    np.testing.assert_allclose(got, expected, atol=1e-9)


@pytest.mark.parametrize(("shift", "rate", "hours"), [(0.1, 0.0, 0.0), (0.04, 0.1, 0.6),
                                                       (0.0, 0.2, 1.0)])
def test_latency_shifts_then_drifts_at_the_documented_rate(shift, rate, hours):
    change = TaskChange(latency_shift_s=shift, latency_drift_s_per_h=rate)
    lag = round((shift + rate * hours) * FS)  # whole samples for these values
    got = _errp(change, 50.0 + hours * 3600, change_s=50.0)[:, FCZ]
    ref = _errp(None, 50.0 + hours * 3600)[:, FCZ]
    np.testing.assert_allclose(got[lag + 50:400], ref[50:400 - lag], atol=1e-6)


def test_the_topography_moves_by_the_shift():
    change = TaskChange(topography_shift=(0.1, -0.2))
    got = _errp(change, 10.0)
    peak = int(np.argmax(np.abs(got[:, FCZ])))
    gen = SyntheticEEG(PAPER_MONTAGE, FS, 3)
    centre = (_ERRP_CENTRE[0] + 0.1, _ERRP_CENTRE[1] - 0.2)
    topo = _topography(gen._positions, centre, _ERRP_SIGMA)
    np.testing.assert_allclose(got[peak] / got[peak, FCZ], topo / topo[FCZ], rtol=1e-9)


def test_responses_before_the_change_keep_the_training_errp():
    gen = SyntheticEEG(PAPER_MONTAGE, FS, 3, response=STEADY)
    before = gen.add_response(10 * FS, True)
    gen.change_task(20 * FS, TESTING_TASK_CHANGE)
    late_registered = gen.add_response(15 * FS, True)  # perceived before the change
    after = gen.add_response(20 * FS, True)
    assert not before.task_changed and not late_registered.task_changed and after.task_changed
    assert after.drift_s == pytest.approx(TESTING_TASK_CHANGE.latency_shift_s)
    assert gen.task_change == (20 * FS, TESTING_TASK_CHANGE)
    with pytest.raises(ValueError, match="already changed"):
        gen.change_task(30 * FS, TESTING_TASK_CHANGE)
    with pytest.raises(ValueError, match="amplitude_factor"):
        TaskChange(amplitude_factor=-0.1)


def _session(model: PersonModel, n_training: int, n_testing: int, seed: int = 4):
    """A person watching training then testing moves 2.5 s apart; the amplifier's EEG."""
    clock, bus = VirtualClock(), EventBus()
    amp = SimAmplifier(DeviceContext(clock, bus), subject_eeg("S02", seed, sampling_rate=FS),
                       person=model)
    rng = np.random.default_rng(seed)
    with clock.participant():
        amp.open()
        for k in range(1, n_training + n_testing + 1):
            t = 1.0 + 2.5 * k
            phase = "training" if k <= n_training else "testing"
            nxt = (-1, 0) if rng.random() < 0.3 else (1, 0)
            bus.publish(MoveCommanded(t=t, phase=phase, trial=k, from_cell=(0, 0), to_cell=nxt,
                                      direction="right", target=(3, 0), is_error=False))
            bus.publish(CursorShown(t=t, trial=k, cell=nxt))
        amp.close()
    return amp.generator


def test_the_change_comes_at_the_first_testing_move_and_training_eeg_is_bit_identical():
    """With the task change the training phase's EEG is, sample for sample, the EEG without
    it (the same draws, the same responses); the first testing move's ErrP is the new one."""
    changed = _session(PersonModel(), 40, 20)
    plain = _session(PersonModel(task_change=None, lapse_end=None), 40, 20)
    first_testing = 1.0 + 2.5 * 41
    assert changed.task_change is not None
    assert changed.task_change[0] == pytest.approx(first_testing * FS)
    flags = [r.task_changed for r in changed.responses]
    assert flags == [False] * 40 + [True] * 20
    cut = int(first_testing * FS)
    assert np.array_equal(changed.samples(0, cut), plain.samples(0, cut))
    assert plain.responses[:40] == changed.responses[:40]
    rest = int(20 * 2.5 * FS)
    if any(r.is_error and r.attended for r in changed.responses[40:]):
        assert not np.array_equal(changed.samples(cut, rest), plain.samples(cut, rest))
    assert plain.task_change is None


def test_a_stream_without_phases_keeps_the_training_errp():
    generator = _session(PersonModel(task_change=None), 0, 10)
    assert generator.task_change is None and not any(r.task_changed
                                                     for r in generator.responses)


def test_the_person_model_documents_a_smaller_lapse_ramp():
    model = PersonModel()
    assert model.task_change == TESTING_TASK_CHANGE and model.lapse_end == pytest.approx(0.3)
    bus = EventBus()
    amp = SimAmplifier(DeviceContext(VirtualClock(), bus), subject_eeg("S02", 1))
    person = SimulatedPerson(bus, amp, model)
    assert person.lapse_rate(0.0) == pytest.approx(amp.generator.response.lapse_rate)
