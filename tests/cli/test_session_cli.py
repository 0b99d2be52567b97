"""The terminal side of a session: progress line, operator review of the calibration, resume."""

import io

import pytest

from errloop.cli.main import main
from errloop.cli.progress import Progress
from errloop.cli.run import ask_operator, session_progress
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import Progress as SessionProgress
from errloop.protocol.session import run_session


def test_progress_line_shows_phase_trial_accuracy_eta():
    out = io.StringIO()
    line = session_progress(Progress("run", out, live=True, min_interval=0.0))
    line(SessionProgress("training", 1, 600, 2.5))
    line(SessionProgress("route_learning", 10, 600, 1600.0, accuracy=0.75))
    text = out.getvalue()
    assert text.startswith("\r") and "\n" not in text
    assert "training" in text and "1/600" in text
    assert "route_learning" in text and "10/600" in text and "decoder acc 0.75" in text
    assert "ETA" in text


@pytest.mark.timeout(180)
def test_operator_rejects_once_then_accepts(tmp_path):
    config = parse_config("[session]\nseed = 4\n[training]\ntrials = 40\n[testing]\ntrials = 4\n"
                          "route_trials = 2\n[calibration]\nreview = \"operator\"\n")
    answers = iter(["x", "r", "a"])
    shown = io.StringIO()
    result = run_session(config, run_dir=tmp_path / "r",
                         review=lambda res: ask_operator(res, shown, lambda _: next(answers)))
    assert "<- best" in shown.getvalue()
    events = load_recording(result.run_dir / "session.xdf").events
    verdicts = [e["accepted"] for e in events if e["type"] == "CalibrationFinished"]
    assert verdicts == [False, True]
    moves = [e for e in events if e["type"] == "MoveCommanded" and e["phase"] == "training"]
    assert len(moves) == 80  # the rejected calibration re-ran the training
    with pytest.raises(ValueError, match="needs a review callback"):
        run_session(config, run_dir=tmp_path / "s")


def test_resume_cli_errors(tmp_path, capsys):
    assert main(["run", "--resume", str(tmp_path)]) == 2
    assert "no session.xdf" in capsys.readouterr().err
    assert main(["run"]) == 2
    assert "either a CONFIG or --resume" in capsys.readouterr().err
