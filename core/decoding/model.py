"""A calibrated ErrP model: a fitted decoder plus everything needed to apply it correctly.

The model knows its delay, window, sampling rate and montage, so the online decoder can
cut the right window from the live stream and refuse a stream that does not match
(:meth:`ErrPModel.check_stream`). Saved and loaded by :mod:`errloop.core.decoding.model_io`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from errloop.core.decoding.decoders import (
    ErrPDecoder,
    FeatureDecoder,
    XdawnTangentDecoder,
    make_decoder,
)
from errloop.core.decoding.features import window_length, window_start
from errloop.core.runtime.errors import MontageMismatchError

__all__ = ["ErrPModel", "MontageMismatchError"]


def _finite_number(value: Any, what: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or (positive and value <= 0):
        raise ValueError(f"{what} must be a {'positive ' if positive else ''}finite number, "
                         f"got {value}")
    return value


def _expect_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}, the decoder needs {shape} for this "
                         "montage and window")


@dataclass
class ErrPModel:
    decoder_name: str
    decoder: ErrPDecoder
    delay: float
    window_s: float
    sampling_rate: float
    channel_names: tuple[str, ...]
    #: cross-validation scores and data summary from the calibration (JSON-ready)
    cv: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_parts(cls, decoder_name: str, meta: Mapping[str, Any],
                   arrays: Mapping[str, np.ndarray]) -> ErrPModel:
        """Build and :meth:`validate` a model from a file's metadata and decoder arrays.

        Raises ValueError naming the first thing that is wrong.
        """
        rate = _finite_number(meta.get("sampling_rate"), "sampling rate", positive=True)
        settings = meta.get("decoder_settings")
        if not isinstance(settings, dict) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in settings.values()):
            raise ValueError(f"decoder settings must map names to finite numbers, "
                             f"got {settings!r}")
        channels = meta.get("channel_names")
        if (not isinstance(channels, list) or not channels
                or not all(isinstance(c, str) for c in channels)
                or len(set(channels)) != len(channels)):
            raise ValueError(f"channel names must be distinct strings, got {channels!r}")
        cv = meta.get("cv", {})
        if not isinstance(cv, dict):
            raise ValueError("cv must be a JSON object")
        try:
            decoder = make_decoder(decoder_name, rate, **settings)
        except TypeError as exc:
            raise ValueError(f"decoder settings {settings!r}: {exc}") from None
        for name, array in arrays.items():
            if array.dtype.kind not in "biuf":
                raise ValueError(f"{name} must hold numbers, not {array.dtype}")
            if not np.all(np.isfinite(array)):
                raise ValueError(f"{name} is not finite (NaN or infinity)")
        decoder.set_arrays(dict(arrays))
        model = cls(decoder_name=decoder_name, decoder=decoder,
                    delay=_finite_number(meta.get("delay"), "delay"),
                    window_s=_finite_number(meta.get("window_s"), "window", positive=True),
                    sampling_rate=rate, channel_names=tuple(channels), cv=cv)
        model.validate()
        return model

    def validate(self) -> None:
        """Check every decoder array against the decoder kind, the montage and the window,
        then score a probe batch: a model that passes gives finite scores."""
        n_channels, n_samples = len(self.channel_names), self.window_samples
        d = self.decoder
        if isinstance(d, FeatureDecoder):
            n_features = d.prepare(np.zeros((1, n_channels, n_samples))).shape[1]
            for name in ("mean_", "scale_", "coef_"):
                _expect_shape(name, getattr(d, name), (n_features,))
            if np.any(d.scale_ <= 0):
                raise ValueError("scale_ must be positive")
        elif isinstance(d, XdawnTangentDecoder):
            if d.filters_.ndim != 2 or d.filters_.shape[1] != n_channels:
                raise ValueError(f"filters_ has shape {d.filters_.shape}, the decoder needs "
                                 f"(filters, {n_channels}) for this montage")
            if d.prototypes_.ndim != 2 or d.prototypes_.shape[1] != n_samples:
                raise ValueError(f"prototypes_ has shape {d.prototypes_.shape}, the decoder "
                                 f"needs (n, {n_samples}) for this window")
            k = d.filters_.shape[0] + d.prototypes_.shape[0]
            _expect_shape("reference_", d.reference_, (k, k))
            if not np.allclose(d.reference_, d.reference_.T, rtol=1e-8, atol=1e-12) or np.any(
                    np.linalg.eigvalsh(d.reference_) <= 0):
                raise ValueError("reference_ must be a symmetric positive-definite matrix")
            _expect_shape("coef_", d.coef_, (k * (k + 1) // 2,))
        _expect_shape("intercept_", d.intercept_, (1,))
        probe = np.random.default_rng(0).standard_normal((4, n_channels, n_samples))
        with np.errstate(all="ignore"):
            scores = self.score_windows(probe)
        if scores.shape != (4,) or not np.all(np.isfinite(scores)):
            raise ValueError("the decoder does not give finite scores")

    @property
    def window_samples(self) -> int:
        return window_length(self.window_s, self.sampling_rate)

    @property
    def start_sample(self) -> int:
        """Offset of the window's first sample from the onset, in samples."""
        return window_start(self.delay, self.sampling_rate)

    def score_windows(self, windows: np.ndarray) -> np.ndarray:
        """Scores (> 0 = error) of pre-processed windows (n, channels, window_samples)."""
        windows = np.asarray(windows, dtype=float)
        expected = (len(self.channel_names), self.window_samples)
        if windows.ndim != 3 or windows.shape[1:] != expected:
            raise ValueError(
                f"expected windows (n, {expected[0]}, {expected[1]}), got {windows.shape}"
            )
        return self.decoder.decision_windows(windows)

    def score_epochs(self, epochs: np.ndarray) -> np.ndarray:
        """Scores of onset-locked epochs (n, channels, >= start + window samples)."""
        start = self.start_sample
        return self.score_windows(np.asarray(epochs)[:, :, start : start + self.window_samples])

    def predict_epochs(self, epochs: np.ndarray) -> np.ndarray:
        return (self.score_epochs(epochs) > 0).astype(int)

    def check_stream(self, channel_names: Sequence[str], sampling_rate: float) -> None:
        """Raise :class:`MontageMismatchError` naming every difference from the model."""
        problems = []
        if abs(float(sampling_rate) - self.sampling_rate) > 1e-6 * self.sampling_rate:
            problems.append(
                f"sampling rate is {float(sampling_rate):g} Hz, the model was calibrated "
                f"at {self.sampling_rate:g} Hz"
            )
        live = [str(c) for c in channel_names]
        model = list(self.channel_names)
        if live != model:
            missing = [c for c in model if c not in live]
            extra = [c for c in live if c not in model]
            if missing:
                problems.append(f"channels missing from the stream: {', '.join(missing)}")
            if extra:
                problems.append(f"channels the model does not know: {', '.join(extra)}")
            if not missing and not extra:
                problems.append(
                    f"channel order differs: stream {', '.join(live)}; model {', '.join(model)}"
                )
        if problems:
            raise MontageMismatchError(
                "stream does not match the ErrP model: " + "; ".join(problems)
            )
