"""Session reports from recordings: an HTML page with the paper's figures, their data as CSV.

:func:`analyse` reads one recording back and extracts everything the figures and tables
need: epochs at FCz (zero-phase and causal 1-10 Hz, CAR), Morlet power of broadband CAR
epochs per class, the calibration row (Tables I/II), the decoder's performance in testing
against the task's true labels, route-learning iterations (complete ones only, Fig. 6) and
target-learning iterations (Fig. 7). A recording cut short (no end of session in it) is
``complete = False`` and every table and figure it enters says "incomplete".
:func:`write_report` aggregates several sessions per condition (:mod:`.report_figures`).
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from errloop.core.decoding.auc import roc_auc
from errloop.core.recording.session_recording import RECORDING_NAME, Recording, load_recording
from errloop.core.runtime.phases import Machine, SessionPhase

__all__ = ["EPOCH_S", "TF_BASELINE_S", "SessionFigures", "analyse", "report_sessions",
           "session_row", "write_report"]

#: The averages' epoch (s after the command); the paper's Fig. 5 axis.
EPOCH_S = (-0.2, 1.5)
#: Morlet epochs are longer so that the wavelets' edges fall outside the shown window.
TF_EPOCH_S = (-1.0, 2.0)
#: Baseline of the time-frequency maps: before the command, after the previous response.
TF_BASELINE_S = (-0.5, -0.05)
TF_FREQS = np.arange(2.0, 31.0)
BAND_HZ = (1.0, 10.0)


@dataclass
class SessionFigures:
    """What the report shows of one session (all time axes in s after the command)."""

    name: str
    subject: str
    condition: str
    complete: bool  # False: the recording was cut short (killed) before the session ended
    times: np.ndarray
    error: np.ndarray  # mean at FCz of the error trials, zero-phase 1-10 Hz
    correct: np.ndarray
    error_causal: np.ndarray  # the same through the causal filter the online decoder uses
    correct_causal: np.ndarray
    epochs: np.ndarray  # zero-phase epochs at FCz (trials, times), for the cluster test
    labels: np.ndarray  # True = error trial
    tf_freqs: np.ndarray
    tf_times: np.ndarray
    tf_error: np.ndarray  # Morlet power of error trials, % change from the baseline
    tf_correct: np.ndarray
    calibration: dict[str, Any]
    testing: dict[str, float]
    route_steps: list[int]  # complete route-learning iterations, in order
    route_truncated: int  # route iterations cut by the switch to target learning
    target_steps: list[int]
    target_correct_share: list[float]  # per target-learning iteration
    target_correct: float | None  # share of target-learning steps on the right guess
    #: the decoder's 1-D -> 2-D transfer (None without testing moves or model file)
    transfer: Any = None  # errloop.protocol.transfer.Transfer

    @property
    def tf_diff(self) -> np.ndarray:
        """E - C of the baseline-corrected power, in percentage points."""
        return self.tf_error - self.tf_correct


def _onset_epochs(x: np.ndarray, eeg_t: np.ndarray, onsets: np.ndarray, rate: float,
                  span: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Epochs of ``x`` (samples, ...) around ``onsets``; also which onsets fit."""
    n0, n1 = round(span[0] * rate), round(span[1] * rate)
    idx = np.searchsorted(eeg_t, onsets)
    ok = (idx + n0 >= 0) & (idx + n1 <= len(x))
    if not ok.any():
        return np.empty((0, n1 - n0) + x.shape[1:]), ok
    return np.stack([x[i + n0 : i + n1] for i in idx[ok]]), ok


def _tf_power(raw: np.ndarray, labels: np.ndarray, rate: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Morlet power (MNE) of broadband epochs per class, baseline-corrected in %."""
    from mne.baseline import rescale
    from mne.time_frequency import tfr_array_morlet

    times = np.arange(raw.shape[1]) / rate + TF_EPOCH_S[0]
    keep = (times >= EPOCH_S[0]) & (times < EPOCH_S[1])
    out = []
    for group in (labels, ~labels):
        if not group.any():
            out.append(np.full((len(TF_FREQS), keep.sum()), np.nan))
            continue
        power = tfr_array_morlet(raw[group][:, None, :], rate, TF_FREQS,
                                 n_cycles=np.maximum(TF_FREQS / 2.0, 2.0),
                                 output="avg_power", verbose="error")[0]
        pct = rescale(power, times, TF_BASELINE_S, mode="percent", verbose="error") * 100.0
        out.append(pct[:, keep])
    return times[keep], out[0], out[1]


def _iterations(rec: Recording, phase: SessionPhase) -> tuple[list[dict[str, Any]], int]:
    """The iterations of ``phase`` that reached their target, and how many were cut short.

    The switch from route to target learning ends the running route iteration wherever the
    robot is: such an iteration is not a learning-curve point (its "steps" are not steps to
    the target)."""
    moves = [e for e in rec.events
             if e["type"] == "MoveCommanded" and e["phase"] == Machine.TESTING]
    move_t = np.array([m["t"] for m in moves])
    done, cut = [], 0
    for e in rec.events:
        if e["type"] != "IterationEnded" or e["phase"] != phase:
            continue
        k = int(np.searchsorted(move_t, e["t"], side="right")) - 1
        if k >= 0 and list(moves[k]["to_cell"]) == list(e["target"]):
            done.append(e)
        else:
            cut += 1
    return done, cut


def _testing_performance(rec: Recording) -> dict[str, float]:
    moves = [e for e in rec.events if e["type"] == "MoveCommanded"]
    truth = {m["trial"]: m["is_error"] for m in moves if m["phase"] == "testing"}
    dec = [(truth[int(d["trial"])], d["is_error"] > 0.5, d["score"]) for d in rec.decisions
           if int(d["trial"]) in truth]
    lost = sum(1 for e in rec.events if e["type"] == "ErrPWindowLost" and e["trial"] in truth)
    if not dec:
        return {"lost": float(lost)} if lost else {}
    y = np.array([d[0] for d in dec])
    p = np.array([d[1] for d in dec])
    sc = np.array([d[2] for d in dec])
    return {"c": float(np.mean(~p[~y])) if (~y).any() else float("nan"),
            "e": float(np.mean(p[y])) if y.any() else float("nan"),
            "auc": roc_auc(y, sc),
            "n": float(len(y)), "lost": float(lost)}


def _target_guesses(rec: Recording) -> dict[int, list[bool]]:
    """Per target-learning iteration, whether each step was taken on the right guess."""
    steps: dict[int, dict[int, bool]] = {}
    for s in rec.snapshots:
        testing = s.get("testing") or {}
        last = testing.get("last_step")
        if last and last["mode"] == "target":
            it = int(testing["state"]["iteration"])
            steps.setdefault(it, {})[int(last["trial"])] = bool(last["guess_correct"])
    return {it: list(by_trial.values()) for it, by_trial in steps.items()}


def analyse(run_dir: Path) -> SessionFigures:
    """Everything the report shows of the session recorded in ``run_dir``."""
    run_dir = Path(run_dir)
    rec = load_recording(run_dir / RECORDING_NAME)
    names = [c.upper() for c in rec.channel_names]
    ch = names.index("FCZ") if "FCZ" in names else 0
    rate = rec.sampling_rate
    moves = [m for m in rec.events if m["type"] == "MoveCommanded"]
    # a session that tested with a model calibrated before has no training moves
    train = ([m for m in moves if m["phase"] == Machine.TRAINING]
             or [m for m in moves if m["phase"] == Machine.TESTING])
    onsets = np.array([m["t"] for m in train], dtype=float)
    labels = np.array([m["is_error"] for m in train], dtype=bool)
    car = rec.eeg - rec.eeg.mean(axis=1, keepdims=True)
    sos = signal.butter(4, BAND_HZ, btype="bandpass", fs=rate, output="sos")
    zero_phase = signal.sosfiltfilt(sos, car[:, ch])  # offline analysis: no phase shift
    causal = signal.sosfilt(sos, car[:, ch])  # what the online decoder sees
    f, ok = _onset_epochs(zero_phase, rec.eeg_t, onsets, rate, EPOCH_S)
    c, _ = _onset_epochs(causal, rec.eeg_t, onsets, rate, EPOCH_S)
    y = labels[ok]
    raw, ok_tf = _onset_epochs(car[:, ch], rec.eeg_t, onsets, rate, TF_EPOCH_S)
    tf_times, tf_e, tf_c = _tf_power(raw, labels[ok_tf], rate)
    calibration_path = run_dir / "calibration.json"
    calibration = json.loads(calibration_path.read_text()) if calibration_path.exists() else {}
    route, cut = _iterations(rec, SessionPhase.ROUTE_LEARNING)
    target, _ = _iterations(rec, SessionPhase.TARGET_LEARNING)
    guesses = _target_guesses(rec)
    flat = [g for it in guesses.values() for g in it]
    shares = [float(np.mean(guesses[e["iteration"]])) if guesses.get(e["iteration"])
              else float("nan") for e in target]
    complete = any(e["type"] == "PhaseChanged" and e["phase"] == "done" for e in rec.events)

    def mean(x: np.ndarray) -> np.ndarray:
        return x.mean(0) if len(x) else np.full(f.shape[1], np.nan)

    return SessionFigures(
        name=run_dir.name, subject=str(rec.header.get("subject", "?")),
        condition=str(rec.header.get("condition", "?")), complete=complete,
        times=np.arange(f.shape[1]) / rate + EPOCH_S[0], error=mean(f[y]), correct=mean(f[~y]),
        error_causal=mean(c[y]), correct_causal=mean(c[~y]), epochs=f, labels=y,
        tf_freqs=TF_FREQS.copy(), tf_times=tf_times, tf_error=tf_e, tf_correct=tf_c,
        calibration=calibration, testing=_testing_performance(rec),
        route_steps=[int(e["steps"]) for e in route], route_truncated=cut,
        target_steps=[int(e["steps"]) for e in target], target_correct_share=shares,
        target_correct=float(np.mean(flat)) if flat else None,
        transfer=_transfer(run_dir, rec))


def _transfer(run_dir: Path, rec: Recording) -> Any:
    from errloop.protocol.transfer import measure_transfer

    try:
        return measure_transfer(run_dir, rec=rec)
    except (FileNotFoundError, ValueError):  # no model (training only) or no testing moves
        return None


# ------------------------------------------------------------------------------- tables

#: The columns of one session's row (Tables I/II plus the learning outcome).
ROW_COLUMNS = ("delay", "train_c", "train_e", "train_auc", "test_c", "test_e", "test_auc",
               "test_lost", "static_auc", "attended_auc", "within_auc", "route_iterations",
               "target_iterations", "target_steps", "correct_guess")


def session_row(s: SessionFigures) -> dict[str, Any]:
    """One session as numbers (NaN where the recording has none)."""
    best = s.calibration.get("best", {})
    nan = float("nan")
    return {"delay": best.get("delay", nan), "train_c": best.get("c", nan),
            "train_e": best.get("e", nan), "train_auc": best.get("auc", nan),
            "test_c": s.testing.get("c", nan), "test_e": s.testing.get("e", nan),
            "test_auc": s.testing.get("auc", nan), "test_lost": s.testing.get("lost", nan),
            "static_auc": s.transfer.static_auc if s.transfer else nan,
            "attended_auc": s.transfer.attended_auc if s.transfer else nan,
            "within_auc": s.transfer.within_auc if s.transfer else nan,
            "route_iterations": len(s.route_steps),
            "target_iterations": len(s.target_steps),
            "target_steps": float(np.mean(s.target_steps)) if s.target_steps else nan,
            "correct_guess": s.target_correct if s.target_correct is not None else nan}


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def report_sessions(sessions: Sequence[SessionFigures], out_dir: Path) -> Path:
    """Write ``out_dir/index.html`` with its PNGs and CSVs for analysed sessions."""
    from errloop.protocol.report_figures import write_figures
    from errloop.protocol.report_tables import html_tables

    if not sessions:
        raise ValueError("a report needs at least one session")
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = write_figures(sessions, out_dir)
    tables = html_tables(sessions, out_dir)
    incomplete = [s.name for s in sessions if not s.complete]
    warning = (f"<p class='warn'>incomplete: {html.escape(', '.join(incomplete))} "
               "(recording cut short before the end of the session)</p>" if incomplete else "")
    body = "".join(f"<h2>{html.escape(title)}</h2><p>{html.escape(caption)}</p>"
                   f"<img src='{png}'><p class='data'>data: <a href='{csv}'>{csv}</a></p>"
                   for title, caption, png, csv in figs)
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>errloop report</title>"
            "<style>body{font-family:sans-serif;margin:2em;max-width:1400px}td,th{border:1px "
            "solid #ccc;padding:3px 8px;text-align:right}table{border-collapse:collapse;"
            "margin-bottom:1em}img{max-width:100%}.warn{color:#b00;font-weight:bold}"
            ".data{font-size:small}</style></head><body>"
            f"<h1>errloop report: {len(sessions)} session(s)</h1>{warning}{tables}{body}"
            "</body></html>")
    index = out_dir / "index.html"
    _write_text(index, page)
    return index


def write_report(run_dirs: Sequence[Path], out_dir: Path) -> Path:
    """Analyse the recordings in ``run_dirs``; write ``out_dir/index.html``, PNGs and CSVs."""
    return report_sessions([analyse(Path(d)) for d in run_dirs], out_dir)
