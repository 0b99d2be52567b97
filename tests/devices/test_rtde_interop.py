"""The third-party judge: ur-rtde's RTDEReceiveInterface reads our simulated controller.

Its constructor blocks forever on a silent server, so it runs in a subprocess with a
timeout; it always connects to port 30004, so each test binds its own 127.0.0.x.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from rtde_support import controller, loopback_host

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.ur.rtde import RTDEClient
from errloop.devices.ur.ur5_rtde import UR5RTDE

pytestmark = pytest.mark.timeout(120)

JUDGED = "timestamp,actual_q,actual_TCP_pose,robot_mode,safety_mode,runtime_state"

READER = r"""
import json, sys, time
import rtde_receive
host, n, variables = sys.argv[1], int(sys.argv[2]), [v for v in sys.argv[3].split(",") if v]
r = rtde_receive.RTDEReceiveInterface(host, -1.0, variables)
print(json.dumps({"ready": True}), flush=True)
last = None
for _ in range(n):
    t = r.getTimestamp()
    while t == last:
        time.sleep(0.0005)
        t = r.getTimestamp()
    last = t
    sample = {
        "timestamp": t, "actual_q": r.getActualQ(), "actual_TCP_pose": r.getActualTCPPose(),
        "robot_mode": r.getRobotMode(), "safety_mode": r.getSafetyMode(),
        "runtime_state": r.getRuntimeState(), "connected": r.isConnected(),
    }
    if r.getTimestamp() == t:  # each getter reads the newest package: keep one-package sets
        print(json.dumps(sample), flush=True)
r.disconnect()
"""


def _read_with_ur_rtde(host: str, samples: int, variables: str = "") -> list[dict]:
    proc = subprocess.run(
        [sys.executable, "-c", READER, host, str(samples), variables],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert lines[0] == {"ready": True}
    return lines[1:]


def _keep_moving(sim, stop: threading.Event) -> None:
    arm = UR5RTDE(
        DeviceContext(WallClock(), EventBus()), sim.host, sim.port, space=sim.backend.space
    )
    arm.move_duration = 0.05
    with arm:
        cells = [(1, 0), (1, 1), (0, 1), (0, 0)]
        i = 0
        while not stop.is_set():
            arm.move_to_cell(cells[i % 4])
            assert arm.wait_until_arrived(5)
            i += 1


@pytest.mark.parametrize("variables", ["", JUDGED], ids=["default-recipe", "judged-variables"])
def test_ur_rtde_reads_what_the_simulation_does_while_the_arm_moves(variables):
    sim = controller(loopback_host(), 30004)
    stop = threading.Event()
    try:
        with ThreadPoolExecutor(1) as pool:
            moving = pool.submit(_keep_moving, sim, stop)
            try:
                samples = _read_with_ur_rtde(sim.host, 400, variables)
            finally:
                stop.set()
            moving.result(timeout=10)
    finally:
        sim.close()
    assert len(samples) > 200
    data, stamps = sim.history.latest(len(sim.history))
    truth = {round(t, 6): row for t, row in zip(stamps, data, strict=True)}
    for s in samples:
        row = truth[round(s["timestamp"], 6)]
        assert np.allclose(s["actual_q"], row[:6], atol=1e-12, rtol=0)
        assert np.allclose(s["actual_TCP_pose"], row[6:], atol=1e-12, rtol=0)
        assert (s["robot_mode"], s["safety_mode"], s["runtime_state"]) == (7, 1, 2)
        assert s["connected"]
    q = np.array([s["actual_q"] for s in samples])
    assert np.ptp(q, axis=0).max() > 0.01, "the arm did not move while ur-rtde watched"
    steps = np.diff([s["timestamp"] for s in samples])
    assert np.all(steps > 0) and np.allclose(np.min(steps), 0.002, atol=1e-9)


def test_ur_rtde_gets_125_hz_from_a_cb_series_controller():
    sim = controller(loopback_host(), 30004, series="cb")
    try:
        samples = _read_with_ur_rtde(sim.host, 50, JUDGED)
    finally:
        sim.close()
    steps = np.diff([s["timestamp"] for s in samples])
    assert np.allclose(np.min(steps), 0.008, atol=1e-9)
    assert np.allclose(steps / 0.008, np.round(steps / 0.008), atol=1e-6)


def test_ur_rtde_sees_a_protective_stop():
    sim = controller(loopback_host(), 30004)
    try:
        sim.protective_stop()
        samples = _read_with_ur_rtde(sim.host, 5, JUDGED)
    finally:
        sim.close()
    assert {s["safety_mode"] for s in samples} == {3}


WRITER = r"""
import sys
import rtde_io
io = rtde_io.RTDEIOInterface(sys.argv[1])
ok = [io.setInputIntRegister(18, 42), io.setInputDoubleRegister(19, 2.5), io.setSpeedSlider(0.25),
      io.setStandardDigitalOut(3, True)]
io.disconnect()
print(all(ok))
"""


def test_ur_rtde_writes_input_registers_through_input_recipes():
    """RTDEIOInterface sets up 16 input recipes (no start) and writes through them."""
    sim = controller(loopback_host(), 30004)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", WRITER, sim.host],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert proc.returncode == 0 and proc.stdout.strip() == "True", proc.stderr[-2000:]
        # the writer closed its link after its last write; the controller applied them in order
        with RTDEClient(sim.host, sim.port, outputs=["input_int_register_18"]) as client:
            client.wait_for(lambda s: s["input_int_register_18"] == 42, 2)
        assert sim.inputs["input_double_register_19"] == 2.5
        assert (sim.inputs["speed_slider_mask"], sim.inputs["speed_slider_fraction"]) == (1, 0.25)
        assert (
            sim.inputs["standard_digital_output_mask"] & 8
            and sim.inputs["standard_digital_output"] & 8
        )
        assert not sim.dropped_clients and not sim.text_messages
    finally:
        sim.close()
