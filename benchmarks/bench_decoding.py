"""ErrP decoding speed: online decision latency vs an MNE + scikit-learn path, calibration time,
and the xDAWN decoder's gain over the paper's pipeline on synthetic subjects.

Data: the synthetic subject presets of :mod:`errloop.sims.subjects.presets` (16 channels, 256 Hz,
modelled on the paper's Tables I/II), 600 trials 2.5 s apart with 25 % errors, pre-processed
exactly as in a session.
"""

from __future__ import annotations

import copy
import functools
import time

import numpy as np

from errloop.core.decoding.adaptation import FeatureAdaptation
from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.features import errp_features
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.decoding.preprocessing import preprocess_offline
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus
from errloop.sims.subjects.eeg import PAPER_MONTAGE
from errloop.sims.subjects.presets import PRESETS, subject_eeg

FS = 256.0
CHUNK = 8  # samples per amplifier chunk (31 ms)


def _session(n_trials: int, subject: str, seed: int):
    rng = np.random.default_rng(seed)
    labels = (rng.random(n_trials) < 0.25).astype(int)
    eeg = subject_eeg(subject, seed, PAPER_MONTAGE, FS)
    onsets = (1.0 + np.arange(n_trials) * 2.5) * FS
    for onset, err in zip(onsets, labels, strict=True):
        eeg.add_response(float(onset), bool(err))
    n = int(onsets[-1] + 3 * FS)
    data = eeg.samples(0, n)
    return data, np.arange(n) / FS, onsets / FS, labels


def _online_latencies(model, data, stamps, onsets, labels=None, mode: str = "none",
                      offsets: tuple[int, ...] = (0,)) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU time of each feed() call that completed a window (one per move).

    Onsets are registered when the stream reaches them, as the protocol's events would be.
    With an adaptation ``mode`` each decision is followed by the decoder's update on that
    move (its label, as in route learning; none for "unsupervised"), timed with it;
    ``offsets``: the window offsets it tracks (latency tracking).
    """
    adaptation = None
    if mode != "none":
        model = copy.deepcopy(model)
        adaptation = FeatureAdaptation(model.decoder, mode, offsets=offsets)
    decoder = OnlineDecoder(model, EventBus(), VirtualClock(), PAPER_MONTAGE, FS,
                            adaptation=adaptation)
    labelled = mode == "supervised"
    wall, cpu = [], []
    k = 0
    for i in range(0, len(data), CHUNK):
        while k < len(onsets) and onsets[k] <= stamps[i]:
            decoder.add_onset(float(onsets[k]), k + 1)
            k += 1
        w0, c0 = time.perf_counter(), time.thread_time()
        made = decoder.feed(data[i : i + CHUNK], stamps[i : i + CHUNK])
        for d in made if adaptation is not None else ():
            decoder.learn(d.trial, bool(labels[d.trial - 1]) if labelled else None)
        if made:
            wall.append((time.perf_counter() - w0) / len(made))
            cpu.append((time.thread_time() - c0) / len(made))
    return np.array(wall), np.array(cpu)


def _mne_latencies(model, data, onsets) -> tuple[np.ndarray, np.ndarray]:
    """The same decision with MNE filtering + a scikit-learn pipeline, per move."""
    import mne
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import FunctionTransformer, StandardScaler
    from sklearn.svm import LinearSVC

    d = model.decoder
    scaler = StandardScaler()
    scaler.mean_, scaler.scale_ = d.mean_, d.scale_
    scaler.n_features_in_ = len(d.mean_)
    svm = LinearSVC(dual="auto")
    svm.coef_, svm.intercept_, svm.classes_ = d.coef_[None], d.intercept_, np.array([0, 1])
    pipe = make_pipeline(FunctionTransformer(lambda w: errp_features(w, FS)), scaler, svm)
    iir = {"order": 4, "ftype": "butter", "output": "sos"}
    lead = int(2 * FS)  # filter history before the onset, like the online buffer
    wall, cpu = [], []
    for t in onsets:
        end = int(t * FS) + model.start_sample + model.window_samples
        w0, c0 = time.perf_counter(), time.thread_time()
        seg = data[max(0, end - lead - model.window_samples - model.start_sample) : end].T
        seg = seg - seg.mean(axis=0, keepdims=True)
        filt = mne.filter.filter_data(seg, FS, 1.0, 10.0, method="iir", iir_params=iir,
                                      phase="forward", verbose="error")
        pipe.decision_function(filt[None, :, -model.window_samples :])
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
    return np.array(wall), np.array(cpu)


def _row(name: str, wall: np.ndarray, cpu: np.ndarray) -> str:
    w50, w99 = np.percentile(wall * 1e3, [50, 99])
    c50, c99 = np.percentile(cpu * 1e3, [50, 99])
    return f"| {name} | {w50:.3f} | {w99:.3f} | {c50:.3f} | {c99:.3f} | {len(wall)} |"


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    import os

    data, stamps, onsets, labels = _session(600, "S02", seed=1)
    epochs, prep_wall, prep_cpu = _timed(
        lambda: extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    )
    runs = {}
    for decoder in ("paper", "xdawn"):
        for n_jobs in (1, 2):
            runs[decoder, n_jobs] = _timed(functools.partial(
                calibrate, epochs.epochs, epochs.labels, FS, decoder=decoder,
                channel_names=PAPER_MONTAGE, n_jobs=n_jobs))
    paper = runs["paper", 1][0].model
    ours = _online_latencies(paper, data, stamps, onsets)
    theirs = _mne_latencies(paper, data, onsets)
    xdawn = _online_latencies(runs["xdawn", 1][0].model, data, stamps, onsets)
    adaptive = {mode: _online_latencies(paper, data, stamps, onsets, labels, mode)
                for mode in ("supervised", "unsupervised")}
    adaptive_xdawn = {mode: _online_latencies(runs["xdawn", 1][0].model, data, stamps, onsets,
                                              labels, mode)
                      for mode in ("supervised", "unsupervised")}

    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start "
          "of the latency runs (wall times include waiting for a core; CPU times do not)\n")
    print("| per-move decision | wall p50 ms | wall p99 ms | CPU p50 ms | CPU p99 ms | moves |")
    print("|---|---|---|---|---|---|")
    print(_row("errloop online decoder (paper SVM)", *ours))
    for mode, times in adaptive.items():
        print(_row(f"errloop online decoder (paper SVM) + {mode} update", *times))
    print(_row("errloop online decoder (xDAWN)", *xdawn))
    for mode, times in adaptive_xdawn.items():
        print(_row(f"errloop online decoder (xDAWN) + {mode} update", *times))
    print(_row("MNE filter_data + sklearn pipeline", *theirs))
    for mode, times in adaptive.items():
        r99 = np.percentile(times[1], 99) / np.percentile(ours[1], 99)
        print(f"\n{mode} adaptive / static (CPU p99): {r99:.2f}x")
    for label, i in (("wall", 0), ("CPU", 1)):
        r50 = np.percentile(theirs[i], 50) / np.percentile(ours[i], 50)
        r99 = np.percentile(theirs[i], 99) / np.percentile(ours[i], 99)
        print(f"\nMNE path / errloop ({label}): {r50:.1f}x at p50, {r99:.1f}x at p99")

    print("\n| 600 trials x 11 delays x 10 folds | n_jobs | wall s | CPU s |")
    print("|---|---|---|---|")
    print(f"| pre-processing + epoching (continuous) | 1 | {prep_wall:.2f} | {prep_cpu:.2f} |")
    for (decoder, n_jobs), (_, wall, cpu) in runs.items():
        print(f"| calibration, {decoder} | {n_jobs} | {wall:.2f} | {cpu:.2f} |")

    print("\n| synthetic subject (preset, seed 2) | paper AUC @ delay | xDAWN AUC @ delay | gain |")
    print("|---|---|---|---|")
    gains = []
    for subject in sorted(PRESETS):
        d, s, o, y = _session(600, subject, seed=2)
        ep = extract_epochs(preprocess_offline(d, FS), s, o, FS, labels=y)
        r = calibrate(ep.epochs, ep.labels, FS, decoder="best", n_jobs=2)
        p, x = r.scores["paper"], r.scores["xdawn"]
        gains.append(x.best_auc - p.best_auc)
        print(f"| {subject} | {p.best_auc:.3f} @ {p.best_delay:.1f} s | "
              f"{x.best_auc:.3f} @ {x.best_delay:.1f} s | {x.best_auc - p.best_auc:+.3f} |")
    print(f"\nmean AUC gain of xDAWN over the paper's pipeline: {np.mean(gains):+.3f}")
