"""ErrP decoders: the paper's linear SVM and stronger alternatives, all serialisable as arrays.

A decoder has two stages so cross-validation stays fast:

* ``prepare(windows)`` — stateless feature extraction from windows (n, ch, t); the
  calibration computes it once per delay for all trials, not once per fold;
* ``fit(X, y)`` / ``decision_function(X)`` on prepared data — everything that learns from
  data (scaling, spatial filters, reference matrices, weights) happens here, so it is
  fitted inside training folds only.

``get_arrays()`` / ``set_arrays()`` expose the fitted state as plain numpy arrays for the
model file (:mod:`errloop.core.decoding.model_io`); applying a loaded decoder never needs pickle.

Decoders (``DECODERS``):

* ``"paper"`` — standardised time + band-power features, linear SVM (§3.7);
* ``"xdawn"`` — xDAWN spatial filters, covariances of filtered super-trials, Riemannian
  tangent space (pyriemann), logistic regression.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from typing import Any, ClassVar

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.linear_model import LogisticRegression
from sklearn.svm import LinearSVC
from sklearn.utils.validation import check_is_fitted

from errloop.core.decoding.estimator_tags import EpochsInput
from errloop.core.decoding.features import errp_features

__all__ = [
    "DECODERS",
    "ErrPDecoder",
    "FeatureDecoder",
    "XdawnTangentDecoder",
    "decoder_settings",
    "make_decoder",
    "oas_covariances",
]


class ErrPDecoder(ClassifierMixin, BaseEstimator, metaclass=ABCMeta):
    """Common interface: ``prepare`` + fit/decision on prepared data + array state.

    Scoring before ``fit`` (or ``set_arrays``) raises sklearn's ``NotFittedError``.
    """

    name: ClassVar[str] = ""
    _array_names: ClassVar[tuple[str, ...]] = ()

    def prepare(self, windows: np.ndarray) -> np.ndarray:
        return np.asarray(windows, dtype=float)

    def prepare_key(self) -> tuple[Any, ...]:
        """Decoders with equal keys prepare identical data (computed once per delay)."""
        return ("windows",)

    @abstractmethod
    def fit(self, X: np.ndarray, y: np.ndarray) -> ErrPDecoder:
        """Learn from prepared data ``X`` and labels (1 = error)."""

    @abstractmethod
    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Scores of prepared data; > 0 means error."""

    def predict(self, X: np.ndarray) -> np.ndarray:
        return (self.decision_function(X) > 0).astype(int)

    def _check_fitted(self) -> None:
        check_is_fitted(self, self._array_names)

    def decision_windows(self, windows: np.ndarray) -> np.ndarray:
        """Scores (> 0 = error) of raw windows (n, ch, t)."""
        return self.decision_function(self.prepare(windows))

    def get_arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in self._array_names}

    def set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        missing = [k for k in self._array_names if k not in arrays]
        if missing:
            raise ValueError(f"{self.name} decoder state lacks {', '.join(missing)}")
        for k in self._array_names:
            setattr(self, k, np.asarray(arrays[k], dtype=float))
        self.classes_ = np.array([0, 1])


class FeatureDecoder(ErrPDecoder):
    """The paper's decoder: time + band-power features, standardised, linear SVM.

    ``fit``/``decision_function`` take the prepared 2-D features (``prepare`` makes them
    from windows), so its sklearn input tags are the default 2-D ones.
    """

    _array_names = ("mean_", "scale_", "coef_", "intercept_")

    def __init__(
        self,
        sampling_rate: float = 256.0,
        time_step: int = 4,
        band_width_hz: float = 2.0,
        C: float = 1.0,
    ) -> None:
        self.sampling_rate = sampling_rate
        self.time_step = time_step
        self.band_width_hz = band_width_hz
        self.C = C

    name = "paper"

    def prepare_key(self) -> tuple[Any, ...]:
        return ("features", self.sampling_rate, self.time_step, self.band_width_hz)

    def prepare(self, windows: np.ndarray) -> np.ndarray:
        return errp_features(windows, self.sampling_rate, self.time_step, self.band_width_hz)

    def fit(self, X: np.ndarray, y: np.ndarray) -> FeatureDecoder:
        X = np.asarray(X, dtype=float)
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 0, scale, 1.0)
        Z = (X - self.mean_) / self.scale_
        clf = LinearSVC(C=self.C, dual="auto", max_iter=5000, random_state=0).fit(Z, y)
        self.coef_ = clf.coef_.ravel().astype(float)
        self.intercept_ = np.asarray(clf.intercept_, dtype=float).ravel()
        self.classes_ = np.array([0, 1])
        return self

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        self._check_fitted()
        X = np.asarray(X, dtype=float)
        return ((X - self.mean_) / self.scale_) @ self.coef_ + self.intercept_[0]


def oas_covariances(X: np.ndarray) -> np.ndarray:
    """Oracle-approximating-shrinkage covariances of trials (n, k, t), vectorised.

    The same estimator as :func:`sklearn.covariance.oas` per trial, without a Python loop:
    the per-trial loop was the cost of the xDAWN decoder's cross-validation.
    """
    X = X - X.mean(axis=-1, keepdims=True)
    k, t = X.shape[1], X.shape[2]
    emp = np.einsum("nit,njt->nij", X, X) / t
    mu = np.trace(emp, axis1=1, axis2=2) / k
    alpha = np.mean(emp**2, axis=(1, 2))
    num = alpha + mu**2
    den = (t + 1.0) * (alpha - mu**2 / k)
    shrink = np.where(den > 0, np.minimum(num / np.where(den > 0, den, 1.0), 1.0), 1.0)
    eye = np.eye(k)
    return (1.0 - shrink)[:, None, None] * emp + (shrink * mu)[:, None, None] * eye


class XdawnTangentDecoder(EpochsInput, ErrPDecoder):
    """xDAWN spatial filtering + Riemannian tangent space + logistic regression.

    xDAWN (pyriemann) finds ``nfilter`` spatial filters per class that maximise the
    evoked-response-to-noise ratio; each trial becomes the covariance of its filtered
    signals stacked under the class prototypes (a "super-trial"), which the tangent space
    at the training mean turns into a vector for a linear classifier.
    """

    name = "xdawn"
    _array_names = ("filters_", "prototypes_", "reference_", "coef_", "intercept_")

    def __init__(self, nfilter: int = 2, C: float = 1.0) -> None:
        self.nfilter = nfilter
        self.C = C

    def _covariances(self, X: np.ndarray) -> np.ndarray:
        filtered = self.filters_ @ np.asarray(X, dtype=float)
        prototypes = np.broadcast_to(self.prototypes_, (len(filtered),) + self.prototypes_.shape)
        return oas_covariances(np.concatenate([prototypes, filtered], axis=1))

    def fit(self, X: np.ndarray, y: np.ndarray) -> XdawnTangentDecoder:
        from pyriemann.spatialfilters import Xdawn
        from pyriemann.tangentspace import TangentSpace

        X = np.asarray(X, dtype=float)
        # shrinkage: common-average-referenced EEG has a rank-deficient covariance
        xdawn = Xdawn(nfilter=self.nfilter, estimator="lwf").fit(X, y)
        self.filters_ = np.asarray(xdawn.filters_, dtype=float)
        self.prototypes_ = np.asarray(xdawn.evokeds_, dtype=float)
        # log-Euclidean reference mean: closed form, no iterations to converge
        ts = TangentSpace(metric={"mean": "logeuclid", "map": "riemann"})
        T = ts.fit_transform(self._covariances(X))
        clf = LogisticRegression(C=self.C, max_iter=1000).fit(T, y)
        self.reference_ = np.asarray(ts.reference_, dtype=float)
        self.coef_ = clf.coef_.ravel().astype(float)
        self.intercept_ = np.asarray(clf.intercept_, dtype=float).ravel()
        self.classes_ = np.array([0, 1])
        return self

    def tangent_features(self, X: np.ndarray) -> np.ndarray:
        from pyriemann.geometry.tangentspace import tangent_space

        self._check_fitted()
        return tangent_space(self._covariances(X), self.reference_, metric="riemann")

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        return self.tangent_features(X) @ self.coef_ + self.intercept_[0]


#: Decoder names accepted by :func:`make_decoder` and the calibration.
DECODERS = ("paper", "xdawn")


def make_decoder(name: str, sampling_rate: float, **settings: Any) -> ErrPDecoder:
    """A fresh decoder by name; ``settings`` are its constructor parameters
    (see :func:`decoder_settings`)."""
    if name == "paper":
        return FeatureDecoder(sampling_rate=sampling_rate, **settings)
    if name == "xdawn":
        return XdawnTangentDecoder(**settings)
    raise ValueError(f"unknown decoder {name!r}; choose one of {', '.join(DECODERS)}")


def decoder_settings(decoder: ErrPDecoder) -> dict[str, Any]:
    """Constructor parameters that, with the name, rebuild ``decoder`` (:func:`make_decoder`)."""
    params = decoder.get_params()
    params.pop("sampling_rate", None)
    return params
