"""The ur5+rtde manipulator against the simulated controller over real loopback TCP."""

from __future__ import annotations

import itertools
import random
import socket
import threading

import numpy as np
import pytest
import rtde_support
from rtde_support import controller, loopback_host

from errloop.core.learning.grids import diamond_grid
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import (
    ArrivalEvent,
    DeviceCondition,
    EventBus,
    EventLog,
    MovementOnset,
)
from errloop.devices.base import DeviceContext, DeviceError, SafetyState
from errloop.devices.registry import create_device
from errloop.devices.ur import ur5_program as prog
from errloop.devices.ur.ur5_rtde import UR5RTDE, RTDERobotBackend
from errloop.sims.emulators.ur_controller import SimURController

pytestmark = pytest.mark.timeout(120)
sim = rtde_support.sim  # the shared fixture: a started controller


def _arm(sim: SimURController, move_s: float = 0.02) -> tuple[UR5RTDE, EventLog]:
    context = DeviceContext(WallClock(), EventBus())
    url = f"ur5+rtde://{sim.host}:{sim.port}?dashboard_port={sim.dashboard_port}&move_s=0.05"
    arm = create_device("manipulator", url, context)
    assert isinstance(arm, UR5RTDE)
    arm.space = sim.backend.space
    arm.move_duration = move_s
    log = EventLog(context.bus)
    arm.open(timeout=5)
    return arm, log


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_600_move_grid_sequence_at_500_hz(sim):
    arm, log = _arm(sim)
    grid = diamond_grid(3)
    rng = random.Random(7)
    cell = grid.start
    arm.move_to_cell(cell)
    assert arm.wait_until_arrived(5)
    log.events.clear()
    visited = []
    try:
        for trial in range(600):
            cell = rng.choice(grid.neighbours(cell))
            arm.move_to_cell(cell, trial=trial)
            assert arm.wait_until_arrived(5), f"move {trial} to {cell} did not arrive"
            visited.append(cell)
            if trial % 50 == 0:
                state = arm.state()
                assert state.cell == cell
                assert np.allclose(state.tool_position, arm.cell_position(cell), atol=5e-4)
    finally:
        arm.close()
    onsets, arrivals = log.of_type(MovementOnset), log.of_type(ArrivalEvent)
    assert [a.cell for a in arrivals] == visited
    assert [o.trial for o in onsets] == list(range(600))
    assert all(o.t < a.t for o, a in zip(onsets, arrivals, strict=True))
    assert all(b.t > a.t for a, b in itertools.pairwise(arrivals))
    assert sim.rate == 500.0 and arm.link.client.frequency == 500.0


def test_watchdog_stops_the_arm_when_heartbeats_stop(sim):
    arm, _ = _arm(sim, move_s=3.0)
    try:
        arm.move_to_cell((2, 0))
        sim_state = arm.link.client.wait_for(lambda v: v[prog.OUT_STATUS] == prog.Status.MOVING, 2)
        assert sim_state
        arm.link.heartbeat = False
        state = arm.link.client.wait_for(
            lambda v: v[prog.OUT_STATUS] == prog.Status.WATCHDOG_STOPPED, 2
        )
        t_tripped = state["timestamp"]
        stopped = arm.link.client.wait_for(lambda v: max(map(abs, v["actual_qd"])) < 1e-3, 2)
        short = np.linalg.norm(np.array(stopped["actual_TCP_pose"][:3]) - arm.cell_position((2, 0)))
        assert short > 0.01  # it stopped on the way
        assert arm.wait_until_arrived(1)  # the move ended, without arrival
        assert arm.state().cell is None
        # heartbeats resume: the program clears the watchdog and accepts moves again
        arm.link.heartbeat = True
        arm.link.client.wait_for(lambda v: v[prog.OUT_STATUS] == prog.Status.IDLE, 2)
        assert t_tripped > prog.WATCHDOG_S
        arm.move_duration = 0.05
        arm.move_to_cell((0, 0))
        assert arm.wait_until_arrived(3)
    finally:
        arm.close()


def test_protective_stop_pauses_the_program_and_unlock_waits_its_delay(sim):
    """What the kit's protective-stop check leaves to the UR: the dashboard and the program."""
    arm, _ = _arm(sim, move_s=2.0)
    try:
        arm.move_to_cell((1, 0))
        sim.protective_stop()
        arm.link.client.wait_for(lambda v: v["safety_mode"] == 3, 2)
        # the stop paused the program: like a real controller, it takes no command now
        arm.link.timeout = 0.5
        with pytest.raises(DeviceError, match="did not take command"):
            arm.move_to_cell((0, 1))
        assert "PAUSED" in arm.link.dashboard("programState")
        arm.link.timeout = 2.0
        # the controller refuses an unlock within its delay after the stop...
        sim.unlock_delay = 60.0
        with pytest.raises(DeviceError, match="Cannot unlock"):
            arm.rearm()
        sim.unlock_delay = 0.0
        arm.rearm()  # unlocks, supersedes the command sent while paused, plays again
        assert arm.link.dashboard("programState").startswith("PLAYING")
    finally:
        arm.close()


def test_emergency_stop_bits_are_the_emergency_state(sim):
    arm, _ = _arm(sim)
    try:
        sim.emergency_stop()
        arm.link.client.wait_for(lambda v: v["safety_status_bits"] & (1 << 6), 2)
        assert arm.state().safety is SafetyState.EMERGENCY_STOP
        sim.emergency_stop(pressed=False)
        arm.link.client.wait_for(lambda v: v["safety_mode"] == 1, 2)
        assert arm.state().safety is SafetyState.NORMAL
    finally:
        arm.close()


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_reconnect_resends_recipes_and_moves_again(sim):
    arm, log = _arm(sim)
    client = arm.link.client
    try:
        for conn in list(sim._conns):  # the controller side drops the link
            conn.channel.shutdown(socket.SHUT_RDWR)
        client.wait_for(lambda v: client.reconnects >= 1, 5)
        assert client.reconnects == 1
        arm.move_to_cell((0, 1))
        assert arm.wait_until_arrived(3)
        assert np.allclose(arm.state().tool_position, arm.cell_position((0, 1)), atol=5e-4)
    finally:
        arm.close()
    conditions = [e.condition for e in log.of_type(DeviceCondition)]
    assert conditions == ["link_lost", "ok"]


def test_a_move_the_client_finds_the_link_down_for_fails_after_the_loss_is_reported(sim):
    """The client notices a dropped connection before it reports it (on its own thread). A
    move commanded in between must fail only once the loss is published: the session pauses
    on that report, and a move that failed before it would end the session."""
    arm, log = _arm(sim)
    client = arm.link.client
    report, entered, attempted = client.on_link, threading.Event(), threading.Event()

    def held_report(up: bool, detail: str) -> None:
        if not up:  # the client has marked the link down and is about to report it
            entered.set()
            attempted.wait(5)
        report(up, detail)

    def send(index, values, _send=client.send):
        try:
            _send(index, values)
        except DeviceError:
            attempted.set()
            raise

    client.on_link, client.send = held_report, send
    try:
        for conn in list(sim._conns):  # the controller side drops the link
            conn.channel.shutdown(socket.SHUT_RDWR)
        assert entered.wait(5)
        with pytest.raises(DeviceError) as failed:
            arm.move_to_cell((0, 1))
        published = [e.condition for e in log.of_type(DeviceCondition)]
        assert attempted.is_set() and published == ["link_lost"], failed.value
        client.wait_for(lambda v: client.reconnects >= 1, 5)
    finally:
        arm.close()


def test_state_goes_link_lost_while_the_controller_is_gone():
    host = loopback_host()
    first = controller(host)
    arm, _log = _arm(first)
    port = first.port
    try:
        first.close()
        arm.link.client.wait_for(lambda v: not arm.link.client.connected, 3)
        assert arm.link.safety() is SafetyState.LINK_LOST
        with pytest.raises(DeviceError, match="down"):
            arm.move_to_cell((1, 0))
        second = controller(host, port)
        try:
            arm.link.client.wait_for(lambda v: arm.link.client.connected, 5)
            arm.link.client.wait_for(lambda v: v["timestamp"] > 0.05, 2)
            arm.move_to_cell((1, 0))
            assert arm.wait_until_arrived(3)
        finally:
            arm.close()
            second.close()
    finally:
        arm.close()


def test_url_errors_name_the_problem():
    context = DeviceContext(WallClock(), EventBus())
    with pytest.raises(ValueError, match="move_s"):
        create_device("manipulator", "ur5+rtde://127.0.0.1?move_s=0", context)
    with pytest.raises(ValueError, match="origin"):
        create_device("manipulator", "ur5+rtde://127.0.0.1?origin=1,2", context)
    with pytest.raises(ValueError, match="watchdog"):
        create_device("manipulator", "ur5+rtde://127.0.0.1?frequency=5", context)
    with pytest.raises(ValueError, match="unknown parameter"):
        create_device("manipulator", "ur5+rtde://127.0.0.1?speed=3", context)
    with pytest.raises(ValueError, match="host"):
        create_device("manipulator", "ur5+rtde://", context)


def test_open_fails_clearly_without_a_controller():
    context = DeviceContext(WallClock(), EventBus())
    arm = create_device("manipulator", f"ur5+rtde://{loopback_host()}:1", context)
    with pytest.raises(DeviceError, match="cannot connect"):
        arm.open(timeout=1)


def test_open_refuses_when_no_program_is_playing():
    sim = controller(program_running=False)
    try:
        context = DeviceContext(WallClock(), EventBus())
        arm = create_device("manipulator", f"ur5+rtde://{sim.host}:{sim.port}", context)
        with pytest.raises(DeviceError, match="errloop_rtde.urscript"):
            arm.open(timeout=2)
    finally:
        sim.close()


def test_rtde_robot_backend_drives_the_controller(sim):
    backend = RTDERobotBackend.from_url(
        f"rtde://{sim.host}:{sim.port}?dashboard_port={sim.dashboard_port}"
    )
    backend.open()
    try:
        target = sim.backend.joint_positions() + 0.1
        backend.move_joints(target, 0.1)
        assert backend.is_moving()
        backend.link.client.wait_for(lambda v: v[prog.OUT_STATUS] == prog.Status.IDLE, 2)
        assert not backend.is_moving()
        assert np.allclose(backend.joint_positions(), target, atol=1e-3)
        assert np.allclose(backend.tool_pose(), sim.backend.tool_pose(), atol=1e-9)
        assert backend.now() > 0 and backend.safety_state() is SafetyState.NORMAL
        sim.protective_stop()
        backend.link.client.wait_for(lambda v: v["safety_mode"] == 3, 2)
        assert backend.safety_state() is SafetyState.PROTECTIVE_STOP
        sim.unlock_delay = 0.0
        backend.rearm()
        assert backend.safety_state() is SafetyState.NORMAL
    finally:
        backend.close()


@pytest.mark.parametrize("uploaded", [False, True], ids=["playing", "sent-to-30002"])
def test_robot_server_runs_on_a_controller_through_rtde(uploaded):
    """``errloop robot-server --backend rtde://`` serves the UDP link with a UR behind it.

    The program is the one playing at start, or sent to the secondary interface as a user
    would send it to a robot.
    """
    import subprocess
    import sys

    from errloop.core.robot.task_space import TaskSpace

    sim = controller(space=TaskSpace(), program_running=not uploaded)
    if uploaded:
        with socket.create_connection((sim.host, sim.script_ports["secondary"]), 5) as sock:
            sock.sendall(prog.script_text().encode())
    key = "hex:" + "ab" * 16
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errloop.cli",
            "robot-server",
            "--bind",
            "127.0.0.1:0",
            "--key",
            key,
            "--run-for",
            "30",
            "--backend",
            f"rtde://{sim.host}:{sim.port}?dashboard_port={sim.dashboard_port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = server.stdout.readline()
        assert line.startswith("robot server listening on"), line + server.stderr.read()
        port = int(line.split()[4].rsplit(":", 1)[1])
        context = DeviceContext(WallClock(), EventBus())
        arm = create_device(
            "manipulator", f"ur5+udp://127.0.0.1:{port}?key={key}&move_s=0.5", context
        )
        with arm:
            arm.move_to_cell((1, 0))
            assert arm.wait_until_arrived(10)
        tool = sim.backend.tool_pose()[:3]
        assert np.allclose(tool, sim.backend.space.cell_position((1, 0)), atol=1e-3)
        assert sim.program is not None and sim.program.name == "errloop_rtde"
        assert sim.program.error is None
    finally:
        server.terminate()
        out, err = server.communicate(timeout=20)
        sim.close()
    assert "executed" in out, err


def test_cb_series_controller_at_125_hz_moves_and_stamps_events_on_the_session_clock():
    sim = controller(series="cb")
    try:
        arm, log = _arm(sim, move_s=0.1)
        clock = arm.context.clock
        try:
            assert arm.link.client.frequency == 125.0
            for cell in [(1, 0), (1, 1), (0, 1), (-1, -1)]:  # (-1, -1): a cell like any
                sent = clock.now()
                arm.move_to_cell(cell)
                assert arm.wait_until_arrived(5)
                done = clock.now()
                onset, arrival = log.of_type(MovementOnset)[-1], log.of_type(ArrivalEvent)[-1]
                assert sent < onset.t < arrival.t <= done + 0.008
                assert arrival.cell == cell and arm.state().cell == cell
        finally:
            arm.close()
    finally:
        sim.close()


def test_the_session_move_duration_sets_how_long_a_move_takes():
    from errloop.core.runtime.config import parse_config
    from errloop.devices.settings import DeviceSettings

    rng = random.Random(13)
    for duration in sorted(rng.uniform(0.2, 1.2) for _ in range(3)):
        config = parse_config(f"[feedback]\nmove_duration_s = {duration}\n")
        settings = DeviceSettings.from_config(config)
        context = DeviceContext(WallClock(), EventBus(), settings=settings)
        sim = controller()  # a fresh program each time: no watchdog stop left by the last arm
        try:
            url = f"ur5+rtde://{sim.host}:{sim.port}?dashboard_port={sim.dashboard_port}"
            arm = create_device("manipulator", url, context)
            assert arm.move_duration == duration
            arm.space = sim.backend.space
            log = EventLog(context.bus)
            arm.open(timeout=5)
            try:
                for cell in ((1, 0), (0, 0)):
                    arm.move_to_cell(cell)
                    assert arm.wait_until_arrived(5)
            finally:
                arm.close()
        finally:
            sim.close()
        onsets, arrivals = log.of_type(MovementOnset), log.of_type(ArrivalEvent)
        assert len(onsets) == len(arrivals) == 2
        for onset, arrival in zip(onsets, arrivals, strict=True):
            # on the controller's own clock: the move runs its planned time, less the slow
            # first milliseconds before the joints pass the onset speed
            assert duration * 0.85 < arrival.t - onset.t < duration * 1.05 + 0.01
