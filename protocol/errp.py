"""The session's ErrP pipeline (paper spec §3): streaming CAR + causal 1-10 Hz band-pass with
carried state, epochs by timestamp, time + band-power features, per-delay linear SVMs chosen
by stratified cross-validated AUC, and the online decision after every move.

The filtered signal is kept for the whole session (a 40-minute session at 256 Hz × 16
channels is ~80 MB), because calibration needs every training epoch at every delay.
Models are stored as ``.npz`` of plain arrays plus a JSON sidecar; loading runs no code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from joblib import Parallel, delayed
from scipy import signal
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import StratifiedKFold
from sklearn.preprocessing import StandardScaler
from sklearn.svm import LinearSVC

__all__ = ["CalibrationResult", "ErrPModel", "FilteredSignal", "calibrate", "features"]

BANDS_HZ = ((2, 4), (4, 6), (6, 8), (8, 10))


class FilteredSignal:
    """CAR, then a 4th-order Butterworth band-pass as SOS with carried state; grows as fed."""

    def __init__(self, n_channels: int, sampling_rate: float, band: tuple[float, float] = (1, 10)):
        self.rate = float(sampling_rate)
        self._sos = signal.butter(4, band, btype="bandpass", fs=self.rate, output="sos")
        self._zi = np.zeros((self._sos.shape[0], 2, n_channels))
        self._data = np.empty((1 << 16, n_channels), dtype=np.float32)
        self._t = np.empty(1 << 16)
        self.n = 0

    def feed(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        if not len(data):
            return
        car = data - data.mean(axis=1, keepdims=True)
        out, self._zi = signal.sosfilt(self._sos, car, axis=0, zi=self._zi)
        need = self.n + len(out)
        if need > len(self._t):
            size = max(need, 2 * len(self._t))
            self._data = np.resize(self._data, (size, self._data.shape[1]))
            self._t = np.resize(self._t, size)
        self._data[self.n : need] = out
        self._t[self.n : need] = timestamps
        self.n = need

    @property
    def last_time(self) -> float:
        return float(self._t[self.n - 1]) if self.n else -np.inf

    def window(self, start: float, n_samples: int) -> np.ndarray | None:
        """(channels, n) from the first sample at or after ``start``; None if incomplete/gapped."""
        i = int(np.searchsorted(self._t[: self.n], start - 0.25 / self.rate))
        if i + n_samples > self.n:
            return None
        t = self._t[i : i + n_samples]
        if t[-1] - t[0] > (n_samples - 0.5) / self.rate:
            return None  # samples are missing inside the window (a stream gap)
        return self._data[i : i + n_samples].T


def features(epochs: np.ndarray, rate: float) -> np.ndarray:
    """(trials, channels, samples) -> time samples subsampled by 4 + 2 Hz band powers."""
    time_part = epochs[:, :, ::4]
    spectrum = np.abs(np.fft.rfft(epochs * np.blackman(epochs.shape[-1]), axis=-1)) ** 2
    freqs = np.fft.rfftfreq(epochs.shape[-1], 1.0 / rate)
    bands = [spectrum[:, :, (freqs >= lo) & (freqs < hi)].sum(axis=-1) for lo, hi in BANDS_HZ]
    power = np.log(np.stack(bands, axis=-1) + 1e-12)
    return np.concatenate([time_part.reshape(len(epochs), -1), power.reshape(len(epochs), -1)], 1)


def _balanced(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices with the majority class randomly downsampled to the minority's size."""
    pos, neg = np.flatnonzero(labels), np.flatnonzero(~labels)
    small, big = (pos, neg) if len(pos) < len(neg) else (neg, pos)
    return np.sort(np.concatenate([small, rng.choice(big, len(small), replace=False)]))


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[StandardScaler, LinearSVC]:
    scaler = StandardScaler().fit(x)
    svm = LinearSVC(C=0.01, dual=True, max_iter=5000, random_state=0).fit(scaler.transform(x), y)
    return scaler, svm


@dataclass(frozen=True)
class ErrPModel:
    """A trained linear decoder at one delay; ``decide`` classifies one epoch."""

    delay: float
    window_s: float
    sampling_rate: float
    channel_names: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float

    @property
    def n_samples(self) -> int:
        return int(self.window_s * self.sampling_rate)

    def score(self, epoch: np.ndarray) -> float:
        x = features(epoch[None], self.sampling_rate)[0]
        return float(((x - self.mean) / self.scale) @ self.coef + self.intercept)

    def save(self, path: Path, extra: dict[str, Any]) -> None:
        """``path`` (.npz) + ``path.json``; both written through a temp file and a rename."""
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, mean=self.mean, scale=self.scale, coef=self.coef)
        tmp.replace(path)
        meta = {"delay": self.delay, "window_s": self.window_s,
                "sampling_rate": self.sampling_rate, "channel_names": list(self.channel_names),
                "intercept": self.intercept, **extra}
        side = path.with_suffix(".json")
        tmp_json = side.with_name(side.name + ".tmp")
        tmp_json.write_text(json.dumps(meta, indent=2))
        tmp_json.replace(side)

    @classmethod
    def load(cls, path: Path) -> ErrPModel:
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path, allow_pickle=False) as arrays:
            return cls(delay=meta["delay"], window_s=meta["window_s"],
                       sampling_rate=meta["sampling_rate"],
                       channel_names=tuple(meta["channel_names"]),
                       mean=arrays["mean"], scale=arrays["scale"], coef=arrays["coef"],
                       intercept=float(meta["intercept"]))


@dataclass(frozen=True)
class CalibrationResult:
    model: ErrPModel
    table: list[dict[str, float]]  # per delay: delay, auc, c, e
    n_trials: int
    n_errors: int

    @property
    def best(self) -> dict[str, float]:
        return max(self.table, key=lambda row: row["auc"])


def calibrate(sig: FilteredSignal, onsets: np.ndarray, labels: np.ndarray, delays: list[float],
              window_s: float, folds: int, channel_names: tuple[str, ...],
              seed: int, n_jobs: int = -1) -> CalibrationResult:
    """Per delay: stratified k-fold AUC with the majority class downsampled in training folds."""
    labels = np.asarray(labels, dtype=bool)
    minority = int(min(labels.sum(), (~labels).sum()))
    if minority < 2:
        raise ValueError(f"calibration needs at least 2 error and 2 correct trials, got "
                         f"{int(labels.sum())} errors in {len(labels)} trials")
    folds = min(folds, minority)  # stratified folds need a trial of each class
    n_samples = int(window_s * sig.rate)

    def one_delay(delay: float) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
        windows = [sig.window(t + delay, n_samples) for t in onsets]
        keep = np.array([w is not None for w in windows])
        epochs = np.stack([w for w in windows if w is not None])
        x, y = features(epochs, sig.rate), labels[keep]
        rng = np.random.default_rng([seed, int(round(delay * 1000))])
        aucs, pred, truth = [], [], []
        cv = StratifiedKFold(n_splits=folds, shuffle=True, random_state=seed)
        for train, test in cv.split(x, y):
            train = train[_balanced(y[train], rng)]
            scaler, svm = _fit(x[train], y[train])
            scores = svm.decision_function(scaler.transform(x[test]))
            aucs.append(roc_auc_score(y[test], scores))
            pred.append(scores > 0)
            truth.append(y[test])
        p, t = np.concatenate(pred), np.concatenate(truth)
        row = {"delay": float(delay), "auc": float(np.mean(aucs)),
               "c": float(np.mean(~p[~t])), "e": float(np.mean(p[t]))}
        return row, x, y

    # liblinear releases the GIL: threads use both cores without copying the signal
    results = Parallel(n_jobs=n_jobs, prefer="threads")(delayed(one_delay)(d) for d in delays)
    table = [r for r, _, _ in results]
    feats = {r["delay"]: (x, y) for r, x, y in results}
    best = max(table, key=lambda row: row["auc"])
    x, y = feats[best["delay"]]
    idx = _balanced(y, np.random.default_rng([seed, 1]))
    scaler, svm = _fit(x[idx], y[idx])
    model = ErrPModel(delay=best["delay"], window_s=window_s, sampling_rate=sig.rate,
                      channel_names=channel_names, mean=scaler.mean_, scale=scaler.scale_,
                      coef=svm.coef_[0].copy(), intercept=float(svm.intercept_[0]))
    return CalibrationResult(model=model, table=table, n_trials=len(labels),
                             n_errors=int(labels.sum()))
