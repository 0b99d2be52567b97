"""The online decoder in a virtual-time session with the simulated amplifier and person."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.decoding.preprocessing import StreamingPreprocessor
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import CursorShown, ErrPDecision, EventBus, EventLog, MoveCommanded
from errloop.devices.base import DeviceContext
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.eeg import SyntheticEEG
from errloop.sims.subjects.person import PersonModel


def _moves(clock, bus, first_trial, n, rng, labels):
    """Protocol stand-in: a move every 2.5 s, 25 % errors, cursor shown at command time."""
    for k in range(n):
        clock.sleep(2.5)
        is_error = bool(rng.random() < 0.25) or k == 0
        labels.append(int(is_error))
        t, trial = clock.now(), first_trial + k
        # the simulated person judges the move by its cells: left is away from (3, 0)
        to_cell, direction = ((-1, 0), "left") if is_error else ((1, 0), "right")
        bus.publish(MoveCommanded(t=t, phase="p", trial=trial, from_cell=(0, 0),
                                  to_cell=to_cell, direction=direction, target=(3, 0),
                                  is_error=is_error))
        bus.publish(CursorShown(t=t, trial=trial, cell=to_cell))
    clock.sleep(2.5)


@pytest.mark.timeout(240)
def test_calibrate_then_decode_online_in_virtual_time():
    clock, bus = VirtualClock(), EventBus()
    amp = SimAmplifier(DeviceContext(clock, bus), SyntheticEEG(seed=3), person=PersonModel())
    rng = np.random.default_rng(0)
    onsets = EventLog(bus, MoveCommanded)
    decisions = EventLog(bus, ErrPDecision)
    with clock.participant():
        amp.open()
        # calibration run: record the stream as the session would, filtered chunk by chunk
        labels: list[int] = []
        pre = StreamingPreprocessor(amp.sampling_rate, len(amp.channel_names))
        task = clock.spawn(lambda: _moves(clock, bus, 1, 120, rng, labels), "protocol")
        chunks, stamps = [], []
        while not task.done_event.is_set():
            chunk = amp.read(timeout=0.25)
            chunks.append(pre.process(chunk.data))
            stamps.append(chunk.timestamps)
        clock.join(task, timeout=10)
        cut = extract_epochs(np.concatenate(chunks), np.concatenate(stamps),
                             [e.t for e in onsets.of_type(MoveCommanded)], amp.sampling_rate,
                             labels=labels)
        assert not cut.rejected
        result = calibrate(cut.epochs, cut.labels, amp.sampling_rate,
                           channel_names=amp.channel_names)

        # online run: the decoder pumps the same amplifier while moves go on
        decoder = OnlineDecoder(result.model, bus, clock, amp.channel_names, amp.sampling_rate)
        online_labels: list[int] = []
        task = clock.spawn(lambda: _moves(clock, bus, 1001, 40, rng, online_labels), "protocol")
        while not task.done_event.is_set():
            decoder.pump(amp, timeout=0.25)
        clock.join(task, timeout=10)
        decoder.close()
        amp.close()
    made = decisions.of_type(ErrPDecision)
    assert [d.trial for d in made] == list(range(1001, 1041))
    assert not decoder.lost
    model = result.model
    last_sample = (model.start_sample + model.window_samples - 1) / amp.sampling_rate
    for d, onset in zip(made, onsets.of_type(MoveCommanded)[120:], strict=True):
        assert d.t >= onset.t + last_sample - 1e-9
        assert 0 <= d.latency <= 0.25 + 1e-9  # at most one read timeout after the window
    assert roc_auc_score(online_labels, [d.score for d in made]) > 0.7
