"""UDP robot link under an unauthenticated flood: the server's reject rate (in-process and over
a loopback socket, beside a bare receive loop), and watchdog stops with and without a flood
at the default 250 ms watchdog, side by side in one run."""

from __future__ import annotations

import logging
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.ur.robot_link import MsgType, encode
from errloop.devices.ur.robot_server import RobotServer
from errloop.devices.ur.ur5_udp import UR5UDPManipulator
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.robot_server_process import closing_counts, robot_server_process
from errloop.sims.emulators.udp_flood import flood_datagrams
from errloop.sims.emulators.udp_proxy import LossyUDPProxy

KEY = b"benchmark-secret"
ROOT = Path(__file__).resolve().parent.parent
RUNS = 3
FLOOD_S = 4.0


def _flood(address: tuple[str, int], seconds: float, session: int, rate: float = 0):
    return subprocess.Popen(
        [sys.executable, "-m", "errloop.sims.emulators.udp_flood", address[0], str(address[1]),
         str(seconds), str(session), str(rate)], cwd=ROOT, stdout=subprocess.PIPE, text=True)


def _server() -> RobotServer:
    backend = MujocoUR5Backend(physics=False)
    return RobotServer(backend, backend.space, session_cells(SessionConfig()), KEY, port=0)


def _in_process_rate() -> float:
    srv = _server()
    srv.handle(encode(KEY, MsgType.HELLO, 0, 1, 0.0, (1,)), ("127.0.0.1", 9))  # session 1
    junk = flood_datagrams(1) * 400
    start = time.perf_counter()
    for data in junk:
        srv.handle(data, ("127.0.0.1", 9))
    return len(junk) / (time.perf_counter() - start)


def _socket_rate() -> tuple[float, float]:
    """Rejections/s of a running server, then of a bare recvfrom loop, under the same flood."""
    srv = _server()
    srv.start()
    try:
        flood = _flood(srv.address, 3.0, 1)
        time.sleep(0.5)
        n0, t0 = sum(srv.rejected.values()), time.perf_counter()
        time.sleep(2.0)
        server_rate = (sum(srv.rejected.values()) - n0) / (time.perf_counter() - t0)
        flood.communicate(timeout=30)
    finally:
        srv.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    flood = _flood(sock.getsockname(), 3.0, 1)
    time.sleep(0.5)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 2.0:
        if select.select([sock], [], [], 0.05)[0]:
            try:
                while True:
                    sock.recvfrom(2048)
                    n += 1
            except BlockingIOError:
                pass
    bare = n / (time.perf_counter() - t0)
    flood.communicate(timeout=30)
    sock.close()
    return server_rate, bare


def _session_run(key_file: Path, rate: float | None, seed: int) -> tuple[int, int]:
    """(watchdog stops, moves that did not arrive) over 10 moves against a server process."""
    with robot_server_process(key_file) as (proc, port):
        driver = UR5UDPManipulator(DeviceContext(WallClock(), EventBus()), "127.0.0.1", port,
                                   KEY, move_duration=0.3)
        driver.open(10.0)
        flood = (_flood(("127.0.0.1", port), FLOOD_S, driver.sender, rate)
                 if rate is not None else None)
        cells = sorted(session_cells(SessionConfig()))
        rng = np.random.default_rng(seed)
        missed = 0
        try:
            for trial in range(1, 11):
                try:
                    driver.move_to_cell(cells[int(rng.integers(len(cells)))], trial)
                    missed += not driver.wait_until_arrived(5.0)
                except DeviceError:  # counted, the run goes on
                    missed += 1
        finally:
            driver.close()
            if flood is not None:
                flood.communicate(timeout=30)
        return closing_counts(proc).watchdog_stops, missed


def _replays() -> tuple[int, int, int]:
    """Datagrams captured on loopback from a whole driver session, replayed 50 times at a
    restarted server: (replayed, accepted other than the handshake, executed)."""
    backend = MujocoUR5Backend(physics=False)
    cells = sorted(session_cells(SessionConfig()))
    first = RobotServer(backend, backend.space, cells, KEY, port=0)
    first.start()
    port = first.address[1]
    with LossyUDPProxy(first.address, loss=0.0, max_delay_s=0.0) as proxy:
        driver = UR5UDPManipulator(DeviceContext(WallClock(), EventBus()), *proxy.address, KEY,
                                   move_duration=0.2)
        driver.open(5.0)
        for trial, cell in enumerate(cells[:5], 1):
            driver.move_to_cell(cell, trial)
            driver.wait_until_arrived(5.0)
        driver.rearm()
        driver.close()
    first.close()
    second = RobotServer(backend, backend.space, cells, KEY, port=port)
    second.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(50):
            for data in proxy.captured:
                sock.sendto(data, second.address)
            time.sleep(0.01)  # paced: a full socket buffer would drop, not reject
        time.sleep(0.2)
    finally:
        sock.close()
        second.close()
    accepted = sum(v for k, v in second.accepted.items() if k != "HELLO")
    return 50 * len(proxy.captured), accepted, len(second.executed)


def main() -> None:
    logging.disable(logging.WARNING)
    replayed, accepted, executed = _replays()
    print(f"captures replayed after a server restart: {accepted} of {replayed} accepted, "
          f"{executed} executed")
    print(f"reject rate, in-process handle(): {_in_process_rate():,.0f} datagrams/s")
    server_rate, bare = _socket_rate()
    print(f"reject rate over loopback (server thread): {server_rate:,.0f} datagrams/s; "
          f"bare recvfrom loop under the same flood: {bare:,.0f}/s "
          f"(ratio {server_rate / bare:.2f})")
    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "key"
        key_file.write_text(KEY.decode())
        print(f"\nwatchdog 250 ms, {RUNS} runs x 10 moves each:")
        print("| flood | watchdog stops | moves not arrived |")
        print("|---|---|---|")
        for label, rate in (("none", None), ("60k/s", 60_000.0), ("max", 0.0)):
            results = [_session_run(key_file, rate, seed) for seed in range(RUNS)]
            print(f"| {label} | {sum(s for s, _ in results)} "
                  f"({sum(s > 0 for s, _ in results)}/{RUNS} runs) | "
                  f"{sum(m for _, m in results)} |", flush=True)
