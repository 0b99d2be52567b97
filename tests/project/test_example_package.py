"""examples/errloop-boardamp: builds offline into a wheel that registers its device; make test
installs it and runs its tests."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "errloop-boardamp"


@pytest.mark.timeout(180)
def test_the_example_builds_offline_into_a_wheel_with_its_entry_point(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(tmp_path), str(EXAMPLE)], capture_output=True, text=True, timeout=170)
    assert done.returncode == 0, done.stderr
    wheel, = tmp_path.glob("errloop_boardamp-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        points, = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        text = zf.read(points).decode()
    assert "[errloop.devices]" in text
    assert "boardamp = errloop_boardamp.amplifier:BoardAmplifier" in text
    assert {"errloop_boardamp/amplifier.py", "errloop_boardamp/emulator.py",
            "errloop_boardamp/framing.py"} <= set(names)


def test_make_test_installs_the_example_without_the_network_and_runs_its_tests():
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())
    assert project["project"]["entry-points"]["errloop.devices"] == {
        "boardamp": "errloop_boardamp.amplifier:BoardAmplifier"}
    makefile = (ROOT / "Makefile").read_text()
    assert "pip install --quiet --no-deps --no-build-isolation ./$(EXAMPLE)" in makefile
    recipe = re.search(r"^test:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert "cd $(EXAMPLE) && $(CURDIR)/$(BIN)/python -m pytest" in recipe
