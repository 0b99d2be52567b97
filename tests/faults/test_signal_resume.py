"""Real signals on ``errloop run`` (a subprocess): SIGINT, SIGTERM, kill -9, and a second
SIGINT; then ``errloop run --resume``. The result is exactly the uninterrupted run's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from faults_harness import differences, outcome

from errloop.core.recording.xdf import TAG_STREAM_FOOTER, scan_chunks
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session

CONFIG = ("[session]\nseed = 5\n[training]\ntrials = 40\n"
          "[testing]\ntrials = 60\nroute_trials = 40\n")

#: ``errloop run`` with every progress report also on stdout, so the test knows where it is.
CHILD = """
import sys
from errloop.cli import main, run

def tap(start):
    def started(*args, on_progress=None, **kwargs):
        def report(p):
            print(p.phase, p.done, flush=True)
            if on_progress is not None:
                on_progress(p)
        return start(*args, on_progress=report, **kwargs)
    return started

run.run_session, run.resume_session = tap(run.run_session), tap(run.resume_session)
sys.exit(main.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    run_session(parse_config(CONFIG), run_dir=run_dir)
    return outcome(run_dir)


def _errloop(args, phase: str, at: int, signals: list[int]):
    """Run the CLI; send ``signals`` once the progress reaches ``at`` trials of ``phase``."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        for line in child.stdout:
            report = line.split()  # "phase done", or the closing summary
            if (signals and len(report) == 2 and report[0].startswith(phase)
                    and int(report[1]) >= at):
                for sig in signals:
                    os.kill(child.pid, sig)
                break
        child.stdout.read()
        err = child.stderr.read()
        child.wait(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return child.returncode, err


@pytest.mark.timeout(600)
@pytest.mark.parametrize(("sigs", "phase", "at", "code"), [
    ([signal.SIGINT], "training", 12, 130),
    ([signal.SIGTERM], "route", 20, 143),
    ([signal.SIGKILL], "target", 8, -9),
    ([signal.SIGINT, signal.SIGINT], "route", 5, 130),
], ids=["sigint-training", "sigterm-route", "kill9-target", "second-sigint"])
def test_signal_then_resume_is_exact(reference, tmp_path, sigs, phase, at, code):
    config = tmp_path / "s.toml"
    config.write_text(CONFIG)
    run_dir = tmp_path / "run"
    rc, err = _errloop(["run", str(config), "--output", str(run_dir)], phase, at, sigs)
    assert rc == code, err
    if code > 0:
        assert "Traceback" not in err, err
        if len(sigs) == 1:  # a clean stop says, in one line, how to go on
            (message,) = [line for line in err.splitlines() if "--resume" in line]
            assert message.endswith(f"errloop run --resume {run_dir}"), err
    assert not (run_dir / "summary.json").exists()
    assert not any(tag == TAG_STREAM_FOOTER for tag, _, _ in scan_chunks(run_dir / "session.xdf"))
    # the resumed run is itself stopped by SIGTERM once, then resumed to the end
    rc, err = _errloop(["run", "--resume", str(run_dir)], "target", 15, [signal.SIGTERM])
    assert rc == 143, err
    rc, err = _errloop(["run", "--resume", str(run_dir)], "", 0, [])
    assert rc == 0, err
    assert differences(reference, outcome(run_dir)) == []
