"""Event labels: a small closed vocabulary, in the recording and on the live marker streams."""

from __future__ import annotations

import dataclasses
import enum
import json
import time
import typing
import uuid

import numpy as np
import pylsl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime import events as ev
from errloop.core.runtime.event_labels import CODES, VOCABULARY, event_label
from errloop.core.runtime.events import EventBus, MoveCommanded
from errloop.core.runtime.phases import ControlState, Machine, MachineState, Phase, SessionPhase
from errloop.devices.lsl.lsl_outlet import EEGOutlet, EventMarkerOutlet

FS = 256.0
EVENT_TYPES = [c for c in vars(ev).values()
               if isinstance(c, type) and issubclass(c, ev.Event) and c is not ev.Event]
_WORDS = st.sampled_from(["ok", "stream_lost", "link_lost", "training", "done", "visual",
                          "control.paused", "weird", "", "route_learning", "display"])

_PHASES = st.one_of(
    st.sampled_from([*SessionPhase, *ControlState]),
    st.builds(MachineState, st.sampled_from(list(Machine)),
              st.sampled_from(["idle", "ready", "listening", "done", "weird"])))


def _value(tp: typing.Any) -> st.SearchStrategy:
    if tp is bool:
        return st.booleans()
    if tp is int:
        return st.integers(0, 10_000)
    if tp is float:
        return st.floats(0, 1e4)
    if tp is str or tp == (str | None):
        return _WORDS
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return st.sampled_from(list(tp))
    if tp in (Phase, Phase | None):
        return _PHASES
    return st.tuples(st.integers(0, 6), st.integers(0, 6))  # cells and site tuples


@st.composite
def _events(draw: st.DrawFn) -> ev.Event:
    cls = draw(st.sampled_from(EVENT_TYPES))
    hints = typing.get_type_hints(cls)
    kwargs = {f.name: draw(_value(hints[f.name])) for f in dataclasses.fields(cls)}
    return cls(**kwargs)


@settings(max_examples=300, deadline=None)
@given(_events())
def test_every_event_has_a_label_of_the_vocabulary(event):
    label = event_label(event.to_dict())
    assert label in VOCABULARY
    assert label == event_label(json.loads(json.dumps(event.to_dict())))  # as recorded
    if isinstance(event, MoveCommanded):
        assert label == ("move/error" if event.is_error else "move/correct")
    if isinstance(event, ev.ErrPDecision):
        assert label == ("decision/error" if event.is_error else "decision/correct")


def test_vocabulary_is_small_with_unique_codes():
    assert len(VOCABULARY) < 50
    assert len(set(CODES.values())) == len(CODES) and all(c > 0 for c in CODES.values())
    # no event type falls through to "other"
    assert not {cls.__name__ for cls in EVENT_TYPES} - {
        "MoveCommanded", "ErrPDecision", "CursorShown", "PhaseChanged", "DeviceCondition",
        "FeedbackModeChanged", "CalibrationFinished", "TrialStarted", "VibrationStarted",
        "MovementOnset", "ArrivalEvent", "ErrPWindowLost", "StimulusPerceived",
        "IterationEnded", "SessionResumed", "DecoderUpdated"}


def _move(t: float, trial: int, is_error: bool) -> MoveCommanded:
    return MoveCommanded(t=t, phase="training", trial=trial, from_cell=(1, 0), to_cell=(2, 0),
                         direction="right", target=(0 if is_error else 3, 0), is_error=is_error)


def _inlet(name: str) -> pylsl.StreamInlet:
    found = pylsl.resolve_bypred(f"name='{name}'", 1, 5.0)
    assert found, f"no LSL stream {name}"
    inlet = pylsl.StreamInlet(found[0], recover=False)
    inlet.open_stream(5.0)
    return inlet


@pytest.mark.timeout(60)
def test_live_markers_are_labels_with_json_and_codes_on_the_same_timestamps():
    name = f"errloop-test-{uuid.uuid4().hex[:10]}"
    bus = EventBus()
    outlet = EventMarkerOutlet(bus, name)
    inlets = {s: _inlet(n) for s, n in
              (("labels", name), ("json", f"{name}-json"), ("codes", f"{name}-codes"))}
    try:
        for stream in inlets:
            assert outlet.wait_for_consumers(5.0, stream)
        now = pylsl.local_clock()
        sent = [_move(now - 1.0, 1, True), _move(now - 0.5, 2, False),
                ev.ErrPDecision(t=now - 0.2, trial=2, is_error=False, score=0.1, delay=0.3)]
        for event in sent:
            bus.publish(event)
        got = {s: [inlet.pull_sample(timeout=5.0) for _ in sent] for s, inlet in inlets.items()}
        assert [v[0] for v, _ in got["labels"]] == ["move/error", "move/correct",
                                                    "decision/correct"]
        assert [json.loads(v[0]) for v, _ in got["json"]] == [e.to_dict() for e in sent]
        assert [v[0] for v, _ in got["codes"]] == [CODES[v[0]] for v, _ in got["labels"]]
        for stream in got.values():
            assert [t for _, t in stream] == pytest.approx([e.t for e in sent], abs=1e-6)
    finally:
        inlets.clear()
        outlet.close()
    outlet.close()  # idempotent
    bus.publish(_move(0.0, 4, True))  # no longer subscribed: nothing pushed, no error
    assert outlet.pushed == len(sent)


@pytest.mark.timeout(90)
def test_mne_lsl_epochs_stream_selects_error_moves_of_a_live_session():
    from mne_lsl.stream import EpochsStream, StreamLSL

    name = f"errloop-test-{uuid.uuid4().hex[:10]}"
    eeg_outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    bus = EventBus()
    markers = EventMarkerOutlet(bus, f"{name}-markers")
    eeg = StreamLSL(bufsize=5, name=name, source_id=name)
    codes = StreamLSL(bufsize=20, name=f"{name}-markers-codes")
    epochs = None
    try:
        eeg.connect(acquisition_delay=0.001, timeout=5)
        codes.connect(acquisition_delay=0.001, timeout=5)
        assert markers.wait_for_consumers(5.0, "codes")
        epochs = EpochsStream(eeg, bufsize=10, event_id={"move/error": CODES["move/error"]},
                              event_channels="code", event_stream=codes, tmin=-0.2, tmax=0.5,
                              baseline=None).connect(acquisition_delay=0.001)
        n = int(3 * FS)
        k = np.arange(n)
        data = (k[:, None] * 16 + np.arange(16)).astype(np.float32)
        t0 = pylsl.local_clock() - 3.0
        stamps = t0 + k / FS
        # an error move, a correct move, an error move; then the EEG around them
        moves = [_move(t0 + 1.0, 1, True), _move(t0 + 1.5, 2, False), _move(t0 + 2.0, 3, True)]
        for move in moves:
            bus.publish(move)
        eeg_outlet.push(data, stamps)
        deadline = time.monotonic() + 20
        while epochs.n_new_epochs < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert epochs.n_new_epochs == 2, "mne-lsl did not epoch the error moves"
        got = epochs.get_data(n_epochs=2)  # (epochs, channels, times), oldest first
        assert got.shape == (2, 16, len(epochs.times))
        for epoch, move in zip(got, (moves[0], moves[2]), strict=True):
            first = int(epoch[0, 0]) // 16  # the sample index the epoch starts at
            assert abs(first - ((move.t - t0) * FS - 0.2 * FS)) <= 1.5
            assert np.array_equal(epoch.T, data[first : first + epoch.shape[1]])
    finally:
        if epochs is not None:
            epochs.disconnect()
        codes.disconnect()
        eeg.disconnect()
        markers.close()
        eeg_outlet.close()


def test_docs_list_the_whole_vocabulary():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "recording.md").read_text()
    for label, (code, meaning) in VOCABULARY.items():
        assert f"| `{label}` | {code} | {meaning} |" in text


@pytest.mark.timeout(150)
def test_mne_lsl_epochs_error_moves_of_errloop_stream():
    """End to end: ``errloop stream --sim`` as the live session, mne-lsl as the consumer."""
    import signal
    import subprocess
    import sys

    from mne_lsl.stream import EpochsStream, StreamLSL

    name = f"errloop-test-{uuid.uuid4().hex[:10]}"
    proc = subprocess.Popen([sys.executable, "-m", "errloop.cli", "stream", "--sim", "--name",
                             name, "--interval", "0.4"], stderr=subprocess.PIPE, text=True)
    eeg = StreamLSL(bufsize=5, name=name)
    codes = StreamLSL(bufsize=200, name=f"{name}-markers-codes")
    epochs = inlet = None
    try:
        found = pylsl.resolve_bypred(f"name='{name}-markers-json'", 1, 60.0)
        assert found, "errloop stream did not start"
        inlet = pylsl.StreamInlet(found[0], recover=False)
        inlet.open_stream(10.0)
        eeg.connect(acquisition_delay=0.001, timeout=10)
        codes.connect(acquisition_delay=0.001, timeout=10)
        epochs = EpochsStream(eeg, bufsize=50, event_id={"move/error": CODES["move/error"]},
                              event_channels="code", event_stream=codes, tmin=-0.1, tmax=0.3,
                              baseline=None).connect(acquisition_delay=0.001)
        deadline = time.monotonic() + 60
        while epochs.n_new_epochs < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        n_epochs = epochs.n_new_epochs
        assert n_epochs >= 3, "no error-move epochs from the live stream"
        records, _ = inlet.pull_chunk(timeout=2.0, max_samples=10_000)
        moves = [json.loads(r[0]) for r in records]
        moves = [m for m in moves if m["type"] == "MoveCommanded"]
        errors = sum(m["is_error"] for m in moves)
        # only error moves were epoched: there were at least as many, and correct ones besides
        assert errors >= n_epochs and len(moves) - errors >= n_epochs
        assert epochs.get_data(n_epochs=n_epochs).shape[:2] == (n_epochs, 16)
    finally:
        if epochs is not None:
            epochs.disconnect()
        for stream in (codes, eeg):
            if stream.connected:
                stream.disconnect()
        del inlet
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert proc.returncode == 0


@given(st.sampled_from(list(ev.Condition)))
def test_a_device_condition_is_recorded_as_its_plain_word(condition):
    event = ev.DeviceCondition(t=1.0, device="amp", condition=condition.value)
    assert event.condition is condition
    recorded = json.loads(json.dumps(event.to_dict()))
    assert recorded["condition"] == condition.value
    assert ev.event_from_dict(recorded) == event
    own = f"device/{condition.value}"
    assert event_label(recorded) == (own if own in VOCABULARY else "device/fault")


def test_an_unknown_device_condition_is_named():
    with pytest.raises(ValueError, match="amp: unknown device condition 'on_fire'"):
        ev.DeviceCondition(t=0.0, device="amp", condition="on_fire")


def test_safety_states_report_their_condition():
    from errloop.devices.base import SafetyState, StreamState

    assert SafetyState.NORMAL.condition is ev.Condition.OK
    assert {s.condition for s in SafetyState if s is not SafetyState.NORMAL} == {
        ev.Condition.PROTECTIVE_STOP, ev.Condition.EMERGENCY_STOP, ev.Condition.LINK_LOST}
    assert {s.value for s in StreamState} == {ev.Condition.OK, ev.Condition.STREAM_LOST}
