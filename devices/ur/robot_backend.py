"""What a robot-side server executes motion on: the MuJoCo UR5, or a real UR over RTDE.

The UDP robot server (``errloop robot-server``) and the simulated RTDE controller both drive
a :class:`RobotBackend`, so the same server code runs on a simulator or on a real arm.
Joint vectors are the UR5's six joints in radians (base, shoulder, elbow, wrist 1-3);
poses are ``(x, y, z, rx, ry, rz)`` in metres and an axis-angle rotation vector, base frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from errloop.devices.base import SafetyState

__all__ = ["RobotBackend"]


class RobotBackend(ABC):
    #: True while the backend's readings are frozen (a simulator's injected fault); the
    #: server reports it in every state datagram.
    feedback_lost: bool = False

    @abstractmethod
    def now(self) -> float:
        """Backend time in seconds (simulation time, or the controller's timestamp)."""

    @abstractmethod
    def joint_positions(self) -> np.ndarray: ...

    @abstractmethod
    def joint_velocities(self) -> np.ndarray: ...

    @abstractmethod
    def tool_pose(self) -> np.ndarray:
        """(x, y, z, rx, ry, rz) of the tool centre point."""

    @abstractmethod
    def move_joints(self, q: np.ndarray, duration: float) -> None:
        """Start a smooth joint-space move to ``q`` taking ``duration`` seconds."""

    @abstractmethod
    def stop(self) -> None:
        """Decelerate to a stop now."""

    @abstractmethod
    def is_moving(self) -> bool: ...

    @abstractmethod
    def safety_state(self) -> SafetyState: ...

    @abstractmethod
    def rearm(self) -> None:
        """Clear a protective stop (after the operator checked the arm)."""

    def advance(self, dt: float) -> None:
        """Simulators step their physics by ``dt``; real backends ignore it (time is real)."""

    def settled_at(self) -> float | None:
        """Backend time the last move settled, when the backend knows it (a simulator knows
        the tick); None: the caller takes the moment it noticed."""
        return None

    def close(self) -> None:
        """Release what the backend holds (a connection); nothing by default."""
