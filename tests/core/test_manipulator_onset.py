"""Kalman movement-onset detection against the MuJoCo simulator's ground truth."""

import numpy as np
import pytest

from errloop.core.learning.grids import diamond_grid
from errloop.core.robot.onset import OnsetDetector
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend


def run_moves(n, noise, known_duration, seed=0):
    backend = MujocoUR5Backend(tool_noise_m=noise, seed=seed)
    detector = OnsetDetector(noise_m=max(noise, 1e-6))
    grid, rng, cell = diamond_grid(3), np.random.default_rng(seed), (0, 0)
    errors, speeds = [], []

    def sample():
        backend.advance(backend.control_dt)
        return detector.update(backend.now(), backend.tool_pose()[:3])

    for _ in range(n):
        for _ in range(int(rng.integers(5, 12))):
            assert sample() is None  # at rest: nothing to report
        detector.arm(backend.now(), 1.0 if known_duration else None)
        for _ in range(int(rng.integers(0, 6))):  # the robot side's latency
            assert sample() is None
        options = grid.neighbours(cell)
        cell = options[int(rng.integers(len(options)))]
        backend.move_joints(backend.space.joints_for_cell(cell), 1.0)
        found = []
        while backend.is_moving():
            if (t := sample()) is not None:
                found.append(t)
            if backend.now() - backend.motion_starts[-1] == pytest.approx(0.5, abs=0.004):
                true_v = backend.kinematics.jacobian(backend.joint_positions())[:3] @ \
                    backend.joint_velocities()
                speeds.append((np.linalg.norm(detector.velocity), np.linalg.norm(true_v)))
        assert len(found) == 1  # exactly one onset per move
        errors.append(found[0] - backend.motion_starts[-1])
    return np.array(errors), np.array(speeds)


@pytest.mark.parametrize("known_duration", [True, False])
def test_onset_within_10_ms_of_the_simulator(known_duration):
    errors, speeds = run_moves(25, 1e-5, known_duration)
    assert np.max(np.abs(errors)) < 0.010, errors
    # the filter's velocity is the arm's (mid-move, at peak speed)
    assert np.allclose(speeds[:, 0], speeds[:, 1], rtol=0.1)


def test_no_onset_without_arming_and_at_rest():
    detector = OnsetDetector(noise_m=1e-5)
    rng = np.random.default_rng(1)
    for i in range(500):
        assert detector.update(i * 0.008, rng.normal(0, 1e-5, 3)) is None
    detector.arm(4.0)
    for i in range(500, 1000):
        assert detector.update(i * 0.008, rng.normal(0, 1e-5, 3)) is None
