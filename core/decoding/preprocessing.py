"""EEG pre-processing of the paper (§3.1-2): common average reference, then a Butterworth
band-pass as second-order sections.

Two ways to run the same filter:

* :class:`StreamingPreprocessor` — causal, state carried across chunks, so the online
  decoder and the calibration data see *identical* samples whatever the chunk sizes are
  (``process(a); process(b)`` equals ``process(concat(a, b))`` to rounding).
* :func:`preprocess_offline` — the same CAR + band-pass on a whole recording, causal by
  default or zero-phase (``zero_phase=True``) for offline analysis.

:class:`CommonAverageReference` and :class:`EpochBandPass` are scikit-learn transformers
over epochs ``(n_trials, n_channels, n_samples)`` for use inside a ``Pipeline``.
"""

from __future__ import annotations

import numpy as np
from scipy import signal
from sklearn.base import BaseEstimator, TransformerMixin

from errloop.core.decoding.estimator_tags import EpochsInput, Stateless

try:  # the kernel behind scipy's sosfilt: a stream filtered 10 times a second pays the
    # public wrapper's checks and axis moves (~40 us) every chunk, for ~3 us of filtering
    from scipy.signal._sosfilt import _sosfilt as _sosfilt_kernel
except ImportError:  # pragma: no cover - a scipy that moved it: its public wrapper
    _sosfilt_kernel = None

__all__ = [
    "CommonAverageReference",
    "EpochBandPass",
    "StreamingPreprocessor",
    "band_pass_sos",
    "common_average_reference",
    "preprocess_offline",
]

PAPER_BAND = (1.0, 10.0)
PAPER_ORDER = 4


def band_pass_sos(
    sampling_rate: float, band: tuple[float, float] = PAPER_BAND, order: int = PAPER_ORDER
) -> np.ndarray:
    """Butterworth band-pass second-order sections (``order`` per edge, like MNE/scipy)."""
    low, high = float(band[0]), float(band[1])
    nyquist = sampling_rate / 2.0
    if not 0.0 < low < high < nyquist:
        raise ValueError(
            f"band-pass {low}-{high} Hz needs 0 < low < high < Nyquist ({nyquist} Hz)"
        )
    return signal.butter(order, [low, high], btype="bandpass", output="sos", fs=sampling_rate)


def common_average_reference(data: np.ndarray, axis: int = -1) -> np.ndarray:
    """Subtract the mean over channels (``axis`` is the channel axis)."""
    data = np.asarray(data, dtype=float)
    return data - data.mean(axis=axis, keepdims=True)


class StreamingPreprocessor:
    """CAR + causal band-pass over a continuous stream fed in chunks of ``(n, channels)``."""

    def __init__(
        self,
        sampling_rate: float,
        n_channels: int,
        band: tuple[float, float] = PAPER_BAND,
        order: int = PAPER_ORDER,
    ) -> None:
        if n_channels < 1:
            raise ValueError("n_channels must be >= 1")
        self.sampling_rate = float(sampling_rate)
        self.n_channels = int(n_channels)
        self.band = (float(band[0]), float(band[1]))
        self.order = int(order)
        self.sos = np.ascontiguousarray(band_pass_sos(self.sampling_rate, self.band,
                                                      self.order))
        self.reset()

    def reset(self) -> None:
        """Forget the filter state (after a gap in the stream the old state is meaningless)."""
        # (channels, sections, 2): the layout sosfilt's kernel updates in place
        self._zi = np.zeros((self.n_channels, self.sos.shape[0], 2))

    def load_state(self, other: StreamingPreprocessor) -> None:
        """Carry on from where ``other`` (the same filter) is in the stream."""
        self._zi = other._zi.copy()

    def process(self, chunk: np.ndarray) -> np.ndarray:
        """Filtered copy of ``chunk`` (n, channels); the filter state carries to the next call.

        The samples are those of ``scipy.signal.sosfilt(sos, car, axis=0, zi=...)``, bit for
        bit: the same kernel, called without the wrapper.
        """
        chunk = np.asarray(chunk, dtype=float)
        if chunk.ndim != 2 or chunk.shape[1] != self.n_channels:
            raise ValueError(f"expected (n, {self.n_channels}) samples, got {chunk.shape}")
        if len(chunk) == 0:
            return chunk.copy()
        referenced = common_average_reference(chunk, axis=1)
        if _sosfilt_kernel is None:  # see the import
            out, zi = signal.sosfilt(self.sos, referenced, axis=0,
                                     zi=self._zi.transpose(1, 2, 0))
            self._zi = np.ascontiguousarray(zi.transpose(2, 0, 1))
            return out
        x = np.array(referenced.T, order="C")  # (channels, n), filtered in place
        _sosfilt_kernel(self.sos, x, self._zi)
        return x.T


def preprocess_offline(
    data: np.ndarray,
    sampling_rate: float,
    band: tuple[float, float] = PAPER_BAND,
    order: int = PAPER_ORDER,
    zero_phase: bool = False,
) -> np.ndarray:
    """CAR + band-pass of a whole recording ``(n_samples, n_channels)``.

    ``zero_phase=False`` gives exactly what :class:`StreamingPreprocessor` gives online;
    ``zero_phase=True`` filters forward and backward (no delay, but not causal: for
    analysis and figures only, never for calibrating an online decoder).
    """
    data = np.asarray(data, dtype=float)
    if data.ndim != 2:
        raise ValueError(f"expected (n_samples, n_channels), got {data.shape}")
    sos = band_pass_sos(sampling_rate, band, order)
    car = common_average_reference(data, axis=1)
    if zero_phase:
        return signal.sosfiltfilt(sos, car, axis=0)
    return signal.sosfilt(sos, car, axis=0)


class CommonAverageReference(EpochsInput, Stateless, TransformerMixin, BaseEstimator):
    """CAR over the channel axis of epochs ``(n_trials, n_channels, n_samples)``."""

    def fit(self, X: np.ndarray, y: np.ndarray | None = None) -> CommonAverageReference:
        return self

    def transform(self, X: np.ndarray) -> np.ndarray:
        return common_average_reference(_check_epochs(X), axis=1)


class EpochBandPass(EpochsInput, Stateless, TransformerMixin, BaseEstimator):
    """Band-pass each epoch (for data that was epoched before filtering).

    Prefer filtering the continuous signal: a per-epoch causal filter starts from zero
    state in every epoch and so differs from the online path near the epoch start.
    """

    def __init__(
        self,
        sampling_rate: float = 256.0,
        band: tuple[float, float] = PAPER_BAND,
        order: int = PAPER_ORDER,
        zero_phase: bool = False,
    ) -> None:
        self.sampling_rate = sampling_rate
        self.band = band
        self.order = order
        self.zero_phase = zero_phase

    def fit(self, X: np.ndarray, y: np.ndarray | None = None) -> EpochBandPass:
        return self

    def transform(self, X: np.ndarray) -> np.ndarray:
        X = _check_epochs(X)
        sos = band_pass_sos(self.sampling_rate, self.band, self.order)
        if self.zero_phase:
            return signal.sosfiltfilt(sos, X, axis=-1)
        return signal.sosfilt(sos, X, axis=-1)


def _check_epochs(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 3:
        raise ValueError(f"expected epochs (n_trials, n_channels, n_samples), got {X.shape}")
    return X
