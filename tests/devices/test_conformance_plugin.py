"""The kit's pytest plugin: ``--errloop-device`` runs the suite of that kind on a URL."""

from __future__ import annotations

import subprocess
import sys

import pytest

from errloop.testing.rig import URLRig, parse_device_option

pytestmark = pytest.mark.timeout(180)


def run_pytest(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           *args], cwd=tmp_path, capture_output=True, text=True, timeout=170)


def test_the_option_runs_the_suite_of_its_kind_only(tmp_path):
    done = run_pytest(tmp_path, "--errloop-device", "vibrotactile=sim://")
    assert done.returncode == 0, done.stdout + done.stderr
    summary = done.stdout.strip().splitlines()[-1]
    assert " passed" in summary and "deselected" in summary and "failed" not in summary
    assert "URLRig(vibrotactile=sim://) does not provide lose()" in done.stdout


def test_an_ambiguous_or_unknown_scheme_is_a_usage_error(tmp_path):
    done = run_pytest(tmp_path, "--errloop-device", "sim://")
    assert done.returncode == 4
    assert "scheme 'sim' is known as amplifier, camera, manipulator, vibrotactile" in done.stderr
    done = run_pytest(tmp_path, "--errloop-device", "toaster://x")
    assert done.returncode == 4 and "scheme 'toaster' is not registered" in done.stderr


def test_option_values():
    assert repr(parse_device_option("camera=opencv:///dev/video0")) == (
        "URLRig(camera=opencv:///dev/video0)")
    assert parse_device_option("ur5+rtde://127.0.0.1").kind == "manipulator"
    with pytest.raises(ValueError, match="unknown device kind"):
        URLRig("toaster", "sim://")


def test_without_a_rig_the_suite_says_what_to_provide(tmp_path):
    (tmp_path / "test_mine.py").write_text(
        "from errloop.testing import CameraSuite\n\n\nclass TestMine(CameraSuite):\n    pass\n")
    done = run_pytest(tmp_path, "test_mine.py")
    assert done.returncode == 1
    assert "define an errloop_rig fixture" in done.stdout
