"""Epoching by timestamps, model files, and the online decoder against the offline path."""

from __future__ import annotations

import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_stream
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.model import MontageMismatchError
from errloop.core.decoding.model_io import ModelFileError, load_model, save_model
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.decoding.preprocessing import StreamingPreprocessor, preprocess_offline
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import (
    CursorShown,
    ErrPDecision,
    ErrPWindowLost,
    EventBus,
    EventLog,
    MoveCommanded,
)
from errloop.protocol.errp import FilteredSignal


@pytest.fixture(scope="module")
def session():
    data, stamps, onsets, labels = make_stream(160, amplitude=1.5, seed=11)
    epochs = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    result = calibrate(epochs.epochs, epochs.labels, FS, delays=(0.3, 0.4, 0.5),
                       decoder="best", channel_names=MONTAGE)
    return data, stamps, onsets, labels, epochs, result


def test_extract_epochs_reports_incomplete_and_gapped_windows():
    stamps = 10.0 + np.arange(2000) / FS
    stamps[1200:] += 0.5  # 0.5 s of samples missing after sample 1200
    data = np.arange(2000.0)[:, None] * np.ones((1, 2))
    onsets = [10.0, 10.0 + 1000 / FS, 10.0 + 1500 / FS, 10.0 + 1900 / FS, 9.0]
    out = extract_epochs(data, stamps, onsets, FS, n_samples=461, labels=[1, 0, 1, 0, 1])
    assert out.kept.tolist() == [0, 2]
    np.testing.assert_array_equal(out.epochs[0, 0], np.arange(461.0))
    assert out.labels.tolist() == [1, 1]
    reasons = {r.index: r.reason for r in out.rejected}
    assert set(reasons) == {1, 3, 4}
    assert "gap" in reasons[1]
    assert "incomplete" in reasons[3]
    assert "before the first sample" in reasons[4]


def test_extract_epochs_honours_reported_gaps_and_window_start_rule():
    stamps = np.arange(1000) / FS
    gap = np.zeros(1000, bool)
    gap[300] = True
    data = np.arange(1000.0)[:, None]
    out = extract_epochs(data, stamps, [0.0, 0.501 + 400 / FS], FS, n_samples=100,
                         gap_before=gap)
    assert [r.index for r in out.rejected] == []
    # the window starts at the first sample at or after the onset
    assert out.epochs[1, 0, 0] == 529.0
    out = extract_epochs(data, stamps, [250 / FS], FS, n_samples=100, gap_before=gap)
    assert "reported a gap" in out.rejected[0].reason
    with pytest.raises(ValueError, match="increase strictly"):
        extract_epochs(data, stamps[::-1], [0.0], FS)


def test_model_round_trip_gives_identical_scores(session, tmp_path):
    *_, epochs, result = session
    for name in ("paper", "xdawn"):
        model = result.model if result.selected == name else None
        if model is None:
            model = calibrate(epochs.epochs, epochs.labels, FS, delays=(0.4,), decoder=name,
                              channel_names=MONTAGE).model
        path = save_model(model, tmp_path / f"{name}.npz")
        loaded = load_model(path, channel_names=MONTAGE, sampling_rate=FS)
        assert loaded.decoder_name == name
        assert loaded.delay == model.delay and loaded.channel_names == MONTAGE
        assert loaded.cv == model.cv
        np.testing.assert_array_equal(loaded.score_epochs(epochs.epochs),
                                      model.score_epochs(epochs.epochs))
        with np.load(path, allow_pickle=False) as raw:  # readable without pickle
            assert "meta" in raw.files


def test_montage_and_rate_mismatch_is_named(session, tmp_path):
    *_, result = session
    path = save_model(result.model, tmp_path / "m.npz")
    swapped = list(MONTAGE)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    with pytest.raises(MontageMismatchError, match="channel order differs"):
        load_model(path, channel_names=swapped)
    mismatch = r"missing from the stream: CP4.*does not know: O1"
    with pytest.raises(MontageMismatchError, match=mismatch):
        load_model(path, channel_names=[*MONTAGE[:-1], "O1"])
    with pytest.raises(MontageMismatchError, match="sampling rate is 512 Hz"):
        load_model(path, sampling_rate=512.0)


def test_bad_model_files_are_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ModelFileError, match="no meta record"):
        load_model(bad)
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ModelFileError, match="not an errloop model"):
        load_model(tmp_path / "text.npz")
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.npz")


@pytest.mark.parametrize("seed", [0, 1])
def test_online_decisions_equal_offline_scores_for_any_chunking(session, seed):
    data, stamps, onsets, _, epochs, result = session
    bus, clock = EventBus(), VirtualClock(start=float(stamps[0]))
    log = EventLog(bus)
    decoder = OnlineDecoder(result.model, bus, clock, MONTAGE, FS)
    rng = np.random.default_rng(seed)
    i = 0
    next_onset = 0
    while i < len(data):
        n = int(rng.integers(1, 40))
        # onsets arrive when the stream reaches them, like markers from the protocol
        while next_onset < len(onsets) and onsets[next_onset] <= stamps[min(i + n, len(data)) - 1]:
            bus.publish(MoveCommanded(t=onsets[next_onset], phase="training",
                                      trial=next_onset + 1, from_cell=(0, 0), to_cell=(1, 0),
                                      direction="right", target=(3, 0), is_error=False))
            next_onset += 1
        decoder.feed(data[i : i + n], stamps[i : i + n])
        i += n
    decisions = log.of_type(ErrPDecision)
    assert [d.trial for d in decisions] == list(range(1, len(onsets) + 1))
    offline = result.model.score_epochs(epochs.epochs)
    np.testing.assert_allclose([d.score for d in decisions], offline, rtol=0, atol=1e-8)
    assert all(d.delay == result.model.delay for d in decisions)
    assert decoder.pending == 0 and not decoder.lost


def test_samples_the_session_filtered_give_the_decisions_of_the_raw_samples(session):
    """A session filters its stream once (``FilteredSignal``) and hands the decoder the
    filtered samples: the same decisions as a decoder that filters on its own, gaps too."""
    data, stamps, onsets, *_, result = session
    raw = OnlineDecoder(result.model, EventBus(), VirtualClock(start=float(stamps[0])),
                        MONTAGE, FS)
    fed = OnlineDecoder(result.model, EventBus(), VirtualClock(start=float(stamps[0])),
                        MONTAGE, FS)
    signal = FilteredSignal(len(MONTAGE), FS)
    fed.warm_start(signal.preprocessor, *signal.latest(0))
    for k, onset in enumerate(onsets):
        raw.add_onset(float(onset), k + 1)
        fed.add_onset(float(onset), k + 1)
    rng = np.random.default_rng(2)
    i, gaps = 0, {int(len(data) * 0.3), int(len(data) * 0.7)}
    while i < len(data):
        n = int(rng.integers(1, 60))
        gap = any(i <= g < i + n for g in gaps)
        part, when = data[i : i + n], stamps[i : i + n]
        raw.feed(part, when, gap)
        fed.feed_filtered(signal.feed(part, when, gap), when, signal.preprocessor, gap)
        i += n
    assert len(fed.decisions) == len(raw.decisions) > 100
    assert [(d.trial, d.score) for d in fed.decisions] == [
        (d.trial, d.score) for d in raw.decisions]
    assert [w.trial for w in fed.lost] == [w.trial for w in raw.lost]


def test_a_decoder_refuses_samples_of_another_filter(session):
    data, stamps, *_, result = session
    decoder = OnlineDecoder(result.model, EventBus(), VirtualClock(), MONTAGE, FS)
    other = StreamingPreprocessor(FS, len(MONTAGE), band=(0.5, 20.0))
    with pytest.raises(ValueError, match="band-pass"):
        decoder.feed_filtered(other.process(data[:10]), stamps[:10], other)


def test_online_decision_as_soon_as_the_window_is_complete(session):
    data, stamps, onsets, *_, result = session
    model = result.model
    bus, clock = EventBus(), VirtualClock(start=float(stamps[0]))
    decoder = OnlineDecoder(model, bus, clock, MONTAGE, FS, onset_event=CursorShown)
    bus.publish(CursorShown(t=float(onsets[0]), trial=7, cell=(1, 0)))
    end = int(np.searchsorted(stamps, onsets[0] + model.delay)) + model.window_samples
    assert decoder.feed(data[: end - 1], stamps[: end - 1]) == []
    assert decoder.pending == 1
    made = decoder.feed(data[end - 1 : end], stamps[end - 1 : end])
    assert [d.trial for d in made] == [7]
    assert made[0].latency == pytest.approx(clock.now() - stamps[end - 1])


def test_online_gap_reports_the_window_lost(session):
    data, stamps, onsets, *_, result = session
    bus, clock = EventBus(), VirtualClock(start=float(stamps[0]))
    lost = EventLog(bus, ErrPWindowLost)
    decoder = OnlineDecoder(result.model, bus, clock, MONTAGE, FS)
    for k in range(3):
        decoder.add_onset(float(onsets[k]), k + 1)
    cut = int(np.searchsorted(stamps, onsets[1] + 0.6))
    skip = cut + 64
    decoder.feed(data[:cut], stamps[:cut])
    decoder.feed(data[skip:], stamps[skip:], gap_before=True)
    assert [d.trial for d in decoder.decisions] == [1, 3]
    assert [e.trial for e in lost.of_type(ErrPWindowLost)] == [2]
    decoder.add_onset(float(stamps[-1]) + 5.0, 9)
    decoder.close()
    assert lost.of_type(ErrPWindowLost)[-1].reason == "decoder closed"


def test_online_decoder_refuses_a_mismatched_stream(session):
    *_, result = session
    with pytest.raises(MontageMismatchError):
        OnlineDecoder(result.model, EventBus(), VirtualClock(), MONTAGE[:-1], FS)


@settings(max_examples=150, deadline=None)
@given(
    gaps=st.lists(st.tuples(st.integers(1, 1999), st.floats(0.01, 2.0)), max_size=4),
    onsets=st.lists(st.floats(-1.0, 10.0), min_size=1, max_size=12),
)
def test_every_event_is_either_epoched_cleanly_or_reported(gaps, onsets):
    steps = np.full(2000, 1 / FS)
    for index, extra in gaps:
        steps[index] += extra
    stamps = np.cumsum(steps)
    data = np.arange(2000.0)[:, None]
    out = extract_epochs(data, stamps, onsets, FS, n_samples=128)
    assert sorted([*out.kept.tolist(), *(r.index for r in out.rejected)]) == list(
        range(len(onsets)))
    for k, epoch in zip(out.kept, out.epochs, strict=True):
        idx = epoch[0].astype(int)
        assert np.all(np.diff(stamps[idx]) < 1.5 / FS)
        assert 0 <= stamps[idx[0]] - onsets[k] < 1.5 / FS
    assert all(r.reason for r in out.rejected)
