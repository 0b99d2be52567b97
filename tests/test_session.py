"""The foundation's end-to-end path: config -> registry -> protocol -> clock/events -> disk."""

import numpy as np

from errloop.core.config import parse_config
from errloop.core.recording import read_eeg, read_events
from errloop.protocol.session import run_session


def test_short_session_records_events_and_eeg(tmp_path):
    config = parse_config("[session]\nseed = 3\n[training]\ntrials = 40\n")
    result = run_session(config, run_dir=tmp_path / "run")
    events = read_events(result.run_dir)
    moves = [e for e in events if e["type"] == "MoveCommanded"]
    assert len(moves) == 40 == result.summary["training_trials"]
    onsets = [e for e in events if e["type"] == "MovementOnset"]
    arrivals = [e for e in events if e["type"] == "ArrivalEvent" and e["trial"] > 0]
    assert len(onsets) >= 40 and len(arrivals) == 40
    # each move: command, then onset after the robot's latency, then arrival
    first = {e["type"]: e["t"] for e in events if e.get("trial") == 1}
    assert first["MoveCommanded"] < first["MovementOnset"] < first["ArrivalEvent"]
    # 2.5 s between consecutive commands within an iteration
    t = np.array([m["t"] for m in moves])
    assert np.all(np.diff(t) >= 2.5 - 1e-9)
    vib = [e for e in events if e["type"] == "VibrationStarted"]
    assert len(vib) == 40 and all(v["t"] >= v["sent_t"] for v in vib)

    data, stamps, meta = read_eeg(result.run_dir)
    assert len(meta["channels"]) == 16 and meta["sampling_rate"] == 256
    assert len(stamps) == result.summary["eeg_samples"]
    assert np.allclose(np.diff(stamps), 1 / 256)
    assert stamps[-1] >= t[-1] + 1.8  # the last epoch is complete


def test_same_seed_same_session(tmp_path):
    config = parse_config("[session]\nseed = 5\n[training]\ntrials = 20\n")
    a = read_events(run_session(config, run_dir=tmp_path / "a").run_dir)
    b = read_events(run_session(config, run_dir=tmp_path / "b").run_dir)
    assert a == b
    ea, _, _ = read_eeg(tmp_path / "a")
    eb, _, _ = read_eeg(tmp_path / "b")
    assert np.array_equal(ea, eb)
