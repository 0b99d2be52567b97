"""Debian packages the tests need (``tests/system-packages.txt``): which are missing, install.

``python3 tests/system_packages.py`` (run by ``make test``) installs the missing ones through
apt-get when it may (root, or passwordless sudo); otherwise it prints one line with the
command to run, and the tests that need them skip. With ``ERRLOOP_REQUIRE_SYSTEM_PACKAGES=1``
(CI) a package that cannot be installed is an error, and so is a test that would skip.
Standard library only: it runs before the virtual environment exists.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

PACKAGE_LIST = Path(__file__).with_name("system-packages.txt")
REQUIRE_ENV = "ERRLOOP_REQUIRE_SYSTEM_PACKAGES"


def required(path: Path = PACKAGE_LIST) -> list[str]:
    """The package names of the list (``#`` starts a comment)."""
    names = []
    for line in path.read_text(encoding="utf-8").splitlines():
        name = line.split("#", 1)[0].strip()
        if name:
            names.append(name)
    return names


def missing(packages: list[str]) -> list[str] | None:
    """The packages dpkg does not report installed; None where there is no dpkg."""
    if not packages:
        return []
    if shutil.which("dpkg-query") is None:
        return None
    result = subprocess.run(
        ["dpkg-query", "-W", "-f=${Package} ${db:Status-Abbrev}\n", *packages],
        capture_output=True, text=True, timeout=30, check=False)
    installed = {line.split()[0].split(":")[0] for line in result.stdout.splitlines()
                 if len(line.split()) > 1 and line.split()[1].startswith("ii")}
    return [p for p in packages if p not in installed]


def install_command(packages: list[str]) -> str:
    return "sudo apt-get install -y --no-install-recommends " + " ".join(packages)


def skip_reason(packages: list[str]) -> str:
    return f"needs the Debian package(s) {', '.join(packages)}: {install_command(packages)}"


def _privilege() -> list[str] | None:
    """The prefix that runs apt-get as root here ([] or ["sudo", "-n"]), or None."""
    if os.geteuid() == 0:
        return []
    if shutil.which("sudo") is not None and subprocess.run(
            ["sudo", "-n", "true"], capture_output=True, timeout=30, check=False).returncode == 0:
        return ["sudo", "-n"]
    return None


def ensure(packages: list[str], out=sys.stderr) -> bool:
    """Install what is missing when permitted; True when nothing is missing afterwards."""
    absent = missing(packages)
    if not absent:  # all there, or no dpkg (not Debian: nothing we can check or install)
        return True
    prefix = _privilege() if shutil.which("apt-get") else None
    if prefix is None:
        print(f"system packages missing (their tests skip): {install_command(absent)}",
              file=out)
        return False
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for step in (["apt-get", "update", "-qq"],
                 ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *absent]):
        if subprocess.run([*prefix, *step], env=env, stdout=subprocess.DEVNULL,
                          check=False).returncode != 0:
            print(f"installing system packages failed: {' '.join(step)}", file=out)
            return False
    return not missing(packages)


def main() -> int:
    ok = ensure(required())
    return 0 if ok or not os.environ.get(REQUIRE_ENV) else 1


if __name__ == "__main__":
    sys.exit(main())
