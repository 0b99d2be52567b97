"""kill -9 during an adaptive session: the resume continues from the decoder's recorded state."""

import json

import numpy as np
import pytest
from test_session_resume import CONFIG, _kill_during

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import resume_session, run_session

ADAPTIVE = CONFIG + "[decoding]\nadaptation = \"both\"\naggressiveness = 0.5\n"


def _updates(run_dir):
    rec = load_recording(run_dir / "session.xdf")
    return rec, [e for e in rec.events if e["type"] == "DecoderUpdated"]


@pytest.mark.timeout(240)
def test_adaptive_resume_matches_uninterrupted(tmp_path):
    reference = run_session(parse_config(ADAPTIVE), run_dir=tmp_path / "ref").summary
    ref, ref_updates = _updates(tmp_path / "ref")
    # both kinds happened: labels in route learning, re-centring in target learning
    assert {u["kind"] for u in ref_updates} == {"supervised", "unsupervised"}
    assert all(u["label"] is None for u in ref_updates if u["kind"] == "unsupervised")
    decided = {int(d["trial"]) for d in ref.decisions}
    assert {u["trial"] for u in ref_updates} <= decided
    # every update in the decoder-updates stream, as in the events
    assert [(int(u["trial"]), ("supervised", "unsupervised")[int(u["kind"])], int(u["updates"]))
            for u in ref.decoder_updates] == [(u["trial"], u["kind"], u["updates"])
                                             for u in ref_updates]
    # compact snapshots: a trial's holds its own update's input, never the full arrays
    testing = [r["testing"]["decoder"] for r in ref.snapshots if r.get("testing")]
    assert all("arrays" not in d and len(d["inputs"]) <= 1 for d in testing)
    assert sum(len(d["inputs"]) for d in testing) == len(ref_updates)
    # five tracked window offsets, deflated (their time features overlap)
    assert max(len(json.dumps(d)) for d in testing) < 16_000
    # the tracked latency is in the recording: decisions say the delay they followed
    assert {u["offset_s"] for u in ref_updates} != {0.0}
    assert {round(d["delay"] - ref.decisions[0]["delay"], 6) for d in ref.decisions} != {0.0}
    run_dir = tmp_path / "killed"
    _kill_during(run_dir, "route", 25, ADAPTIVE)
    resumed = resume_session(run_dir).summary
    rec, updates = _updates(run_dir)
    assert rec.runs == 2
    assert [u["trial"] for u in updates] == [u["trial"] for u in ref_updates]
    assert [d["is_error"] for d in rec.decisions] == [d["is_error"] for d in ref.decisions]
    ours, theirs = resumed["final_learner"], reference["final_learner"]
    assert ours["learner"] == theirs["learner"] and ours["state"] == theirs["state"]
    # the decoder resumed from its snapshot; only the windows right after the resume point may
    # differ by float32 EEG history (see test_session_resume), so its state agrees closely
    a, b = ours["decoder"], theirs["decoder"]
    assert a["updates"] == b["updates"] and a["mode"] == "both"
    for key in b["arrays"]:
        np.testing.assert_allclose(a["arrays"][key], b["arrays"][key], rtol=1e-3, atol=1e-4)
