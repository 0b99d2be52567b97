"""A session whose EEG stream loses samples: lost windows are "no decision" for the learner."""

from __future__ import annotations

import json

import numpy as np
import pytest

from errloop.core.learning.route_learning import RouteLearner
from errloop.core.learning.target_learning import TargetLearner
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.report import analyse, session_row
from errloop.protocol.session import run_session

# 0.6 s of every 7 s never arrive: with 2.5 s between moves some windows overlap a hole
CONFIG = ("[session]\nseed = 5\n[devices]\namplifier = \"sim://?dropout=7:0.6\"\n"
          "[training]\ntrials = 40\n[testing]\ntrials = 40\nroute_trials = 25\n")


@pytest.mark.timeout(240)
def test_lost_windows_are_no_decision_counted_everywhere(tmp_path):
    result = run_session(parse_config(CONFIG), run_dir=tmp_path / "run")
    rec = load_recording(result.run_dir / "session.xdf")
    testing = {e["trial"] for e in rec.events
               if e["type"] == "MoveCommanded" and e["phase"] == "testing"}
    lost = [e for e in rec.events if e["type"] == "ErrPWindowLost" and e["trial"] in testing]
    decided = {int(d["trial"]) for d in rec.decisions} & testing
    assert lost, "the dropout must cost some windows"
    assert decided, "and leave others complete"
    assert {e["trial"] for e in lost}.isdisjoint(decided)
    assert len(lost) + len(decided) == len(testing) == 40
    assert result.summary["windows_lost"] == len(lost)
    # the learner was told "no decision" for exactly those steps
    steps = [s["testing"]["last_step"] for s in rec.snapshots
             if s.get("testing") and s["testing"]["last_step"]]
    by_trial = {s["trial"]: s for s in steps}
    assert {t for t, s in by_trial.items() if s["decision"] is None} == {e["trial"] for e in lost}
    row = session_row(analyse(result.run_dir))
    assert row["test_lost"] == len(lost)
    assert json.loads((result.run_dir / "summary.json").read_text())["windows_lost"] == len(lost)


@pytest.mark.parametrize("seed", range(20))
def test_no_decision_leaves_the_rewards_untouched(seed):
    """Property: a None step never changes r or rt, and its Q/Qt updates are a no-ErrP step's."""
    rng = np.random.default_rng(seed)
    grids = []
    for _ in range(2):
        learner = RouteLearner.for_session(parse_config(""), np.random.default_rng(seed))
        grids.append((learner, TargetLearner(learner)))
    (none_route, none_target), (false_route, false_target) = grids
    cell, target = none_route.grid.start, none_route.targets[0]
    for _ in range(30):
        nxt = none_route.choose(cell, target)
        assert false_route.choose(cell, target) == nxt
        r_before = none_route.r.copy()
        errp = None if rng.random() < 0.5 else bool(rng.random() < 0.5)
        none_route.update(cell, nxt, target, errp)
        false_route.update(cell, nxt, target, False if errp is None else errp)
        if errp is None and nxt != target:
            assert np.array_equal(none_route.r, r_before)
        assert np.array_equal(none_route.q, false_route.q)
        cell = none_route.grid.start if nxt == target else nxt
    none_target.start_iteration()
    false_target.start_iteration()
    cell = none_route.grid.start
    for _ in range(10):
        nxt = none_target.choose(cell)
        assert false_target.choose(cell) == nxt
        rt_before = none_target.rt.copy()
        at = nxt in none_route.targets
        none_target.update(cell, nxt, None, at_target=at)
        false_target.update(cell, nxt, False, at_target=at)
        assert np.array_equal(none_target.rt, rt_before)
        assert np.array_equal(none_target.qt, false_target.qt)
        if at:
            break
        cell = nxt
