"""``errloop ur-sim``: the simulated controller as a command."""

from __future__ import annotations

import subprocess
import sys

import pytest
from rtde_support import loopback_host

from errloop.devices.ur.rtde import RTDEClient

pytestmark = pytest.mark.timeout(60)


def _ur_sim(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "errloop.cli", "ur-sim", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_ur_sim_serves_rtde_until_its_time_is_up():
    host = loopback_host()
    proc = _ur_sim(
        "--host", host, "--port", "0", "--dashboard-port", "0", "--series", "cb", "--seconds", "20"
    )
    try:
        line = proc.stdout.readline()
        assert "cb-series, 125 Hz" in line, line + proc.stderr.read()
        port = int(line.split()[2].rsplit(":", 1)[1].rstrip(","))
        with RTDEClient(host, port, outputs=["timestamp", "actual_q"]) as client:
            state = client.wait_for(lambda s: s["timestamp"] > 0.1, 5)
            assert client.frequency == 125.0 and len(state["actual_q"]) == 6
    finally:
        proc.terminate()
        proc.communicate(timeout=20)


def test_ur_sim_rejects_a_non_loopback_host():
    proc = _ur_sim("--host", "203.0.113.10")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "loopback" in err
