"""The URScript interpreter on its own: language, threads, built-ins, errors with lines."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import pytest

from errloop.core.robot.ur5_kinematics import UR5
from errloop.devices.ur import ur5_program as prog
from errloop.sims.emulators.urscript import (
    Interpreter,
    Pose,
    ScriptRobot,
    ScriptRuntimeError,
    ScriptSyntaxError,
    builtins_for,
)

HOME = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])


class PlanRobot(ScriptRobot):
    """A robot that is exactly where its plan says, one cycle of ``dt`` per ``tick``."""

    dt = 0.002
    kinematics = UR5

    def __init__(self) -> None:
        self.t = 0.0
        self.values: dict[str, Any] = {"output_bit_registers0_to_31": 0}
        self.plan: Any = None
        self.q = HOME.copy()
        self.messages: list[tuple[str, str]] = []
        self.watchdogs: list[tuple[str, float, str]] = []

    def read(self, name: str) -> Any:
        return self.values.get(name, 0)

    def write(self, name: str, value: Any) -> None:
        self.values[name] = value

    def now(self) -> float:
        return self.t

    def commanded(self) -> tuple[np.ndarray, np.ndarray]:
        if self.plan is None:
            return self.q.copy(), np.zeros(6)
        q, v, _ = self.plan.evaluate(self.t)
        return q, v

    def joint_positions(self) -> np.ndarray:
        return self.commanded()[0]

    def joint_speeds(self) -> np.ndarray:
        return self.commanded()[1]

    def flange_pose(self) -> np.ndarray:
        return UR5.fk_pose(self.joint_positions())

    def follow(self, trajectory: Any) -> None:
        self.plan = trajectory

    def is_moving(self) -> bool:
        return self.plan is not None and self.t < self.plan.t_end

    def message(self, text: str, source: str) -> None:
        self.messages.append((text, source))

    def set_watchdog(self, name: str, min_frequency: float, action: str) -> None:
        self.watchdogs.append((name, min_frequency, action))

    def tick(self, interpreter: Interpreter, cycles: int = 1) -> None:
        for _ in range(cycles):
            interpreter.cycle()
            self.t += self.dt
            if self.plan is not None and self.t >= self.plan.t_end:
                self.q, self.plan = self.plan.target.copy(), None


def run(source: str, cycles: int = 10) -> tuple[Interpreter, PlanRobot]:
    robot = PlanRobot()
    interpreter = Interpreter(source, builtins_for(robot))
    robot.tick(interpreter, cycles)
    return interpreter, robot


def out(robot: PlanRobot, n: int) -> Any:
    return robot.values.get(f"output_int_register_{n}")


# ------------------------------------------------------------------------ language


def test_arithmetic_comparisons_and_precedence_match_a_python_model():
    rng = random.Random(3)
    ops = ["+", "-", "*"]
    for _ in range(200):
        a, b, c = (rng.randint(-50, 50) for _ in range(3))
        op1, op2 = rng.choice(ops), rng.choice(ops)
        cmp = rng.choice(["==", "!=", "<", ">", "<=", ">="])
        expr = f"{a} {op1} {b} {op2} {c}"
        source = f"x = {expr}\nok = ({expr}) {cmp} {b}\nwrite_output_integer_register(0, x)\n"
        interp, robot = run(source, 1)
        assert interp.error is None
        assert out(robot, 0) == eval(expr)
        assert interp.globals["ok"] == eval(f"({expr}) {cmp} {b}")


def test_functions_return_locals_globals_lists_poses_and_strings():
    source = """
def square(x):
  return x * x
end
def program():
  global total = 0
  local i = 0
  values = [1, 2.5, 3]
  while i < 3:
    total = total + square(values[i])
    i = i + 1
  end
  values[1] = -1
  pose = p[0.1, 0.2, 0.3, 0, 0, 0]
  global first = pose[0]
  global kept = values
  global words = str_cat("a", to_str(True))
  if total > 100:
    global branch = 1
  elif total > 10:
    global branch = 2
  else:
    global branch = 3
  end
  global logic = not False and (True or False) and (1 != 2)
end
program()
"""
    interp, _ = run(source, 1)
    assert interp.error is None and interp.finished
    g = interp.globals
    assert g["total"] == 1 + 6.25 + 9 and g["kept"] == [1, -1, 3]
    assert g["first"] == 0.1 and g["words"] == "aTrue" and g["branch"] == 2
    assert g["logic"] is True
    assert isinstance(run("x = p[1, 2, 3, 4, 5, 6]", 1)[0].globals["x"], Pose)


def test_arrays_are_assigned_by_value():
    interp, _ = run("a = [1, 2]\nb = a\nb[0] = 9\n", 1)
    assert interp.globals["a"] == [1, 2] and interp.globals["b"] == [9, 2]


def test_syntax_errors_name_the_line():
    with pytest.raises(ScriptSyntaxError, match="line 3"):
        Interpreter("x = 1\ny = 2\nif x ==\n", {})
    with pytest.raises(ScriptSyntaxError, match="missing 'end'"):
        Interpreter("def f():\n  x = 1\n", {})
    with pytest.raises(ScriptSyntaxError, match="line 2: unexpected character"):
        Interpreter("x = 1\ny = 2 ? 3\n", {})


@pytest.mark.parametrize(
    ("source", "line", "text"),
    [
        ("x = 1\nforce_mode(p[0,0,0,0,0,0], [1,0,0,0,0,0], [0,0,0,0,0,0], 2, [0,0,0,0,0,0])\n",
         2, "force_mode() is not supported"),
        ("x = 1\n\ny = z + 1\n", 3, "variable 'z' is not defined"),
        ("a = [1, 2]\nb = a[2]\n", 2, "out of range"),
        ("x = 1 / 0\n", 1, "division by zero"),
        ("write_output_integer_register(50, 1)\n", 1, "register index"),
        ("movej([0, 0, 0])\n", 1, "movej(): joint positions must be 6 numbers"),
        ("while True:\n  x = 1\nend\n", 2, "infinite loop"),
        ("movej([0, 0, 0, 0, 0, 0], foo=1)\n", 1, "movej(): got an unexpected keyword"),
    ],
)  # fmt: skip
def test_runtime_exceptions_stop_the_program_and_name_function_and_line(source, line, text):
    interp, _ = run(source, 2)
    assert interp.finished and interp.error is not None
    assert interp.error.line == line and text in str(interp.error), interp.error
    assert isinstance(interp.error, ScriptRuntimeError)


# ------------------------------------------------------------------------ threads


def test_threads_run_until_they_wait_and_interleave_by_cycle():
    source = """
def program():
  global log = []
  global a = 0
  global b = 0
  thread counter():
    while True:
      a = a + 1
      sync()
    end
  end
  thread burst():
    b = 5
    sleep(0.01)
    b = 6
  end
  t1 = run counter()
  t2 = run burst()
  join t2
  kill t1
  global after = a
  sleep(0.01)
  global later = a
end
program()
"""
    interp, robot = run(source, 30)
    assert interp.error is None and interp.finished
    g = interp.globals
    assert g["b"] == 6
    assert g["after"] == g["later"]  # killed: counts no more
    assert 4 <= g["after"] <= 7  # one count per 2 ms cycle while burst slept 10 ms


def test_a_thread_killing_itself_stops_at_once():
    source = "def p():\n  thread t():\n    global x = 1\n    kill me\n    x = 2\n  end\n"
    source += "  global me = run t()\n  sleep(0.01)\nend\np()\n"
    interp, _ = run(source, 10)
    assert interp.error is None and interp.globals["x"] == 1


# ------------------------------------------------------------------------ motion


def test_movej_runs_a_trapezoid_at_the_given_acceleration_and_speed():
    target = HOME + np.array([0.5, 0, 0, 0, 0, 0])
    source = f"movej({target.tolist()}, a=1.0, v=0.5)\nwrite_output_integer_register(0, 1)\n"
    robot = PlanRobot()
    interp = Interpreter(source, builtins_for(robot))
    speeds, done_at = [], None
    for k in range(3000):
        robot.tick(interp)
        speeds.append(robot.joint_speeds()[0])
        if out(robot, 0) == 1 and done_at is None:
            done_at = k * robot.dt
    assert interp.error is None
    # d = 0.5 rad, v^2/a = 0.25 < d: 0.5 s up, 0.5 s cruise, 0.5 s down
    assert done_at == pytest.approx(1.5, abs=3 * robot.dt)
    assert max(speeds) == pytest.approx(0.5, abs=1e-9)
    assert np.allclose(robot.q, target)


def test_speedj_ramps_and_stopj_brakes_at_their_accelerations():
    source = "speedj([0.2, 0, 0, 0, 0, 0], a=1.0, t=0.5)\nstopj(2.0)\n"
    robot = PlanRobot()
    interp = Interpreter(source, builtins_for(robot))
    speeds = []
    for _ in range(400):
        robot.tick(interp)
        speeds.append(robot.joint_speeds()[0])
    assert interp.error is None and interp.finished
    assert max(speeds) == pytest.approx(0.2, abs=1e-6)
    accel = np.diff(speeds) / robot.dt
    assert np.max(accel) == pytest.approx(1.0, rel=0.01)
    assert np.min(accel) == pytest.approx(-2.0, rel=0.01)
    assert speeds[-1] == 0.0


def test_movel_keeps_the_tool_on_a_straight_line():
    start = UR5.fk_pose(HOME)
    goal = start + np.array([0.05, -0.03, 0.02, 0, 0, 0])
    source = f"movel(p{goal.tolist()}, a=0.5, v=0.1)\n"
    robot = PlanRobot()
    interp = Interpreter(source, builtins_for(robot))
    points = []
    while not interp.finished:
        robot.tick(interp)
        points.append(robot.flange_pose()[:3])
    assert interp.error is None
    points = np.array(points)
    direction = (goal[:3] - start[:3]) / np.linalg.norm(goal[:3] - start[:3])
    off_line = points - start[:3] - np.outer((points - start[:3]) @ direction, direction)
    assert np.max(np.linalg.norm(off_line, axis=1)) < 1e-6
    assert np.allclose(points[-1], goal[:3], atol=1e-9)


def test_inverse_and_forward_kinematics_and_pose_trans_agree():
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = HOME + rng.uniform(-0.4, 0.4, 6)
        source = f"x = get_forward_kin({q.tolist()})\nq = get_inverse_kin(x, qnear={q.tolist()})\n"
        source += "y = pose_trans(x, pose_inv(x))\n"
        interp, _ = run(source, 1)
        assert interp.error is None
        assert np.allclose(interp.globals["q"], q, atol=1e-6)
        assert np.allclose(interp.globals["y"], 0, atol=1e-9)


# ------------------------------------------------------------------------ the shipped script


def test_the_shipped_program_takes_moves_and_its_watchdog_trips():
    robot = PlanRobot()
    interp = Interpreter(prog.script_text(), builtins_for(robot))
    beat = 0

    def cycles(n: int, heartbeat: bool = True) -> None:
        nonlocal beat
        for _ in range(n):
            if heartbeat:
                beat += 1
                robot.values[prog.HEARTBEAT] = beat
            robot.tick(interp)

    cycles(5)
    assert robot.values[prog.OUT_STATUS] == prog.Status.IDLE
    target = HOME + 0.1
    robot.values.update({n: float(v) for n, v in zip(prog.TARGET, target, strict=True)})
    robot.values.update({prog.DURATION: 0.2, prog.CMD_KIND: prog.Command.MOVE_JOINTS})
    robot.values[prog.CMD_SEQ] = 1
    cycles(3)
    assert robot.values[prog.OUT_ACK] == 1
    assert robot.values[prog.OUT_STATUS] == prog.Status.MOVING
    cycles(110)
    assert robot.values[prog.OUT_DONE] == 1 and robot.values[prog.OUT_STATUS] == prog.Status.IDLE
    assert np.allclose(robot.q, target)
    cycles(200, heartbeat=False)  # 0.4 s without a heartbeat
    assert robot.values[prog.OUT_STATUS] == prog.Status.WATCHDOG_STOPPED
    cycles(3)
    assert robot.values[prog.OUT_STATUS] == prog.Status.IDLE
    assert interp.error is None and not interp.finished


def test_a_move_rejected_as_the_watchdog_clears_stays_rejected():
    """A command that arrives in the cycle the heartbeat resumes is refused (the watchdog was
    still tripped); clearing the watchdog must not overwrite that "rejected" with "idle", or
    the client would take the ack for an accepted move and wait for it forever."""
    robot = PlanRobot()
    interp = Interpreter(prog.script_text(), builtins_for(robot))
    robot.values[prog.HEARTBEAT] = 1
    for _ in range(200):  # 0.4 s without a change of heartbeat: tripped
        robot.tick(interp)
    assert robot.values[prog.OUT_STATUS] == prog.Status.WATCHDOG_STOPPED
    robot.values.update({n: float(v) for n, v in zip(prog.TARGET, HOME + 0.1, strict=True)})
    robot.values.update({prog.DURATION: 0.2, prog.CMD_KIND: prog.Command.MOVE_JOINTS,
                         prog.CMD_SEQ: 1, prog.HEARTBEAT: 2})  # one cycle: command and beat
    for _ in range(3):
        robot.tick(interp)
    assert robot.values[prog.OUT_ACK] == 1
    assert robot.values[prog.OUT_STATUS] == prog.Status.REJECTED
    assert robot.values[prog.OUT_DONE] != 1


def test_a_move_interrupted_by_a_pause_goes_on_to_its_target_on_play():
    target = HOME + np.array([0.4, 0, 0, 0, 0, 0])
    robot = PlanRobot()
    interp = Interpreter(f"movej({target.tolist()}, a=2.0, v=1.0)\n", builtins_for(robot))
    robot.tick(interp, 200)  # part of the way
    q, _ = robot.commanded()
    robot.plan, robot.q = None, q  # a safety stop halted the arm where it was
    robot.t += 1.0  # the program paused a while
    robot.resumes += 1  # ... and plays again
    robot.tick(interp, 1000)
    assert interp.error is None and interp.finished
    assert np.allclose(robot.q, target)


def test_tcp_payload_messages_and_steadiness():
    source = """
set_tcp(p[0, 0, 0.1, 0, 0, 0])
global tool = get_actual_tcp_pose()
global flange = get_actual_tool_flange_pose()
set_payload(1.5, [0, 0, 0.05])
global mass = get_target_payload()
global cog = get_target_payload_cog()
global steady = is_steady()
textmsg("mass ", mass)
popup("check the gripper", title="Operator")
"""
    interp, robot = run(source, 1)
    assert interp.error is None
    g = interp.globals
    offset = UR5.fk(HOME)[:3, :3] @ np.array([0, 0, 0.1])
    assert np.allclose(np.array(g["tool"][:3]) - g["flange"][:3], offset, atol=1e-12)
    assert (g["mass"], g["cog"], g["steady"]) == (1.5, [0, 0, 0.05], True)
    assert robot.messages == [("mass 1.5", "textmsg"), ("Operator: check the gripper", "popup")]
    interp, _ = run("set_payload(-1)\n", 1)
    assert interp.error is not None and "mass must be" in str(interp.error)


def test_functions_that_wait_through_other_functions_wait():
    source = """
def pause_one():
  sync()
  return 1
end
def twice():
  return pause_one() + pause_one()
end
def plain(x):
  return x + 1
end
global n = plain(twice())
"""
    robot = PlanRobot()
    interp = Interpreter(source, builtins_for(robot))
    robot.tick(interp, 2)
    assert not interp.finished  # two syncs: still waiting after two cycles
    robot.tick(interp, 1)
    assert interp.finished and interp.error is None and interp.globals["n"] == 3
