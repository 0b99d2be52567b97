"""Streaming CAR + band-pass: chunk-size invariance and agreement with MNE."""

from __future__ import annotations

import mne
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import sosfilt

from errloop.core.decoding import preprocessing
from errloop.core.decoding.preprocessing import (
    CommonAverageReference,
    EpochBandPass,
    StreamingPreprocessor,
    preprocess_offline,
)

FS = 256.0
SIGNAL = np.random.default_rng(0).standard_normal((2000, 16)) * 20 + 5


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=300), min_size=1, max_size=40))
def test_any_chunking_gives_the_same_output(sizes):
    bounds = np.cumsum([0, *sizes])
    bounds = bounds[bounds < len(SIGNAL)]
    pieces = np.split(SIGNAL, bounds[1:])
    pre = StreamingPreprocessor(FS, 16)
    chunked = np.concatenate([pre.process(p) for p in pieces])
    whole = StreamingPreprocessor(FS, 16).process(SIGNAL)
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-10)
    np.testing.assert_allclose(whole, preprocess_offline(SIGNAL, FS), rtol=0, atol=1e-10)


def test_the_stream_filter_gives_scipys_sosfilt_bit_for_bit(monkeypatch):
    """The filter calls sosfilt's kernel without the wrapper; without the kernel (a scipy
    that moved it) it calls the wrapper: both are scipy.signal.sosfilt to the bit."""
    pieces = np.split(SIGNAL.astype(np.float32), [7, 8, 300, 301, 1290])
    sos = StreamingPreprocessor(FS, 16).sos
    zi, expected = np.zeros((sos.shape[0], 2, 16)), []
    for p in pieces:
        car = p.astype(float) - p.astype(float).mean(axis=1, keepdims=True)
        out, zi = sosfilt(sos, car, axis=0, zi=zi)
        expected.append(out)
    kernel = StreamingPreprocessor(FS, 16)
    assert np.array_equal(np.concatenate([kernel.process(p) for p in pieces]),
                          np.concatenate(expected))
    monkeypatch.setattr(preprocessing, "_sosfilt_kernel", None)
    wrapper = StreamingPreprocessor(FS, 16)
    assert np.array_equal(np.concatenate([wrapper.process(p) for p in pieces]),
                          np.concatenate(expected))


def _mne_car_bandpass(data: np.ndarray, phase: str) -> np.ndarray:
    info = mne.create_info([f"EEG{i}" for i in range(data.shape[1])], FS, "eeg")
    raw = mne.io.RawArray(data.T * 1e-6, info, verbose="error")
    raw.set_eeg_reference("average", projection=False, verbose="error")
    raw.filter(
        1.0, 10.0, method="iir", phase=phase,
        iir_params={"order": 4, "ftype": "butter", "output": "sos"}, verbose="error",
    )
    return raw.get_data().T * 1e6


def test_causal_filter_agrees_with_mne():
    ours = StreamingPreprocessor(FS, 16).process(SIGNAL)
    np.testing.assert_allclose(ours, _mne_car_bandpass(SIGNAL, "forward"), rtol=0, atol=1e-9)


def test_zero_phase_variant_agrees_with_mne_in_the_interior():
    # MNE pads the edges differently; away from them the zero-phase filters agree
    long = np.random.default_rng(1).standard_normal((12000, 16)) * 20
    ours = preprocess_offline(long, FS, zero_phase=True)
    theirs = _mne_car_bandpass(long, "zero")
    np.testing.assert_allclose(ours[4000:-4000], theirs[4000:-4000], rtol=0, atol=1e-9)


def test_car_removes_the_common_mode_and_rejects_bad_shapes():
    pre = StreamingPreprocessor(FS, 16)
    out = pre.process(SIGNAL[:10])
    np.testing.assert_allclose(out.sum(axis=1), 0, atol=1e-9)
    assert pre.process(np.empty((0, 16))).shape == (0, 16)
    with pytest.raises(ValueError, match=r"expected \(n, 16\)"):
        pre.process(np.zeros((5, 15)))
    with pytest.raises(ValueError, match="Nyquist"):
        StreamingPreprocessor(16.0, 4)


def test_epoch_transformers_compose_in_a_pipeline():
    from sklearn.pipeline import make_pipeline

    epochs = SIGNAL[:1800].T.reshape(16, 4, 450).transpose(1, 0, 2)
    out = make_pipeline(CommonAverageReference(), EpochBandPass(FS)).fit_transform(epochs)
    expected = np.stack([preprocess_offline(e.T, FS).T for e in epochs])
    np.testing.assert_allclose(out, expected, atol=1e-10)
