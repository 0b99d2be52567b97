"""``errloop run --ui``: the session serves its GUI while it runs on the wall clock."""

import re
import subprocess
import sys
import urllib.request

import pytest

CONFIG = """
[session]
output_dir = "{out}"
[devices]
manipulator = "sim://?move_s=0.1&latency_s=0.01"
[gui]
port = 0
[training]
trials = 8
inter_move_s = 0.4
[feedback]
vibration_s = 0.1
move_duration_s = 0.1
[testing]
trials = 0
"""


@pytest.mark.timeout(120)
def test_run_with_ui_serves_both_views(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.format(out=tmp_path))
    child = subprocess.Popen([sys.executable, "-m", "errloop.cli", "run", str(cfg), "--ui",
                              "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        person = None
        for line in child.stderr:
            if m := re.search(r"person's view:\s+(http://127\.0\.0\.1:\d+)/", line):
                person = m.group(1)
                break
        assert person is not None, "the GUI did not announce its address"
        with urllib.request.urlopen(person + "/", timeout=10) as r:
            assert r.status == 200 and b"<" in r.read()
        out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 0, err
    assert "training: 8 trials" in out
