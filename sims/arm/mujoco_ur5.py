"""The MuJoCo UR5 as a :class:`~errloop.devices.ur.robot_backend.RobotBackend`.

Public API (what servers and simulated controllers use):

* ``MujocoUR5Backend(space=None, cells=(), control_dt=0.008, physics_dt=0.002, ...)`` builds
  the scene of :mod:`errloop.sims.arm.ur5_model` (``cells`` drawn on the table) with the arm
  at ``initial`` (default: the task space's cell (0, 0)). ``backend.model`` / ``backend.data``
  are the MuJoCo model and data (for rendering: camera ``scene``; call :meth:`sync_render`
  before rendering to make sure the kinematics are current).
* ``now()`` simulation time; ``advance(dt)`` / ``advance_to(t)`` step it. Time advances in
  control ticks of ``control_dt`` (125 Hz, the CB-series controller rate); the readings are
  those of the last tick. Physics is only stepped while the arm moves or settles, so idle
  time costs nothing; the caller decides whether that is virtual or real time.
  ``physics=False`` (kinematic mode) puts the arm exactly on the planned trajectory and
  uses MuJoCo only for the kinematics: the cost of a move no longer depends on its length.
* ``joint_positions()``, ``joint_velocities()`` (rad, rad/s), ``tool_pose()``
  (x, y, z, rx, ry, rz of the flange, base frame), ``is_moving()``, ``safety_state()``.
* ``move_joints(q, duration)`` starts a quintic move from the current commanded state
  (a move while moving blends smoothly); raises :class:`BackendError` for a target outside
  the joint limits or a duration that breaks the speed/acceleration limits, and
  :class:`BackendSafetyError` while in a protective stop.
* ``follow(trajectory)`` executes a trajectory planned elsewhere (the URScript moves of the
  simulated controller), starting from ``commanded()`` at ``command_time()``.
* ``stop()`` decelerates smoothly to a standstill; ``rearm()`` clears a protective stop.
* Ground truth for tests: ``motion_starts`` (time every move actually started),
  ``arrivals`` (time the arm settled at each target), ``target``.
* ``menagerie=path`` (the ``ur5e.xml`` of a local MuJoCo Menagerie, see
  :func:`~errloop.sims.arm.ur5_model.menagerie_ur5e_xml`) uses that meshed UR5e instead of the
  DH-built UR5; give it a task space with ``kinematics=UR5E``.
* Simulated faults: ``protective_stop(reason)``, ``lag_joint(index, factor)`` (weak servo
  on one joint), ``feedback_lost`` (readings freeze at their last value), ``tool_noise_m``
  (Gaussian noise on the reported tool position).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpace
from errloop.core.robot.trajectory import PEAK_ACCELERATION, PEAK_VELOCITY, Quintic
from errloop.core.runtime.errors import DeviceError
from errloop.devices.base import SafetyState
from errloop.devices.ur.robot_backend import RobotBackend
from errloop.sims.arm.ur5_model import (
    JOINT_NAMES,
    MENAGERIE_JOINTS,
    load_menagerie_model,
    load_model,
)

__all__ = ["BackendError", "BackendSafetyError", "MujocoUR5Backend", "Trajectory"]

#: The longest stretch of a plan evaluated ahead (ticks; 80 s at 125 Hz); later ticks one
#: at a time.
_MAX_PLAN_TICKS = 10_000

#: Settled: every joint within this of its target (rad) and slower than SETTLE_SPEED (rad/s).
SETTLE_POSITION = 2e-4
SETTLE_SPEED = 5e-3


class Trajectory(Protocol):
    """What the arm follows: a :class:`~errloop.core.robot.trajectory.Quintic` or a URScript
    move."""

    target: np.ndarray

    @property
    def t_end(self) -> float: ...

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class BackendError(DeviceError, ValueError):
    """A motion command the backend refuses (limits, shape)."""


class BackendSafetyError(BackendError):
    """The arm is in a protective stop; it needs :meth:`MujocoUR5Backend.rearm`."""


class MujocoUR5Backend(RobotBackend):
    def __init__(
        self,
        space: TaskSpace | None = None,
        cells: Iterable[Cell] = (),
        control_dt: float = 0.008,
        physics_dt: float = 0.002,
        initial: np.ndarray | None = None,
        max_speed: float | None = None,
        max_acceleration: float = np.radians(800.0),
        tool_noise_m: float = 0.0,
        seed: int = 0,
        physics: bool = True,
        menagerie: Path | None = None,
    ) -> None:
        self.space = space or TaskSpace()
        self.kinematics = self.space.kinematics
        if menagerie is None:
            self.model = load_model(self.kinematics, self.space, cells, physics_dt)
            joints = JOINT_NAMES
        else:
            self.model = load_menagerie_model(
                menagerie, self.kinematics, self.space, cells, physics_dt
            )
            joints = MENAGERIE_JOINTS
        self.data = mujoco.MjData(self.model)
        self.control_dt = float(control_dt)
        self._substeps = max(1, round(self.control_dt / physics_dt))
        self.max_speed = float(max_speed if max_speed is not None else self.kinematics.max_speed)
        self.max_acceleration = float(max_acceleration)
        self.tool_noise_m = float(tool_noise_m)
        self.physics = physics
        self._rng = np.random.default_rng(seed)
        self._site = self.model.site("tool").id
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in joints])
        self._vadr = np.array([self.model.joint(n).dofadr[0] for n in joints])
        self._kp0 = self.model.actuator_gainprm[:6, 0].copy()
        self._kv0 = -self.model.actuator_biasprm[:6, 2].copy()
        self._lock = threading.RLock()
        q0 = self.space.joints_for_cell((0, 0)) if initial is None else np.asarray(initial, float)
        self.data.qpos[self._qadr] = q0
        self.data.ctrl[:6] = q0
        mujoco.mj_forward(self.model, self.data)
        self._ticks = 0
        self._pending = 0.0
        self._trajectory: Trajectory | None = None
        self.target = q0.copy()
        self._settled = True
        self._safety = SafetyState.NORMAL
        self.safety_reason = ""
        self.feedback_lost = False
        self._frozen: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._moved = 0  # counts the ticks that changed the arm: the readings' cache key
        self._read_moved = -1
        #: kinematic mode: the plan at every tick to its end, (plan, first tick, q, qd)
        self._plan_ticks: tuple[Trajectory, int, np.ndarray, np.ndarray] | None = None
        self.motion_starts: list[float] = []
        self.arrivals: list[float] = []

    # -- readings ---------------------------------------------------------------------

    def now(self) -> float:
        return self._ticks * self.control_dt

    @property
    def _t(self) -> float:
        return self._ticks * self.control_dt

    def _readings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.feedback_lost and self._frozen is not None:
            return self._frozen
        if self._frozen is not None and self._read_moved == self._moved:
            return self._frozen  # the arm has not changed since (it rests, or the same tick)
        q = self.data.qpos[self._qadr].copy()
        v = self.data.qvel[self._vadr].copy()
        pose = np.concatenate(
            [self.data.site_xpos[self._site], _rotvec(self.data.site_xmat[self._site])]
        )
        self._frozen = (q, v, pose)
        self._read_moved = self._moved
        return q, v, pose

    def joint_positions(self) -> np.ndarray:
        with self._lock:
            return self._readings()[0].copy()

    def joint_velocities(self) -> np.ndarray:
        with self._lock:
            return self._readings()[1].copy()

    def tool_pose(self) -> np.ndarray:
        with self._lock:
            pose = self._readings()[2].copy()
        if self.tool_noise_m > 0:
            pose[:3] += self._rng.normal(0.0, self.tool_noise_m, 3)
        return pose

    def settled_at(self) -> float | None:
        return self.arrivals[-1] if self.arrivals else None

    def is_moving(self) -> bool:
        with self._lock:
            return not self._settled

    def safety_state(self) -> SafetyState:
        return self._safety

    def sync_render(self) -> None:
        """Make ``data``'s derived quantities current for a renderer."""
        with self._lock:
            mujoco.mj_forward(self.model, self.data)

    # -- commands ---------------------------------------------------------------------

    def _commanded(self, t: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._trajectory is None:
            zero = np.zeros(6)
            return self.target.copy(), zero, zero.copy()
        return self._trajectory.evaluate(self._t if t is None else t)

    def _command_time(self) -> float:
        """Now, between ticks: a command takes effect when it is given, not at the last tick."""
        return self._t + self._pending

    def move_joints(self, q: np.ndarray, duration: float) -> None:
        q = np.asarray(q, dtype=float)
        with self._lock:
            if self._safety is not SafetyState.NORMAL:
                raise BackendSafetyError(
                    f"arm is in {self._safety.value} ({self.safety_reason}); rearm first"
                )
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise BackendError(f"move_joints needs 6 finite joint angles, got {q!r}")
            if not self.kinematics.within_limits(q):
                raise BackendError(f"joint target {np.round(q, 4).tolist()} is outside the limits")
            if not np.isfinite(duration) or duration <= 0:
                raise BackendError(f"move duration must be > 0 s, got {duration}")
            t_cmd = self._command_time()
            q0, v0, a0 = self._commanded(t_cmd)
            span = float(np.max(np.abs(q - q0)))
            moving = bool(np.any(v0 != 0))
            if not moving:
                if PEAK_VELOCITY * span / duration > self.max_speed * (1 + 1e-9):
                    raise BackendError(
                        f"{duration:.3f} s for {np.degrees(span):.1f} deg exceeds the joint "
                        f"speed limit {np.degrees(self.max_speed):.0f} deg/s"
                    )
                if PEAK_ACCELERATION * span / duration**2 > self.max_acceleration * (1 + 1e-9):
                    raise BackendError(
                        f"{duration:.3f} s for {np.degrees(span):.1f} deg exceeds the joint "
                        f"acceleration limit {np.degrees(self.max_acceleration):.0f} deg/s^2"
                    )
            self._trajectory = Quintic.between(t_cmd, duration, q0, q, v0, a0)
            self.target = q.copy()
            if self._settled and span > 0:
                self.motion_starts.append(t_cmd)
            self._settled = span == 0 and not moving
            if self._settled:  # already there: arrived without moving
                self._trajectory = None
                self.arrivals.append(t_cmd)

    def follow(self, trajectory: Trajectory) -> None:
        """Execute a planned trajectory as it is (URScript moves plan their own profiles).

        It must start at the commanded state (:meth:`commanded`) at :meth:`command_time`;
        raises like :meth:`move_joints` for a target outside the limits or a safety stop.
        """
        with self._lock:
            if self._safety is not SafetyState.NORMAL:
                raise BackendSafetyError(
                    f"arm is in {self._safety.value} ({self.safety_reason}); rearm first"
                )
            target = np.asarray(trajectory.target, dtype=float)
            if not self.kinematics.within_limits(target):
                raise BackendError(
                    f"joint target {np.round(target, 4).tolist()} is outside the limits"
                )
            t_cmd = self._command_time()
            moves = trajectory.t_end > t_cmd
            if self._settled and moves:
                self.motion_starts.append(t_cmd)
            self._trajectory = trajectory if moves else None
            self.target = target.copy()
            self._settled = not moves and not np.any(self._commanded(t_cmd)[1] != 0)

    def command_time(self) -> float:
        """Where a command given now takes effect (between control ticks)."""
        with self._lock:
            return self._command_time()

    def commanded(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) of the plan now: the state a new trajectory starts from."""
        with self._lock:
            q, v, _ = self._commanded(self._command_time())
            return q, v

    def stop(self) -> None:
        with self._lock:
            self._stop_now()

    def _stop_now(self) -> None:
        t_cmd = self._command_time()
        q0, v0, a0 = self._commanded(t_cmd)
        speed = float(np.max(np.abs(v0)))
        if speed == 0.0:
            self._trajectory = None
            self.target = q0
            return
        duration = max(0.05, 2.0 * speed / self.max_acceleration)
        q1 = q0 + v0 * duration / 2
        self._trajectory = Quintic.between(t_cmd, duration, q0, q1, v0, a0)
        self.target = q1

    def rearm(self) -> None:
        with self._lock:
            if self._safety is SafetyState.PROTECTIVE_STOP:
                self._safety = SafetyState.NORMAL
                self.safety_reason = ""

    # -- faults -----------------------------------------------------------------------

    def protective_stop(self, reason: str = "simulated protective stop") -> None:
        """Stop the arm the way the UR's safety system does; commands fail until rearmed."""
        with self._lock:
            self._safety = SafetyState.PROTECTIVE_STOP
            self.safety_reason = reason
            self._stop_now()

    def lag_joint(self, index: int, factor: float) -> None:
        """Weaken joint ``index``'s servo: stiffness x ``factor`` (< 1: it lags behind).

        Damping scales with the square root, so the joint stays as well damped, only slower.
        A servo fault needs the dynamics: this switches kinematic mode to physics.
        """
        with self._lock:
            self.physics = True
            kp = self._kp0[index] * factor
            self.model.actuator_gainprm[index, 0] = kp
            self.model.actuator_biasprm[index, 1] = -kp
            self.model.actuator_biasprm[index, 2] = -self._kv0[index] * np.sqrt(factor)

    # -- time -------------------------------------------------------------------------

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"cannot advance by {dt} s")
        with self._lock:
            self._pending += dt
            while self._pending >= self.control_dt - 1e-12:
                if self._settled or not self.physics:  # jump the whole stretch at once
                    n = int((self._pending + 1e-12) // self.control_dt)
                    self._ticks += n
                    self._pending -= n * self.control_dt
                    if not self._settled:
                        self._follow_plan()
                    break
                self._pending -= self.control_dt
                self._tick()

    def advance_to(self, t: float) -> None:
        """Advance until :meth:`now` is the last control tick at or before ``t``."""
        with self._lock:
            self.advance(max(0.0, t - self._t - self._pending + 1e-12))

    def _follow_plan(self) -> None:
        """Kinematic mode: the arm is exactly where the plan says (MuJoCo for the pose)."""
        t = self._t
        if self._trajectory is not None:
            q, v = self._planned(self._trajectory)
            t_end = self._trajectory.t_end
        else:
            q, v, t_end = self.target, np.zeros(6), t
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = v
        mujoco.mj_kinematics(self.model, self.data)
        self._moved += 1
        if t >= t_end - 1e-12:
            self._trajectory = None
            self._settled = True
            # the first tick at or after the plan's end
            self.arrivals.append(np.ceil(t_end / self.control_dt - 1e-9) * self.control_dt)

    def _planned(self, plan: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) of ``plan`` at this tick. A quintic plan is evaluated for all its ticks
        at once when it is first followed (the same numbers as tick by tick)."""
        table = self._plan_ticks
        if (table is None or table[0] is not plan) and isinstance(plan, Quintic):
            first = self._ticks
            ahead = math.ceil((plan.t_end - self._t) / self.control_dt) + 1
            n = min(_MAX_PLAN_TICKS, max(1, ahead))
            q, v = plan.evaluate_many(np.arange(first, first + n) * self.control_dt)
            table = self._plan_ticks = (plan, first, q, v)
        if table is not None and table[0] is plan:
            row = self._ticks - table[1]
            if 0 <= row < len(table[2]):
                return table[2][row], table[3][row]
        q, v, _ = plan.evaluate(self._t)
        return q, v

    def _tick(self) -> None:
        self._ticks += 1
        t_next = self._t
        if self._settled:
            return
        self._moved += 1
        if self._trajectory is not None:
            # the plan at mid-tick: the servo neither leads nor lags the plan on average
            q_des, v_des, _ = self._trajectory.evaluate(t_next - self.control_dt / 2)
            # velocity feed-forward: kp (ctrl - q) - kv qd = kp (q_des - q) + kv (v_des - qd)
            kp = self.model.actuator_gainprm[:6, 0]
            kv = -self.model.actuator_biasprm[:6, 2]
            self.data.ctrl[:6] = q_des + v_des * kv / kp
        else:
            self.data.ctrl[:6] = self.target
        mujoco.mj_step(self.model, self.data, nstep=self._substeps)
        if self._trajectory is not None and t_next >= self._trajectory.t_end:
            self._trajectory = None
        if self._trajectory is None:
            err = np.max(np.abs(self.data.qpos[self._qadr] - self.target))
            speed = np.max(np.abs(self.data.qvel[self._vadr]))
            if err < SETTLE_POSITION and speed < SETTLE_SPEED:
                self._settled = True
                # physics stops here: the arm rests, so it reports no residual speed
                self.data.qvel[self._vadr] = 0.0
                self.arrivals.append(self._t)


def _rotvec(xmat: np.ndarray) -> np.ndarray:
    """Rotation vector of a flat 3x3 rotation matrix (MuJoCo's quaternion, no scipy overhead;
    scalar arithmetic: a 3-vector costs more in array operations than it computes)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(xmat, dtype=float))
    w, x, y, z = quat.tolist()
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])  # small angle: twice the vector part
    k = 2.0 * float(np.arctan2(s, w)) / s
    return np.array([k * x, k * y, k * z])
