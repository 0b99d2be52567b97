"""A session recording in the formats EEG tools read: MNE Raw (.fif), labelled epochs
(-epo.fif), EEG-BIDS (mne-bids) and EDF+ (MNE's export).

Everything starts from one MNE ``Raw`` (:func:`recording_raw`): the EEG in volts, 10-10
positions, ``meas_date`` from the file header and one annotation per event, described by
its label (:mod:`errloop.core.runtime.event_labels`). An annotation sits on the first sample at or
after the event's time, so events stay on their samples across a gap in the EEG (which is
marked ``BAD boundary`` / ``EDGE boundary``, as MNE marks concatenated recordings). A
recording cut short by a crash exports what it holds.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from errloop.core.recording.eeg_header import standard_fiducials_mm, standard_position_mm
from errloop.core.recording.session_recording import RECORDING_NAME, Recording, load_recording
from errloop.core.recording.xdf import XdfError
from errloop.core.runtime.errors import RecordingError
from errloop.core.runtime.event_labels import CODES, event_label
from errloop.core.runtime.phases import Machine

if TYPE_CHECKING:
    import mne

__all__ = ["BIDS_TASK", "EXPORT_FORMATS", "MOVE_EVENT_ID", "ExportError", "export_recording",
           "move_epochs", "recording_path", "recording_raw"]

EXPORT_FORMATS = ("fif", "epochs", "bids", "edf")
BIDS_TASK = "errloop"
#: Event ids of the exported move epochs: ``epochs["move/error"]`` takes both phases.
MOVE_EVENT_ID = {"training/move/correct": 1, "training/move/error": 2,
                 "testing/move/correct": 3, "testing/move/error": 4}
EPOCH_TMIN_S = -0.2
_BOUNDARY = ("BAD boundary", "EDGE boundary")


class ExportError(RecordingError, ValueError):
    """The recording cannot be exported as asked (named in the message)."""


def recording_path(run: Path) -> Path:
    """The ``session.xdf`` of a run folder (or the file itself)."""
    run = Path(run)
    if run.is_dir():
        path = run / RECORDING_NAME
        if not path.exists():
            raise ExportError(f"{run}: not a run folder (no {RECORDING_NAME})")
        return path
    if not run.exists():
        raise ExportError(f"{run}: no such run folder or recording")
    if run.suffix.lower() != ".xdf":
        raise ExportError(f"{run}: not a run folder or an .xdf recording")
    return run


def _meas_date(header: dict[str, Any]) -> dt.datetime | None:
    # "created" to the microsecond (one recording's own), LabRecorder's "datetime" otherwise
    for key, fmt in (("created", None), ("datetime", "%Y-%m-%dT%H:%M:%S%z")):
        value = header.get(key)
        if value:
            try:
                when = (dt.datetime.strptime(value, fmt) if fmt
                        else dt.datetime.fromisoformat(value))
            except ValueError:
                continue
            return when.astimezone(dt.UTC)
    return None


def _samples(rec: Recording, times: np.ndarray) -> np.ndarray:
    """Index of the first EEG sample at or after each time."""
    return np.searchsorted(rec.eeg_t, times, side="left")


def recording_raw(rec: Recording) -> mne.io.RawArray:
    """The recording as an MNE Raw with the event labels as annotations."""
    import mne

    if len(rec.eeg_t) < 2:
        raise ExportError("the recording holds no EEG to export")
    fs = rec.sampling_rate
    info = mne.create_info(list(rec.channel_names), fs, "eeg")
    raw = mne.io.RawArray(rec.eeg.T * 1e-6, info, verbose="error")
    positions = {c: np.array(p) / 1000.0 for c in rec.channel_names
                 if (p := standard_position_mm(c)) is not None}
    if positions:
        fiducials = {k: np.array(v) / 1000.0 for k, v in standard_fiducials_mm().items()}
        raw.set_montage(mne.channels.make_dig_montage(positions, coord_frame="head",
                                                      **fiducials), on_missing="ignore")
    raw.set_meas_date(_meas_date(rec.header))
    subject = str(rec.header.get("subject", ""))
    if subject:
        raw.info["subject_info"] = {"his_id": subject}
    inside = [e for e in rec.events if rec.eeg_t[0] <= e["t"] <= rec.eeg_t[-1]]
    onsets = _samples(rec, np.array([e["t"] for e in inside])) / fs
    labels = [event_label(e) for e in inside]
    gaps = np.flatnonzero(np.diff(rec.eeg_t) > 1.5 / fs) + 1
    for i in gaps:
        onsets = np.concatenate([onsets, [i / fs, i / fs]])
        labels += list(_BOUNDARY)
    raw.set_annotations(mne.Annotations(onsets, np.zeros(len(onsets)), labels))
    return raw


def move_epochs(rec: Recording, raw: mne.io.BaseRaw | None = None) -> mne.Epochs:
    """Epochs of every training and testing move, from 0.2 s before the command to the end
    of the latest decoder window; ids ``PHASE/move/error|correct`` (:data:`MOVE_EVENT_ID`)."""
    import mne

    raw = raw if raw is not None else recording_raw(rec)
    moves = [e for e in rec.events if e["type"] == "MoveCommanded"
             and e["phase"] in (Machine.TRAINING, Machine.TESTING) and rec.eeg_t[0] <= e["t"]]
    if not moves:
        raise ExportError("the recording holds no moves to epoch")
    codes = [MOVE_EVENT_ID[f"{m['phase']}/{event_label(m)}"] for m in moves]
    events = np.column_stack([_samples(rec, np.array([m["t"] for m in moves])),
                              np.zeros(len(moves), dtype=int), codes])
    calibration = (rec.config if "config" in rec.header else {}).get("calibration", {})
    tmax = max(calibration.get("delays_s", [1.0])) + calibration.get("window_s", 0.8)
    present = {k: v for k, v in MOVE_EVENT_ID.items() if v in set(codes)}
    return mne.Epochs(raw, events, present, tmin=EPOCH_TMIN_S, tmax=tmax, baseline=None,
                      preload=True, on_missing="ignore", verbose="error")


def _bids(raw: mne.io.BaseRaw, rec: Recording, root: Path) -> Path:
    from mne_bids import BIDSPath, get_entity_vals, write_raw_bids

    subject = re.sub(r"[^A-Za-z0-9]", "", str(rec.header.get("subject", ""))) or "01"
    scans = root / f"sub-{subject}" / f"sub-{subject}_scans.tsv"
    when = raw.info["meas_date"]
    if when is not None and scans.exists():  # the same recording again: not a new run
        stamp = when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        for line in scans.read_text().splitlines()[1:]:
            if stamp in line.split("\t"):
                raise FileExistsError(f"{root}: the recording is in the dataset already as "
                                      f"{line.split()[0]}")
    runs = [int(r) for r in get_entity_vals(root, "run", include_match=f"sub-{subject}/")
            ] if root.exists() else []
    path = BIDSPath(subject=subject, task=BIDS_TASK, run=max(runs, default=0) + 1,
                    datatype="eeg", root=root)
    event_id = {label: CODES.get(label, 0) for label in set(raw.annotations.description)}
    write_raw_bids(raw, path, event_id=event_id, format="BrainVision", allow_preload=True,
                   overwrite=False, verbose="error")
    return path.fpath


def _atomic(target: Path, write: Callable[[Path], None]) -> Path:
    """Write ``target`` through a temporary folder beside it: never a half-written file."""
    if target.exists():
        raise FileExistsError(f"{target} exists")
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=target.parent))
    try:
        write(tmp / target.name)
        os.replace(tmp / target.name, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def export_recording(run: Path, to: str, output: Path) -> Path:
    """Export a run (folder or ``session.xdf``) into ``output``; returns what was written."""
    if to not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {to!r} (one of {', '.join(EXPORT_FORMATS)})")
    path = recording_path(run)
    stem = path.parent.name if path.name == RECORDING_NAME else path.stem
    output = Path(output)
    target = output / {"fif": f"{stem}_raw.fif", "epochs": f"{stem}-epo.fif",
                       "edf": f"{stem}.edf", "bids": ""}[to]
    if to != "bids" and target.exists():  # before the reading, which takes a while
        raise FileExistsError(f"{target} exists")
    try:
        rec = load_recording(path)
    except (OSError, ValueError, XdfError) as exc:
        raise ExportError(f"{path}: cannot read the recording: {exc}") from exc
    raw = recording_raw(rec)
    output.mkdir(parents=True, exist_ok=True)
    if to == "bids":
        return _bids(raw, rec, output)
    if to == "fif":
        return _atomic(target, lambda p: raw.save(p, verbose="error"))
    if to == "epochs":
        epochs = move_epochs(rec, raw)
        return _atomic(target, lambda p: epochs.save(p, verbose="error"))
    import mne

    return _atomic(target, lambda p: mne.export.export_raw(p, raw, fmt="edf", verbose="error"))
