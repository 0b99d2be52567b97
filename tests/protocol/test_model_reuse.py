"""Calibrate on day 1, test on day 2: `errloop calibrate RUN_DIR` and `[calibration] model`."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from test_session_resume import _kill_during

from errloop.core.decoding.model import MontageMismatchError
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session

SEED = 3
DAY1 = f"[session]\nseed = {SEED}\n[training]\ntrials = 60\n[testing]\ntrials = {{m}}\n" \
       "route_trials = {r}\n"


def _errloop(*args):
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], capture_output=True,
                          text=True, timeout=600)


def _day2(model, amplifier="sim://"):
    return (f'[session]\nseed = 4\n[devices]\namplifier = "{amplifier}"\n'
            f'[calibration]\nmodel = "{model}"\n[testing]\ntrials = 12\nroute_trials = 6\n')


@pytest.fixture(scope="module")
def day1(tmp_path_factory):
    """A session that calibrated itself (for comparison) and the model calibrated offline."""
    root = tmp_path_factory.mktemp("reuse")
    run = run_session(parse_config(DAY1.format(m=4, r=2)), run_dir=root / "day1").run_dir
    r = _errloop("calibrate", str(run), "-o", str(root / "cal"), "--decoder", "paper",
                 "--seed", str(SEED), "--jobs", "1")
    assert r.returncode == 0, r.stderr
    return run, root / "cal"


def test_calibrate_on_a_run_folder_repeats_the_sessions_own_calibration(day1):
    run, cal = day1
    session = json.loads((run / "calibration.json").read_text())
    offline = json.loads((cal / "report.json").read_text())
    assert offline["n_trials"] == session["n_trials"] == 60
    assert offline["n_errors"] == session["n_errors"]
    # the recording is filtered as the session filtered it live: the same scores per delay
    np.testing.assert_allclose([d["auc"] for d in offline["decoders"]["paper"]["per_delay"]],
                               [row["auc"] for row in session["table"]], atol=0.02)
    assert offline["best_delay"] == session["best"]["delay"]
    assert (cal / "model.npz").exists()


def test_calibrate_takes_the_session_xdf_too_and_refuses_a_run_without_training(day1, tmp_path):
    run, _ = day1
    r = _errloop("calibrate", str(run / "session.xdf"), "-o", str(tmp_path / "x"),
                 "--decoder", "paper", "--folds", "5", "--delays", "0.3", "0.5", "--jobs", "1")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "x" / "report.json").read_text())["n_trials"] == 60
    empty = tmp_path / "empty"
    empty.mkdir()
    r = _errloop("calibrate", str(empty), "-o", str(tmp_path / "y"))
    assert r.returncode == 2 and "no session.xdf" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_session_with_a_model_goes_straight_to_testing_and_records_where_it_came_from(
        day1, tmp_path):
    _, cal = day1
    model = cal / "model.npz"
    result = run_session(parse_config(_day2(model)), run_dir=tmp_path / "day2")
    s = result.summary
    assert s["training_trials"] == 0 and s["testing_trials"] == 12
    assert s["decoder_accuracy"] is not None
    rec = load_recording(result.run_dir / "session.xdf")
    phases = [e["phase"] for e in rec.events if e["type"] == "PhaseChanged"]
    assert "training" not in phases and "calibration" not in phases
    assert not [e for e in rec.events if e["type"] == "MoveCommanded"
                and e["phase"] == "training"]
    assert len(rec.decisions) == 12
    digest = hashlib.sha256(model.read_bytes()).hexdigest()
    provenance = json.loads((result.run_dir / "calibration.json").read_text())["model"]
    assert provenance["path"] == str(model.resolve()) and provenance["sha256"] == digest
    assert json.loads(rec.header["model"])["sha256"] == digest
    assert (result.run_dir / "decoder.npz").read_bytes() == model.read_bytes()
    offline = json.loads((cal / "report.json").read_text())
    assert s["calibration"]["delay"] == offline["best_delay"]
    from errloop.protocol.report import write_report  # its ERPs come from the testing moves

    assert write_report([result.run_dir], result.run_dir / "report").exists()


@pytest.mark.parametrize(("amplifier", "message"), [
    ("sim://?channels=Fz,FCz,Cz", "channels missing from the stream: "),
    ("sim://?rate=512", "sampling rate is 512 Hz, the model was calibrated at 256 Hz"),
])
def test_a_model_that_does_not_fit_the_amplifier_is_refused(day1, tmp_path, amplifier, message):
    _, cal = day1
    config = parse_config(_day2(cal / "model.npz", amplifier))
    with pytest.raises(MontageMismatchError, match=message):
        run_session(config, run_dir=tmp_path / "no")
    assert not (tmp_path / "no" / "session.xdf").exists()
    path = tmp_path / "day2.toml"
    path.write_text(_day2(cal / "model.npz", amplifier))
    r = _errloop("run", str(path), "--output", str(tmp_path / "cli"))
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_model_key_with_no_testing_is_a_config_error():
    from errloop.core.runtime.config import ConfigError

    with pytest.raises(ConfigError, match="calibration.model: a session with a model only tests"):
        parse_config('[calibration]\nmodel = "m.npz"\n[testing]\ntrials = 0\n')


@pytest.mark.timeout(300)
def test_a_resumed_session_keeps_the_model_it_started_with(day1, tmp_path):
    import shutil

    from errloop.protocol.session import resume_session

    _, cal = day1
    model = tmp_path / "model.npz"
    shutil.copyfile(cal / "model.npz", model)
    digest = hashlib.sha256(model.read_bytes()).hexdigest()
    run_dir = tmp_path / "day2"
    _kill_during(run_dir, "", 4, _day2(model))  # kill -9 four trials in
    model.rename(tmp_path / "moved.npz")  # the configured file is gone by day 3
    summary = resume_session(run_dir).summary
    assert summary["training_trials"] == 0 and summary["testing_trials"] == 12
    provenance = json.loads((run_dir / "calibration.json").read_text())["model"]
    assert provenance["sha256"] == digest and provenance["path"] == str(model.resolve())
