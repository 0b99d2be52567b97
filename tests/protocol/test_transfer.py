"""The transfer measures: a frozen decoder re-applied offline gives the online scores."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from errloop.core.runtime.config import parse_config
from errloop.protocol.report import write_report
from errloop.protocol.session import run_session
from errloop.protocol.transfer import measure_transfer, running_auc

CONFIG = ("[session]\nseed = 4\n[training]\ntrials = 80\n"
          "[testing]\ntrials = 90\nroute_trials = 70\n")


@pytest.mark.timeout(300)
def test_static_decoder_on_testing_moves_is_what_the_online_decoder_gave(tmp_path):
    run = run_session(parse_config(CONFIG), run_dir=tmp_path / "run").run_dir
    t = measure_transfer(run, window=30, folds=3)
    assert t.static_auc == pytest.approx(t.online_auc, abs=1e-9)
    assert 0.0 <= t.within_auc <= 1.0
    # the moves the simulated person attended to: lapsed errors (no ErrP) left out
    from errloop.core.recording.session_recording import load_recording

    rec = load_recording(run / "session.xdf")
    start = min(e["t"] for e in rec.events if e["type"] == "MoveCommanded"
                and e["phase"] == "testing")
    perceived = [e for e in rec.events if e["type"] == "StimulusPerceived" and e["t"] >= start]
    assert len(perceived) == 90 and any(not e["attended"] for e in perceived if e["is_error"])
    assert 0.0 <= t.attended_auc <= 1.0 and t.attended_auc != t.static_auc
    assert len(t.running_trials) == len(t.running) == 90
    assert np.isnan(t.running[:29]).all() and not math.isnan(t.running[-1])
    calibrated = json.loads((run / "calibration.json").read_text())["best"]["delay"]
    assert t.calibrated_delay == pytest.approx(calibrated)
    assert len(t.delays) == 90 and np.allclose(t.delays, calibrated)  # frozen: one delay
    # the report shows it: per-session columns and the running-AUC figure with its data
    write_report([run], tmp_path / "report")
    table = (tmp_path / "report" / "tables_I_II.csv").read_text().splitlines()
    header, first = table[0].split(","), table[1].split(",")
    assert float(first[header.index("static_auc")]) == pytest.approx(t.static_auc, abs=1e-4)
    assert float(first[header.index("attended_auc")]) == pytest.approx(t.attended_auc, abs=1e-4)
    assert (tmp_path / "report" / "decoder_running_auc.png").stat().st_size > 0
    curve = (tmp_path / "report" / "decoder_running_auc.csv").read_text().splitlines()
    assert len(curve) == 1 + 90
    column = curve[0].split(",").index("delay_s")
    assert {float(row.split(",")[column]) for row in curve[1:]} == {float(t.delays[0])}


@pytest.mark.parametrize("seed", range(10))
def test_running_auc_is_the_auc_of_each_window(seed):
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(seed)
    y = rng.random(60) < 0.3
    s = rng.normal(size=60) + y
    if seed % 2:  # tied scores count half, as in roc_auc_score
        s = np.round(s)
    out = running_auc(y, s, 20)
    for k in range(19, 60):
        w = slice(k - 19, k + 1)
        expected = roc_auc_score(y[w], s[w]) if 0 < y[w].sum() < 20 else np.nan
        assert out[k] == pytest.approx(expected, nan_ok=True)
