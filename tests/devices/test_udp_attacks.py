"""Attacks on the UDP robot link over real loopback sockets: replays across a server restart,
captures from many senders, stale traffic, floods, and the driver after a watchdog stop."""

import subprocess
import sys
import threading

import numpy as np
import pytest
from test_manipulator_udp import ROOT, make_driver, open_session, raw_socket, wait_for
from udp_support import KEY, robot_server

from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import DeviceCondition
from errloop.devices.ur.robot_link import MsgType, decode, encode, session_key
from errloop.devices.ur.robot_server import MAX_PEERS, RobotServer
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.robot_server_process import closing_counts
from errloop.sims.emulators.udp_proxy import LossyUDPProxy

pytestmark = pytest.mark.timeout(180)
CELLS = sorted(session_cells(SessionConfig()))
NOW = WallClock().now


@pytest.fixture
def backend():
    return MujocoUR5Backend(tool_noise_m=1e-5, seed=3, physics=False)


def start_server(backend, port=0, **kwargs):
    srv = RobotServer(backend, backend.space, CELLS, KEY, port=port, **kwargs)
    srv.start()
    return srv


def kill(driver):
    """The control PC dies: no STOP, nothing more on the wire."""
    driver._shutdown()


def test_captures_from_before_a_server_restart_are_never_accepted(backend):
    first = start_server(backend)
    port = first.address[1]
    with LossyUDPProxy(first.address, loss=0.0, max_delay_s=0.0) as proxy:
        driver, _ = make_driver(proxy.address, move_duration=0.3)
        driver.open(3.0)
        driver.move_to_cell((1, 0), 1)
        assert driver.wait_until_arrived(5.0)
        driver.rearm()
        driver.state()
        driver.close()
    captured = list(proxy.captured)
    kinds = {MsgType(d[5]) for d in captured}
    assert {MsgType.HELLO, MsgType.QUERY_STATE, MsgType.HEARTBEAT, MsgType.MOVE_CELL,
            MsgType.STOP, MsgType.REARM} <= kinds
    first.close()
    second = start_server(backend, port=port)  # the same arm, restarted
    try:
        victim, _ = make_driver(second.address, move_duration=3.0)
        victim.open(3.0)
        victim.move_to_cell((3, 0), 2)
        assert wait_for(backend.is_moving)
        before = dict(second.accepted)
        executed = len(second.executed)
        kill(victim)
        killed_at = NOW()
        sock = raw_socket()
        try:
            stop = threading.Event()
            while not stop.wait(0.01) and NOW() - killed_at < 1.0:  # 100 times a second
                for data in captured:
                    sock.sendto(data, second.address)
        finally:
            sock.close()
        assert second.watchdog_stops == 1
        last_heard, stopped_at = second.watchdog_log[0]
        assert last_heard <= killed_at
        assert stopped_at - killed_at <= second.watchdog_s + 0.05
        assert wait_for(lambda: not backend.is_moving(), timeout=1.0)
    finally:
        second.close()
    fed = {k: v - before.get(k, 0) for k, v in second.accepted.items()
           if k != "HELLO" and v != before.get(k, 0)}
    assert fed == {}  # nothing but the handshake answered; nothing fed the watchdog
    assert len(second.executed) == executed
    assert second.rejected["bad_hmac"] > 0


@pytest.mark.timeout(400)
@pytest.mark.parametrize("senders", [17, 100, 1000])
def test_captured_moves_of_any_number_of_senders_never_run_twice(backend, senders):
    server = start_server(backend)
    rng = np.random.default_rng(senders)
    captured = []
    sock = raw_socket()
    try:
        for i in range(senders):
            session, run_key = open_session(sock, server.address, nonce=i + 1)
            cell = CELLS[int(rng.integers(len(CELLS)))]
            move = encode(run_key, MsgType.MOVE_CELL, session, 2, NOW(), (*cell, i, 0.5))
            sock.sendto(move, server.address)
            while True:
                data = sock.recvfrom(2048)[0]
                if data[5] == MsgType.ACK:
                    assert decode(run_key, data).fields[2] == 0
                    break
            captured.append(move)
        assert len(server.executed) == senders
        for round_ in range(3):
            for k, move in enumerate(captured):
                sock.sendto(move, server.address)
                if k % 50 == 49:  # pace: a full socket buffer would drop, not reject
                    n = round_ * senders + k + 1
                    assert wait_for(lambda n=n: server.accepted["duplicate"]
                                    + server.rejected["expired_session"] >= n)
        total = 3 * senders
        assert wait_for(lambda: server.accepted["duplicate"]
                        + server.rejected["expired_session"] == total)
    finally:
        sock.close()
        server.close()
    assert len(server.executed) == senders  # 0 re-executions
    assert len(server._peers) <= MAX_PEERS  # bounded memory: one integer for the rest
    assert server.session_floor == senders - MAX_PEERS + 1


def test_late_traffic_does_not_feed_the_watchdog(backend):
    server = RobotServer(backend, backend.space, CELLS, KEY, port=0)
    addr = ("127.0.0.1", 9)
    server.handle(encode(KEY, MsgType.HELLO, 0, 1, NOW(), (5,)), addr)
    run_key = session_key(KEY, server.server_id)
    t0 = NOW()
    server.handle(encode(run_key, MsgType.HEARTBEAT, 1, 1, t0), addr)
    assert server.accepted["HEARTBEAT"] == 1
    # held back by someone on the path and released later: authentic, new, but not fresh
    server.handle(encode(run_key, MsgType.HEARTBEAT, 1, 2, t0 - 2 * server.watchdog_s), addr)
    server.handle(encode(run_key, MsgType.MOVE_CELL, 1, 3, t0 - 1.0, (1, 0, 1, 0.5)), addr)
    assert server.rejected["stale"] == 2 and server.accepted["HEARTBEAT"] == 1
    assert server.executed == []


def test_watchdog_stop_is_reported_and_the_next_move_is_accepted(backend):
    server = start_server(backend)
    try:
        with LossyUDPProxy(server.address, loss=0.0, max_delay_s=0.0) as proxy:
            # the driver keeps hearing STATE: only the server notices the silence
            driver, log = make_driver(proxy.address, move_duration=3.0, link_timeout_s=5.0)
            driver.open(3.0)
            try:
                driver.move_to_cell((3, 0), 1)
                assert wait_for(backend.is_moving)
                proxy.blackhole_upstream = True
                assert wait_for(lambda: server.watchdog_stops == 1, timeout=2.0)
                assert not driver.wait_until_arrived(1.0)  # reported, not a time-out
                conditions = log.of_type(DeviceCondition)
                assert any(c.condition == "link_lost" and "watchdog" in c.detail
                           for c in conditions)
                proxy.blackhole_upstream = False
                assert wait_for(lambda: [c.condition for c in log.of_type(DeviceCondition)][-1]
                                == "ok")
                driver.rearm()
                driver.move_to_cell((0, 0), 2)
                assert driver.wait_until_arrived(8.0)
            finally:
                driver.close()
    finally:
        server.close()


def flood_process(address, seconds, session, rate=0):
    return subprocess.Popen(
        [sys.executable, "-m", "errloop.sims.emulators.udp_flood", address[0], str(address[1]),
         str(seconds), str(session), str(rate)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("run", range(3))
def test_an_unauthenticated_flood_never_trips_the_watchdog(tmp_path, run):
    # a 1 s watchdog: on a loaded test machine a 250 ms one trips without any flood (the
    # benchmark compares both side by side); what a flood does to a shared queue — drop
    # the session's datagrams with the junk — shows as lost heartbeats
    with robot_server(tmp_path, "--watchdog", "1.0") as (server, port):
        driver, log = make_driver(("127.0.0.1", port), move_duration=0.4, link_timeout_s=2.0)
        driver.open(10.0)
        flood = flood_process(("127.0.0.1", port), 6.0, driver.sender)
        try:
            rng = np.random.default_rng(run)
            for trial in range(1, 13):
                driver.move_to_cell(CELLS[int(rng.integers(len(CELLS)))], trial)
                assert driver.wait_until_arrived(5.0), log.of_type(DeviceCondition)
            out, err = flood.communicate(timeout=30)
        finally:
            if flood.poll() is None:
                flood.kill()
            driver.close()
        assert flood.returncode == 0, err
        counts = closing_counts(server)
    assert counts.watchdog_stops == 0
    assert not log.of_type(DeviceCondition)  # the link never faltered
    assert counts.executed == 13  # 12 moves and the stop on close
    # not one heartbeat lost to the flood
    assert counts.accepted["HEARTBEAT"] == driver.sent["HEARTBEAT"]
    assert int(out) > 100_000 and sum(counts.rejected.values()) > 10_000
