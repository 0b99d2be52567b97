"""URScript built-in functions on a :class:`~.robot.ScriptRobot`.

The set the shipped ``errloop_rtde.urscript`` and ur_rtde's control script call: RTDE
registers, moves (``movej``, ``movel``, ``servoj``, ``speedj``, ``speedl``, ``stopj``,
``stopl``), state, kinematics, pose maths, ``sync``/``sleep``, messages. Functions that
wait are generators (one ``yield`` per control cycle). Defaults are the manual's.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Generator
from typing import Any

import numpy as np

from errloop.core.robot.ur5_kinematics import matrix_to_pose, pose_to_matrix
from errloop.sims.emulators.urscript import motion
from errloop.sims.emulators.urscript.interpreter import Builtin
from errloop.sims.emulators.urscript.robot import ScriptRobot
from errloop.sims.emulators.urscript.values import Pose, render

__all__ = ["builtins_for"]

Wait = Generator[None, None, Any]
_REGISTERS = 48


def _index(n: Any, kind: str, count: int = _REGISTERS) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < count:
        raise ValueError(
            f"{kind} register index must be an integer 0..{count - 1}, got {render(n)}"
        )
    return n


def _vector(value: Any, what: str, n: int = 6) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{what} must be {n} numbers, got {render(value)}")
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in value):
        raise ValueError(f"{what} must be numbers, got {render(value)}")
    return np.asarray(value, dtype=float)


def _pose(value: Any, what: str = "pose") -> np.ndarray:
    return _vector(value, what)


def _in_range(value: Any, what: str, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise ValueError(f"{what} must be a number in [{low:g}, {high:g}], got {render(value)}")
    return float(value)


def _list(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]


def pose_trans(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return matrix_to_pose(pose_to_matrix(a) @ pose_to_matrix(b))


def pose_inv(a: np.ndarray) -> np.ndarray:
    return matrix_to_pose(np.linalg.inv(pose_to_matrix(a)))


class _Builtins:
    def __init__(self, robot: ScriptRobot) -> None:
        self.robot = robot
        self.tcp = np.zeros(6)
        self.payload = (0.0, [0.0, 0.0, 0.0])
        self.force_settings: dict[str, float] = {}

    # ------------------------------------------------------------------ registers

    def read_input_integer_register(self, line: int, n: Any) -> int:
        return int(self.robot.read(f"input_int_register_{_index(n, 'integer')}"))

    def read_input_float_register(self, line: int, n: Any) -> float:
        return float(self.robot.read(f"input_double_register_{_index(n, 'float')}"))

    def read_input_boolean_register(self, line: int, n: Any) -> bool:
        n = _index(n, "boolean", 128)
        if n >= 64:
            return bool(self.robot.read(f"input_bit_register_{n}"))
        word = "input_bit_registers0_to_31" if n < 32 else "input_bit_registers32_to_63"
        return bool((int(self.robot.read(word)) >> (n % 32)) & 1)

    def write_output_integer_register(self, line: int, n: Any, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
            raise ValueError(f"value must be an integer, got {render(value)}")
        if not -(2**31) <= value < 2**31:
            raise ValueError(f"{value} does not fit a 32-bit integer register")
        self.robot.write(f"output_int_register_{_index(n, 'integer')}", int(value))

    def write_output_float_register(self, line: int, n: Any, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"value must be a number, got {render(value)}")
        self.robot.write(f"output_double_register_{_index(n, 'float')}", float(value))

    def write_output_boolean_register(self, line: int, n: Any, value: Any) -> None:
        n = _index(n, "boolean", 64)
        word = "output_bit_registers0_to_31" if n < 32 else "output_bit_registers32_to_63"
        bits = int(self.robot.read(word))
        bit = 1 << (n % 32)
        self.robot.write(word, (bits | bit) if value else (bits & ~bit))

    def rtde_set_watchdog(
        self, line: int, variable_name: Any, min_frequency: Any, action: Any = "pause"
    ) -> None:
        if not isinstance(variable_name, str) or not variable_name.startswith("input_"):
            raise ValueError(f"{render(variable_name)} is not an RTDE input variable")
        if action not in ("ignore", "pause", "stop"):
            raise ValueError(f"action must be 'ignore', 'pause' or 'stop', got {render(action)}")
        self.robot.set_watchdog(variable_name, float(min_frequency), str(action))

    # ------------------------------------------------------------------ time

    def sync(self, line: int) -> Wait:
        yield

    def sleep(self, line: int, t: Any) -> Wait:
        if isinstance(t, bool) or not isinstance(t, int | float) or t < 0:
            raise ValueError(f"time must be a number >= 0, got {render(t)}")
        for _ in range(max(1, math.ceil(t / self.robot.dt - 1e-9))):
            yield

    def get_steptime(self, line: int) -> float:
        return self.robot.dt

    # ------------------------------------------------------------------ moves

    def _run(self, plan: Callable[[], Any]) -> Wait:
        """Follow ``plan()`` to its end; planned again from where the arm is after a pause
        (a safety stop stops the arm; on play the move goes on to its target, as on a UR)."""
        trajectory, resumed = plan(), self.robot.resumes
        self.robot.follow(trajectory)
        while self.robot.now() < trajectory.t_end - 1e-9 or self.robot.is_moving():
            yield
            if self.robot.resumes != resumed:
                trajectory, resumed = plan(), self.robot.resumes
                self.robot.follow(trajectory)

    def _joint_target(self, value: Any) -> np.ndarray:
        if isinstance(value, Pose):
            q = self._inverse(_pose(value), self.robot.commanded()[0])
        else:
            q = _vector(value, "joint positions")
        if not self.robot.kinematics.within_limits(q):
            raise ValueError(f"joint target {render(_list(q))} is outside the joint limits")
        return q

    def movej(self, line: int, q: Any, a: Any = 1.4, v: Any = 1.05, t: Any = 0, r: Any = 0) -> Wait:
        target = self._joint_target(q)
        yield from self._run(
            lambda: motion.trapezoid(self.robot.now(), self.robot.commanded()[0], target, a, v, t)
        )

    def movel(
        self, line: int, pose: Any, a: Any = 1.2, v: Any = 0.25, t: Any = 0, r: Any = 0
    ) -> Wait:
        goal = _pose(pose) if isinstance(pose, Pose) else self._forward(self._joint_target(pose))
        flange_goal = pose_trans(goal, pose_inv(self.tcp))

        def plan() -> motion.ToolLine:
            q0, _ = self.robot.commanded()
            return motion.ToolLine(
                self.robot.now(), q0, self.robot.kinematics.fk_pose(q0), flange_goal, float(a),
                float(v), float(t), self.robot.kinematics,
            )  # fmt: skip

        yield from self._run(plan)

    def servoj(
        self, line: int, q: Any, a: Any = 0, v: Any = 0, t: Any = 0.002,
        lookahead_time: Any = 0.1, gain: Any = 300,
    ) -> Wait:  # fmt: skip
        target = self._joint_target(q)
        duration = max(float(t), self.robot.dt)
        start, _ = self.robot.commanded()
        steps = max(1, round(duration / self.robot.dt))
        line_q = start + np.outer(np.arange(steps + 1) / steps, target - start)
        path = motion.SampledPath(self.robot.now(), duration / steps, line_q)
        self.robot.follow(path)
        for _ in range(steps):
            yield

    def speedj(self, line: int, qd: Any, a: Any = 1.4, t: Any = 0) -> Wait:
        speeds = _vector(qd, "joint speeds")
        hold = max(float(t), self.robot.dt)
        yield from self._speed(lambda: speeds, float(a), hold)

    def speedl(self, line: int, xd: Any, a: Any = 1.2, t: Any = 0, aRot: Any = None) -> Wait:
        tool_speed = _vector(xd, "tool speed")
        hold = max(float(t), self.robot.dt)

        def joint_speed() -> np.ndarray:
            jac = self.robot.kinematics.jacobian(self.robot.commanded()[0])
            return np.linalg.lstsq(jac, tool_speed, rcond=None)[0]

        yield from self._speed(joint_speed, float(a) * 4.0, hold)  # joint a from tool a

    def _speed(self, speeds: Any, a: float, hold: float) -> Wait:
        left = hold
        while left > 1e-9:  # re-planned every cycle, as the controller does
            q, v = self.robot.commanded()
            profile = motion.speed_profile(self.robot.now(), q, v, speeds(), a, left)
            self.robot.follow(profile)
            yield
            left -= self.robot.dt

    def stopj(self, line: int, a: Any, aRot: Any = None) -> Wait:
        q, v = self.robot.commanded()
        profile = motion.stop_profile(self.robot.now(), q, v, float(a))
        yield from self._run(lambda: profile)

    def stopl(self, line: int, a: Any, aRot: Any = None) -> Wait:
        q, v = self.robot.commanded()
        jac = self.robot.kinematics.jacobian(q)
        tool = float(np.linalg.norm((jac @ v)[:3]))
        top = float(np.max(np.abs(v)))
        joint_a = float(a) * top / tool if tool > 1e-9 else max(float(a), 1e-3) * 4.0
        profile = motion.stop_profile(self.robot.now(), q, v, joint_a)
        yield from self._run(lambda: profile)

    def force_mode_set_gain_scaling(self, line: int, scaling: Any) -> None:
        """A force-mode setting: kept (force mode itself is not simulated)."""
        self.force_settings["gain_scaling"] = _in_range(scaling, "scaling", 0.0, 2.0)

    def force_mode_set_damping(self, line: int, damping: Any) -> None:
        self.force_settings["damping"] = _in_range(damping, "damping", 0.0, 1.0)

    def is_steady(self, line: int) -> bool:
        return not self.robot.is_moving()

    # ------------------------------------------------------------------ state

    def get_actual_joint_positions(self, line: int) -> list[float]:
        return _list(self.robot.joint_positions())

    def get_target_joint_positions(self, line: int) -> list[float]:
        return _list(self.robot.commanded()[0])

    def get_actual_joint_speeds(self, line: int) -> list[float]:
        return _list(self.robot.joint_speeds())

    def get_target_joint_speeds(self, line: int) -> list[float]:
        return _list(self.robot.commanded()[1])

    def get_actual_tcp_pose(self, line: int) -> Pose:
        return Pose(_list(pose_trans(self.robot.flange_pose(), self.tcp)))

    def get_target_tcp_pose(self, line: int) -> Pose:
        return Pose(_list(self._forward(self.robot.commanded()[0])))

    def get_actual_tool_flange_pose(self, line: int) -> Pose:
        return Pose(_list(self.robot.flange_pose()))

    def get_tcp_offset(self, line: int) -> Pose:
        return Pose(_list(self.tcp))

    def set_tcp(self, line: int, pose: Any) -> None:
        self.tcp = _pose(pose, "tcp offset")

    def set_payload(self, line: int, m: Any, cog: Any = None) -> None:
        if isinstance(m, bool) or not isinstance(m, int | float) or m < 0:
            raise ValueError(f"mass must be a number >= 0, got {render(m)}")
        center = self.payload[1] if cog is None else _list(_vector(cog, "centre of gravity", 3))
        self.payload = (float(m), center)

    def get_target_payload(self, line: int) -> float:
        return self.payload[0]

    def get_target_payload_cog(self, line: int) -> list[float]:
        return list(self.payload[1])

    # ------------------------------------------------------------------ kinematics

    def _forward(self, q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
        return pose_trans(self.robot.kinematics.fk_pose(q), self.tcp if tcp is None else tcp)

    def _solve(self, pose: np.ndarray, near: np.ndarray) -> np.ndarray | None:
        flange = pose_trans(pose, pose_inv(self.tcp))
        return self.robot.kinematics.ik_closest(pose_to_matrix(flange), near)

    def _inverse(self, pose: np.ndarray, near: np.ndarray) -> np.ndarray:
        q = self._solve(pose, near)
        if q is None:
            raise ValueError(f"no inverse kinematics solution for {render(_list(pose))}")
        return q

    def get_forward_kin(self, line: int, q: Any = None, tcp: Any = None) -> Pose:
        joints = self.robot.joint_positions() if q is None else _vector(q, "joint positions")
        offset = None if tcp is None else _pose(tcp, "tcp")
        return Pose(_list(self._forward(joints, offset)))

    def get_inverse_kin(
        self, line: int, x: Any, qnear: Any = None, maxPositionError: Any = 1e-10,
        maxOrientationError: Any = 1e-10, tcp: Any = None,
    ) -> list[float]:  # fmt: skip
        near = self.robot.joint_positions() if qnear is None else _vector(qnear, "qnear")
        saved = self.tcp
        if tcp is not None:
            self.tcp = _pose(tcp, "tcp")
        try:
            return _list(self._inverse(_pose(x), near))
        finally:
            self.tcp = saved

    def get_inverse_kin_has_solution(
        self,
        line: int,
        x: Any,
        qnear: Any = None,
        maxPositionError: Any = 1e-10,
        maxOrientationError: Any = 1e-10,
        tcp: Any = None,
    ) -> bool:
        near = self.robot.joint_positions() if qnear is None else _vector(qnear, "qnear")
        return self._solve(_pose(x), near) is not None

    def is_within_safety_limits(self, line: int, pose: Any) -> bool:
        if isinstance(pose, Pose):
            return self._solve(_pose(pose), self.robot.joint_positions()) is not None
        return self.robot.kinematics.within_limits(_vector(pose, "joint positions"))

    # ------------------------------------------------------------------ poses and maths

    def pose_trans(self, line: int, p_from: Any, p_from_to: Any) -> Pose:
        return Pose(_list(pose_trans(_pose(p_from), _pose(p_from_to))))

    def pose_inv(self, line: int, p_from: Any) -> Pose:
        return Pose(_list(pose_inv(_pose(p_from))))

    def pose_add(self, line: int, p1: Any, p2: Any) -> Pose:
        a, b = _pose(p1), _pose(p2)
        rot = pose_to_matrix(b)[:3, :3] @ pose_to_matrix(a)[:3, :3]
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = a[:3] + b[:3]
        return Pose(_list(matrix_to_pose(m)))

    def pose_sub(self, line: int, p_to: Any, p_from: Any) -> Pose:
        a, b = _pose(p_to), _pose(p_from)
        rot = pose_to_matrix(a)[:3, :3] @ pose_to_matrix(b)[:3, :3].T
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = a[:3] - b[:3]
        return Pose(_list(matrix_to_pose(m)))

    def pose_dist(self, line: int, p_from: Any, p_to: Any) -> float:
        return float(np.linalg.norm(_pose(p_to)[:3] - _pose(p_from)[:3]))

    def norm(self, line: int, a: Any) -> float:
        if isinstance(a, list):
            return float(np.linalg.norm(np.asarray(a, dtype=float)))
        return abs(float(a))

    def point_dist(self, line: int, p_from: Any, p_to: Any) -> float:
        return self.pose_dist(line, p_from, p_to)

    def sqrt(self, line: int, f: Any) -> float:
        if f < 0:
            raise ValueError(f"square root of a negative number ({render(f)})")
        return math.sqrt(f)

    def floor(self, line: int, f: Any) -> int:
        return math.floor(f)

    def ceil(self, line: int, f: Any) -> int:
        return math.ceil(f)

    def round(self, line: int, f: Any) -> int:
        return int(math.floor(f + 0.5))

    def to_num(self, line: int, s: Any) -> float | int:
        text = str(s).strip()
        try:
            return int(text)
        except ValueError:
            return float(text)

    def to_str(self, line: int, val: Any) -> str:
        return render(val)

    def str_cat(self, line: int, op1: Any, op2: Any) -> str:
        return render(op1) + render(op2)

    def length(self, line: int, v: Any) -> int:
        if not isinstance(v, list | str):
            raise ValueError(f"length of {render(v)}")
        return len(v)

    def get_list_length(self, line: int, v: Any) -> int:
        return self.length(line, v)

    # ------------------------------------------------------------------ messages

    def textmsg(self, line: int, s1: Any, s2: Any = "") -> None:
        self.robot.message(render(s1) + render(s2), "textmsg")

    def popup(self, line: int, s: Any, title: Any = "Popup", warning: Any = False,
              error: Any = False, blocking: Any = False) -> None:  # fmt: skip
        self.robot.message(f"{render(title)}: {render(s)}", "popup")


_MATH = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "asin": math.asin, "acos": math.acos,
    "atan": math.atan, "atan2": math.atan2, "pow": math.pow, "log": lambda b, f: math.log(f, b),
    "d2r": math.radians, "r2d": math.degrees, "fabs": abs, "abs": abs,
}  # fmt: skip


def builtins_for(robot: ScriptRobot) -> dict[str, Builtin]:
    """The built-in functions of a program running on ``robot``."""
    impl = _Builtins(robot)
    table: dict[str, Builtin] = {}
    for name in dir(impl):
        if name.startswith("_") or name in ("robot", "tcp", "payload", "force_settings"):
            continue
        fn = getattr(impl, name)
        table[name] = Builtin(fn, waits=_is_generator(fn))
    for name, fn in _MATH.items():
        table[name] = Builtin(lambda line, *a, _fn=fn: _fn(*a))
    return table


def _is_generator(fn: Any) -> bool:
    return inspect.isgeneratorfunction(fn)
