"""The wheel must contain every module of the source tree, found by ``setup.py``'s discovery."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FOLDERS = ("cli", "core", "devices", "firmware", "protocol", "sims", "ui")
MAPPING = {"errloop": "errloop", **{f"errloop.{f}": f for f in FOLDERS}}


def test_setup_maps_every_code_folder():
    """A new top-level code folder must be added to setup.py, or it would be left out."""
    setup = (ROOT / "setup.py").read_text()
    for folder in FOLDERS:
        assert f'"{folder}"' in setup
    code_folders = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"benchmarks"}
    assert code_folders <= set(MAPPING.values()), sorted(code_folders - set(MAPPING.values()))


def test_wheel_contains_every_module(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--quiet",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("errloop-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = set()
    for package, folder in MAPPING.items():
        for source in (ROOT / folder).rglob("*.py"):
            relative = source.relative_to(ROOT / folder)
            expected.add("/".join([*package.split("."), *relative.parts]))
    missing = sorted(expected - names)
    assert not missing, (
        f"modules missing from the wheel (a folder without __init__.py?): {missing}"
    )
    assert any(n.endswith("entry_points.txt") for n in names)
