"""The third-party judge of the simulated controller's control side: ur-rtde's
RTDEControlInterface uploads its own control script (to port 30003) and moves the arm
through it; RTDEReceiveInterface watches. The clients run in a subprocess (their
constructors block on a silent server) on a 127.0.0.x of the test's own, since they dial
the standard ports.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from typing import Any

import numpy as np
import pytest
from rtde_support import controller, loopback_host

from errloop.core.robot.task_space import TaskSpace
from errloop.core.robot.ur5_kinematics import UR5
from errloop.devices.ur import ur5_program as prog

pytestmark = pytest.mark.timeout(180)

STANDARD_PORTS = {
    "dashboard_port": 29999,
    "primary_port": 30001,
    "secondary_port": 30002,
    "realtime_port": 30003,
}

CONTROL = r"""
import json, sys, time
import rtde_control, rtde_receive
host = sys.argv[1]
def emit(**kw):
    print(json.dumps(kw), flush=True)
def settle():  # the receive side may be behind on a loaded machine: wait until it shows rest
    deadline = time.monotonic() + 10
    while max(map(abs, r.getActualQd())) > 1e-3 and time.monotonic() < deadline:
        time.sleep(0.01)
c = rtde_control.RTDEControlInterface(host)
r = rtde_receive.RTDEReceiveInterface(host)
emit(step="connected", running=c.isProgramRunning())
q0 = r.getActualQ()
target = [q0[0] + 0.3] + q0[1:]
ok = c.moveJ(target, 1.05, 1.4)
settle()
emit(step="moveJ", ok=ok, q=r.getActualQ(), target=target)
pose = r.getActualTCPPose()
goal = [pose[0] + 0.05, pose[1], pose[2] - 0.03] + pose[3:]
ik = c.getInverseKinematics(goal)
ok = c.moveL(goal, 0.25, 1.2)
settle()
emit(step="moveL", ok=ok, pose=r.getActualTCPPose(), goal=goal, ik=ik)
q = r.getActualQ()
for k in range(1, 51):
    t0 = c.initPeriod()
    c.servoJ([q[0] - 0.002 * k] + q[1:], 0.5, 0.5, 0.008, 0.1, 300)
    c.waitPeriod(t0)
c.servoStop()
time.sleep(0.3)
settle()
emit(step="servoJ", q=r.getActualQ(), start=q)
top, t = 0.0, time.monotonic()
while time.monotonic() - t < 0.6:
    t0 = c.initPeriod()
    c.speedJ([0.2, 0, 0, 0, 0, 0], 1.0, 0.008)
    top = max(top, abs(r.getActualQd()[0]))
    c.waitPeriod(t0)
c.speedStop(2.0)
time.sleep(0.3)
settle()
emit(step="speedJ", top=top, qd=r.getActualQd())
q = r.getActualQ()
c.moveJ([q[0] - 1.0] + q[1:], 0.5, 1.0, True)
time.sleep(0.5)
c.stopJ(2.0)
time.sleep(0.3)
settle()
emit(step="stopJ", q=r.getActualQ(), start=q, qd=r.getActualQd())
pose = r.getActualTCPPose()
c.moveL([pose[0] - 0.1] + pose[1:], 0.04, 0.5, True)
time.sleep(0.4)
c.stopL(1.0)
time.sleep(0.3)
settle()
emit(step="stopL", pose=r.getActualTCPPose(), start=pose, qd=r.getActualQd())
emit(step="waiting")
sys.stdin.readline()
deadline = time.monotonic() + 5
while not r.isProtectiveStopped() and time.monotonic() < deadline:
    time.sleep(0.01)
emit(step="protective", receive=r.isProtectiveStopped(), mode=r.getSafetyMode(),
     control=c.isProgramRunning())
r.disconnect()
c.disconnect()
"""


def _steps(sim: Any) -> dict[str, dict]:
    proc = subprocess.Popen(
        [sys.executable, "-c", CONTROL, sim.host],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    steps: dict[str, dict] = {}
    said: list[str] = []  # what ur-rtde prints itself (a reconnect when starved of CPU)
    watchdog = threading.Timer(120, proc.kill)  # its calls block without a timeout of their own
    watchdog.start()
    try:
        assert proc.stdout is not None and proc.stdin is not None
        for line in proc.stdout:
            if not line.startswith("{"):
                said.append(line)
                continue
            step = json.loads(line)
            steps[step["step"]] = step
            if step["step"] == "waiting":
                sim.protective_stop()
                proc.stdin.write("go\n")
                proc.stdin.flush()
        _, err = proc.communicate(timeout=30)
    finally:
        watchdog.cancel()
        proc.kill()
    assert proc.returncode == 0, err[-3000:] + "".join(said)
    return steps


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_ur_rtde_control_interface_drives_the_simulated_arm():
    # ur-rtde's receive threads fall behind for a while on a loaded machine: let the
    # controller queue 2 MiB (seconds of its recipes) before it drops a client that lags
    sim = controller(
        loopback_host(),
        30004,
        space=TaskSpace(),
        program_running=False,
        max_pending=2 << 20,
        **STANDARD_PORTS,
    )
    try:
        steps = _steps(sim)
        program = sim.program
    finally:
        sim.close()
    assert program is not None and program.name == "rtde_control"
    assert program.error is None, program.error
    assert steps["connected"]["running"]
    move_j = steps["moveJ"]
    assert move_j["ok"] and np.allclose(move_j["q"], move_j["target"], atol=2e-3)
    move_l = steps["moveL"]
    assert move_l["ok"] and np.allclose(move_l["pose"][:3], move_l["goal"][:3], atol=5e-4)
    assert np.allclose(UR5.fk_pose(np.array(move_l["ik"]))[:3], move_l["goal"][:3], atol=1e-9)
    servo = steps["servoJ"]
    assert servo["q"][0] < servo["start"][0] - 0.09  # 50 targets 2 mm-rad apart, then a stop
    assert np.allclose(servo["q"][1:], servo["start"][1:], atol=2e-3)
    assert steps["speedJ"]["top"] == pytest.approx(0.2, abs=0.02)
    assert max(map(abs, steps["speedJ"]["qd"])) < 0.01
    stop_j = steps["stopJ"]  # a 1 rad move stopped after 0.5 s: about 0.19 rad gone
    assert 0.05 < stop_j["start"][0] - stop_j["q"][0] < 0.5
    assert max(map(abs, stop_j["qd"])) < 0.01
    stop_l = steps["stopL"]  # a 10 cm line at 4 cm/s stopped after 0.4 s
    assert 0.005 < stop_l["start"][0] - stop_l["pose"][0] < 0.09
    protective = steps["protective"]
    assert protective["receive"] and protective["mode"] == 3
    assert not protective["control"]  # the stop paused the control script


def _send_until(host: str, port: int, text: str, taken) -> None:
    """Send program text and keep the connection until ``taken()``: a client that closes
    with the controller's state stream unread resets the connection (RST), and the kernel
    then drops what the controller had not read yet."""
    with socket.create_connection((host, port), timeout=5) as sock:
        sock.sendall(text.encode())
        taken()


def test_a_program_sent_to_the_secondary_interface_replaces_the_running_one():
    sim = controller(loopback_host(), 0, program_running=False)
    try:
        def wait_until(condition) -> None:  # each step its own time: a busy machine is slow
            deadline = sim.clock.now() + 20
            while not condition() and sim.clock.now() < deadline:
                sim.clock.sleep(0.01)

        _send_until(sim.host, sim.script_ports["secondary"], prog.script_text(),
                    lambda: wait_until(lambda: sim.program_running))
        assert sim.program is not None and sim.program.name == "errloop_rtde"
        _send_until(sim.host, sim.script_ports["primary"],
                    "def broken():\n  x = 1\n  y = foo(x)\nend\n",
                    lambda: wait_until(lambda: sim.program.name == "broken"))
        assert sim.program.name == "broken"
        wait_until(lambda: not sim.program_running)
        error = sim.program.error
        assert error is not None and error.line == 3 and "foo() is not supported" in str(error)
        with socket.create_connection((sim.host, sim.dashboard_port), timeout=5) as sock:
            reader = sock.makefile("rb")
            reader.readline()
            sock.sendall(b"programState\n")
            assert reader.readline().decode().strip() == "STOPPED broken.urp"
    finally:
        sim.close()
