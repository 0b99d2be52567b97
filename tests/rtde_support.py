"""Shared pieces of the RTDE tests: a kinematic UR5 backend and per-test loopback addresses."""

from __future__ import annotations

import itertools
import os

import numpy as np
from errloop.devices.base import SafetyState
from errloop.devices.robot_backend import RobotBackend
from errloop.sims import ur5_kinematics

_hosts = itertools.count(2 + (os.getpid() % 50) * 5)


def loopback_host() -> str:
    """A 127.0.0.x of its own for each controller, so port 30004 never clashes."""
    return f"127.0.0.{2 + next(_hosts) % 252}"


class KinematicUR5(RobotBackend):
    """Joint-space minimum-jerk moves stepped by ``advance``; tool pose by UR5 kinematics."""

    def __init__(self) -> None:
        self.t = 0.0
        self.q = ur5_kinematics.HOME_Q.copy()
        self.qd = np.zeros(6)
        self._from = self._to = self.q.copy()
        self._t0 = self._t1 = 0.0
        self.safety = SafetyState.NORMAL

    def now(self) -> float:
        return self.t

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()

    def joint_velocities(self) -> np.ndarray:
        return self.qd.copy()

    def tool_pose(self) -> np.ndarray:
        return ur5_kinematics.forward(self.q)

    def move_joints(self, q: np.ndarray, duration: float) -> None:
        if self.safety is not SafetyState.NORMAL:
            raise ValueError("safety-stopped")
        self._from, self._to = self.q.copy(), np.asarray(q, dtype=float)
        self._t0, self._t1 = self.t, self.t + duration

    def stop(self) -> None:
        self._from = self._to = self.q.copy()
        self._t1 = self.t
        self.qd[:] = 0

    def is_moving(self) -> bool:
        return self.t < self._t1

    def safety_state(self) -> SafetyState:
        return self.safety

    def rearm(self) -> None:
        self.safety = SafetyState.NORMAL

    def advance(self, dt: float) -> None:
        self.t += dt
        if self._t1 <= self._t0:
            return
        s = min(max((self.t - self._t0) / (self._t1 - self._t0), 0.0), 1.0)
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        new = self._from + shape * (self._to - self._from)
        self.qd = (new - self.q) / dt
        self.q = new
