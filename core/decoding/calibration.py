"""Decoder calibration: the paper's offline analysis (§3.6-8) and decoder selection.

Entry point::

    result = calibrate(epochs, labels, sampling_rate)          # the paper's SVM
    result = calibrate(epochs, labels, fs, decoder="best")     # paper vs xDAWN, pick the better
    result.best_delay, result.auc, result.c, result.e, result.model

``epochs`` are onset-locked windows (n_trials, n_channels, n_samples) of already
pre-processed EEG (CAR + band-pass, :mod:`errloop.core.decoding.preprocessing`) starting at the
onset marker and long enough for the largest delay plus the window (461 samples at
256 Hz for delays up to 1.0 s and 0.8 s windows); ``labels`` are 1 = error, 0 = correct.

For every decoder and delay: stratified k-fold CV; in each training fold the majority
class is randomly downsampled to the minority's size and the decoder (scaling included)
is fitted on that fold only; the held-out fold is scored untouched. The folds and the
downsampling are the same for every delay and decoder, so their AUCs compare like with
like. Reported per delay: mean fold ROC AUC (and its SD), C = share of correct trials
classified correct and E = share of errors classified error (pooled over held-out folds).
The best delay has the highest AUC; the final model is fitted on all data, balanced the
same way, at that delay.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from joblib import Parallel, delayed
from sklearn import config_context
from sklearn.base import clone
from sklearn.model_selection import StratifiedKFold

from errloop.core.decoding.auc import roc_auc
from errloop.core.decoding.decoders import DECODERS, ErrPDecoder, decoder_settings, make_decoder
from errloop.core.decoding.epochs import check_labelled_epochs
from errloop.core.decoding.features import window_length, window_start
from errloop.core.decoding.model import ErrPModel

__all__ = ["DEFAULT_DELAYS", "CalibrationResult", "DelayScores", "balanced_indices", "calibrate"]

log = logging.getLogger(__name__)

#: The paper's 11 candidate delays, 0.0 to 1.0 s.
DEFAULT_DELAYS: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(11))

#: ``decoder="best"`` compares these and keeps the one with the higher best-delay AUC.
BEST_OF: tuple[str, ...] = ("paper", "xdawn")


@dataclass
class DelayScores:
    """Cross-validated scores of one decoder at every candidate delay."""

    decoder: str
    delays: np.ndarray
    auc: np.ndarray
    auc_std: np.ndarray
    c: np.ndarray
    e: np.ndarray

    @property
    def best_index(self) -> int:
        return int(np.argmax(self.auc))

    @property
    def best_delay(self) -> float:
        return float(self.delays[self.best_index])

    @property
    def best_auc(self) -> float:
        return float(self.auc[self.best_index])

    def to_dict(self) -> dict[str, Any]:
        i = self.best_index
        return {
            "decoder": self.decoder,
            "best_delay": self.best_delay,
            "auc": float(self.auc[i]),
            "c": float(self.c[i]),
            "e": float(self.e[i]),
            "per_delay": [
                {
                    "delay": float(d),
                    "auc": float(a),
                    "auc_std": float(s),
                    "c": float(c),
                    "e": float(e),
                }
                for d, a, s, c, e in zip(
                    self.delays, self.auc, self.auc_std, self.c, self.e, strict=True
                )
            ],
        }


@dataclass
class CalibrationResult:
    """Per-delay scores of every decoder tried, the selected one, and the final model."""

    selected: str
    scores: dict[str, DelayScores]
    model: ErrPModel
    n_trials: int
    n_errors: int
    folds: int
    seed: int
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def delays(self) -> np.ndarray:
        return self.scores[self.selected].delays

    @property
    def best_delay(self) -> float:
        return self.scores[self.selected].best_delay

    @property
    def auc_per_delay(self) -> np.ndarray:
        return self.scores[self.selected].auc

    @property
    def c_per_delay(self) -> np.ndarray:
        return self.scores[self.selected].c

    @property
    def e_per_delay(self) -> np.ndarray:
        return self.scores[self.selected].e

    @property
    def auc(self) -> float:
        """AUC of the selected decoder at the best delay (the Table I/II value)."""
        return self.scores[self.selected].best_auc

    @property
    def c(self) -> float:
        s = self.scores[self.selected]
        return float(s.c[s.best_index])

    @property
    def e(self) -> float:
        s = self.scores[self.selected]
        return float(s.e[s.best_index])

    def to_dict(self) -> dict[str, Any]:
        return {
            "selected": self.selected,
            "best_delay": self.best_delay,
            "auc": self.auc,
            "c": self.c,
            "e": self.e,
            "n_trials": self.n_trials,
            "n_errors": self.n_errors,
            "folds": self.folds,
            "seed": self.seed,
            "settings": self.settings,
            "decoders": {name: s.to_dict() for name, s in self.scores.items()},
        }


def balanced_indices(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices with the majority class randomly downsampled to the minority's size (sorted)."""
    labels = np.asarray(labels)
    pos = np.flatnonzero(labels == 1)
    neg = np.flatnonzero(labels == 0)
    n = min(len(pos), len(neg))
    if len(pos) > n:
        pos = rng.choice(pos, n, replace=False)
    if len(neg) > n:
        neg = rng.choice(neg, n, replace=False)
    return np.sort(np.concatenate([pos, neg]))


def _check_inputs(
    epochs: np.ndarray,
    labels: np.ndarray,
    sampling_rate: float,
    delays: Sequence[float],
    window_s: float,
    folds: int,
    channel_names: Sequence[str] | None,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    epochs, labels, names = check_labelled_epochs(epochs, labels, channel_names)
    if not np.isfinite(epochs).all():
        raise ValueError("epochs contain NaN or infinite values")
    if sampling_rate <= 0:
        raise ValueError(f"sampling_rate must be > 0, got {sampling_rate}")
    if len(delays) == 0 or min(delays) < 0:
        raise ValueError("delays must be a non-empty sequence of values >= 0")
    need = window_start(max(delays), sampling_rate) + window_length(window_s, sampling_rate)
    if epochs.shape[2] < need:
        raise ValueError(
            f"epochs have {epochs.shape[2]} samples; delay {max(delays)} s + window "
            f"{window_s} s at {sampling_rate:g} Hz needs {need}"
        )
    minority = int(min(labels.sum(), len(labels) - labels.sum()))
    if folds < 2 or minority < folds:
        raise ValueError(
            f"{folds}-fold CV needs >= {folds} trials of each class; got "
            f"{int(labels.sum())} error and {int(len(labels) - labels.sum())} correct"
        )
    return epochs, labels, names


def _cross_validate(
    proto: ErrPDecoder,
    X: np.ndarray,
    y: np.ndarray,
    splits: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[float, float, float, float]:
    scores = np.empty(len(y))
    aucs = []
    # the inputs were checked once (finite, labelled); scikit-learn's own checks of every
    # fold's arrays and arguments cost more than a small fold's fit, and change no number
    with config_context(assume_finite=True, skip_parameter_validation=True):
        for train, test in splits:
            est = clone(proto).fit(X[train], y[train])
            s = est.decision_function(X[test])
            scores[test] = s
            aucs.append(roc_auc(y[test], s))
    c = float(np.mean(scores[y == 0] <= 0))
    e = float(np.mean(scores[y == 1] > 0))
    return float(np.mean(aucs)), float(np.std(aucs)), c, e


Scores = dict[str, tuple[float, float, float, float]]


def _score_delay(epochs: np.ndarray, labels: np.ndarray, start: int, n_win: int,
                 protos: dict[str, ErrPDecoder],
                 splits: list[tuple[np.ndarray, np.ndarray]]) -> Scores:
    """Every decoder cross-validated on the windows starting at sample ``start``."""
    windows = epochs[:, :, start : start + n_win]
    prepared: dict[tuple[Any, ...], np.ndarray] = {}
    out = {}
    for name, proto in protos.items():
        key = proto.prepare_key()
        if key not in prepared:
            prepared[key] = proto.prepare(windows)
        out[name] = _cross_validate(proto, prepared[key], labels, splits)
    return out


def _score_delays(epochs: np.ndarray, labels: np.ndarray, starts: list[int], n_win: int,
                  protos: dict[str, ErrPDecoder],
                  splits: list[tuple[np.ndarray, np.ndarray]]) -> list[Scores]:
    """:func:`_score_delay` for several window starts (one task for another process)."""
    return [_score_delay(epochs, labels, s, n_win, protos, splits) for s in starts]


#: How long the calibration waits for the other process once its own share is done, before
#: it scores that share itself (under the virtual clock's stall watch, 30 s).
REMOTE_WAIT_S = 20.0


def _offload(executor: Executor | None, epochs: np.ndarray, labels: np.ndarray,
             starts: list[int], n_win: int, protos: dict[str, ErrPDecoder],
             splits: list[tuple[np.ndarray, np.ndarray]]) -> Future[list[Scores]] | None:
    if executor is None or not starts:
        return None
    try:
        return executor.submit(_score_delays, epochs, labels, starts, n_win, protos, splits)
    except Exception as exc:  # a pool shut down or broken: score everything here
        log.warning("calibration: no second process (%r); scoring every delay here", exc)
        return None


def _collect(remote: Future[list[Scores]], epochs: np.ndarray, labels: np.ndarray,
             starts: list[int], n_win: int, protos: dict[str, ErrPDecoder],
             splits: list[tuple[np.ndarray, np.ndarray]]) -> list[Scores]:
    """The other process's scores; if it failed or is late, the same computed here."""
    try:
        return remote.result(timeout=REMOTE_WAIT_S)
    except Exception as exc:
        remote.cancel()
        log.warning("calibration: the second process failed (%r); its delays scored here", exc)
        return _score_delays(epochs, labels, starts, n_win, protos, splits)


def calibrate(
    epochs: np.ndarray,
    labels: np.ndarray,
    sampling_rate: float,
    delays: Sequence[float] = DEFAULT_DELAYS,
    window_s: float = 0.8,
    folds: int = 10,
    decoder: str | Sequence[str] = "paper",
    seed: int = 0,
    *,
    channel_names: Sequence[str] | None = None,
    time_step: int = 4,
    band_width_hz: float = 2.0,
    progress: Callable[[int, int], None] | None = None,
    n_jobs: int = 1,
    executor: Executor | None = None,
) -> CalibrationResult:
    """Cross-validate every decoder at every delay; fit the best one at its best delay.

    ``decoder`` is a name from :data:`~errloop.core.decoding.decoders.DECODERS`, a sequence of
    names,
    or ``"best"`` (the paper's SVM against xDAWN + tangent space). ``time_step`` and
    ``band_width_hz`` set the paper-feature counts (4 and 2.0 Hz give 51 + 4 per channel).
    ``n_jobs`` delays are cross-validated in parallel threads; liblinear (the paper's SVM)
    draws its coordinate order from one process-wide random generator, so with more than one
    thread its scores can differ in the last digits from run to run (``n_jobs=1`` is exact).
    ``executor`` (a process pool, e.g. a
    :class:`~errloop.core.decoding.calibration_worker.CalibrationWorker`'s) scores every
    other delay in another process meanwhile: each process seeds its own solver, so that is
    exact; should it fail, those delays are scored here. ``progress(done, total)`` hears of
    each delay done.
    """
    delays = [float(d) for d in delays]
    epochs, labels, names = _check_inputs(
        epochs, labels, sampling_rate, delays, window_s, folds, channel_names
    )
    if isinstance(decoder, str):
        wanted = list(BEST_OF) if decoder == "best" else [decoder]
    else:
        wanted = list(decoder)
    for name in wanted:
        if name not in DECODERS:
            raise ValueError(f"unknown decoder {name!r}; choose from {', '.join(DECODERS)} or best")
    feature_settings = {"time_step": time_step, "band_width_hz": band_width_hz}
    protos = {
        name: make_decoder(name, sampling_rate, **(feature_settings if name != "xdawn" else {}))
        for name in wanted
    }

    rng = np.random.default_rng(seed)
    kfold = StratifiedKFold(n_splits=folds, shuffle=True, random_state=seed)
    splits = [
        (train[balanced_indices(labels[train], rng)], test)
        for train, test in kfold.split(np.zeros(len(labels)), labels)
    ]

    n_win = window_length(window_s, sampling_rate)
    results = {name: np.empty((len(delays), 4)) for name in wanted}

    starts = [window_start(d, sampling_rate) for d in delays]
    away = list(range(1, len(delays), 2))  # for the other process, if there is one
    remote = _offload(executor, epochs, labels, [starts[i] for i in away], n_win, protos, splits)
    here = [i for i in range(len(delays)) if remote is None or i not in away]
    # threads: the solvers and FFTs release the GIL, and nothing is copied to workers
    local = Parallel(n_jobs=n_jobs, prefer="threads", return_as="generator")(
        delayed(_score_delay)(epochs, labels, starts[i], n_win, protos, splits) for i in here
    )

    def scored() -> Iterator[tuple[int, Scores]]:
        yield from zip(here, local, strict=True)
        if remote is not None:  # collected once this process's share is done
            yield from zip(away, _collect(remote, epochs, labels, [starts[i] for i in away],
                                          n_win, protos, splits), strict=True)

    for done, (i, per_decoder) in enumerate(scored(), 1):
        for name, row in per_decoder.items():
            results[name][i] = row
        if progress is not None:
            progress(done, len(delays))

    scores = {
        name: DelayScores(name, np.array(delays), r[:, 0], r[:, 1], r[:, 2], r[:, 3])
        for name, r in results.items()
    }
    selected = max(wanted, key=lambda n: (scores[n].best_auc, -wanted.index(n)))
    best = scores[selected]
    start = window_start(best.best_delay, sampling_rate)
    final_idx = balanced_indices(labels, np.random.default_rng(seed))
    final = clone(protos[selected])
    final.fit(final.prepare(epochs[final_idx, :, start : start + n_win]), labels[final_idx])
    n_errors = int(labels.sum())
    settings = {
        "window_s": float(window_s),
        "sampling_rate": float(sampling_rate),
        "delays": delays,
        **feature_settings,
    }
    summary = {
        "auc": best.best_auc,
        "c": float(best.c[best.best_index]),
        "e": float(best.e[best.best_index]),
        "folds": folds,
        "n_trials": len(labels),
        "n_errors": n_errors,
        "per_decoder_auc": {n: s.best_auc for n, s in scores.items()},
    }
    model = ErrPModel(
        decoder_name=selected,
        decoder=final,
        delay=best.best_delay,
        window_s=float(window_s),
        sampling_rate=float(sampling_rate),
        channel_names=names,
        cv=summary,
    )
    return CalibrationResult(
        selected=selected,
        scores=scores,
        model=model,
        n_trials=len(labels),
        n_errors=n_errors,
        folds=folds,
        seed=seed,
        settings=settings | {"decoder_settings": decoder_settings(final)},
    )
