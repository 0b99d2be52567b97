"""``errloop study`` end to end: files, table, bad input, the Dask scheduler option."""

import csv
import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from errloop.cli.study import parse_accuracies


def study(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "errloop.cli", "study", "--quiet", *args],
                          capture_output=True, text=True, timeout=timeout, check=False)


def test_study_writes_figures_csv_and_table(tmp_path):
    out = tmp_path / "s"
    r = study("--sims", "6", "--route-iterations", "5", "--target-iterations", "4",
              "--output", str(out))
    assert r.returncode == 0, r.stderr
    assert "| condition | quantity | paper |" in r.stdout and "24 simulations" in r.stdout
    for name in ("fig3_route_learning.png", "fig4_target_learning.png", "accuracy.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    rows = pq.read_table(out / "route_runs.parquet").to_pylist()
    assert len(rows) == 4 * 6 * 2 * 5
    assert {r["target"] for r in rows} == {1, 25}
    assert {r["condition"] for r in rows} == {"100% ErrP", "80% ErrP", "60% ErrP",
                                              "simple Q-learning"}
    assert all(r["best_route_length"] is None or r["best_route_length"] >= 3 for r in rows)
    rows = pq.read_table(out / "target_runs.parquet").to_pylist()
    assert len(rows) == 3 * 6 * 4
    assert all(r["correct_guess_steps"] <= r["steps"] for r in rows)
    assert not list(out.glob("*.csv"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sims"] == 6 and len(summary["conditions"]) == 4
    assert (out / "comparison.md").read_text().startswith("| condition |")
    assert not list(out.glob(".*tmp*"))


def test_study_options_flags_and_config(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[testing]\ntargets = "horizontal"\ngrid_radius = 2\n[learning]\nalpha = 0.5\n')
    r = study("--sims", "3", "--route-iterations", "2", "--target-iterations", "1",
              "--accuracies", "0.9", "--error-rate", "0.7", "--no-baseline", "--config",
              str(cfg), "--learning", "switch_reward_sign='listing'",
              "--learning", "reward_before_update=true", "--format", "csv",
              "--output", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["radius"] == 2 and summary["targets"] == "horizontal"
    learning = summary["learning"]
    assert learning["alpha"] == 0.5 and learning["switch_reward_sign"] == "listing"
    assert learning["reward_before_update"] is True
    assert [c["condition"] for c in summary["conditions"]] == ["C 90% / E 70% ErrP"]
    with open(tmp_path / "o" / "route_runs.csv", newline="") as f:
        assert {r["target"] for r in csv.DictReader(f)} == {"5", "9"}  # (-2,0), (2,0)


@pytest.mark.parametrize("args, message", [
    (["--accuracies", "1.5"], "outside [0, 1]"),
    (["--accuracies", "0.5:1:0"], "START:STOP:STEP"),
    (["--learning", "alpha=2"], "above the maximum"),
    (["--learning", "alpah=0.5"], "did you mean 'alpha'"),
    (["--learning", "novalue"], "KEY=VALUE"),
    (["--scheduler", "localhost"], "tcp://HOST:PORT"),
    (["--sims", "0"], "sims must be >= 1"),
    (["--jobs", "0"], "--jobs"),
    (["--learning", "use_errp=false"], "simple Q-learning is its own condition"),
])
def test_bad_input_exits_2_with_a_message(args, message, tmp_path):
    r = study(*args, "--output", str(tmp_path / "x"))
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x").exists()


@pytest.mark.timeout(60)
def test_unreachable_scheduler_is_a_clear_failure(tmp_path):
    r = study("--sims", "2", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout", "1",
              "--output", str(tmp_path / "x"))
    assert r.returncode == 1 and "cannot reach the Dask scheduler" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x").exists()


def test_help():
    r = subprocess.run([sys.executable, "-m", "errloop.cli", "study", "--help"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0 and "--scheduler" in r.stdout and "examples:" in r.stdout


def test_parse_accuracies():
    assert parse_accuracies("0.5:1:0.05") == [round(1 - 0.05 * k, 10) for k in range(11)]
    assert parse_accuracies("0.6, 1.0,0.8,0.6") == [1.0, 0.8, 0.6]


@pytest.mark.timeout(240)
def test_study_on_a_dask_scheduler(tmp_path):
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        r = study("--sims", "4", "--route-iterations", "3", "--target-iterations", "2",
                  "--chunk", "2", "--scheduler", address, "--output", str(tmp_path / "d"))
    assert r.returncode == 0, r.stderr
    local = study("--sims", "4", "--route-iterations", "3", "--target-iterations", "2",
                  "--chunk", "2", "--output", str(tmp_path / "l"))
    assert local.returncode == 0
    for name in ("route_runs.parquet", "target_runs.parquet"):
        assert pq.read_table(tmp_path / "d" / name).equals(pq.read_table(tmp_path / "l" / name))
