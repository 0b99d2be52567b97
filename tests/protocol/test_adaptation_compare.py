"""errloop replicate --adaptations: the static decoder against the adaptive ones, paired by
seed, per subject and condition, with the goal checked; --sim for the simulated drifts."""

import csv
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.cli.main import main
from errloop.core.runtime.config import ConfigError
from errloop.protocol.adaptation_compare import (
    COMPARED,
    compare_adaptations,
    replicate_adaptations,
    summarise,
)
from errloop.protocol.replicate import RunSpec, plan_runs, run_config, sim_params

SHORT = ["training.trials=60", "calibration.folds=3", "testing.trials=16",
         "testing.route_trials=10"]


def _row(subject, condition, seed, auc, **extra):
    row = {"subject": subject, "condition": condition, "base_seed": float(seed),
           "status": "complete"}
    row.update({k: 1.0 for k in COMPARED})
    row.update(test_auc=auc, **extra)
    return row


@settings(max_examples=40, deadline=None)
@given(aucs=st.lists(st.tuples(st.floats(0.4, 0.9), st.floats(-0.1, 0.1)), min_size=1,
                     max_size=6))
def test_differences_are_paired_by_seed_and_the_goal_checked(aucs):
    """Two subjects, several seeds each: ΔAUC per subject is the mean over its seeds of
    adaptive − static of the same seed; the goal needs the mean lift and no bad subject."""
    static, adaptive = [], []
    for k, (auc, lift) in enumerate(aucs):
        for subject in ("S01", "S02"):
            extra = lift if subject == "S01" else 2 * lift
            static.append(_row(subject, "V", k, auc))
            adaptive.append(_row(subject, "V", k, auc + extra))
    adaptive.append(_row("S01", "V", 99, 0.99))  # no static run of that seed: not paired
    rows = compare_adaptations({"none": static, "both": adaptive})
    by = {(r["subject"], r["mode"]): r for r in rows}
    lift = sum(x for _, x in aucs) / len(aucs)
    assert by[("S01", "both")]["d_auc"] == pytest.approx(lift, abs=1e-9)
    assert by[("S02", "both")]["d_auc"] == pytest.approx(2 * lift, abs=1e-9)
    assert by[("S01", "both")]["seeds"] == len(aucs) + 1
    assert math.isnan(by[("S01", "none")]["d_auc"])
    summary = {r["mode"]: r for r in summarise(rows)}
    assert summary["both"]["d_auc"] == pytest.approx(1.5 * lift, abs=1e-9)
    assert summary["both"]["worst_d_auc"] == pytest.approx(min(lift, 2 * lift), abs=1e-9)
    met = 1.5 * lift >= 0.05 and min(lift, 2 * lift) >= -0.02
    assert summary["both"]["goal_met"] == ("yes" if met else "no")
    assert summary["none"]["goal_met"] == ""


def test_incomplete_runs_are_left_out_and_the_static_mode_is_needed():
    static = [_row("S01", "V", 0, 0.6), {**_row("S01", "V", 1, 0.1), "status": "incomplete"}]
    rows = compare_adaptations({"none": static, "supervised": [_row("S01", "V", 1, 0.7)]})
    assert [r["seeds"] for r in rows] == [1, 1]
    assert math.isnan(rows[1]["d_auc"])  # its only pair was incomplete
    with pytest.raises(ValueError, match="static decoder"):
        compare_adaptations({"both": static})


def test_sim_parameters_are_checked_and_reach_the_amplifier(tmp_path):
    assert sim_params("") == ""
    query = sim_params("errp_drift=-0.3&noise_drift=1")
    text = run_config(RunSpec("S01", "V", 0), {}, tmp_path, query)
    assert "errp_drift=-0.3&noise_drift=1" in text
    for bad, message in (("seed=3", "unknown parameter 'seed'"),
                         ("errp_drift=fast", "not a number"),
                         ("noise_drift=1&noise_drift=2", "given twice"),
                         ("errp_drift", "expected KEY=VALUE")):
        with pytest.raises(ConfigError, match=message):
            sim_params(bad)
    with pytest.raises(ConfigError, match="set per mode"):
        replicate_adaptations([], tmp_path, ["none", "both"], ["decoding.adaptation=both"])
    with pytest.raises(ConfigError, match="none is required|expected none"):
        replicate_adaptations([], tmp_path, ["both"])


@pytest.mark.timeout(600)
def test_cli_compares_the_modes_closed_loop(tmp_path, capsys):
    out = tmp_path / "cmp"
    args = ["replicate", "--subjects", "S01", "--adaptations", "none,both", "-o", str(out),
            "--sim", "latency_drift=0.1", "--quiet"]
    for item in SHORT:
        args += ["--set", item]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "V both: AUC" in printed and "comparison:" in printed
    for mode in ("none", "both"):
        run = out / mode / "runs" / "S01-V-seed0"
        config = json.loads((run / "config.json").read_text())
        assert config["decoding"]["adaptation"] == mode
        assert "latency_drift=0.1" in config["devices"]["amplifier"]
    with open(out / "adaptation.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["subject"], r["mode"]) for r in rows] == [("S01", "none"), ("S01", "both")]
    assert rows[0]["d_auc"] == "" and rows[1]["d_auc"] != ""
    assert "ΔAUC" in (out / "adaptation.md").read_text()
    assert "both/report/index.html" in (out / "adaptation.html").read_text()
    assert plan_runs(["S01"], "paper", 1)[0].name == "S01-V-seed0"


def test_the_lift_on_the_same_moves_pairs_each_run_with_its_own_frozen_decoder():
    static = [_row("S01", "V", k, 0.6, static_auc=0.6) for k in range(2)]
    adaptive = [_row("S01", "V", 0, 0.70, static_auc=0.62),
                _row("S01", "V", 1, 0.58, static_auc=0.55)]
    rows = compare_adaptations({"none": static, "both": adaptive})
    by = {r["mode"]: r for r in rows}
    assert by["both"]["d_auc"] == pytest.approx((0.10 - 0.02) / 2)
    assert by["both"]["d_auc_moves"] == pytest.approx((0.08 + 0.03) / 2)
    assert math.isnan(by["none"]["d_auc_moves"])
    summary = {r["mode"]: r for r in summarise(rows)}
    assert summary["both"]["worst_d_auc_moves"] == pytest.approx(0.055)
