"""The simulated controller's dashboard server and client interfaces, over loopback TCP."""

from __future__ import annotations

import socket
import struct
import time
from typing import Any

import numpy as np
import pytest
import rtde_support
from rtde_support import controller

from errloop.sims.emulators.ur_controller import SimURController

pytestmark = pytest.mark.timeout(120)
sim = rtde_support.sim  # the shared fixture: a started controller


class Dashboard:
    def __init__(self, sim: SimURController) -> None:
        self.sock = socket.create_connection((sim.host, sim.dashboard_port), timeout=5)
        self.reader = self.sock.makefile("rb")
        assert self.reader.readline() == b"Connected: Universal Robots Dashboard Server\n"

    def __call__(self, command: str) -> str:
        self.sock.sendall(command.encode() + b"\n")
        return self.reader.readline().decode().rstrip("\n")

    def close(self) -> None:
        self.sock.close()


def _until(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_dashboard_answers_in_the_real_reply_formats(sim):
    ask = Dashboard(sim)
    try:
        assert ask("PolyscopeVersion") == "URSoftware 5.11.0.108000 (Sep 22 2021)"
        assert ask("version") == "5.11.0.108000"
        assert ask("robotmode") == "Robotmode: RUNNING"
        assert ask("safetymode") == "Safetymode: NORMAL"
        assert ask("safetystatus") == "Safetystatus: NORMAL"
        assert ask("programState") == "PLAYING errloop_rtde.urp"
        assert ask("running") == "Program running: true"
        assert ask("is in remote control") == "true"
        assert ask("get serial number").isdigit()
        assert ask("close safety popup") == "closing safety popup"
        assert ask("get loaded program") == "Loaded program: /programs/errloop_rtde.urp"
        assert ask("pause") == "Pausing program"
        assert ask("programState") == "PAUSED errloop_rtde.urp"
        assert ask("play") == "Starting program"
        assert ask("stop") == "Stopped"
        assert ask("running") == "Program running: false"
        assert ask("stop") == "Failed to execute: stop"
        assert ask("load /programs/missing.urp") == "File not found: /programs/missing.urp"
        assert ask("load /programs/errloop_rtde.urp") == (
            "Loading program: /programs/errloop_rtde.urp"
        )
        assert ask("play") == "Starting program"
        assert ask("unlock protective stop").startswith("Cannot unlock protective stop")
        assert ask("power off") == "Powering off"
        assert ask("robotmode") == "Robotmode: POWER_OFF"
        assert ask("programState").startswith("STOPPED")
        assert ask("play") == "Failed to execute: play"
        assert ask("power on") == "Powering on"
        assert ask("robotmode") == "Robotmode: IDLE"
        assert ask("brake release") == "Brake releasing"
        assert ask("robotmode") == "Robotmode: RUNNING"
        assert ask("play") == "Starting program"
        assert ask("fly") == "could not understand: 'fly'"
        assert ask("quit") == "Disconnected"
    finally:
        ask.close()


def test_protective_stop_unlock_waits_its_delay_and_the_program_waits_for_play(sim):
    ask = Dashboard(sim)
    try:
        sim.unlock_delay = 0.3
        sim.protective_stop()
        assert ask("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
        assert ask("programState") == "PAUSED errloop_rtde.urp"
        assert ask("unlock protective stop").startswith("Cannot unlock protective stop until 0.3s")
        assert _until(lambda: sim.clock.now() - sim.stopped_at > 0.3)
        assert ask("unlock protective stop") == "Protective stop releasing"
        assert ask("programState") == "PAUSED errloop_rtde.urp"
        assert ask("play") == "Starting program"
        assert ask("running") == "Program running: true"
    finally:
        ask.close()


def test_cb3_dashboard_reports_its_version_and_lacks_e_series_commands():
    sim = controller(series="cb")
    ask = Dashboard(sim)
    try:
        assert ask("PolyscopeVersion") == "URSoftware 3.15.7.106331 (Nov 26 2021)"
        assert ask("is in remote control") == "could not understand: 'is in remote control'"
    finally:
        ask.close()
        sim.close()


def _packages(reader: Any, count: int) -> list[tuple[int, bytes]]:
    out = []
    for _ in range(count):
        size, kind = struct.unpack(">iB", reader.read(5))
        out.append((kind, reader.read(size - 5)))
    return out


def test_secondary_interface_sends_version_then_robot_state_at_10_hz(sim):
    with socket.create_connection((sim.host, sim.script_ports["secondary"]), timeout=5) as sock:
        (kind, version), *states = _packages(sock.makefile("rb"), 11)
    assert kind == 20
    stamp, source, message = struct.unpack(">QbB", version[:10])
    assert message == 3 and version[11:20] == b"URControl"
    assert struct.unpack(">BB", version[20:22]) == (5, 11)
    stamps = []
    for kind, body in states:
        assert kind == 16
        subs, i = {}, 0
        while i < len(body):
            size, sub = struct.unpack(">iB", body[i : i + 5])
            subs[sub] = body[i + 5 : i + size]
            i += size
        assert set(subs) == {0, 1, 4}
        stamps.append(struct.unpack(">Q", subs[0][:8])[0] / 1e6)
        running, paused = struct.unpack(">??", subs[0][13:15])
        assert running and not paused
        q = [struct.unpack(">d", subs[1][41 * j : 41 * j + 8])[0] for j in range(6)]
        data, times = sim.history.latest(len(sim.history))
        row = data[np.argmin(np.abs(times - stamps[-1]))]
        assert np.allclose(q, row[:6], atol=1e-12)
    # one package per 100 ms slot of controller time (a late cycle on a loaded machine can
    # carry the controller over a slot boundary, but never two packages into one slot)
    slots = np.floor(np.array(stamps) * 10 + 1e-6)
    assert np.all(np.diff(slots) >= 1)
    assert np.median(np.diff(stamps)) == pytest.approx(0.1, abs=0.01)


def test_realtime_interface_streams_every_cycle(sim):
    with socket.create_connection((sim.host, sim.script_ports["realtime"]), timeout=5) as sock:
        reader = sock.makefile("rb")
        times = []
        for _ in range(50):
            size = struct.unpack(">i", reader.read(4))[0]
            assert size == 1220
            values = np.frombuffer(reader.read(size - 4), dtype=">f8")
            times.append(values[0])
    steps = np.diff(times)
    assert np.all(steps > 0) and np.isclose(np.min(steps), 0.002, atol=1e-9)


def test_a_script_sent_in_pieces_runs_once_complete(sim):
    with socket.create_connection((sim.host, sim.script_ports["secondary"]), timeout=5) as sock:
        for part in ["def two_", "parts():\n  textmsg(", '"joined")\n', "end\n"]:
            sock.sendall(part.encode())
            time.sleep(0.03)  # pauses longer than the controller waits for more of a program
        assert _until(lambda: sim.program is not None and sim.program.name == "two_parts")
    assert _until(lambda: ("textmsg", "joined") in [(s, t) for _, s, t in sim.program_log])


def test_syntax_errors_stop_the_program_and_are_reported_with_the_line(sim):
    with socket.create_connection((sim.host, sim.script_ports["primary"]), timeout=5) as sock:
        reader = sock.makefile("rb")
        _packages(reader, 1)  # version message
        sock.sendall(b"def bad():\n  x = (1 +\nend\n")
        assert _until(lambda: not sim.program_running)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            kind, body = _packages(reader, 1)[0]
            if kind == 20 and body[9] == 10:  # runtime exception message
                line = struct.unpack(">i", body[10:14])[0]
                text = body[18:].decode()
                break
        else:
            pytest.fail("no runtime exception message")
    assert line == 3 and "syntax error" in text
