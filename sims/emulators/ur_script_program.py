"""The program a simulated UR controller runs: URScript on the controller's arm and registers.

:class:`ScriptProgram` is the :class:`~errloop.sims.emulators.urscript.ScriptRobot` of one program:
the interpreter's built-ins read the RTDE inputs, write the output registers and move the
:class:`~errloop.sims.arm.mujoco_ur5.MujocoUR5Backend`. The controller calls :meth:`cycle` once
per control cycle. Like the real controller: a safety stop pauses the program (and the arm
stops), ``play`` resumes it, a runtime exception stops it and is kept in :attr:`error`
(with its line) for the dashboard and the primary interface, and an ``rtde_set_watchdog``
whose input goes quiet pauses or stops it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from enum import Enum
from typing import Any

import numpy as np

from errloop.sims.arm.mujoco_ur5 import BackendError, MujocoUR5Backend, Trajectory
from errloop.sims.emulators.urscript import (
    Interpreter,
    ScriptRobot,
    ScriptRuntimeError,
    builtins_for,
)

__all__ = ["ProgramState", "ScriptProgram"]

log = logging.getLogger(__name__)

#: Deceleration (rad/s^2) when a program stops or pauses, as a ``stopj``.
STOP_DECELERATION = 4.0


class ProgramState(Enum):
    PLAYING = "PLAYING"
    PAUSED = "PAUSED"
    STOPPED = "STOPPED"


class ScriptProgram(ScriptRobot):
    """One URScript program on ``backend``; ``inputs``/``outputs`` are the controller's."""

    def __init__(
        self,
        source: str,
        name: str,
        backend: MujocoUR5Backend,
        inputs: dict[str, Any],
        outputs: dict[str, Any],
        dt: float,
        *,
        written_at: Callable[[str], float] = lambda name: 0.0,
        on_message: Callable[[str, str], None] = lambda text, source: None,
    ) -> None:
        self.name = name
        self.source = source
        self.backend = backend
        self.kinematics = backend.kinematics
        self.inputs, self.outputs = inputs, outputs
        self.dt = float(dt)
        self._written_at = written_at
        self._on_message = on_message
        self._watchdogs: dict[str, tuple[float, str]] = {}
        self._watch_from = 0.0
        self.interpreter = Interpreter(source, builtins_for(self))  # syntax errors raise here
        self.state = ProgramState.PLAYING
        self.error: ScriptRuntimeError | None = None

    # ----------------------------------------------------------------- controller side

    @property
    def line(self) -> int:
        return self.interpreter.line

    def cycle(self) -> None:
        """One control cycle of the program's threads (nothing while paused or stopped)."""
        if self.state is not ProgramState.PLAYING:
            return
        for name, (frequency, action) in self._watchdogs.items():
            quiet = self.now() - max(self._written_at(name), self._watch_from)
            if action != "ignore" and quiet > 1.0 / frequency:
                self.message(f"RTDE input {name} not written at {frequency:g} Hz", "watchdog")
                (self.pause if action == "pause" else self.stop)()
                return
        try:
            self.interpreter.cycle()
        except BackendError as exc:  # a move the arm refuses is the program's exception
            self.interpreter.error = ScriptRuntimeError(self.line, str(exc))
            self.interpreter.stop()
        if self.interpreter.finished:
            self.error = self.interpreter.error
            if self.error is not None:
                log.info("program %s stopped: %s", self.name, self.error)
                self.message(f"runtime exception: {self.error}", "runtime")
            self._halt_arm()
            self.state = ProgramState.STOPPED

    def pause(self) -> None:
        if self.state is ProgramState.PLAYING:
            self._halt_arm()
            self.state = ProgramState.PAUSED

    def play(self) -> bool:
        """Resume a paused program; False if it has stopped (it must be loaded again)."""
        if self.state is ProgramState.PAUSED:
            self.state = ProgramState.PLAYING
            self.resumes += 1
        return self.state is ProgramState.PLAYING

    def stop(self) -> None:
        if self.state is not ProgramState.STOPPED:
            self.interpreter.stop()
            self._halt_arm()
            self.state = ProgramState.STOPPED

    def _halt_arm(self) -> None:
        self.backend.stop()

    # ------------------------------------------------------------- what the script sees

    def read(self, name: str) -> Any:
        if name in self.inputs:
            return self.inputs[name]
        return self.outputs[name]

    def write(self, name: str, value: Any) -> None:
        if name not in self.outputs:
            raise ValueError(f"{name} is not an output register")
        self.outputs[name] = value

    def now(self) -> float:
        return self.backend.command_time()

    def joint_positions(self) -> np.ndarray:
        return self.backend.joint_positions()

    def joint_speeds(self) -> np.ndarray:
        return self.backend.joint_velocities()

    def commanded(self) -> tuple[np.ndarray, np.ndarray]:
        return self.backend.commanded()

    def flange_pose(self) -> np.ndarray:
        return self.backend.tool_pose()

    def follow(self, trajectory: Trajectory) -> None:
        self.backend.follow(trajectory)

    def is_moving(self) -> bool:
        return self.backend.is_moving()

    def message(self, text: str, source: str) -> None:
        self._on_message(text, source)

    def set_watchdog(self, name: str, min_frequency: float, action: str) -> None:
        if name not in self.inputs:
            raise ValueError(f"{name} is not an RTDE input variable")
        if min_frequency <= 0:
            raise ValueError(f"minimum frequency must be > 0, got {min_frequency:g}")
        self._watchdogs[name] = (min_frequency, action)
        self._watch_from = self.now()
