"""kill -9 mid-session: the XDF file stays readable and a resume ends in the same learner state."""

import os
import signal
import subprocess
import sys

import pytest
import pyxdf

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import ResumeError, resume_session, run_session

CONFIG = ("[session]\nseed = 11\n[training]\ntrials = 40\n"
          "[testing]\ntrials = 60\nroute_trials = 40\n")

CHILD = """
import sys
from pathlib import Path
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session
def progress(p):
    print(p.phase, p.done, flush=True)
run_session(parse_config({config!r}), run_dir=Path(sys.argv[1]), on_progress=progress)
"""


def _kill_during(run_dir, phase_prefix, at, config=CONFIG):
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(config=config), str(run_dir)],
                             stdout=subprocess.PIPE, text=True)
    try:
        for line in child.stdout:
            phase, done = line.split()
            if phase.startswith(phase_prefix) and int(done) >= at:
                os.kill(child.pid, signal.SIGKILL)
                break
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL


@pytest.mark.timeout(180)
@pytest.mark.parametrize(("phase", "at"), [("route", 25), ("training", 20)])
def test_kill9_then_resume_matches_uninterrupted(tmp_path, phase, at):
    reference = run_session(parse_config(CONFIG), run_dir=tmp_path / "ref").summary
    run_dir = tmp_path / "killed"
    _kill_during(run_dir, phase, at)
    # the file is readable by pyxdf as it is, with every stream
    streams, header = pyxdf.load_xdf(str(run_dir / "session.xdf"))
    names = {s["info"]["name"][0] for s in streams}
    assert names == {"EEG", "events", "events-json", "robot", "cuffs", "decoder",
                     "decoder-updates", "learner"}
    assert "config" in header["info"]
    eeg = next(s for s in streams if s["info"]["name"][0] == "EEG")
    assert len(eeg["time_stamps"]) > 0
    assert not (run_dir / "summary.json").exists()

    resumed = resume_session(run_dir).summary
    assert resumed["final_learner"] == reference["final_learner"]
    assert resumed["testing_trials"] == 60
    rec = load_recording(run_dir / "session.xdf")
    assert rec.runs == 2
    trials = [e["trial"] for e in rec.events
              if e["type"] == "MoveCommanded" and e["phase"] == "testing"]
    assert trials == list(range(1, 61))  # superseded duplicates dropped, nothing missing
    ref = load_recording(tmp_path / "ref" / "session.xdf")
    # the filter and the decoder continue on the recorded float32 EEG, and what the kill
    # lost comes again from the simulation: every decision, score and moment is the same
    assert [(d["trial"], d["score"], d["latency"]) for d in rec.decisions] == [
        (d["trial"], d["score"], d["latency"]) for d in ref.decisions]
    assert {k: v for k, v in resumed.items() if k != "run_dir"} == {
        k: v for k, v in reference.items() if k != "run_dir"}
    with pytest.raises(ResumeError, match="finished"):
        resume_session(run_dir)
