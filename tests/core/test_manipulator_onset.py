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


@pytest.mark.parametrize("seed", range(8))
def test_closed_form_filter_is_filterpys_kalman_filter(seed):
    """The onset filter computes filterpy's KalmanFilter with the same model, to rounding:
    random noise settings, tracks and sample intervals (steady, jittered and irregular)."""
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    from errloop.core.robot.onset import ConstantVelocityFilter

    rng = np.random.default_rng(seed)
    noise, acceleration = 10 ** rng.uniform(-6, -3), 10 ** rng.uniform(-1, 1)
    reference = KalmanFilter(dim_x=6, dim_z=3)
    reference.H = np.zeros((3, 6))
    reference.H[0, 0] = reference.H[1, 2] = reference.H[2, 4] = 1.0
    reference.R *= noise**2
    fast = ConstantVelocityFilter(noise, acceleration)
    z, v = rng.normal(0.0, 0.3, 3), rng.normal(0.0, 0.2, 3)
    reference.x = np.array([[z[0]], [0.0], [z[1]], [0.0], [z[2]], [0.0]])
    reference.P = np.diag([noise**2 + 1e-12, 1e-6] * 3)
    fast.start(tuple(z))
    for _ in range(400):
        dt = float(rng.choice([0.008, 0.008 + 1e-12, 0.008 - 1e-12, rng.uniform(1e-3, 0.1)]))
        z = z + v * dt + rng.normal(0.0, noise, 3)
        v = v + rng.normal(0.0, 0.05, 3) * (rng.random() < 0.3)
        reference.F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
        reference.Q = Q_discrete_white_noise(2, dt, acceleration**2, block_size=3)
        reference.predict()
        reference.update(z.reshape(3, 1))
        fast.step(dt, z.tolist())
        x = reference.x[:, 0]
        np.testing.assert_allclose(fast.position, x[[0, 2, 4]], rtol=1e-12, atol=0)
        scale = max(float(np.abs(x[[1, 3, 5]]).max()), 1e-9)
        np.testing.assert_allclose(fast.velocity, x[[1, 3, 5]], rtol=0, atol=1e-9 * scale)
        a, b, c = fast.covariance
        block = np.array([[a, b], [b, c]])
        for axis in range(3):  # three equal blocks, nothing between the axes
            i = 2 * axis
            np.testing.assert_allclose(reference.P[i:i + 2, i:i + 2], block, rtol=1e-9)
        assert np.count_nonzero(reference.P) == 12
        assert fast.speed == pytest.approx(float(np.linalg.norm(x[[1, 3, 5]])), rel=1e-9)
