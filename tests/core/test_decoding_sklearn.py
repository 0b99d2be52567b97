"""The estimators speak sklearn's conventions: 3-D input tags, NotFittedError before fit."""

import numpy as np
import pytest
from sklearn.exceptions import NotFittedError
from sklearn.utils import get_tags
from sklearn.utils.validation import check_is_fitted

from errloop.core.decoding.decoders import FeatureDecoder, XdawnTangentDecoder, make_decoder
from errloop.core.decoding.features import ErrPFeatures, WindowSelector
from errloop.core.decoding.preprocessing import CommonAverageReference, EpochBandPass

FS = 128.0
STATELESS = [WindowSelector(FS, 0.1, 0.5), ErrPFeatures(FS), CommonAverageReference(),
             EpochBandPass(FS)]


@pytest.mark.parametrize("estimator", [*STATELESS, XdawnTangentDecoder()],
                         ids=lambda e: type(e).__name__)
def test_epoch_estimators_declare_3d_input(estimator):
    tags = get_tags(estimator)
    assert tags.input_tags.three_d_array and not tags.input_tags.two_d_array


def test_the_paper_decoder_takes_its_prepared_2d_features():
    tags = get_tags(FeatureDecoder(FS))
    assert tags.input_tags.two_d_array and not tags.input_tags.three_d_array


@pytest.mark.parametrize("estimator", STATELESS, ids=lambda e: type(e).__name__)
def test_stateless_transformers_need_no_fit(estimator):
    assert get_tags(estimator).requires_fit is False
    check_is_fitted(estimator)  # passes: nothing to learn
    epochs = np.random.default_rng(0).normal(size=(3, 4, 128))
    assert len(estimator.transform(epochs)) == 3


def _windows(n=40, seed=0):
    rng = np.random.default_rng(seed)
    y = np.arange(n) % 2
    X = rng.normal(size=(n, 4, 64)) + y[:, None, None] * np.hanning(64)
    return X, y


@pytest.mark.parametrize("name", ["paper", "xdawn"])
def test_decoders_raise_not_fitted_before_fit_and_score_after(name):
    decoder = make_decoder(name, FS)
    X, y = _windows()
    prepared = decoder.prepare(X)
    with pytest.raises(NotFittedError):
        decoder.decision_function(prepared)
    with pytest.raises(NotFittedError):
        decoder.decision_windows(X)
    with pytest.raises(NotFittedError):
        check_is_fitted(decoder)
    decoder.fit(prepared, y)
    check_is_fitted(decoder)
    assert decoder.decision_function(prepared).shape == (len(y),)


@pytest.mark.parametrize("name", ["paper", "xdawn"])
def test_a_decoder_rebuilt_from_arrays_counts_as_fitted(name):
    X, y = _windows()
    fitted = make_decoder(name, FS)
    fitted.fit(fitted.prepare(X), y)
    loaded = make_decoder(name, FS)
    loaded.set_arrays(fitted.get_arrays())
    check_is_fitted(loaded)
    np.testing.assert_allclose(loaded.decision_windows(X), fitted.decision_windows(X))
