"""Importing ErrP data recorded elsewhere, for calibration.

* :func:`from_arrays` — epochs ``(n_trials, n_channels, n_samples)`` + labels;
* :func:`load_npz` — a ``.npz`` with ``epochs``, ``labels``, ``sampling_rate`` and optionally
  ``channel_names`` (read with ``allow_pickle=False``);
* :func:`from_mne_epochs` / :func:`load_fif` — MNE ``Epochs`` (public ErrP datasets load
  into MNE); samples from time 0 (the onset) on are used, so ``tmin`` must be <= 0;
* :func:`from_mne_raw` — an MNE ``Raw`` plus an events array: the continuous signal is
  pre-processed with the online filter, then epoched by timestamp, so the result matches
  what the online decoder will see. Epochs that do not fit are listed in ``rejected``;
* :func:`load_session_recording` — a recorded errloop session (its run folder or its
  ``session.xdf``): the training moves, epoched the same way; a session that ran only
  its training phase (``testing.trials = 0``) is recorded for exactly this.

Data are in microvolts. Arrays and ``Epochs`` are taken as already pre-processed unless
``preprocess=True`` (CAR + causal band-pass per epoch: filtering the continuous signal,
as ``from_mne_raw`` does, is better because per-epoch filtering starts from rest).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.epochs import RejectedEvent, check_labelled_epochs, extract_epochs
from errloop.core.decoding.preprocessing import (
    CommonAverageReference,
    EpochBandPass,
    preprocess_offline,
)
from errloop.core.runtime.errors import RecordingError
from errloop.core.runtime.phases import Machine

__all__ = [
    "DatasetError",
    "ErrPDataset",
    "from_arrays",
    "from_mne_epochs",
    "from_mne_raw",
    "load_dataset",
    "load_fif",
    "load_npz",
    "load_session_recording",
]


class DatasetError(RecordingError, ValueError):
    """External data that cannot be used for calibration; the message says why."""


@dataclass
class ErrPDataset:
    epochs: np.ndarray  # (n_trials, n_channels, n_samples), µV, pre-processed, from onset
    labels: np.ndarray  # 1 = error, 0 = correct
    sampling_rate: float
    channel_names: tuple[str, ...]
    source: str = ""
    rejected: list[RejectedEvent] = field(default_factory=list)


def from_arrays(
    epochs: np.ndarray,
    labels: np.ndarray,
    sampling_rate: float,
    channel_names: Sequence[str] | None = None,
    preprocess: bool = False,
    source: str = "arrays",
) -> ErrPDataset:
    try:
        epochs, labels, names = check_labelled_epochs(epochs, labels, channel_names)
    except ValueError as exc:
        raise DatasetError(str(exc)) from None
    if not sampling_rate > 0:
        raise DatasetError(f"sampling rate must be > 0, got {sampling_rate}")
    if preprocess:
        epochs = EpochBandPass(float(sampling_rate)).transform(
            CommonAverageReference().transform(epochs)
        )
    return ErrPDataset(epochs, labels, float(sampling_rate), names, source)


def load_npz(path: str | os.PathLike[str], preprocess: bool = False) -> ErrPDataset:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: cannot read as .npz without pickle ({exc})") from None
    missing = [k for k in ("epochs", "labels", "sampling_rate") if k not in contents]
    if missing:
        raise DatasetError(f"{path}: lacks {', '.join(missing)} (has {', '.join(contents)})")
    names = contents.get("channel_names")
    return from_arrays(
        contents["epochs"],
        contents["labels"],
        float(contents["sampling_rate"]),
        [str(c) for c in names] if names is not None else None,
        preprocess=preprocess,
        source=str(path),
    )


def _error_codes(event_id: dict[str, int], error_events: Sequence[str | int]) -> set[int]:
    codes = set()
    for e in error_events:
        if isinstance(e, str) and not e.lstrip("-").isdigit():
            matches = [v for k, v in event_id.items() if k == e or k.split("/")[0] == e]
            if not matches:
                raise DatasetError(f"no event named {e!r}; events are {', '.join(event_id)}")
            codes.update(matches)
        else:
            codes.add(int(e))
    return codes


def from_mne_epochs(
    epochs: Any, error_events: Sequence[str | int], preprocess: bool = False
) -> ErrPDataset:
    """Use MNE ``Epochs``; ``error_events`` are the event names or codes of error trials."""
    if epochs.tmin > 1e-9:
        raise DatasetError(
            f"epochs start at {epochs.tmin} s; they must include the onset (tmin <= 0)"
        )
    picks = epochs.copy().pick("eeg") if "eeg" in epochs.get_channel_types() else epochs
    zero = int(np.argmin(np.abs(picks.times)))
    data = picks.get_data(units="uV")[:, :, zero:]
    codes = _error_codes(epochs.event_id, error_events)
    labels = np.isin(picks.events[:, 2], list(codes)).astype(int)
    return from_arrays(data, labels, float(picks.info["sfreq"]), picks.ch_names,
                       preprocess=preprocess, source="mne.Epochs")


def from_mne_raw(
    raw: Any,
    events: np.ndarray,
    error_codes: Sequence[int],
    correct_codes: Sequence[int],
    n_samples: int | None = None,
) -> ErrPDataset:
    """Pre-process a continuous MNE ``Raw`` causally and epoch it at the given events.

    ``n_samples`` defaults to 1.8 s (delays up to 1.0 s plus the 0.8 s window).
    """
    picks = raw.copy().pick("eeg") if "eeg" in raw.get_channel_types() else raw
    fs = float(picks.info["sfreq"])
    data = picks.get_data(units="uV").T
    timestamps = picks.times
    events = np.asarray(events)
    keep = np.isin(events[:, 2], list(error_codes) + list(correct_codes))
    if not keep.any():
        raise DatasetError("none of the events has an error or correct code")
    onsets = (events[keep, 0] - picks.first_samp) / fs
    labels = np.isin(events[keep, 2], list(error_codes)).astype(int)
    n = n_samples if n_samples is not None else round(1.8 * fs)
    cut = extract_epochs(preprocess_offline(data, fs), timestamps, onsets, fs, n_samples=n,
                         labels=labels)
    ds = from_arrays(cut.epochs, cut.labels, fs, picks.ch_names, source="mne.Raw")
    ds.rejected = cut.rejected
    return ds


def _filtered_segments(data: np.ndarray, timestamps: np.ndarray,
                       fs: float) -> tuple[np.ndarray, np.ndarray]:
    """The online filter over each run of samples without a gap (it restarts after one, as
    the session's does); returns the filtered data and the gap flag of every sample."""
    gap_before = np.zeros(len(timestamps), dtype=bool)
    gap_before[1:] = np.diff(timestamps) > 1.5 / fs
    starts = np.flatnonzero(gap_before)
    out = np.empty(data.shape)
    for lo, hi in zip([0, *starts], [*starts, len(data)], strict=True):
        out[lo:hi] = preprocess_offline(data[lo:hi], fs)
    return out, gap_before


def load_session_recording(path: str | os.PathLike[str], epoch_s: float = 1.8) -> ErrPDataset:
    """The training moves of a recorded session (run folder or ``session.xdf``), epoched
    from each command over ``epoch_s`` (the largest delay plus the window)."""
    from errloop.core.recording.session_recording import RECORDING_NAME, load_recording

    path = Path(path)
    xdf = path / RECORDING_NAME if path.is_dir() else path
    if not xdf.is_file():
        raise DatasetError(f"{path}: no {RECORDING_NAME} in this folder")
    try:
        rec = load_recording(xdf)
    except (OSError, ValueError, KeyError, IndexError, EOFError) as exc:
        raise DatasetError(f"{xdf}: not a readable errloop session recording ({exc})") from None
    moves = [e for e in rec.events
             if e["type"] == "MoveCommanded" and e["phase"] == Machine.TRAINING]
    if not moves:
        raise DatasetError(f"{xdf}: the recording has no training moves to calibrate on")
    fs = rec.sampling_rate
    data, gap_before = _filtered_segments(rec.eeg, rec.eeg_t, fs)
    labels = [int(e["is_error"]) for e in moves]
    cut = extract_epochs(data, rec.eeg_t, [e["t"] for e in moves], fs,
                         n_samples=round(epoch_s * fs), labels=labels, gap_before=gap_before)
    ds = from_arrays(cut.epochs, cut.labels, fs, rec.channel_names, source=str(xdf))
    ds.rejected = cut.rejected
    return ds


def load_fif(
    path: str | os.PathLike[str], error_events: Sequence[str | int], preprocess: bool = False
) -> ErrPDataset:
    try:
        import mne
    except ImportError:
        raise DatasetError(
            f"{path}: reading .fif needs MNE-Python (pip install 'errloop[mne]')"
        ) from None
    try:
        epochs = mne.read_epochs(path, preload=True, verbose="error")
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read MNE epochs ({exc})") from None
    ds = from_mne_epochs(epochs, error_events, preprocess)
    ds.source = str(path)
    return ds


def load_dataset(
    path: str | os.PathLike[str],
    error_events: Sequence[str | int] = (),
    preprocess: bool = False,
    epoch_s: float = 1.8,
) -> ErrPDataset:
    """Load ``.npz``, MNE ``-epo.fif`` or a session recording (folder or ``.xdf``);
    ``epoch_s`` is the epoch length cut from a recording."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    if path.is_dir() or path.suffix == ".xdf":
        if preprocess:
            raise DatasetError(f"{path}: a recording is filtered as the session filters it; "
                               "pre-processing is for epochs that were not")
        return load_session_recording(path, epoch_s)
    if path.suffix == ".npz":
        return load_npz(path, preprocess)
    if path.suffix in (".fif", ".gz") or path.name.endswith(".fif.gz"):
        if not error_events:
            raise DatasetError(f"{path}: say which events are errors (--error-event)")
        return load_fif(path, error_events, preprocess)
    raise DatasetError(
        f"{path}: unsupported file type (use .npz, MNE epochs .fif, a run folder or .xdf)")
