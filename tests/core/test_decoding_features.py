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
