"""The report's figures and tables from recordings: what they show, and what they refuse to."""

import csv
import dataclasses
import shutil

import numpy as np
import pytest

from errloop.core.runtime.config import parse_config
from errloop.protocol.report import analyse, report_sessions
from errloop.protocol.report_figures import significant_samples
from errloop.protocol.session import run_session

CFG = """
[session]
subject = "S01"
condition = "V"
seed = 3
[devices]
amplifier = "sim://?difficulty=0&lapse=0"
[training]
trials = 160
[calibration]
folds = 3
[testing]
trials = 60
route_trials = 40
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "S01-run"
    return run_session(parse_config(CFG), run_dir=out).run_dir


@pytest.fixture(scope="module")
def session(run_dir):
    return analyse(run_dir)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.timeout(300)
def test_only_iterations_that_reached_the_target_are_learning_points(session, run_dir):
    from errloop.core.recording.session_recording import load_recording

    ended = [e for e in load_recording(run_dir / "session.xdf").events
             if e["type"] == "IterationEnded" and e["phase"] == "route_learning"]
    assert len(session.route_steps) + session.route_truncated == len(ended)
    assert session.route_truncated <= 1  # only the switch to target learning cuts one
    assert all(steps >= 3 for steps in session.route_steps)  # the start is 3 moves away
    assert session.complete and session.subject == "S01" and session.condition == "V"


@pytest.mark.timeout(300)
def test_cluster_test_marks_the_errp_not_the_baseline(session):
    mask, how = significant_samples([session])
    assert "over trials" in how
    diff = session.error - session.correct
    t = session.times
    trough = np.argmin(np.where((t > 0.1) & (t < 1.0), diff, np.inf))
    assert mask[trough]
    assert not mask[t < 0.0].any()
    # a group test needs enough sessions, then runs over them
    rng = np.random.default_rng(0)
    group = [dataclasses.replace(session, error=session.error + rng.normal(0, 0.5, len(t)))
             for _ in range(6)]
    _, how = significant_samples(group)
    assert "over 6 sessions" in how


@pytest.mark.timeout(300)
def test_time_frequency_is_morlet_on_broadband_data(session):
    f, t = session.tf_freqs, session.tf_times
    assert f.min() <= 3 and f.max() >= 30  # broadband, not the 1-10 Hz decoding band
    base = (t >= -0.2) & (t < -0.05)
    assert np.abs(session.tf_correct[:, base]).mean() < 15  # baseline-corrected, in %
    box = np.ix_((f >= 5) & (f <= 10), (t >= 1.0) & (t <= 1.5))
    assert session.tf_diff[box].mean() > 5  # the preset's 5-10 Hz increase after errors


@pytest.mark.timeout(300)
def test_a_truncated_recording_is_incomplete_everywhere(run_dir, session, tmp_path):
    cut = tmp_path / "S01-killed"
    shutil.copytree(run_dir, cut, ignore=shutil.ignore_patterns("report", "summary.json"))
    xdf = cut / "session.xdf"
    data = xdf.read_bytes()
    xdf.write_bytes(data[: int(len(data) * 0.8)])
    killed = analyse(cut)
    assert not killed.complete
    index = report_sessions([session, killed], tmp_path / "report")
    page = index.read_text()
    assert "incomplete: S01-killed" in page and "Table I: condition V (incomplete)" in page
    table = {r["session"]: r for r in _rows(tmp_path / "report" / "tables_I_II.csv")}
    assert table["S01-killed"]["status"] == "incomplete"
    assert table["S01-run"]["status"] == "complete"
    assert table["mean V"]["status"] == "incomplete"
    route = _rows(tmp_path / "report" / "fig6_route_learning.csv")
    assert {r["complete"] for r in route if r["session"] == "S01-killed"} <= {"False"}
    for name in ("fig5_grand_average", "fig5_causal", "fig5_time_frequency",
                 "fig6_route_learning", "fig7_target_learning"):
        assert (tmp_path / "report" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
