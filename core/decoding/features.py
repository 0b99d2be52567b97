"""ErrP features of the paper (§3.3-5), vectorised over trials.

An *epoch* starts at the onset marker (command / cursor time) and runs long enough for
the largest delay plus the window. For a delay ``d`` the window is the half-open
interval ``[d, d + window_s)``: the first sample is the first one at or after ``d``
(``ceil(d * fs)``), and it holds ``floor(window_s * fs)`` samples (204 at 256 Hz). The
same rule is used when cutting windows by timestamp online (:mod:`errloop.core.decoding.epochs`).

Per channel: the window subsampled by ``time_step`` (51 values for 204 samples and step 4;
``window_s = 180 / 256`` gives the paper's stated 45) and the power of the Blackman-windowed
FFT in ``band_width_hz`` bands from 2 to 10 Hz (4 values; ``band_width_hz = 1`` gives the
paper's stated 8).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin

from errloop.core.decoding.estimator_tags import EpochsInput, Stateless

__all__ = [
    "ErrPFeatures",
    "WindowSelector",
    "band_edges",
    "band_power_features",
    "errp_features",
    "time_features",
    "window_length",
    "window_start",
]

#: Window length whose subsampling by 4 gives exactly the paper's 45 time features.
PAPER_45_WINDOW_S = 180 / 256


def window_start(delay: float, sampling_rate: float) -> int:
    """Index of the first sample of the window at ``delay`` (first sample >= delay)."""
    return math.ceil(delay * sampling_rate - 1e-9)


def window_length(window_s: float, sampling_rate: float) -> int:
    """Samples in the half-open window ``[0, window_s)``."""
    n = math.floor(window_s * sampling_rate + 1e-9)
    if n < 8:
        raise ValueError(f"window of {window_s} s at {sampling_rate} Hz has only {n} samples")
    return n


def band_edges(
    band_width_hz: float = 2.0, fmin: float = 2.0, fmax: float = 10.0
) -> list[tuple[float, float]]:
    """Non-overlapping half-open bands ``[lo, lo + width)`` covering ``[fmin, fmax)``."""
    if band_width_hz <= 0 or fmax <= fmin:
        raise ValueError("need band_width_hz > 0 and fmax > fmin")
    n = round((fmax - fmin) / band_width_hz)
    return [(fmin + i * band_width_hz, fmin + (i + 1) * band_width_hz) for i in range(n)]


def time_features(windows: np.ndarray, time_step: int = 4) -> np.ndarray:
    """Every ``time_step``-th sample of each channel: (n, ch, t) -> (n, ch * ceil(t / step))."""
    sub = windows[:, :, ::time_step]
    return sub.reshape(len(windows), -1)


@functools.lru_cache(maxsize=32)
def _band_plan(
    n: int, sampling_rate: float, band_width_hz: float, fmin: float, fmax: float
) -> tuple[np.ndarray, np.ndarray]:
    """For one window length: the tapered DFT basis of the frequency bins inside the bands
    (cosines, then negated sines; (n, 2 * bins)) and the (bin -> band mean) matrix."""
    n_fft = 1 << math.ceil(math.log2(max(n, 2.0 * sampling_rate / band_width_hz)))
    freqs = np.fft.rfftfreq(n_fft, 1.0 / sampling_rate)
    bands = band_edges(band_width_hz, fmin, fmax)
    averaging = np.zeros((len(freqs), len(bands)))
    for i, (lo, hi) in enumerate(bands):
        sel = (freqs >= lo) & (freqs < hi)
        if not sel.any():
            raise ValueError(f"band {lo}-{hi} Hz is above Nyquist ({sampling_rate / 2} Hz)")
        averaging[sel, i] = 1.0 / sel.sum()
    used = np.flatnonzero(averaging.any(axis=1))
    angle = 2.0 * np.pi * np.outer(np.arange(n), used) / n_fft
    basis = np.concatenate([np.cos(angle), -np.sin(angle)], axis=1) * np.blackman(n)[:, None]
    return basis, averaging[used]


def band_power_features(
    windows: np.ndarray,
    sampling_rate: float,
    band_width_hz: float = 2.0,
    fmin: float = 2.0,
    fmax: float = 10.0,
) -> np.ndarray:
    """Mean power of the Blackman-windowed spectrum in each band, per channel.

    The spectrum is that of the window zero-padded to a power of two giving at least two
    bins per band, so narrow bands (1 Hz) are never empty. Only the bins inside the bands
    are computed, as a DFT by one matrix product: the zero-padded FFT's values to rounding
    (~1e-14), several times faster for these few bins (the online decoder computes them for
    every window it tracks).
    """
    basis, averaging = _band_plan(
        windows.shape[-1], float(sampling_rate), float(band_width_hz), float(fmin), float(fmax)
    )
    parts = windows @ basis
    half = basis.shape[1] // 2
    power = parts[..., :half] ** 2 + parts[..., half:] ** 2
    return (power @ averaging).reshape(len(windows), -1)


def errp_features(
    windows: np.ndarray,
    sampling_rate: float,
    time_step: int = 4,
    band_width_hz: float = 2.0,
) -> np.ndarray:
    """Time and band-power features of windows (n, ch, t), concatenated per trial."""
    windows = np.asarray(windows, dtype=float)
    if windows.ndim != 3:
        raise ValueError(f"expected windows (n_trials, n_channels, n_samples), got {windows.shape}")
    return np.concatenate(
        [
            time_features(windows, time_step),
            band_power_features(windows, sampling_rate, band_width_hz),
        ],
        axis=1,
    )


class WindowSelector(EpochsInput, Stateless, TransformerMixin, BaseEstimator):
    """Cut the window at ``delay`` out of onset-locked epochs (n, ch, t) -> (n, ch, window)."""

    def __init__(self, sampling_rate: float = 256.0, delay: float = 0.5, window_s: float = 0.8):
        self.sampling_rate = sampling_rate
        self.delay = delay
        self.window_s = window_s

    def fit(self, X: np.ndarray, y: np.ndarray | None = None) -> WindowSelector:
        return self

    def transform(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        start = window_start(self.delay, self.sampling_rate)
        stop = start + window_length(self.window_s, self.sampling_rate)
        if X.ndim != 3 or X.shape[-1] < stop:
            raise ValueError(
                f"epochs of shape {X.shape} are too short for the window at delay "
                f"{self.delay} s (need {stop} samples)"
            )
        return X[:, :, start:stop]


class ErrPFeatures(EpochsInput, Stateless, TransformerMixin, BaseEstimator):
    """scikit-learn wrapper of :func:`errp_features` on windows (n, ch, t)."""

    def __init__(
        self, sampling_rate: float = 256.0, time_step: int = 4, band_width_hz: float = 2.0
    ):
        self.sampling_rate = sampling_rate
        self.time_step = time_step
        self.band_width_hz = band_width_hz

    def fit(self, X: np.ndarray, y: np.ndarray | None = None) -> ErrPFeatures:
        return self

    def transform(self, X: np.ndarray) -> np.ndarray:
        return errp_features(X, self.sampling_rate, self.time_step, self.band_width_hz)
