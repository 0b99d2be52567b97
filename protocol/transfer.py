"""The 1-D -> 2-D transfer of a session's decoder, measured from its recording.

Three numbers per session, all on the testing phase's moves (labels from the task logic):

* ``static_auc``: the decoder calibrated on the training phase (the run's model file, never
  adapted), applied offline to the testing windows, i.e. what a frozen decoder gets;
* ``within_auc``: a decoder cross-validated within testing, on the route-learning moves
  (the labelled ones), at the model's delay; the ceiling a decoder trained in 2-D reaches;
* ``attended_auc`` (simulated sessions only): ``static_auc`` without the error moves the
  simulated person did not attend to (the ``StimulusPerceived`` ground truth of
  :mod:`errloop.sims.subjects.person`; such a move carries no ErrP). What is left between it and the
  calibration's AUC is what a decoder could still recover; the gap to ``static_auc`` is the
  attention lapses' share of the drop, which no decoder recovers. Never used by a decoder;
* ``online_auc`` and the running AUC: the scores the session's online decoder really gave
  (adaptive or not), over a sliding window of moves; beside them the delay each decision
  followed (the calibrated one, or with latency tracking that plus the tracked offsets' mean
  under their weights).

The testing epochs come from the recorded EEG through the same causal filter the online
decoder uses (:class:`~errloop.protocol.errp.FilteredSignal`), so the frozen decoder sees
the windows it would have seen live.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from errloop.core.decoding.auc import roc_auc
from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.model_io import load_model
from errloop.core.recording.session_recording import RECORDING_NAME, Recording, load_recording
from errloop.protocol.errp import FilteredSignal
from errloop.protocol.session import MODEL_NAME

__all__ = ["Transfer", "measure_transfer", "running_auc"]


@dataclass(frozen=True)
class Transfer:
    static_auc: float
    within_auc: float
    attended_auc: float
    online_auc: float
    #: trial numbers (end of each sliding window) and the online AUC over that window
    running_trials: np.ndarray
    running: np.ndarray
    #: the delay (s) each of those trials' decision followed, and the calibrated one
    delays: np.ndarray
    calibrated_delay: float


def running_auc(labels: np.ndarray, scores: np.ndarray, window: int) -> np.ndarray:
    """AUC over the last ``window`` moves at every move (NaN before ``window`` moves or when
    the window holds a single class)."""
    labels, scores = np.asarray(labels, dtype=bool), np.asarray(scores, dtype=float)
    out = np.full(len(labels), np.nan)
    for k in range(window - 1, len(labels)):
        out[k] = roc_auc(labels[k - window + 1 : k + 1], scores[k - window + 1 : k + 1])
    return out


def measure_transfer(run_dir: Path, window: int = 100, folds: int = 5,
                     rec: Recording | None = None) -> Transfer:
    """The four AUCs and the running online AUC of the session recorded in ``run_dir``
    (``rec``: its recording, when the caller has already loaded it)."""
    run_dir = Path(run_dir)
    rec = rec if rec is not None else load_recording(run_dir / RECORDING_NAME)
    model = load_model(run_dir / MODEL_NAME, rec.channel_names, rec.sampling_rate)
    moves = [e for e in rec.events if e["type"] == "MoveCommanded" and e["phase"] == "testing"]
    if not moves:
        raise ValueError(f"{run_dir}: the recording has no testing moves")
    signal = FilteredSignal(len(rec.channel_names), rec.sampling_rate)
    signal.feed(rec.eeg, rec.eeg_t)
    n = model.start_sample + model.window_samples
    cut = extract_epochs(signal._data[: signal.n], signal._t[: signal.n],
                         [m["t"] for m in moves], rec.sampling_rate, n_samples=n,
                         labels=[int(m["is_error"]) for m in moves])
    y = np.asarray(cut.labels, dtype=bool)
    frozen = model.score_epochs(cut.epochs)
    static = roc_auc(y, frozen)
    attended = {e["trial"]: bool(e["attended"]) for e in rec.events  # testing trials only
                if e["type"] == "StimulusPerceived" and "attended" in e and e["t"] >= moves[0]["t"]}
    trials = [moves[i]["trial"] for i in cut.kept]
    keep = np.array([attended.get(t, False) or not err for t, err in zip(trials, y, strict=True)])
    attended_auc = (roc_auc(y[keep], frozen[keep]) if all(t in attended for t in trials)
                    else float("nan"))
    switch = next((e["t"] for e in rec.events if e["type"] == "PhaseChanged"
                   and e["phase"] == "target_learning"), np.inf)
    route = np.array([moves[i]["t"] < switch for i in cut.kept])  # the target was known
    within = float("nan")
    yr = y[route]
    minority = int(min(yr.sum(), len(yr) - yr.sum()))
    if minority >= 2:
        result = calibrate(cut.epochs[route], yr.astype(int), rec.sampling_rate,
                           delays=(model.delay,), window_s=model.window_s,
                           folds=min(folds, minority), decoder=model.decoder_name,
                           channel_names=rec.channel_names)
        within = float(result.auc)
    truth = {m["trial"]: bool(m["is_error"]) for m in moves}
    decided = [d for d in rec.decisions if int(d["trial"]) in truth]
    labels = np.array([truth[int(d["trial"])] for d in decided])
    scores = np.array([d["score"] for d in decided])
    return Transfer(static_auc=static, within_auc=within, attended_auc=attended_auc,
                    online_auc=roc_auc(labels, scores),
                    running_trials=np.array([int(d["trial"]) for d in decided]),
                    running=running_auc(labels, scores, window),
                    delays=np.array([float(d["delay"]) for d in decided]),
                    calibrated_delay=float(model.delay))

