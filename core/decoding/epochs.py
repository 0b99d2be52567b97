"""Cutting onset-locked epochs out of a timestamped stream, by timestamp.

For an event at time ``t`` the epoch holds the ``n_samples`` samples starting with the
first sample stamped at or after ``t + offset_s``; the decoder's window at delay ``d`` is
then ``[t + d, t + d + window_s)`` (see :mod:`errloop.core.decoding.features`). An event whose
epoch is incomplete (recording starts too late or ends too early) or overlaps a gap in the
stream (missing samples, or a chunk flagged ``gap_before``) is *reported* in
:attr:`EpochSet.rejected` with the reason — never silently dropped or padded.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["EpochSet", "RejectedEvent", "check_labelled_epochs", "extract_epochs", "find_window"]

#: A step between consecutive timestamps above this many sample periods is a gap.
GAP_TOLERANCE = 1.5


@dataclass(frozen=True)
class RejectedEvent:
    index: int  # position in the events handed in
    t: float
    reason: str


@dataclass
class EpochSet:
    """Epochs (n, channels, samples) of the accepted events, and the rejected ones."""

    epochs: np.ndarray
    onsets: np.ndarray  # event times of the accepted epochs
    kept: np.ndarray  # indices of the accepted events in the input
    labels: np.ndarray | None = None  # labels of the accepted events, if given
    rejected: list[RejectedEvent] = field(default_factory=list)


def find_window(
    timestamps: np.ndarray,
    start_t: float,
    n_samples: int,
    sampling_rate: float,
    gap_before: np.ndarray | None = None,
) -> tuple[int, str]:
    """Index of the first of ``n_samples`` contiguous samples from ``start_t``, or (-1, reason).

    ``gap_before`` optionally flags samples preceded by a gap (from
    :attr:`SampleChunk.gap_before`).
    """
    period = 1.0 / sampling_rate
    if len(timestamps) == 0:
        return -1, "no samples"
    i0 = int(np.searchsorted(timestamps, start_t - 1e-9 * period, side="left"))
    if i0 + n_samples > len(timestamps):
        return -1, (
            f"incomplete: needs {n_samples} samples from t={start_t:.3f}, "
            f"stream has {max(0, len(timestamps) - i0)}"
        )
    late = timestamps[i0] - start_t
    if late > GAP_TOLERANCE * period:
        where = "before the first sample" if i0 == 0 else "in a gap in the stream"
        return -1, f"window start t={start_t:.3f} falls {where} ({late:.3f} s missing)"
    steps = np.diff(timestamps[i0 : i0 + n_samples])
    if len(steps) and steps.max() > GAP_TOLERANCE * period:
        k = int(np.argmax(steps))
        return -1, f"gap of {steps[k]:.3f} s in the stream at t={timestamps[i0 + k]:.3f}"
    if gap_before is not None and gap_before[i0 + 1 : i0 + n_samples].any():
        return -1, "the stream reported a gap inside the window"
    return i0, ""


def extract_epochs(
    data: np.ndarray,
    timestamps: np.ndarray,
    onsets: Sequence[float],
    sampling_rate: float,
    n_samples: int = 461,
    offset_s: float = 0.0,
    labels: Sequence[int] | None = None,
    gap_before: np.ndarray | None = None,
) -> EpochSet:
    """Epochs of ``n_samples`` from each onset + ``offset_s`` of ``data`` (n, channels).

    461 samples at 256 Hz cover delays up to 1.0 s plus the 0.8 s window.
    """
    data = np.asarray(data)  # converted once the windows are cut (a session's is float32)
    timestamps = np.asarray(timestamps, dtype=float)
    if data.ndim != 2 or len(data) != len(timestamps):
        raise ValueError(f"data {data.shape} and timestamps {timestamps.shape} do not match")
    if len(timestamps) > 1 and np.any(np.diff(timestamps) <= 0):
        raise ValueError("timestamps must increase strictly")
    if labels is not None and len(labels) != len(onsets):
        raise ValueError(f"{len(onsets)} onsets but {len(labels)} labels")
    if gap_before is not None and len(gap_before) != len(timestamps):
        raise ValueError("gap_before must flag every sample")
    kept: list[int] = []
    starts: list[int] = []
    rejected: list[RejectedEvent] = []
    for i, t in enumerate(onsets):
        start, reason = find_window(timestamps, float(t) + offset_s, n_samples, sampling_rate,
                                    gap_before)
        if start < 0:
            rejected.append(RejectedEvent(i, float(t), reason))
        else:
            kept.append(i)
            starts.append(start)
    index = np.asarray(starts, dtype=int)[:, None] + np.arange(n_samples)
    epochs = (data[index].astype(float).transpose(0, 2, 1) if kept
              else np.empty((0, data.shape[1], n_samples)))
    kept_arr = np.asarray(kept, dtype=int)
    return EpochSet(
        epochs=np.ascontiguousarray(epochs),
        onsets=np.asarray(onsets, dtype=float)[kept_arr] if kept else np.empty(0),
        kept=kept_arr,
        labels=np.asarray(labels, dtype=int)[kept_arr] if labels is not None else None,
        rejected=rejected,
    )


def check_labelled_epochs(
    epochs: object, labels: object, channel_names: Sequence[str] | None = None
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """``(n_trials, n_channels, n_samples)`` floats, one 0/1 label each (1 = error) and a name
    per channel (``ch1``, ``ch2``... when none are given).

    The one check of labelled epochs handed in from outside (calibration, imported data);
    raises ValueError saying what is wrong.
    """
    epochs = np.asarray(epochs, dtype=float)
    labels = np.asarray(labels)
    if epochs.ndim != 3:
        raise ValueError(f"epochs must be (n_trials, n_channels, n_samples), got {epochs.shape}")
    if labels.shape != (len(epochs),):
        raise ValueError(f"{len(epochs)} epochs but labels of shape {labels.shape}")
    if not np.isin(labels, (0, 1)).all():
        raise ValueError("labels must be 1 (error) or 0 (correct)")
    names = (
        tuple(str(c) for c in channel_names)
        if channel_names is not None
        else tuple(f"ch{i + 1}" for i in range(epochs.shape[1]))
    )
    if len(names) != epochs.shape[1]:
        raise ValueError(f"{len(names)} channel names for {epochs.shape[1]} channels")
    return epochs, labels.astype(int), names
