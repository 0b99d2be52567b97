"""`make test` on a fresh machine: the system packages the tests need, installed or named."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import system_packages

ROOT = Path(__file__).resolve().parents[2]


def test_the_list_holds_what_ci_used_to_install():
    assert {"socat", "libegl1", "libgl1-mesa-dri", "libosmesa6", "chromium"} <= set(
        system_packages.required())


def test_an_absent_package_is_reported_missing():
    assert system_packages.missing(["dpkg", "errloop-no-such-package"]) in (
        ["errloop-no-such-package"], None)


def test_without_permission_one_line_names_the_exact_command(monkeypatch):
    monkeypatch.setattr(system_packages, "missing", lambda pkgs: ["chromium", "socat"])
    monkeypatch.setattr(system_packages, "_privilege", lambda: None)
    out = io.StringIO()
    assert system_packages.ensure(["chromium", "socat"], out) is False
    lines = out.getvalue().splitlines()
    assert lines == ["system packages missing (their tests skip): "
                     "sudo apt-get install -y --no-install-recommends chromium socat"]


def test_nothing_to_do_when_everything_is_present(monkeypatch):
    monkeypatch.setattr(system_packages, "missing", lambda pkgs: [])
    monkeypatch.setattr(system_packages, "_privilege", lambda: 1 / 0)  # never asked
    assert system_packages.ensure(["chromium"], io.StringIO())


def test_the_script_runs_with_the_system_python_and_without_the_project():
    r = subprocess.run([sys.executable, "-I", str(ROOT / "tests" / "system_packages.py")],
                       capture_output=True, text=True, timeout=600, cwd="/")
    assert r.returncode == 0, r.stderr
    assert len(r.stderr.splitlines()) <= 1


def test_make_test_installs_them_and_ci_only_calls_make_test():
    makefile = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^test:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert "tests/system_packages.py" in recipe.splitlines()[0]
    commands = [line for line in (ROOT / ".ci" / "run").read_text().splitlines()
                if line and not line.startswith(("#", "set ", "cd ", "export "))]
    assert commands == ["make test"]
