"""Every expected failure of the CLI: one line on stderr, exit 1 (2 usage, 130 Ctrl-C), no
traceback (``--debug`` shows it), and no config-only run folder left behind."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(300)


def errloop(*args: str, cwd: Path, stdin=subprocess.DEVNULL) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], cwd=cwd, stdin=stdin,
                          capture_output=True, text=True, timeout=240)


def config(tmp_path: Path, body: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'[session]\noutput_dir = "{tmp_path / "runs"}"\n{body}')
    return path


def assert_one_line(r: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code, r.stderr
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("errloop ") and "Traceback" not in r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def assert_no_config_only_folder(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    leftovers = [d for d in runs.iterdir() if not (d / "session.xdf").exists()] \
        if runs.exists() else []
    assert leftovers == []


def assert_no_run_folder(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    assert not runs.exists() or list(runs.iterdir()) == []


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> Path:
    """A short finished session (8 training trials) to replay and to write over."""
    tmp = tmp_path_factory.mktemp("recorded")
    r = errloop("run", str(config(tmp, "[training]\ntrials = 8\n")), "-q", "-o",
                str(tmp / "run"), cwd=tmp)
    assert r.returncode == 0, r.stderr
    return tmp / "run"


@pytest.mark.parametrize(("devices", "needles"), [
    (f'amplifier = "lsl://?name=errloop-absent-{uuid.uuid4().hex}"', ("no LSL stream",)),
    (f'manipulator = "ur5+rtde://127.{random.randint(40, 250)}.{random.randint(1, 250)}.9'
     '?timeout=1"', ("RTDE", "refused")),
    ('vibrotactile = "serial:///dev/ttyERRLOOP-ABSENT"', ("/dev/ttyERRLOOP-ABSENT",)),
], ids=["lsl-stream-absent", "rtde-refused", "serial-port-missing"])
def test_an_unreachable_device_is_one_line_and_leaves_no_folder(tmp_path, devices, needles):
    cfg = config(tmp_path, f"[training]\ntrials = 4\n[devices]\n{devices}\n")
    assert_one_line(errloop("run", str(cfg), "--realtime", "-q", cwd=tmp_path), 1, *needles)
    assert_no_run_folder(tmp_path)


def test_an_empty_config_is_a_usage_error(tmp_path):
    (tmp_path / "empty.toml").write_text("# nothing here\n\n")
    assert_one_line(errloop("run", "empty.toml", cwd=tmp_path), 2, "empty.toml", "empty")


def test_a_bad_dataset_is_one_line(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not really a zip")
    assert_one_line(errloop("calibrate", "bad.npz", "-o", "out", cwd=tmp_path), 2, "bad.npz")
    assert not (tmp_path / "out").exists()


def test_a_bad_model_file_is_one_line_and_leaves_no_folder(tmp_path):
    (tmp_path / "decoder.npz").write_bytes(b"PK\x03\x04" + os.urandom(200))
    cfg = config(tmp_path, f'[training]\ntrials = 4\n[testing]\ntrials = 4\nroute_trials = 2\n'
                 f'[calibration]\nmodel = "{tmp_path / "decoder.npz"}"\n')
    assert_one_line(errloop("run", str(cfg), "-q", cwd=tmp_path), 2, "calibration.model",
                    "decoder.npz")
    assert_no_run_folder(tmp_path)


def test_a_bad_recording_to_play_back_is_one_line(tmp_path):
    (tmp_path / "bad.xdf").write_bytes(b"XDF:" + os.urandom(64))
    cfg = config(tmp_path, f'[training]\ntrials = 4\n[devices]\n'
                 f'amplifier = "playback://{tmp_path / "bad.xdf"}"\n')
    assert_one_line(errloop("run", str(cfg), "-q", cwd=tmp_path), 1, "bad.xdf")
    assert_no_run_folder(tmp_path)


def test_an_existing_recording_is_not_overwritten(tmp_path, recorded_run):
    before = (recorded_run / "session.xdf").read_bytes()
    cfg = config(tmp_path, "[training]\ntrials = 4\n")
    assert_one_line(errloop("run", str(cfg), "-q", "-o", str(recorded_run), cwd=tmp_path), 1,
                    str(recorded_run), "already holds a recording")
    assert (recorded_run / "session.xdf").read_bytes() == before
    r = errloop("run", str(cfg), "-q", "-o", str(recorded_run), "--debug", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" in r.stderr and "FileExistsError" in r.stderr


def test_an_unwritable_output_is_one_line(tmp_path):
    (tmp_path / "a-file").write_text("")
    cfg = config(tmp_path, "[training]\ntrials = 4\n")
    target = tmp_path / "a-file" / "run"
    assert_one_line(errloop("run", str(cfg), "-q", "-o", str(target), cwd=tmp_path), 1,
                    str(target))


def test_an_abort_is_one_line(tmp_path, recorded_run):
    """A fault with ``policy = "abort"`` (the recording played to its end) aborts the session."""
    cfg = config(tmp_path, f'[training]\ntrials = 600\n[faults]\npolicy = "abort"\n'
                 f'[devices]\namplifier = "playback://{recorded_run}?speed=1"\n')
    assert_one_line(errloop("run", str(cfg), "-q", cwd=tmp_path), 1, "session aborted",
                    "playback")
    assert_no_config_only_folder(tmp_path)


def test_end_of_input_at_the_operator_prompt_is_one_line(tmp_path):
    cfg = config(tmp_path, '[training]\ntrials = 40\n[testing]\ntrials = 4\nroute_trials = 2\n'
                 '[calibration]\nreview = "operator"\n')
    r = errloop("run", str(cfg), "-q", cwd=tmp_path)
    errors = [line for line in r.stderr.splitlines() if line.startswith("errloop ")]
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(errors) == 1 and "end of input" in errors[0] and "--resume" in errors[0]
    assert r.stderr.strip().splitlines()[-1] == errors[0]  # below the calibration table
    assert_no_config_only_folder(tmp_path)


def test_ctrl_c_in_virtual_time_is_one_line_and_exit_130(tmp_path):
    cfg = config(tmp_path, "[training]\ntrials = 600\n")
    proc = subprocess.Popen([sys.executable, "-m", "errloop.cli", "run", str(cfg), "-q"],
                            cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((tmp_path / "runs").glob("*/session.xdf")):  # the session has started
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    r = subprocess.CompletedProcess(proc.args, proc.returncode, "", err)
    assert_one_line(r, 130, "SIGINT", "--resume")
    assert "baton" not in err
    assert_no_config_only_folder(tmp_path)


def _chunk_after(data: bytes, offset: int) -> int:
    """Where the first XDF chunk at or after ``offset`` starts (walking the chunk headers)."""
    at = 4  # after the magic "XDF:"
    while at < offset:
        width = data[at]
        at += 1 + width + int.from_bytes(data[at + 1 : at + 1 + width], "little")
    return at


def test_report_on_a_damaged_recording_names_the_offset(tmp_path, recorded_run):
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    data = bytearray((recorded_run / "session.xdf").read_bytes())
    middle = _chunk_after(data, len(data) // 2)
    data[middle] = 3  # a chunk's length-of-length byte may only be 1, 4 or 8
    (damaged / "session.xdf").write_bytes(bytes(data))
    line = assert_one_line(errloop("report", str(damaged), "-o", "out", cwd=tmp_path), 1,
                           str(damaged / "session.xdf"), "at byte ")
    assert int(line.split("at byte ")[1].split(":")[0]) <= middle + 16
    assert not (tmp_path / "out").exists()


def test_report_on_a_recording_cut_short_still_reports(tmp_path, recorded_run):
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (recorded_run / "session.xdf").read_bytes()
    (cut / "session.xdf").write_bytes(data[: len(data) * 2 // 3])
    r = errloop("report", str(cut), "-o", "out", "-q", cwd=tmp_path)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert (tmp_path / "out" / "index.html").exists()
