"""Feature extraction: counts, window rule, band powers, scikit-learn composition."""

from __future__ import annotations

import numpy as np
import pytest
from errp_synth import FS, make_epochs
from sklearn.model_selection import cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import LinearSVC

from errloop.core.decoding.features import (
    PAPER_45_WINDOW_S,
    ErrPFeatures,
    WindowSelector,
    band_power_features,
    errp_features,
    window_length,
    window_start,
)


def test_paper_feature_counts():
    assert window_length(0.8, FS) == 204
    assert [window_start(d / 10, FS) for d in range(11)][-1] + 204 == 460
    windows = np.zeros((3, 16, 204))
    assert errp_features(windows, FS).shape == (3, 16 * (51 + 4))
    stated = np.zeros((3, 16, window_length(PAPER_45_WINDOW_S, FS)))
    assert errp_features(stated, FS, band_width_hz=1.0).shape == (3, 16 * (45 + 8))


def test_band_power_finds_the_right_band():
    t = np.arange(204) / FS
    windows = np.sin(2 * np.pi * 7.0 * t)[None, None, :]
    power = band_power_features(windows, FS)
    assert np.argmax(power[0]) == 2  # the 6-8 Hz band


@pytest.mark.parametrize(("n", "band_width"), [(204, 2.0), (180, 1.0), (236, 2.0), (300, 0.5)])
def test_band_power_is_the_zero_padded_fft_of_the_tapered_window(n, band_width):
    """The bins inside the bands, computed by matrix product, are the FFT's (the definition:
    Blackman taper, zero padding to a power of two with at least two bins per band)."""
    windows = np.random.default_rng(n).normal(size=(3, 2, n))
    n_fft = 1 << int(np.ceil(np.log2(max(n, 2 * FS / band_width))))
    freqs = np.fft.rfftfreq(n_fft, 1 / FS)
    power = np.abs(np.fft.rfft(windows * np.blackman(n), n=n_fft)) ** 2
    expected = np.stack([power[..., (freqs >= lo) & (freqs < lo + band_width)].mean(-1)
                         for lo in np.arange(2.0, 10.0, band_width)], axis=-1).reshape(3, -1)
    assert np.allclose(band_power_features(windows, FS, band_width), expected, rtol=1e-11)


def test_window_selector_cuts_half_open_windows_and_complains_when_short():
    epochs = np.arange(461.0)[None, None, :]
    out = WindowSelector(FS, delay=0.1).transform(epochs)
    assert out[0, 0, 0] == 26 and out.shape[-1] == 204
    with pytest.raises(ValueError, match="too short"):
        WindowSelector(FS, delay=1.0).transform(epochs[:, :, :400])


def test_transformers_compose_with_sklearn():
    X, y = make_epochs(120, latency=0.4, amplitude=2.0, seed=6)
    pipe = make_pipeline(WindowSelector(FS, 0.4), ErrPFeatures(FS), StandardScaler(),
                         LinearSVC(dual="auto"))
    scores = cross_val_score(pipe, X, y, cv=3, scoring="roc_auc")
    assert scores.mean() > 0.7


def test_decoders_tune_with_grid_search():
    from sklearn.model_selection import GridSearchCV

    from errloop.core.decoding.decoders import FeatureDecoder

    X, y = make_epochs(120, latency=0.4, amplitude=2.0, seed=6)
    pipe = make_pipeline(WindowSelector(FS, 0.4), ErrPFeatures(FS), FeatureDecoder(FS))
    search = GridSearchCV(pipe, {"featuredecoder__C": [0.01, 1.0]}, cv=3, scoring="roc_auc")
    search.fit(X, y)
    assert search.best_score_ > 0.7
