"""Manipulator: UDP command round trip, MuJoCo speed over a 600-move sequence, sim:// cost,
IK cost and the Kalman onset error against the simulator's ground truth."""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from errloop.core.learning.grids import diamond_grid
from errloop.core.robot.onset import OnsetDetector
from errloop.core.robot.task_space import session_cells
from errloop.core.robot.ur5_kinematics import UR5
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.ur.robot_server import RobotServer
from errloop.devices.ur.ur5_udp import UR5UDPManipulator
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.devices.manipulator import SimManipulator
from errloop.sims.emulators.udp_proxy import LossyUDPProxy

KEY = b"benchmark-secret"


def _walk(n: int, seed: int = 0) -> list[tuple[int, int]]:
    grid, rng, cell, out = diamond_grid(3), np.random.default_rng(seed), (0, 0), []
    for _ in range(n):
        options = grid.neighbours(cell)
        cell = options[int(rng.integers(len(options)))]
        out.append(cell)
    return out


def _round_trips(address: tuple[str, int], n: int) -> np.ndarray:
    driver = UR5UDPManipulator(DeviceContext(WallClock(), EventBus()), *address, KEY)
    driver.open(5.0)
    try:
        out = []
        for _ in range(n):
            start = time.perf_counter()
            driver.rearm()  # a reliable command: send, execute, ACK
            out.append(time.perf_counter() - start)
        return np.array(out)
    finally:
        driver.close()


def _udp_figures() -> list[tuple[str, str]]:
    backend = MujocoUR5Backend()
    server = RobotServer(backend, backend.space, session_cells(SessionConfig()), KEY, port=0)
    rows = []
    with server:
        direct = _round_trips(server.address, 2000)
        with LossyUDPProxy(server.address, loss=0.2, max_delay_s=0.01, seed=0) as proxy:
            lossy = _round_trips(proxy.address, 300)
    for name, rtt in (("loopback", direct), ("20% loss, 0-10 ms reordering", lossy)):
        p50, p99 = np.percentile(rtt, [50, 99]) * 1e3
        rows.append((f"UDP command round trip, {name}: p50 / p99", f"{p50:.2f} / {p99:.2f} ms"))
    return rows


def _mujoco_figures(n_moves: int = 600) -> list[tuple[str, str]]:
    backend = MujocoUR5Backend()
    space = backend.space
    moving = 0.0
    start = time.perf_counter()
    for cell in tqdm(_walk(n_moves), desc="600 MuJoCo moves", leave=False):
        t_cmd = backend.now()
        backend.move_joints(space.joints_for_cell(cell), 1.0)
        while backend.is_moving():
            backend.advance(backend.control_dt)
        moving += backend.now() - t_cmd
        backend.advance_to(t_cmd + 2.5)
    wall = time.perf_counter() - start
    return [
        (f"MuJoCo UR5, {n_moves} moves (2.5 s apart): session time / wall",
         f"{backend.now():.0f} s / {wall:.2f} s"),
        ("MuJoCo UR5 speed over the session", f"{backend.now() / wall:,.0f}x real time"),
        ("MuJoCo UR5 speed while moving (2 ms physics, 125 Hz servo)",
         f"{moving / wall:,.0f}x real time"),
    ]


def _sim_manipulator_figures(n_moves: int = 1200, physics: bool = False) -> list[tuple[str, str]]:
    clock = VirtualClock()
    device = SimManipulator(DeviceContext(clock, EventBus()), physics=physics)
    mode = "physics" if physics else "kinematic"
    with clock.participant():
        device.open()
        start = time.perf_counter()
        for trial, cell in enumerate(tqdm(_walk(n_moves, 1), desc="sim:// moves", leave=False)):
            t = clock.now()
            device.move_to_cell(cell, trial)
            device.wait_until_arrived(10.0)
            clock.sleep_until(t + 2.5)
        wall = time.perf_counter() - start
        session = clock.now()
    return [
        (f"sim:// manipulator ({mode}), {n_moves} moves: cost per move",
         f"{1e3 * wall / n_moves:.2f} ms"),
        (f"sim:// manipulator ({mode}), {n_moves} moves: session / wall",
         f"{session:.0f} s / {wall:.2f} s ({session / wall:,.0f}x)"),
    ]


def _ik_figures() -> list[tuple[str, str]]:
    rng = np.random.default_rng(0)
    poses = [UR5.fk(rng.uniform(-np.pi, np.pi, 6)) for _ in range(500)]
    start = time.perf_counter()
    for T in poses:
        UR5.ik(T)
    return [("analytic IK (all 8 solutions, FK-checked)",
             f"{1e6 * (time.perf_counter() - start) / len(poses):.0f} us per pose")]


def _onset_figures(n_moves: int = 200, noise: float = 1e-5,
                   known_duration: bool = True) -> list[tuple[str, str]]:
    backend = MujocoUR5Backend(tool_noise_m=noise, seed=5)
    detector = OnsetDetector(noise_m=noise)
    rng = np.random.default_rng(2)
    errors = []
    for cell in tqdm(_walk(n_moves, 2), desc="onset accuracy", leave=False):
        for _ in range(int(rng.integers(5, 15))):
            backend.advance(backend.control_dt)
            detector.update(backend.now(), backend.tool_pose()[:3])
        detector.arm(backend.now(), 1.0 if known_duration else None)
        for _ in range(int(rng.integers(0, 6))):  # command latency before the arm moves
            backend.advance(backend.control_dt)
            detector.update(backend.now(), backend.tool_pose()[:3])
        backend.move_joints(backend.space.joints_for_cell(cell), 1.0)
        truth, found = backend.motion_starts[-1], None
        while backend.is_moving():
            backend.advance(backend.control_dt)
            found = detector.update(backend.now(), backend.tool_pose()[:3]) or found
        errors.append(abs(found - truth) if found is not None else np.inf)
    e = np.array(errors) * 1e3
    p50, p99, worst = np.percentile(e, [50, 99, 100])
    how = "duration known" if known_duration else "duration unknown"
    name = f"Kalman onset error, {n_moves} moves, {noise * 1e6:.0f} um noise, {how}"
    return [(f"{name}: p50 / p99 / max", f"{p50:.1f} / {p99:.1f} / {worst:.1f} ms")]


def main() -> None:
    rows = [*_udp_figures(), *_mujoco_figures(), *_sim_manipulator_figures(),
            *_sim_manipulator_figures(physics=True), *_ik_figures(),
            *_onset_figures(), *_onset_figures(known_duration=False),
            *_onset_figures(100, 2e-5)]
    print("| measure | value |")
    print("|---|---|")
    for name, value in rows:
        print(f"| {name} | {value} |")
