"""The UDP robot link over real sockets on 127.0.0.1: loss, reordering, attacks, safety."""

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from udp_support import KEY

from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import (
    ArrivalEvent,
    DeviceCondition,
    EventBus,
    EventLog,
    MovementOnset,
)
from errloop.devices.base import DeviceContext, DeviceError, SafetyState
from errloop.devices.registry import create_device
from errloop.devices.ur.robot_link import MsgType, decode, encode, session_key
from errloop.devices.ur.robot_server import RobotServer
from errloop.devices.ur.ur5_udp import UR5UDPManipulator
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.udp_proxy import LossyUDPProxy

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def backend():
    return MujocoUR5Backend(tool_noise_m=1e-5, seed=3)


@pytest.fixture
def server(backend):
    srv = RobotServer(backend, backend.space, session_cells(SessionConfig()), KEY, port=0)
    srv.start()
    yield srv
    srv.close()


def make_driver(address, **kwargs):
    bus = EventBus()
    log = EventLog(bus)
    driver = UR5UDPManipulator(DeviceContext(WallClock(), bus), address[0], address[1],
                               kwargs.pop("key", KEY), **kwargs)
    return driver, log


def wait_for(condition, timeout=5.0):
    """Wait on a condition that another thread makes true (checked every 5 ms)."""
    done = threading.Event()
    deadline = WallClock().now() + timeout
    while not condition():
        if WallClock().now() > deadline:
            return False
        done.wait(0.005)
    return True


def raw_socket():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    return sock


def open_session(sock, addr, nonce=7):
    """HELLO -> WELCOME on a raw socket: (session id, run key)."""
    sock.sendto(encode(KEY, MsgType.HELLO, 0, 1, WallClock().now(), (nonce,)), addr)
    while True:
        data = sock.recvfrom(2048)[0]
        if data[5] == MsgType.WELCOME:
            dg = decode(KEY, data)
            assert dg.fields[0] == nonce
            return dg.fields[1], session_key(KEY, dg.sender)


def handshake(server):
    """Issue a session through ``handle`` (no socket): (session id, run key)."""
    server.handle(encode(KEY, MsgType.HELLO, 0, 1, WallClock().now(), (1,)), ("127.0.0.1", 9))
    return server._next_session - 1, session_key(KEY, server.server_id)


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_every_command_executed_exactly_once_through_a_lossy_reordering_link(server, backend):
    with LossyUDPProxy(server.address, loss=0.2, max_delay_s=0.01, seed=1) as proxy:
        # heartbeats every 20 ms: 12 in a row must be lost to trip the 250 ms watchdog
        driver, log = make_driver(proxy.address, move_duration=0.3, heartbeat_s=0.02)
        driver.open(3.0)
        try:
            cells = [(1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (0, 0), (0, -1), (0, 0)]
            for trial, cell in enumerate(cells, start=1):
                driver.move_to_cell(cell, trial)
                assert driver.wait_until_arrived(5.0), cell
            for _ in range(150):
                driver.rearm()  # reliable no-ops: many round trips through the bad link
            assert driver.state().cell == (0, 0)
        finally:
            driver.close()
    assert server.watchdog_stops == 0
    mine = [c for c in server.executed if c.sender == driver.sender]
    moves = [c for c in mine if c.type is MsgType.MOVE_CELL]
    assert [(c.fields[0], c.fields[1]) for c in moves] == cells
    assert len([c for c in mine if c.type is MsgType.REARM]) == 150
    assert len({c.seq for c in mine}) == len(mine)  # no command executed twice
    assert proxy.dropped > 100 and proxy.reordered > 0
    assert driver.retransmissions > 0 and server.accepted["duplicate"] > 0
    arrivals = log.of_type(ArrivalEvent)
    assert [a.cell for a in arrivals] == cells and [a.trial for a in arrivals] == [1, 2, 3, 4,
                                                                                5, 6, 7, 8]
    assert len(log.of_type(MovementOnset)) == len(cells)
    assert np.allclose(backend.tool_pose()[:3], backend.space.cell_position((0, 0)), atol=1e-3)


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_onset_and_arrival_match_the_simulator(server, backend):
    driver, log = make_driver(server.address, move_duration=0.6)
    driver.open(3.0)
    try:
        for trial, cell in enumerate([(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (0, 0)], 1):
            driver.move_to_cell(cell, trial)
            assert driver.wait_until_arrived(5.0)
    finally:
        driver.close()
    onsets = [e.t for e in log.of_type(MovementOnset)]
    arrivals = [e.t for e in log.of_type(ArrivalEvent)]
    truth_onsets = [server._t0 + t for t in backend.motion_starts]
    truth_arrivals = [server._t0 + t for t in backend.arrivals]
    assert len(onsets) == len(truth_onsets) == 6
    errors = np.abs(np.array(onsets) - truth_onsets)
    assert np.all(errors < 0.010), errors
    assert np.allclose(arrivals, truth_arrivals, atol=0.002)
    assert abs(driver.clock_offset) < 0.002  # same host: the estimated offset is ~0


def test_forged_replayed_and_fuzzed_datagrams_over_the_socket(server, backend):
    sock = raw_socket()
    addr = server.address
    now = WallClock().now
    try:
        sender, run_key = open_session(sock, addr)
        # a valid command is executed once; its replays are answered, never re-executed
        move = encode(run_key, MsgType.MOVE_CELL, sender, 10, now(), (1, 0, 1, 0.5))
        for _ in range(20):
            sock.sendto(move, addr)
        ack = decode(run_key, sock.recvfrom(2048)[0])
        assert ack.type is MsgType.ACK and ack.fields[0] == 10 and ack.fields[2] == 0
        # forged: the wrong key, a flipped bit
        sock.sendto(encode(b"not-the-key", MsgType.MOVE_CELL, sender, 11, now(), (2, 0, 1, 0.5)),
                    addr)
        flipped = bytearray(encode(run_key, MsgType.MOVE_CELL, sender, 12, now(),
                                   (2, 0, 1, 0.5)))
        flipped[40] ^= 0x01
        sock.sendto(bytes(flipped), addr)
        # replayed from far behind the window
        sock.sendto(encode(run_key, MsgType.HEARTBEAT, sender, 5000, now()), addr)
        sock.sendto(encode(run_key, MsgType.STOP, sender, 11, now()), addr)
        assert wait_for(lambda: server.rejected["replayed"] == 1)
        assert server.rejected["bad_hmac"] == 2
        # fuzz: random bytes and mutated valid datagrams
        rng = np.random.default_rng(7)
        valid = encode(run_key, MsgType.MOVE_CELL, sender, 6000, now(), (0, 1, 1, 0.5))
        before = sum(server.rejected.values())
        assert wait_for(lambda: sum(server.rejected.values()) - before >= 0)
        for i in range(3000):
            if i % 2:
                data = rng.bytes(int(rng.integers(0, 200)))
            else:
                data = bytearray(valid)
                for _ in range(int(rng.integers(1, 4))):
                    data[int(rng.integers(len(data)))] ^= int(rng.integers(1, 256))
                data = bytes(data)
            sock.sendto(data, addr)
            if i % 100 == 99:  # pace the burst: a full socket buffer would drop, not reject
                assert wait_for(lambda n=i: sum(server.rejected.values()) - before >= n + 1)
        # the server is alive and answers
        sock.sendto(encode(run_key, MsgType.QUERY_STATE, sender, 6001, now()), addr)
        assert wait_for(lambda: server.accepted["QUERY_STATE"] >= 1)
    finally:
        sock.close()
    server.check()
    moves = [c for c in server.executed if c.sender == sender]
    assert [(c.type, c.seq) for c in moves] == [(MsgType.MOVE_CELL, 10)]
    assert server.accepted["duplicate"] >= 19
    assert server.rejected["replayed"] == 1
    # most mutations break the tag; those of the header are refused before any HMAC work
    assert server.rejected["bad_hmac"] >= 2 + 500
    assert server.rejected["bad_version"] + server.rejected["unknown_session"] > 0
    assert sum(server.rejected.values()) == before + 3000  # every fuzzed datagram counted


def test_parser_and_server_reject_100k_fuzzed_datagrams(backend):
    srv = RobotServer(backend, backend.space, session_cells(SessionConfig()), KEY, port=0)
    rng = np.random.default_rng(11)
    session, run_key = handshake(srv)
    templates = [
        encode(run_key, MsgType.MOVE_CELL, session, 1, 0.0, (1, 0, 1, 0.5)),
        encode(run_key, MsgType.MOVE_POSE, session, 2, 0.0, (0.4, 0.0, 0.1, 1, 0.5)),
        encode(run_key, MsgType.STOP, session, 3, 0.0),
        encode(run_key, MsgType.HEARTBEAT, session, 4, 0.0),
        encode(run_key, MsgType.QUERY_STATE, session, 5, 0.0),
        encode(KEY, MsgType.HELLO, 0, 6, 0.0, (9,)),
    ]
    for i in range(100_000):
        kind = i % 4
        if kind == 0:
            data = rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:  # mutated valid datagram
            data = bytearray(templates[i % len(templates)])
            while data == templates[i % len(templates)]:  # two flips may cancel out
                for _ in range(int(rng.integers(1, 5))):
                    data[int(rng.integers(len(data)))] ^= int(rng.integers(1, 256))
            data = bytes(data)
        elif kind == 2:  # truncated or extended
            t = templates[i % len(templates)]
            cut = int(rng.integers(0, len(t) + 40))
            cut += cut == len(t)  # never the intact datagram
            data = t[:cut] if cut < len(t) else t + rng.bytes(cut - len(t))
        else:  # right magic and size, forged tag
            data = b"ELRL" + rng.bytes(int(rng.integers(60, 140)))
        srv.handle(data, ("127.0.0.1", 9))
    assert srv.executed == []
    assert sum(srv.rejected.values()) == 100_000
    assert srv.rejected["internal_error"] == 0
    assert srv.accepted == {"HELLO": 1}  # the handshake above, nothing fuzzed
    assert {"too_short", "bad_hmac", "bad_magic", "unknown_session"} <= set(srv.rejected)


def test_datagrams_recorded_before_a_server_restart_are_rejected(backend):
    cells = session_cells(SessionConfig())
    first = RobotServer(backend, backend.space, cells, KEY, port=0)
    second = RobotServer(backend, backend.space, cells, KEY, port=0)  # the same arm, restarted
    session, run_key = handshake(first)
    assert handshake(second)[0] == session  # the same session id, another run
    now = WallClock().now()
    recorded = [encode(run_key, MsgType.MOVE_CELL, session, 1, now, (1, 0, 1, 0.5)),
                encode(run_key, MsgType.QUERY_STATE, session, 2, now),
                encode(run_key, MsgType.HEARTBEAT, session, 3, now)]
    for data in recorded:
        first.handle(data, ("127.0.0.1", 9))
    assert [c.seq for c in first.executed] == [1]
    for data in recorded:
        second.handle(data, ("127.0.0.1", 9))
    assert second.executed == [] and second.rejected["bad_hmac"] == 3
    assert second.accepted == {"HELLO": 1}  # nothing answered, nothing fed the watchdog
    second.handle(encode(KEY, MsgType.QUERY_STATE, session, 4, now), ("127.0.0.1", 9))
    assert second.rejected["bad_hmac"] == 4  # the shared key signs the handshake only


def test_driver_reconnects_to_a_restarted_server(backend):
    cells = session_cells(SessionConfig())
    first = RobotServer(backend, backend.space, cells, KEY, port=0)
    first.start()
    port = first.address[1]
    driver, log = make_driver(first.address, move_duration=0.3, link_timeout_s=0.2)
    driver.open(3.0)
    try:
        driver.move_to_cell((1, 0), 1)
        assert driver.wait_until_arrived(5.0)
        first.close()
        assert wait_for(lambda: driver.state().safety is SafetyState.LINK_LOST)
        second = RobotServer(backend, backend.space, cells, KEY, port=port)
        second.start()
        try:
            assert wait_for(lambda: driver.state().safety is SafetyState.NORMAL)
            driver.move_to_cell((0, 0), 2)
            assert driver.wait_until_arrived(5.0)
            assert [c.seq for c in second.executed if c.type is MsgType.MOVE_CELL]
        finally:
            driver.close()
            second.close()
    finally:
        if driver.is_open:
            driver.close()
    assert [e.cell for e in log.of_type(ArrivalEvent)] == [(1, 0), (0, 0)]


def test_out_of_range_commands_are_rejected_with_a_reason(server):
    driver, _log = make_driver(server.address)
    driver.open(3.0)
    try:
        with pytest.raises(DeviceError, match=r"cell \(9, 9\) is not a configured grid cell"):
            driver.move_to_cell((9, 9))
        with pytest.raises(DeviceError, match="outside the safety box"):
            driver.move_to_pose((0.45, 0.0, 0.9))
        assert not driver.state().moving
        driver.move_to_pose((0.45, 0.03, 0.12))  # inside the box: fine
        assert driver.wait_until_arrived(5.0)
    finally:
        driver.close()
    assert server.rejected["out_of_range"] == 2
    sock = raw_socket()
    try:
        session, run_key = open_session(sock, server.address)
        sock.sendto(encode(run_key, MsgType.MOVE_CELL, session, 1, WallClock().now(),
                           (1, 0, 1, float("nan"))), server.address)
        assert wait_for(lambda: server.rejected["not_finite"] == 1)
    finally:
        sock.close()


@pytest.mark.flaky(reruns=2, reruns_delay=1)  # wall-clock real-time loop: see tests/conftest.py
def test_watchdog_stops_the_arm_when_the_link_goes_quiet(server, backend):
    with LossyUDPProxy(server.address, loss=0.0, max_delay_s=0.0) as proxy:
        driver, log = make_driver(proxy.address, move_duration=3.0, link_timeout_s=0.3)
        driver.open(3.0)
        try:
            driver.move_to_cell((3, 0), 1)
            assert wait_for(lambda: backend.is_moving())
            proxy.blackhole = True  # the cable is cut
            assert wait_for(lambda: server.watchdog_stops == 1, timeout=2.0)
            silent_since, stopped_at = server.watchdog_log[0]
            assert 0.25 <= stopped_at - silent_since <= 0.25 + 0.03
            assert wait_for(lambda: not backend.is_moving(), timeout=1.0)
            assert not np.allclose(backend.tool_pose()[:3], backend.space.cell_position((3, 0)),
                                   atol=0.01)  # stopped on the way
            assert wait_for(lambda: any(e.condition == "link_lost"
                                        for e in log.of_type(DeviceCondition)))
            assert driver.state().safety is SafetyState.LINK_LOST
            proxy.blackhole = False
            assert wait_for(lambda: not server.link_lost)
            assert wait_for(lambda: driver.state().safety is SafetyState.NORMAL)
            assert not driver.wait_until_arrived(0.5)  # that move will never arrive
            driver.stop()
            driver.move_to_cell((0, 0), 2)
            assert driver.wait_until_arrived(8.0)
        finally:
            driver.close()


def test_lost_feedback_is_reported(server, backend):
    driver, log = make_driver(server.address)
    driver.open(3.0)
    try:
        backend.feedback_lost = True
        assert wait_for(lambda: any(e.condition == "feedback_lost"
                                    for e in log.of_type(DeviceCondition)))
        backend.feedback_lost = False
        assert wait_for(lambda: [e.condition for e in log.of_type(DeviceCondition)][-1] == "ok")
    finally:
        driver.close()


def test_open_fails_clearly_without_a_server_or_with_the_wrong_key(server):
    driver, _ = make_driver(server.address, key=b"wrong-key-123")
    with pytest.raises(DeviceError, match="no STATE from the robot server.*same key"):
        driver.open(0.3)
    assert server.rejected["bad_hmac"] >= 1
    free = raw_socket()
    port = free.getsockname()[1]
    free.close()
    driver, _ = make_driver(("127.0.0.1", port))
    with pytest.raises(DeviceError, match="no STATE"):
        driver.open(0.3)


def test_driver_from_url(server):
    bus = EventBus()
    ctx = DeviceContext(WallClock(), bus)
    host, port = server.address
    device = create_device("manipulator", f"ur5+udp://{host}:{port}?key=lab-shared-secret"
                                          "&move_s=0.4", ctx)
    with device:
        device.move_to_cell((0, 1), 1)
        assert device.wait_until_arrived(5.0)
        assert device.state().cell == (0, 1)
    with pytest.raises(ValueError, match="missing required parameter 'key'"):
        create_device("manipulator", f"ur5+udp://{host}:{port}", ctx)
    with pytest.raises(ValueError, match="at least 8 bytes"):
        create_device("manipulator", f"ur5+udp://{host}:{port}?key=short", ctx)
    virtual = create_device("manipulator", f"ur5+udp://{host}:{port}?key=lab-shared-secret",
                            DeviceContext(VirtualClock(), bus))
    with pytest.raises(DeviceError, match="real-time session clock"):
        virtual.open(1.0)


def test_robot_server_cli(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("cli-shared-secret\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "errloop.cli", "robot-server", "--bind", "127.0.0.1:0",
         "--key-file", str(key_file)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("robot server listening on 127.0.0.1:"), line
        port = int(line.split()[4].rsplit(":", 1)[1])
        driver, _log = make_driver(("127.0.0.1", port), key=b"cli-shared-secret",
                                  move_duration=0.3)
        driver.open(10.0)
        try:
            driver.move_to_cell((1, 0), 1)
            assert driver.wait_until_arrived(5.0)
        finally:
            driver.close()
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "executed 2 commands" in out  # the move and the stop on close
    r = subprocess.run([sys.executable, "-m", "errloop.cli", "robot-server", "--key", "short"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2 and "at least 8 bytes" in r.stderr
    env = {**os.environ, "MENAGERIE_ROOT": str(tmp_path / "nowhere")}
    r = subprocess.run([sys.executable, "-m", "errloop.cli", "robot-server", "--key-file",
                        str(key_file), "--backend", "menagerie"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2 and "MENAGERIE_ROOT=" in r.stderr and "ur5e.xml" in r.stderr
