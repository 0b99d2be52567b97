"""End-to-end path: config -> registry -> protocol -> clock/events -> XDF on disk."""

import numpy as np
import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session

SHORT = ("[session]\nseed = {seed}\n[training]\ntrials = {n}\n"
         "[testing]\ntrials = {m}\nroute_trials = {r}\n")


def short_config(seed=3, n=60, m=30, r=20):
    return parse_config(SHORT.format(seed=seed, n=n, m=m, r=r))


@pytest.mark.timeout(120)
def test_short_session_records_every_stream(tmp_path):
    result = run_session(short_config(), run_dir=tmp_path / "run")
    rec = load_recording(result.run_dir / "session.xdf")
    events = rec.events
    moves = [e for e in events if e["type"] == "MoveCommanded"]
    assert len([m for m in moves if m["phase"] == "training"]) == 60
    assert len([m for m in moves if m["phase"] == "testing"]) == 30
    first = {e["type"]: e["t"] for e in events if e.get("trial") == 1}
    assert first["MoveCommanded"] < first["MovementOnset"] < first["ArrivalEvent"]
    t = np.array([m["t"] for m in moves if m["phase"] == "training"])
    assert np.all(np.diff(t) >= 2.5 - 1e-9)
    vib = [e for e in events if e["type"] == "VibrationStarted"]
    assert len(vib) == 90 and all(v["t"] >= v["sent_t"] for v in vib)
    assert len(rec.decisions) == 30
    assert len(rec.snapshots) == 60 + 30  # after every trial
    assert len(rec.channel_names) == 16 and rec.sampling_rate == 256
    assert len(rec.eeg_t) == result.summary["eeg_samples"]
    assert np.allclose(np.diff(rec.eeg_t), 1 / 256)
    assert rec.config["session"]["seed"] == 3 and rec.header["software"].startswith("errloop")


@pytest.mark.timeout(120)
def test_same_seed_same_session(tmp_path):
    a = run_session(short_config(5, 30, 10, 5), run_dir=tmp_path / "a").summary
    b = run_session(short_config(5, 30, 10, 5), run_dir=tmp_path / "b").summary
    assert a["final_learner"] == b["final_learner"]
    ra = load_recording(tmp_path / "a" / "session.xdf")
    rb = load_recording(tmp_path / "b" / "session.xdf")
    assert np.array_equal(ra.eeg, rb.eeg)
    assert ra.events == rb.events


@pytest.mark.timeout(300)
def test_a_long_training_calibrates_with_a_second_process_that_is_gone_after(tmp_path,
                                                                             monkeypatch):
    import os
    import select

    import errloop.protocol.session as session_module
    from errloop.core.decoding.calibration_worker import MIN_TRIALS, CalibrationWorker

    workers = []  # the pid of the process each calibration handed work to

    class Watched(CalibrationWorker):
        @property
        def executor(self):
            pool = super().executor
            workers.append(pool.submit(os.getpid).result(timeout=120))
            return pool

    monkeypatch.setattr(session_module, "CalibrationWorker", Watched)
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    result = run_session(short_config(4, MIN_TRIALS, 2, 1), run_dir=tmp_path / "run")
    assert len(workers) == 1 and workers[0] != os.getpid()
    assert result.summary["calibration"]["auc"] > 0.5
    try:
        exited = os.pidfd_open(workers[0])  # readable once the process has ended
    except ProcessLookupError:
        return  # ended and reaped already
    try:
        assert select.select([exited], [], [], 30.0)[0], "the worker outlived the session"
    finally:
        os.close(exited)
