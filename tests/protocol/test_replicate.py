"""errloop replicate: per-run seeds, the plan, --set, the same tables whatever ran them."""

import csv
import itertools
import json

import pytest

from errloop.cli.main import main
from errloop.core.runtime.config import ConfigError
from errloop.protocol.replicate import (
    RunSpec,
    apply_settings,
    plan_runs,
    replicate,
    run_config,
    run_seed,
)
from errloop.sims.subjects.presets import PRESETS

#: Short sessions: enough training for a 3-fold calibration, a few testing steps.
SHORT = ["training.trials=60", "calibration.folds=3", "testing.trials=16",
         "testing.route_trials=10"]


def _table(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_run_seeds_are_stable_and_distinct():
    # documented derivation: SeedSequence([base, subject number, condition]) -> 31 bits
    assert run_seed("S01", "V", 0) == 1982462498
    seeds = {run_seed(s, c, b) for s, c, b in itertools.product(PRESETS, ("V", "VT"), range(20))}
    assert len(seeds) == 8 * 2 * 20
    assert all(0 <= s < 2**31 for s in seeds)
    assert run_seed("s03", "VT", 4) == RunSpec("S03", "VT", 4).seed


def test_plan():
    paper = plan_runs(sorted(PRESETS), "paper", 1)
    assert [(r.subject, r.condition) for r in paper] == [
        (name, PRESETS[name].condition) for name in sorted(PRESETS)]
    both = plan_runs(["S01", "s01", "S04"], "both", 2, base_seed=5)
    assert [r.name for r in both] == ["S01-V-seed5", "S01-V-seed6", "S01-VT-seed5",
                                      "S01-VT-seed6", "S04-V-seed5", "S04-V-seed6",
                                      "S04-VT-seed5", "S04-VT-seed6"]
    with pytest.raises(ValueError, match="unknown subject"):
        plan_runs(["S09"], "paper", 1)
    with pytest.raises(ValueError, match="seeds must be >= 1"):
        plan_runs(["S01"], "paper", 0)


def test_settings_are_checked_by_the_config(tmp_path):
    spec = RunSpec("S02", "VT", 0)
    text = run_config(spec, apply_settings(["calibration.decoder=xdawn", "training.trials=30"]),
                      tmp_path)
    assert 'decoder = "xdawn"' in text and "trials = 30" in text
    assert f"sim://?seed={spec.seed}" in text
    with pytest.raises(ConfigError) as exc:
        run_config(spec, apply_settings(["training.trails=3"]), tmp_path)
    assert exc.value.problems[0].startswith("--set: unknown key 'trails' in [training]")
    assert "did you mean 'trials'" in exc.value.problems[0]
    with pytest.raises(ConfigError, match="set per run"):
        apply_settings(["session.seed=3"])
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        apply_settings(["trials=3"])


def test_cli_errors(tmp_path, capsys):
    out = str(tmp_path / "out")
    assert main(["replicate", "--set", "training.trails=3", "-o", out, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'trails'" in err and "did you mean 'trials'" in err
    assert main(["replicate", "--subjects", "S01,S10", "-o", out, "--quiet"]) == 2
    assert "unknown subject(s) S10" in capsys.readouterr().err
    assert main(["replicate", "--scheduler", "127.0.0.1:1", "-o", out, "--quiet"]) == 2
    assert not (tmp_path / "out").exists()  # nothing ran, nothing written


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    runs = plan_runs(["S01", "S02"], "paper", 1)
    ticks = []
    rows, index = replicate(runs, out, SHORT, progress=lambda d, n: ticks.append((d, n)))
    assert ticks == [(1, 2), (2, 2)]
    return out, rows, index


def _numbers(rows):
    return json.dumps(rows, sort_keys=True)  # NaN-safe equality


@pytest.mark.timeout(300)
def test_runs_tables_and_report(sequential):
    out, rows, index = sequential
    table = _table(out / "tables.csv")
    assert [r["run"] for r in table] == ["S01-V-seed0", "S02-VT-seed0"]
    for r in table:
        assert r["status"] == "complete" and r["paper_condition"] == r["condition"]
        assert (out / "runs" / r["run"] / "session.xdf").exists()
        assert int(r["seed"]) == run_seed(r["subject"], r["condition"], 0)
        assert 0.0 <= float(r["train_auc"]) <= 1.0 and float(r["delay"]) >= 0.0
    assert float(table[0]["paper_train_auc"]) == PRESETS["S01"].published.train_auc
    page = index.read_text()
    assert "Table I: condition V" in page and "Table II: condition VT" in page
    # every subject gets its own random draws: not the same errors in the same trials
    from errloop.core.recording.session_recording import load_recording

    errors = []
    for r in table:
        events = load_recording(out / "runs" / r["run"] / "session.xdf").events
        errors.append([e["trial"] for e in events
                       if e["type"] == "MoveCommanded" and e["phase"] == "training"
                       and e["is_error"]])
    assert errors[0] != errors[1]


@pytest.mark.timeout(300)
def test_same_tables_with_workers_and_when_reused(sequential, tmp_path):
    out, rows, _ = sequential
    runs = plan_runs(["S01", "S02"], "paper", 1)
    parallel, _ = replicate(runs, tmp_path / "par", SHORT, n_jobs=2)
    assert _numbers(parallel) == _numbers(rows)
    # finished runs of the same config are kept, not run again
    stamp = (out / "runs" / "S01-V-seed0" / "session.xdf").stat().st_mtime_ns
    again, _ = replicate(runs, out, SHORT)
    assert _numbers(again) == _numbers(rows)
    assert (out / "runs" / "S01-V-seed0" / "session.xdf").stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="another config"):
        replicate(runs[:1], out, [*SHORT, "learning.alpha=0.5"])


@pytest.mark.timeout(300)
def test_runs_on_a_dask_cluster_on_loopback(sequential, tmp_path):
    from dask.distributed import LocalCluster

    _, rows, _ = sequential
    runs = plan_runs(["S01", "S02"], "paper", 1)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        done = []
        remote, _ = replicate(runs, tmp_path / "dask", SHORT,
                              scheduler=cluster.scheduler_address,
                              progress=lambda d, n: done.append(d))
    assert done == [1, 2]
    assert _numbers(remote) == _numbers(rows)
