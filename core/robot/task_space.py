"""Task space: grid cells -> tool poses on a plane in front of the robot -> UR5 joint angles.

Cell ``(x, y)`` sits at ``origin + spacing * (x * x_axis + y * y_axis)`` with the tool held
at one fixed orientation, so the 1-D line of training and the diamond of testing share the
plane. Every cell's joint solution is the inverse-kinematics solution nearest to the home
posture; :meth:`TaskSpace.check` runs at config load and names every cell that is out of
reach, too close to a singularity or outside the safety box, so a bad plane is found
before a session starts, not at trial 417.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from errloop.core.learning.grids import Cell, diamond_grid, line_grid
from errloop.core.robot.trajectory import min_duration
from errloop.core.robot.ur5_kinematics import UR5, DHParameters, pose_to_matrix
from errloop.core.runtime.errors import ConfigError

__all__ = [
    "MIN_ELBOW_SIN",
    "MIN_SHOULDER_M",
    "MIN_WRIST_SIN",
    "TaskSpace",
    "TaskSpaceError",
    "session_cells",
]

#: Singularity margins: |sin q5| (wrist), |sin q3| (elbow), wrist-to-base-axis distance.
MIN_WRIST_SIN = 0.1
MIN_ELBOW_SIN = 0.1
MIN_SHOULDER_M = 0.05


class TaskSpaceError(ConfigError):
    """A cell or pose the arm cannot (or must not) go to; the message names it."""


def _unit(v: Iterable[float], name: str) -> np.ndarray:
    arr = np.asarray(list(v), dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise TaskSpaceError(f"{name} must be 3 finite numbers, got {list(arr)}")
    norm = float(np.linalg.norm(arr))
    if norm < 1e-9:
        raise TaskSpaceError(f"{name} must not be the zero vector")
    return arr / norm


def _fmt(v: Iterable[float]) -> list[float]:
    return [round(float(x), 3) for x in v]


class TaskSpace:
    """Where each grid cell is, and the joint angles that put the tool there."""

    def __init__(
        self,
        origin: Iterable[float] = (0.45, 0.0, 0.10),
        x_axis: Iterable[float] = (0.0, 1.0, 0.0),
        y_axis: Iterable[float] = (-1.0, 0.0, 0.0),
        spacing: float = 0.06,
        tool_rotation: Iterable[float] = (np.pi, 0.0, 0.0),
        home: Iterable[float] = np.radians([180.0, -70.0, 115.0, -135.0, -90.0, 0.0]),
        box_min: Iterable[float] = (0.15, -0.45, 0.02),
        box_max: Iterable[float] = (0.75, 0.45, 0.60),
        max_speed: float = np.radians(60.0),
        max_acceleration: float = np.radians(120.0),
        kinematics: DHParameters = UR5,
    ) -> None:
        self.origin = np.asarray(list(origin), dtype=float)
        if self.origin.shape != (3,):
            raise TaskSpaceError(f"origin must be 3 numbers, got {list(self.origin)}")
        self.x_axis = _unit(x_axis, "x_axis")
        self.y_axis = _unit(y_axis, "y_axis")
        if abs(float(self.x_axis @ self.y_axis)) > 1e-6:
            raise TaskSpaceError(
                f"x_axis {list(self.x_axis)} and y_axis {list(self.y_axis)} must be orthogonal"
            )
        if spacing <= 0:
            raise TaskSpaceError(f"spacing must be > 0, got {spacing}")
        self.spacing = float(spacing)
        self.tool_rotation = np.asarray(list(tool_rotation), dtype=float)
        self.home = np.asarray(list(home), dtype=float)
        if self.home.shape != (6,):
            raise TaskSpaceError(f"home posture needs 6 joint angles, got {len(self.home)}")
        self.box_min = np.asarray(list(box_min), dtype=float)
        self.box_max = np.asarray(list(box_max), dtype=float)
        if np.any(self.box_min >= self.box_max):
            raise TaskSpaceError(
                f"safety box: box_min {list(self.box_min)} must be below box_max "
                f"{list(self.box_max)} on every axis"
            )
        if not 0 < max_speed <= kinematics.max_speed:
            raise TaskSpaceError(
                f"joint speed limit {np.degrees(max_speed):.1f} deg/s must be in "
                f"(0, {np.degrees(kinematics.max_speed):.0f}]"
            )
        self.max_speed = float(max_speed)
        self.max_acceleration = float(max_acceleration)
        self.kinematics = kinematics
        self._cell_joints: dict[Cell, np.ndarray] = {}

    @classmethod
    def from_config(cls, robot: Any, kinematics: DHParameters = UR5) -> TaskSpace:
        """From a :class:`~errloop.core.runtime.config.RobotConfig` section."""
        return cls(
            kinematics=kinematics,
            origin=robot.origin,
            x_axis=robot.x_axis,
            y_axis=robot.y_axis,
            spacing=robot.spacing,
            tool_rotation=robot.tool_rotation,
            home=np.radians(robot.home_joints_deg),
            box_min=robot.box_min,
            box_max=robot.box_max,
            max_speed=np.radians(robot.max_joint_speed_deg_s),
            max_acceleration=np.radians(robot.max_joint_acc_deg_s2),
        )

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.x_axis, self.y_axis)

    def cell_position(self, cell: Cell) -> np.ndarray:
        return self.origin + self.spacing * (cell[0] * self.x_axis + cell[1] * self.y_axis)

    def pose(self, position: Iterable[float]) -> np.ndarray:
        """The tool pose at ``position`` with the task's tool orientation."""
        return np.concatenate([np.asarray(list(position), dtype=float), self.tool_rotation])

    def in_box(self, position: Iterable[float]) -> bool:
        p = np.asarray(list(position), dtype=float)
        return bool(np.all(p >= self.box_min) and np.all(p <= self.box_max))

    def _solve(self, position: np.ndarray) -> tuple[np.ndarray | None, str]:
        """(joints, "") or (None, why not)."""
        if not self.in_box(position):
            return None, f"outside the safety box {_fmt(self.box_min)}..{_fmt(self.box_max)}"
        q = self.kinematics.ik_closest(pose_to_matrix(self.pose(position)), self.home)
        if q is None:
            return None, "out of reach"
        problems = self.kinematics.singularity(q).problems(
            MIN_WRIST_SIN, MIN_ELBOW_SIN, MIN_SHOULDER_M
        )
        if problems:
            return None, "; ".join(problems)
        return q, ""

    def joints_for_position(self, position: Iterable[float]) -> np.ndarray:
        """Joint angles for the tool at ``position``; raises :class:`TaskSpaceError`."""
        p = np.asarray(list(position), dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise TaskSpaceError(f"position must be 3 finite numbers, got {list(p)}")
        q, why = self._solve(p)
        if q is None:
            raise TaskSpaceError(f"position {_fmt(p)} m: {why}")
        return q

    def joints_for_cell(self, cell: Cell) -> np.ndarray:
        if cell not in self._cell_joints:
            q, why = self._solve(self.cell_position(cell))
            if q is None:
                raise TaskSpaceError(f"cell {cell}: {why}")
            self._cell_joints[cell] = q
        return self._cell_joints[cell].copy()

    def check(self, cells: Iterable[Cell]) -> None:
        """Raise naming every cell that cannot be used (all of them, in one message)."""
        bad = []
        for cell in cells:
            try:
                self.joints_for_cell(cell)
            except TaskSpaceError as exc:
                reason = str(exc).split(": ", 1)[1]
                bad.append(f"{tuple(cell)} at {_fmt(self.cell_position(cell))} m: {reason}")
        if bad:
            raise TaskSpaceError(f"{len(bad)} unreachable cell(s): " + " | ".join(bad))

    def move_duration(self, q0: np.ndarray, q1: np.ndarray, requested: float) -> float:
        """``requested`` or longer, so that the quintic stays within the joint limits."""
        return max(
            requested,
            min_duration(np.asarray(q1) - np.asarray(q0), self.max_speed, self.max_acceleration),
        )


def session_cells(config: Any) -> list[Cell]:
    """Every cell a session with this :class:`SessionConfig` can visit (both grids)."""
    cells: set[Cell] = set()
    for orientation in set(config.training.orientations) & {"horizontal", "vertical"}:
        if config.training.grid_length % 2 == 1:
            cells.update(line_grid(config.training.grid_length, orientation).cells)
    cells.update(diamond_grid(config.testing.grid_radius).cells)
    return sorted(cells)
