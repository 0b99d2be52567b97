"""The MuJoCo UR5 backend: moves, limits, protective stop and re-arm, simulated faults."""

import numpy as np
import pytest

from errloop.core.robot.task_space import TaskSpace
from errloop.core.robot.ur5_kinematics import pose_to_matrix
from errloop.devices.base import SafetyState
from errloop.sims.arm.mujoco_ur5 import BackendError, BackendSafetyError, MujocoUR5Backend


def run_until_settled(backend, limit=5.0):
    while backend.is_moving():
        assert backend.now() < limit, "arm did not settle"
        backend.advance(backend.control_dt)


def test_move_reaches_the_cell_and_records_ground_truth():
    backend = MujocoUR5Backend()
    space = backend.space
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((0, 0)), atol=1e-6)
    backend.advance(0.504)  # idle: time passes, nothing moves
    assert backend.now() == pytest.approx(0.504) and not backend.is_moving()
    backend.move_joints(space.joints_for_cell((1, 0)), 1.0)
    assert backend.motion_starts == [pytest.approx(0.504)]
    lag = []
    while backend.is_moving():
        backend.advance(0.008)
        commanded = space.kinematics.fk(backend._commanded()[0])[:3, 3]
        lag.append(np.linalg.norm(backend.tool_pose()[:3] - commanded))
    assert max(lag) < 2e-3  # the servo follows the plan within 2 mm
    assert backend.arrivals[-1] == pytest.approx(1.504, abs=0.1)
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((1, 0)), atol=3e-4)
    R = pose_to_matrix(backend.tool_pose())[:3, :3]
    assert np.allclose(R, pose_to_matrix(space.pose(np.zeros(3)))[:3, :3], atol=1e-3)


def test_limits_are_enforced():
    backend = MujocoUR5Backend()
    q = backend.joint_positions()
    with pytest.raises(BackendError, match="speed limit"):
        backend.move_joints(q + np.array([2.0, 0, 0, 0, 0, 0]), 0.5)
    with pytest.raises(BackendError, match="outside the limits"):
        backend.move_joints(q + np.array([0, 0, 4.0, 0, 0, 0]), 10.0)
    with pytest.raises(BackendError, match="6 finite"):
        backend.move_joints(np.full(6, np.nan), 1.0)
    assert backend.motion_starts == []


def test_stop_decelerates_smoothly():
    backend = MujocoUR5Backend()
    backend.move_joints(backend.space.joints_for_cell((3, 0)), 2.0)
    backend.advance(0.8)
    moving_speed = np.max(np.abs(backend.joint_velocities()))
    assert moving_speed > 0.05
    backend.stop()
    run_until_settled(backend)
    assert backend.now() < 1.2
    pose = backend.tool_pose()[:3]
    assert not np.allclose(pose, backend.space.cell_position((3, 0)), atol=0.01)


def test_protective_stop_needs_rearm():
    backend = MujocoUR5Backend()
    backend.move_joints(backend.space.joints_for_cell((1, 0)), 1.0)
    backend.advance(0.4)
    backend.protective_stop("collision detected")
    assert backend.safety_state() is SafetyState.PROTECTIVE_STOP
    run_until_settled(backend)
    with pytest.raises(BackendSafetyError, match="collision detected.*rearm"):
        backend.move_joints(backend.space.joints_for_cell((0, 0)), 1.0)
    backend.rearm()
    assert backend.safety_state() is SafetyState.NORMAL
    backend.move_joints(backend.space.joints_for_cell((0, 0)), 1.0)
    run_until_settled(backend)
    assert np.allclose(backend.tool_pose()[:3], backend.space.cell_position((0, 0)), atol=3e-4)


def test_lagging_joint_arrives_late():
    normal, lagging = MujocoUR5Backend(), MujocoUR5Backend()
    lagging.lag_joint(0, 0.01)
    for b in (normal, lagging):
        b.move_joints(b.space.joints_for_cell((3, 0)), 1.0)
        run_until_settled(b)
    assert lagging.arrivals[-1] > normal.arrivals[-1] + 0.05


def test_lost_feedback_freezes_readings():
    backend = MujocoUR5Backend()
    before = backend.tool_pose()
    backend.feedback_lost = True
    backend.move_joints(backend.space.joints_for_cell((1, 0)), 1.0)
    backend.advance(0.5)
    assert np.array_equal(backend.tool_pose(), before)
    backend.feedback_lost = False
    assert not np.array_equal(backend.tool_pose(), before)


def test_custom_task_space_and_drawn_cells():
    space = TaskSpace(spacing=0.04)
    backend = MujocoUR5Backend(space, cells=[(0, 0), (1, 0)])
    assert backend.model.geom("cell_1_0").id >= 0
    assert np.allclose(backend.model.geom("cell_1_0").pos[:2],
                       space.cell_position((1, 0))[:2])


def test_kinematic_mode_follows_the_plan_exactly():
    backend = MujocoUR5Backend(physics=False)
    space = backend.space
    q1 = space.joints_for_cell((2, 0))
    backend.advance(0.1)
    backend.move_joints(q1, 1.0)
    backend.advance(0.5)
    planned = backend._commanded()[0]
    assert np.allclose(backend.joint_positions(), planned)
    assert np.allclose(backend.tool_pose()[:3], space.kinematics.fk(planned)[:3, 3], atol=1e-12)
    assert backend.is_moving()
    backend.advance(0.6)
    assert not backend.is_moving()
    # 0.1 s is 12.5 ticks of 8 ms: the move starts when told, not at the last whole tick
    assert backend.motion_starts == [pytest.approx(0.1)]
    assert backend.arrivals == [pytest.approx(1.104)]  # the first tick at or after 1.1 s
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((2, 0)), atol=1e-9)
    backend.lag_joint(0, 0.5)  # a servo fault needs the dynamics
    assert backend.physics


def test_kinematic_mode_reads_the_plan_of_every_tick_through_replans_and_rest():
    """The plan is evaluated ahead for all its ticks; the readings are those of each tick
    (to the bit), a move replanned midway or stopped follows its new plan, and at rest the
    arm reads the same until it moves again."""
    from scipy.spatial.transform import Rotation

    backend = MujocoUR5Backend(physics=False)
    space = backend.space
    commands = {10: ("move", (2, 0), 1.0), 60: ("move", (0, 1), 0.8), 120: ("stop",),
                200: ("move", (1, 1), 0.5)}
    at_rest = None
    for tick in range(320):
        command = commands.get(tick)
        if command and command[0] == "move":
            backend.move_joints(space.joints_for_cell(command[1]), command[2])
        elif command:
            backend.stop()
        plan = backend._trajectory
        backend.advance(backend.control_dt)
        q, v = backend.joint_positions(), backend.joint_velocities()
        if plan is not None:
            q_plan, v_plan, _ = plan.evaluate(backend.now())
            assert np.array_equal(q, q_plan) and np.array_equal(v, v_plan), tick
        pose = backend.tool_pose()
        fk = space.kinematics.fk(q)
        assert np.allclose(pose[:3], fk[:3, 3], atol=1e-12)
        assert np.allclose(Rotation.from_rotvec(pose[3:]).as_matrix(), fk[:3, :3], atol=1e-9)
        if backend.is_moving():
            at_rest = None
        elif at_rest is None:
            at_rest = (q, pose)
        else:
            assert np.array_equal(at_rest[0], q) and np.array_equal(at_rest[1], pose)
    assert len(backend.arrivals) == 2 and not backend.is_moving()  # the stop, the last move
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((1, 1)), atol=1e-9)
