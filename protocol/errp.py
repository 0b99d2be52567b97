"""The session's filtered EEG, kept for calibration: the continuous stream through the same
streaming pre-processing the online decoder uses (:class:`StreamingPreprocessor`), so the
training epochs are exactly what the decoder sees live.

A 40-minute session at 256 Hz × 16 channels is ~80 MB as float32 (every training epoch at
every delay is needed at once).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import Executor

import numpy as np

from errloop.core.decoding.calibration import CalibrationResult, calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.features import window_length, window_start
from errloop.core.decoding.preprocessing import StreamingPreprocessor

__all__ = ["FilteredSignal", "calibrate_session"]


class FilteredSignal:
    """CAR + causal band-pass with carried state; grows as fed."""

    def __init__(self, n_channels: int, sampling_rate: float) -> None:
        self.rate = float(sampling_rate)
        self._pre = StreamingPreprocessor(self.rate, n_channels)
        self._data = np.empty((1 << 16, n_channels), dtype=np.float32)
        self._t = np.empty(1 << 16)
        self._gap = np.zeros(1 << 16, dtype=bool)
        self.n = 0

    def feed(self, data: np.ndarray, timestamps: np.ndarray,
             gap_before: bool = False) -> np.ndarray:
        """Filter and keep ``data``; returns the filtered samples (float64, before they are
        kept as float32), for an online decoder on the same filter."""
        if not len(data):
            return np.empty((0, self._data.shape[1]))
        if gap_before:
            self._pre.reset()  # the carried state belongs to samples before the gap
        out = self._pre.process(data)
        need = self.n + len(out)
        if need > len(self._t):
            size = max(need, 2 * len(self._t))
            self._data = np.resize(self._data, (size, self._data.shape[1]))
            self._t = np.resize(self._t, size)
            self._gap = np.resize(self._gap, size)
        self._data[self.n : need] = out
        self._t[self.n : need] = timestamps
        self._gap[self.n : need] = False
        self._gap[self.n] = gap_before
        self.n = need
        return out


    @property
    def preprocessor(self) -> StreamingPreprocessor:
        """The filter where the stream is now (an online decoder continues from it)."""
        return self._pre

    def latest(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The newest ``n`` filtered samples, their timestamps and the stream's gap times."""
        lo = max(0, self.n - n)
        stamps = self._t[lo : self.n]
        return self._data[lo : self.n], stamps, stamps[self._gap[lo : self.n]]


def calibrate_session(sig: FilteredSignal, onsets: Sequence[float], labels: Sequence[bool],
                      delays: Sequence[float], window_s: float, folds: int, decoder: str,
                      channel_names: Sequence[str], seed: int,
                      executor: Executor | None = None) -> CalibrationResult:
    """Epochs of the training moves (reported, never padded, when incomplete) -> calibration
    (``executor``: a process that scores half the delays, as exact)."""
    labels = np.asarray(labels, dtype=int)
    minority = int(min(labels.sum(), len(labels) - labels.sum()))
    if minority < 2:
        raise ValueError(f"calibration needs at least 2 error and 2 correct trials, got "
                         f"{int(labels.sum())} errors in {len(labels)} trials")
    n = window_start(max(delays), sig.rate) + window_length(window_s, sig.rate)
    cut = extract_epochs(sig._data[: sig.n], sig._t[: sig.n], onsets, sig.rate, n_samples=n,
                         labels=labels, gap_before=sig._gap[: sig.n])
    # epochs lost to stream gaps are dropped: the folds follow the epochs that remain
    kept = np.asarray(cut.labels, dtype=int)
    minority = int(min(kept.sum(), len(kept) - kept.sum()))
    return calibrate(cut.epochs, cut.labels, sig.rate, delays, window_s,
                     max(2, min(folds, minority)), decoder, seed, channel_names=channel_names,
                     n_jobs=1,  # exact: a resumed session calibrates again to the same digits
                     executor=executor)
