"""``errloop cuffs``: the emulator and the check in two processes, on a real pty."""

from __future__ import annotations

import selectors
import signal
import subprocess
import sys

import pytest


def errloop(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], capture_output=True,
                          text=True, timeout=timeout, check=False)


@pytest.mark.timeout(120)
def test_check_against_the_emulator_in_another_process(tmp_path):
    link = tmp_path / "ttyCUFF0"
    emulator = subprocess.Popen(
        [sys.executable, "-m", "errloop.cli", "cuffs", "emulate", "--link", str(link),
         "--seconds", "60", "--plot", str(tmp_path / "felt.png")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(emulator.stdout, selectors.EVENT_READ)
            assert sel.select(timeout=30), "the emulator did not start within 30 s"
        assert emulator.stdout.readline().startswith(f"emulating a cuff controller on {link}")
        r = errloop("cuffs", "check", f"serial://{link}", "--duration", "0.05", "--pings", "5")
        assert r.returncode == 0, r.stderr
        assert "firmware 1.0" in r.stdout and "up: left_wrist + right_wrist" in r.stdout
        emulator.send_signal(signal.SIGINT)
        out, err = emulator.communicate(timeout=30)
    finally:
        if emulator.poll() is None:
            emulator.kill()
            emulator.wait(timeout=10)
    assert emulator.returncode == 0, err
    assert "felt 6 vibrations" in out
    assert out.count("| left_wrist |") == 2 and out.count("| right_ankle |") == 1
    assert not link.exists()
    assert (tmp_path / "felt.png").read_bytes()[:4] == b"\x89PNG"


def test_check_errors():
    r = errloop("cuffs", "check", "serial://")
    assert r.returncode == 2 and "expected a port path" in r.stderr
    r = errloop("cuffs", "check", "serial:///nonexistent/ttyUSB9")
    assert r.returncode == 1 and "cannot open" in r.stderr and "Traceback" not in r.stderr
    r = errloop("cuffs", "check", "sim://", "--duration", "0")
    assert r.returncode == 2 and "--duration" in r.stderr
    r = errloop("cuffs", "emulate", "--link", "/nonexistent/dir/tty")
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = errloop("cuffs", "emulate", "--link", "/tmp/tty", "--plot", "felt.txt")
    assert r.returncode == 2 and "expected a .png" in r.stderr
    assert errloop("cuffs", "--help").returncode == 0
