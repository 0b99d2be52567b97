"""A calibrated ErrP model: a fitted decoder plus everything needed to apply it correctly.

The model knows its delay, window, sampling rate and montage, so the online decoder can
cut the right window from the live stream and refuse a stream that does not match
(:meth:`ErrPModel.check_stream`). Saved and loaded by :mod:`errloop.core.model_io`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from errloop.core.decoding import ErrPDecoder
from errloop.core.features import window_length, window_start

__all__ = ["ErrPModel", "MontageMismatchError"]


class MontageMismatchError(ValueError):
    """The live stream's channels or sampling rate differ from the model's."""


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
