"""What a URScript program sees of the controller: registers, the arm, messages, time.

:class:`~errloop.sims.emulators.ur_controller.SimURController` implements it on its backend; the
built-ins (:mod:`.builtins`) only talk to this interface, so tests can give them a
recording robot of their own.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from errloop.core.robot.ur5_kinematics import DHParameters

__all__ = ["ScriptRobot"]


class ScriptRobot(ABC):
    #: Seconds per control cycle (``get_steptime()``).
    dt: float
    kinematics: DHParameters
    #: Counts the times the program played again after a pause: moves in progress re-plan.
    resumes: int = 0

    @abstractmethod
    def read(self, name: str) -> Any:
        """An RTDE variable: an input (``input_int_register_24``) or an output register."""

    @abstractmethod
    def write(self, name: str, value: Any) -> None:
        """An RTDE output variable (``output_int_register_24``, ...)."""

    @abstractmethod
    def now(self) -> float:
        """Controller time: where a new trajectory starts."""

    @abstractmethod
    def joint_positions(self) -> np.ndarray: ...

    @abstractmethod
    def joint_speeds(self) -> np.ndarray: ...

    @abstractmethod
    def commanded(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) of the current plan: where a new trajectory starts from."""

    @abstractmethod
    def flange_pose(self) -> np.ndarray: ...

    @abstractmethod
    def follow(self, trajectory: Any) -> None:
        """Execute a trajectory (``evaluate(t)``, ``t_end``, ``target``); raises ValueError."""

    @abstractmethod
    def is_moving(self) -> bool: ...

    @abstractmethod
    def message(self, text: str, source: str) -> None:
        """``textmsg``/``popup`` output, as the controller logs it."""

    @abstractmethod
    def set_watchdog(self, name: str, min_frequency: float, action: str) -> None:
        """``rtde_set_watchdog``: act when ``name`` is not written at ``min_frequency``."""
