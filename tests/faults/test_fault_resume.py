"""Property: a session stopped at any moment, in any way, and resumed ends in exactly the
uninterrupted run's state — learner, every decision and event, counts, calibration, summary.

Moments are drawn at random (seeded) inside every phase; ``ERRLOOP_FAULT_MOMENTS`` sets how
many per phase and kind (default 1), ``ERRLOOP_FAULT_SEED`` the draw.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from faults_harness import (
    KINDS,
    PHASES,
    device_failure,
    differences,
    folder_state,
    moments,
    outcome,
    phase_windows,
    run_until_stopped,
)

from errloop.core.recording.session_recording import load_recording
from errloop.core.recording.xdf import TAG_STREAM_FOOTER, scan_chunks
from errloop.core.runtime.config import load_config, parse_config
from errloop.protocol.session import ResumeError, resume_session, run_session

CONFIG = ("[session]\nseed = 11\n[training]\ntrials = 40\n"
          "[testing]\ntrials = 60\nroute_trials = 40\n")
OPERATOR = CONFIG + "[calibration]\nreview = \"operator\"\n"
PER_PHASE = int(os.environ.get("ERRLOOP_FAULT_MOMENTS", "1"))
SEED = int(os.environ.get("ERRLOOP_FAULT_SEED", "15"))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    run_session(parse_config(CONFIG), run_dir=run_dir)
    return run_dir, outcome(run_dir), phase_windows(run_dir)


def _resume_to_end(run_dir: Path, review=None) -> None:
    assert not (run_dir / "summary.json").exists()
    resume_session(run_dir, review=review)


def _has_footers(run_dir: Path) -> bool:
    return any(tag == TAG_STREAM_FOOTER for tag, _, _ in scan_chunks(run_dir / "session.xdf"))


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("kind", KINDS)
def test_any_stop_at_any_moment_resumes_exactly(reference, tmp_path, kind):
    ref_dir, ref, windows = reference
    assert list(windows) == list(PHASES)
    rng = np.random.default_rng([SEED, KINDS.index(kind)])
    failures = []
    for i, (phase, at) in enumerate(moments(windows, PER_PHASE, rng)):
        run_dir = tmp_path / f"{kind}-{i}"
        raised = run_until_stopped(parse_config(CONFIG), run_dir, kind, at)
        assert raised is not None, f"{kind} at {at:.2f} s ({phase}) did not stop the run"
        assert not _has_footers(run_dir), "a stopped session's recording must stay open-ended"
        _resume_to_end(run_dir)
        diff = differences(ref, outcome(run_dir))
        if diff:
            failures.append(f"{kind} at t={at:.3f} s ({phase}): {'; '.join(diff)}")
    assert not failures, "\n".join(failures)


@pytest.mark.timeout(1800)
def test_repeated_stops_including_during_resumes(reference, tmp_path):
    """Three stops of random kinds at increasing random moments (two of them while resumed
    runs are under way), then the last resume: still exactly the uninterrupted run."""
    _, ref, windows = reference
    rng = np.random.default_rng([SEED, 99])
    end = windows["target_learning"][1]
    for trial in range(PER_PHASE):
        run_dir = tmp_path / f"chain-{trial}"
        stops = sorted(rng.uniform(1.0, end, 3))
        kinds = rng.choice(KINDS, 3)
        for n, (kind, at) in enumerate(zip(kinds, stops, strict=True)):
            raised = run_until_stopped(parse_config(CONFIG), run_dir, str(kind), float(at),
                                       resume=n > 0)
            assert raised is not None, f"{kind} at {at:.2f} s did not stop the run"
        _resume_to_end(run_dir)
        assert differences(ref, outcome(run_dir)) == [], (list(kinds), stops)
        assert load_recording(run_dir / "session.xdf").runs == 4


@pytest.mark.timeout(900)
def test_a_failed_resume_changes_nothing_on_disk(reference, tmp_path):
    """Resumes that fail before they continue (a device that cannot be opened, the arm
    failing on its way back to where the run stopped) leave every file as it was."""
    _, ref, windows = reference
    rng = np.random.default_rng([SEED, 7])
    for attempt in range(20):  # a moment after which the arm must move back to its cell
        run_dir = tmp_path / f"run-{attempt}"
        at = float(rng.uniform(*windows["route_learning"]))
        run_until_stopped(parse_config(CONFIG), run_dir, "kill", at)
        cell = load_recording(run_dir / "session.xdf").snapshots[-1]["testing"]["state"]["cell"]
        if tuple(cell) != (0, 0):
            break
    before = folder_state(run_dir)
    for failure in ("robot_open", "amplifier_open", "robot"):
        with device_failure(failure, 0.0), pytest.raises(Exception, match="injected failure"):
            resume_session(run_dir)
        assert folder_state(run_dir) == before, failure
    _resume_to_end(run_dir)
    assert differences(ref, outcome(run_dir)) == []
    with pytest.raises(ResumeError, match="finished"):
        resume_session(run_dir)


@pytest.mark.timeout(900)
def test_end_of_input_at_the_calibration_review_resumes_exactly(tmp_path):
    """The operator's terminal closes at the review prompt: the resumed run asks again."""
    accept = []

    def accepting(result):
        accept.append(result.auc)
        return True

    def closed(result):
        raise EOFError("no operator input")

    ref_dir = tmp_path / "ref"
    run_session(parse_config(OPERATOR), run_dir=ref_dir, review=accepting)
    run_dir = tmp_path / "run"
    with pytest.raises(EOFError):
        run_session(parse_config(OPERATOR), run_dir=run_dir, review=closed)
    assert not _has_footers(run_dir)
    resume_session(run_dir, review=accepting)
    assert accept[0] == accept[1]  # the same calibration was put to the operator again
    assert differences(outcome(ref_dir), outcome(run_dir)) == []


@pytest.mark.timeout(900)
def test_stop_during_a_rerun_of_training_after_a_rejected_calibration(tmp_path):
    answers = iter([False, True])
    ref_dir = tmp_path / "ref"
    run_session(parse_config(OPERATOR), run_dir=ref_dir, review=lambda r: next(answers))
    rec = load_recording(ref_dir / "session.xdf")
    rejected = next(e["t"] for e in rec.events if e["type"] == "CalibrationFinished")
    accepted = [e["t"] for e in rec.events if e["type"] == "CalibrationFinished"][1]
    at = float(np.random.default_rng([SEED, 3]).uniform(rejected + 1.0, accepted))
    run_dir = tmp_path / "run"
    answers = iter([False])
    run_until_stopped(parse_config(OPERATOR), run_dir, "kill", at, review=lambda r: next(answers))
    resume_session(run_dir, review=lambda r: True)
    assert differences(outcome(ref_dir), outcome(run_dir)) == []


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_full_paper_session_stopped_in_every_learning_phase(tmp_path):
    """configs/sim.toml (600 training and 600 testing trials): a kill -9 in route learning,
    then a SIGTERM-like stop of the resumed run in target learning."""
    config = load_config(Path(__file__).resolve().parents[2] / "configs" / "sim.toml")
    ref_dir = tmp_path / "ref"
    run_session(config, run_dir=ref_dir)
    windows = phase_windows(ref_dir)
    rng = np.random.default_rng([SEED, 600])
    run_dir = tmp_path / "run"
    assert run_until_stopped(config, run_dir, "kill",
                             float(rng.uniform(*windows["route_learning"]))) is not None
    assert run_until_stopped(config, run_dir, "signal",
                             float(rng.uniform(*windows["target_learning"])),
                             resume=True) is not None
    _resume_to_end(run_dir)
    assert differences(outcome(ref_dir), outcome(run_dir)) == []


@pytest.mark.timeout(900)
def test_jittered_cuff_starts_are_drawn_again_the_same(tmp_path):
    """Simulated cuffs with start jitter: their random draws depend on the trial alone."""
    config = parse_config(CONFIG + "[devices]\nvibrotactile = \"sim://?jitter_s=0.02&seed=3\"\n")
    ref_dir = tmp_path / "ref"
    run_session(config, run_dir=ref_dir)
    windows = phase_windows(ref_dir)
    rng = np.random.default_rng([SEED, 5])
    for phase in ("training", "route_learning"):
        run_dir = tmp_path / phase
        run_until_stopped(config, run_dir, "kill", float(rng.uniform(*windows[phase])))
        _resume_to_end(run_dir)
        assert differences(outcome(ref_dir), outcome(run_dir)) == [], phase


@pytest.mark.timeout(900)
@pytest.mark.parametrize("kind", ["kill", "amplifier"])
def test_stop_before_the_first_trial_completes(reference, tmp_path, kind):
    _, ref, _ = reference
    run_dir = tmp_path / "run"
    assert run_until_stopped(parse_config(CONFIG), run_dir, kind, 0.3) is not None
    # killed: nothing to continue from but the file; a failed amplifier: the first move
    # (under way) is finished before the session stops
    assert len(load_recording(run_dir / "session.xdf").snapshots) == (kind == "amplifier")
    _resume_to_end(run_dir)
    assert differences(ref, outcome(run_dir)) == []


ADAPTIVE = CONFIG + "[decoding]\nadaptation = \"both\"\naggressiveness = 0.5\n"


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("kind", ["kill", "signal"])
def test_adaptive_session_stopped_while_learning_resumes_exactly(tmp_path, kind):
    """The adaptive decoder is restored by replaying the recorded update inputs: a stop
    anywhere in route or target learning ends in the uninterrupted run's decisions, events,
    learners and final decoder state, bit for bit."""
    ref_dir = tmp_path / "reference"
    run_session(parse_config(ADAPTIVE), run_dir=ref_dir)
    ref = outcome(ref_dir)
    windows = {p: w for p, w in phase_windows(ref_dir).items()
               if p in ("route_learning", "target_learning")}
    rng = np.random.default_rng([SEED, 7, KINDS.index(kind)])
    failures = []
    for i, (phase, at) in enumerate(moments(windows, PER_PHASE, rng)):
        run_dir = tmp_path / f"{kind}-{i}"
        assert run_until_stopped(parse_config(ADAPTIVE), run_dir, kind, at) is not None
        _resume_to_end(run_dir)
        diff = differences(ref, outcome(run_dir))
        if diff:
            failures.append(f"{kind} at t={at:.3f} s ({phase}): {'; '.join(diff)}")
    assert not failures, "\n".join(failures)
