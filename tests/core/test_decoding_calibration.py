"""Calibration: per-delay CV of the paper's pipeline and of xDAWN, decoder selection."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_epochs

from errloop.core.decoding.calibration import DEFAULT_DELAYS, balanced_indices, calibrate


@pytest.mark.parametrize("latency", [0.3, 0.6])
def test_best_delay_recovered(latency):
    X, y = make_epochs(300, latency=latency, amplitude=2.0, seed=3)
    result = calibrate(X, y, FS, channel_names=MONTAGE)
    assert abs(result.best_delay - latency) <= 0.1 + 1e-9
    assert result.auc > 0.75
    assert len(result.auc_per_delay) == len(DEFAULT_DELAYS) == 11
    assert 0.5 < result.c <= 1 and 0.5 < result.e <= 1
    assert result.model.delay == result.best_delay
    assert result.model.channel_names == MONTAGE


@pytest.mark.parametrize("decoder", ["paper", "xdawn"])
def test_no_errp_gives_chance_auc(decoder):
    # downsampling and scaling are fitted inside the training folds only, so pure noise
    # must not look decodable
    X, y = make_epochs(300, amplitude=0.0, seed=5)
    result = calibrate(X, y, FS, delays=(0.0, 0.5, 1.0), decoder=decoder)
    auc = result.auc_per_delay
    assert abs(auc.mean() - 0.5) < 0.07
    assert auc.max() < 0.65


def test_best_selects_the_better_decoder_and_reports_both():
    X, y = make_epochs(300, latency=0.4, amplitude=1.0, seed=1)
    result = calibrate(X, y, FS, delays=(0.2, 0.4, 0.6), decoder="best")
    assert set(result.scores) == {"paper", "xdawn"}
    best = max(result.scores.values(), key=lambda s: s.best_auc)
    assert result.selected == best.decoder == result.model.decoder_name
    assert result.auc == best.best_auc
    report = result.to_dict()
    assert set(report["decoders"]) == {"paper", "xdawn"}
    assert len(report["decoders"]["xdawn"]["per_delay"]) == 3


def test_final_model_scores_epochs_like_the_cv():
    X, y = make_epochs(300, latency=0.4, amplitude=2.0, seed=7)
    result = calibrate(X, y, FS, delays=(0.4,))
    Xt, yt = make_epochs(200, latency=0.4, amplitude=2.0, seed=8)
    from sklearn.metrics import roc_auc_score

    assert roc_auc_score(yt, result.model.score_epochs(Xt)) > 0.75


def test_calibration_is_deterministic_for_a_seed():
    X, y = make_epochs(120, latency=0.4, amplitude=2.0, seed=2)
    a = calibrate(X, y, FS, delays=(0.2, 0.4), folds=5, seed=4)
    b = calibrate(X, y, FS, delays=(0.2, 0.4), folds=5, seed=4, n_jobs=2)
    np.testing.assert_array_equal(a.auc_per_delay, b.auc_per_delay)
    np.testing.assert_array_equal(a.model.decoder.coef_, b.model.decoder.coef_)


def test_balanced_indices_downsample_the_majority():
    y = np.array([1] * 10 + [0] * 30)
    idx = balanced_indices(y, np.random.default_rng(0))
    assert (y[idx] == 1).sum() == (y[idx] == 0).sum() == 10
    assert set(np.flatnonzero(y == 1)) <= set(idx)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"epochs": np.zeros((40, 4, 300))}, "needs 460"),
        ({"labels": np.full(40, 2)}, "labels must be 1"),
        ({"labels": np.zeros(39)}, "labels of shape"),
        ({"labels": np.r_[np.ones(3), np.zeros(37)]}, "10-fold CV needs"),
        ({"decoder": "cnn"}, "unknown decoder"),
        ({"channel_names": ["Cz"]}, "1 channel names for 4"),
    ],
)
def test_bad_input_is_named(kwargs, message):
    args = {
        "epochs": np.random.default_rng(0).standard_normal((40, 4, 461)),
        "labels": np.r_[np.ones(12), np.zeros(28)],
        "sampling_rate": FS,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        calibrate(**args)


def test_session_config_offers_every_decoder():
    import dataclasses

    from errloop.core.decoding.decoders import DECODERS
    from errloop.core.runtime.config import CalibrationConfig

    field = {f.name: f for f in dataclasses.fields(CalibrationConfig)}["decoder"]
    assert set(field.metadata["choices"]) == {*DECODERS, "best"}
    assert CalibrationConfig().decoder == "paper"


@pytest.mark.parametrize("decoder", ["paper", "best"])
def test_skipping_scikit_learns_fold_checks_changes_no_number(monkeypatch, decoder):
    """The folds run without scikit-learn's per-call input and parameter checks: every
    score and the final model are those of the checked computation, to the bit."""
    import contextlib

    import errloop.core.decoding.calibration as calibration

    epochs, labels = make_epochs(160, latency=0.3, amplitude=1.0, seed=4)
    fast = calibrate(epochs, labels, FS, folds=5, decoder=decoder, seed=2)
    monkeypatch.setattr(calibration, "config_context", lambda **_: contextlib.nullcontext())
    checked = calibrate(epochs, labels, FS, folds=5, decoder=decoder, seed=2)
    assert fast.to_dict() == checked.to_dict()
    for name in fast.scores:
        for field in ("auc", "auc_std", "c", "e"):
            assert np.array_equal(getattr(fast.scores[name], field),
                                  getattr(checked.scores[name], field))
    assert np.array_equal(fast.model.score_epochs(epochs), checked.model.score_epochs(epochs))


def test_a_second_process_scores_half_the_delays_to_the_same_digits():
    from errloop.core.decoding.calibration_worker import CalibrationWorker

    X, y = make_epochs(160, latency=0.4, amplitude=1.0, seed=6)
    alone = calibrate(X, y, FS, delays=(0.0, 0.2, 0.4, 0.6, 0.8), folds=5, seed=2)
    done = []
    with CalibrationWorker() as worker:
        shared = calibrate(X, y, FS, delays=(0.0, 0.2, 0.4, 0.6, 0.8), folds=5, seed=2,
                           executor=worker.executor, progress=lambda d, n: done.append((d, n)))
    assert shared.to_dict() == alone.to_dict()
    np.testing.assert_array_equal(shared.model.decoder.coef_, alone.model.decoder.coef_)
    assert done == [(k, 5) for k in range(1, 6)]


class _FailingPool(ThreadPoolExecutor):
    """A pool whose process died: every task it was given fails."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        future.set_exception(BrokenProcessPool("the worker process was killed"))
        return future


@pytest.mark.parametrize(("pool", "said"), [("broken", "its delays scored here"),
                                            ("shut down", "scoring every delay here")])
def test_a_second_process_that_fails_leaves_its_delays_to_this_one(pool, said, caplog):
    X, y = make_epochs(100, latency=0.4, amplitude=1.0, seed=7)
    executor = _FailingPool(1)
    if pool == "shut down":
        executor = ThreadPoolExecutor(1)
        executor.shutdown()
    alone = calibrate(X, y, FS, delays=(0.2, 0.4, 0.6), folds=4, seed=1)
    shared = calibrate(X, y, FS, delays=(0.2, 0.4, 0.6), folds=4, seed=1, executor=executor)
    assert shared.to_dict() == alone.to_dict()
    assert said in caplog.text


def test_a_worker_is_started_for_long_trainings_on_more_than_one_core():
    from errloop.core.decoding.calibration_worker import MIN_TRIALS, worth_a_worker

    assert worth_a_worker(MIN_TRIALS, cpus=2) and worth_a_worker(600, cpus=8)
    assert not worth_a_worker(MIN_TRIALS - 1, cpus=2)
    assert not worth_a_worker(600, cpus=1)


def test_a_script_without_a_main_guard_runs_once_with_a_worker(tmp_path):
    """Researchers' scripts call the session at module level: the worker process must not
    run them again (multiprocessing's spawn would)."""
    import subprocess
    import sys

    script = tmp_path / "study.py"
    script.write_text(
        "print('script body')\n"
        "from errloop.core.decoding.calibration_worker import CalibrationWorker, _warm_up\n"
        "with CalibrationWorker() as worker:\n"
        "    print('worker', worker.executor.submit(_warm_up).result(timeout=120))\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=180, check=True)
    assert done.stdout.count("script body") == 1 and "worker " in done.stdout


@pytest.mark.timeout(180)
def test_the_worker_of_a_killed_session_does_not_outlive_it(tmp_path):
    import os
    import select
    import subprocess
    import sys

    script = tmp_path / "killed.py"
    script.write_text(
        "import os, signal\n"
        "import errloop.core.decoding.calibration_worker as worker\n"
        "worker.IDLE_EXIT_S = 1.0\n"
        "w = worker.CalibrationWorker()\n"
        "print(w.executor.submit(worker._warm_up).result(timeout=120), flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")
    with subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                          text=True) as session:
        pid = int(session.stdout.readline())
        assert session.wait(timeout=60) == -9

    try:
        exited = os.pidfd_open(pid)  # readable once the process has ended
    except ProcessLookupError:
        return  # gone already
    try:
        # its idle exit, then loky's wait for its parent (30 s), and slack
        ready, _, _ = select.select([exited], [], [], 1.0 + 30.0 + 30.0)
    finally:
        os.close(exited)
    assert ready, f"worker {pid} outlived its killed session"


def test_a_worker_that_cannot_start_leaves_the_calibration_to_the_session(monkeypatch, caplog):
    from errloop.core.decoding import calibration_worker

    def no_process(*args, **kwargs):
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(calibration_worker, "ProcessPoolExecutor", no_process)
    assert calibration_worker.CalibrationWorker.start() is None
    assert "no calibration worker" in caplog.text and "one process" in caplog.text
