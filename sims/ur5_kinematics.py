"""UR5 forward and inverse kinematics from UR's published Denavit-Hartenberg parameters.

The simulated controller needs them where the real controller uses its own kinematics:
``get_inverse_kin`` in the URScript program (moves to a tool pose) and ``actual_TCP_pose``
for backends that only know joint angles. Poses are ``(x, y, z, rx, ry, rz)``, base frame,
axis-angle rotation vector, as RTDE reports them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["HOME_Q", "IKError", "forward", "inverse"]

_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

#: A comfortable start: tool 0.49 m in front of the base, pointing down.
HOME_Q = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])


class IKError(ValueError):
    """The pose is out of reach (no joint solution near the current configuration)."""


def _transform(q: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(_ALPHA[i]), np.sin(_ALPHA[i])
        t = t @ np.array(
            [
                [ct, -st * ca, st * sa, _A[i] * ct],
                [st, ct * ca, -ct * sa, _A[i] * st],
                [0.0, sa, ca, _D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return t


def forward(q: np.ndarray) -> np.ndarray:
    """Tool pose of joint angles ``q``."""
    t = _transform(np.asarray(q, dtype=float))
    return np.concatenate([t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_rotvec()])


def _error(q: np.ndarray, target: np.ndarray, target_rot: Rotation) -> np.ndarray:
    t = _transform(q)
    rot_err = (target_rot * Rotation.from_matrix(t[:3, :3]).inv()).as_rotvec()
    return np.concatenate([target[:3] - t[:3, 3], rot_err])


def inverse(pose: np.ndarray, q_near: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Joint angles reaching ``pose``, found by damped least squares from ``q_near``."""
    target = np.asarray(pose, dtype=float)
    target_rot = Rotation.from_rotvec(target[3:])
    q = np.asarray(q_near, dtype=float).copy()
    eps, damping = 1e-6, 1e-3
    for _ in range(200):
        err = _error(q, target, target_rot)
        if np.linalg.norm(err) < tol:
            return q
        jac = np.empty((6, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = eps
            jac[:, j] = (err - _error(q + dq, target, target_rot)) / eps
        step = np.linalg.solve(jac.T @ jac + damping * np.eye(6), jac.T @ err)
        q = q + np.clip(step, -0.3, 0.3)
    raise IKError(f"no joint solution for pose {np.round(target, 4).tolist()} near the arm")
