"""UR5 kinematics from the published DH parameters: forward, analytic inverse, singularities.

The arm is described by standard (distal) Denavit-Hartenberg parameters as Universal Robots
publishes them; joint angles are the controller's own (zero = arm stretched out along the
base's -x axis), so the same numbers go to a real UR, to the MuJoCo model and to the
kinematics. The inverse is the closed form for the UR wrist (three parallel middle axes):
up to eight solutions, each checked against the forward kinematics. A solution is picked
as the one closest to a seed configuration, so consecutive cells keep the same arm posture.

Poses are ``(x, y, z, rx, ry, rz)``: metres and an axis-angle rotation vector, base frame,
as in URScript.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "UR5",
    "UR5E",
    "DHParameters",
    "Singularity",
    "matrix_to_pose",
    "pose_to_matrix",
]


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(x, y, z, rx, ry, rz) -> 4x4 homogeneous transform."""
    pose = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(pose[3:6]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform -> (x, y, z, rx, ry, rz)."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


@dataclass(frozen=True)
class Singularity:
    """How close a configuration is to each of the UR's three singularities (1 = far)."""

    wrist: float  # |sin q5|: wrist axes 4 and 6 aligned
    elbow: float  # |sin q3|: arm fully stretched or folded
    shoulder: float  # metres from the wrist to the base axis, in the arm's plane

    def problems(self, min_wrist: float, min_elbow: float, min_shoulder: float) -> list[str]:
        out = []
        if self.wrist < min_wrist:
            out.append(f"wrist singularity (|sin q5| = {self.wrist:.3f} < {min_wrist})")
        if self.elbow < min_elbow:
            out.append(f"elbow singularity (|sin q3| = {self.elbow:.3f} < {min_elbow})")
        if self.shoulder < min_shoulder:
            out.append(
                f"shoulder singularity (wrist {self.shoulder:.3f} m from the base axis "
                f"< {min_shoulder} m)"
            )
        return out


@dataclass(frozen=True)
class DHParameters:
    """Standard DH table of a six-axis UR arm, plus its joint limits."""

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]
    #: Position limits per joint (rad); the UR's elbow is limited to +-180 deg by its cabling.
    lower: tuple[float, ...] = (-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi)
    upper: tuple[float, ...] = (2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi)
    #: The controller's hard maximum joint speed (180 deg/s on the CB-series UR5).
    max_speed: float = np.pi

    def link_transform(self, i: int, theta: float) -> np.ndarray:
        """Transform of DH frame ``i+1`` in frame ``i`` for joint angle ``theta``."""
        ct, st = np.cos(theta), np.sin(theta)
        ca, sa = np.cos(self.alpha[i]), np.sin(self.alpha[i])
        return np.array(
            [
                [ct, -st * ca, st * sa, self.a[i] * ct],
                [st, ct * ca, -ct * sa, self.a[i] * st],
                [0.0, sa, ca, self.d[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )

    def frames(self, q: np.ndarray) -> list[np.ndarray]:
        """Base-frame transforms of DH frames 0..6."""
        T = np.eye(4)
        out = [T]
        for i in range(6):
            T = T @ self.link_transform(i, float(q[i]))
            out.append(T)
        return out

    def fk(self, q: np.ndarray) -> np.ndarray:
        """4x4 transform of the tool flange for joint angles ``q``."""
        return self.frames(q)[-1]

    def fk_pose(self, q: np.ndarray) -> np.ndarray:
        return matrix_to_pose(self.fk(q))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric 6x6 Jacobian (linear rows first) of the flange, base frame."""
        frames = self.frames(q)
        p_end = frames[-1][:3, 3]
        J = np.zeros((6, 6))
        for i in range(6):
            z, p = frames[i][:3, 2], frames[i][:3, 3]
            J[:3, i] = np.cross(z, p_end - p)
            J[3:, i] = z
        return J

    def singularity(self, q: np.ndarray) -> Singularity:
        # frame 5's origin leaves the base axis sideways by d4 at any q1; what is left
        # in the arm's plane is the shoulder's lever (zero: q1 is undetermined)
        p05 = self.frames(q)[5][:3, 3]
        r2 = float(p05[0] ** 2 + p05[1] ** 2) - self.d[3] ** 2
        return Singularity(
            wrist=abs(float(np.sin(q[4]))),
            elbow=abs(float(np.sin(q[2]))),
            shoulder=float(np.sqrt(max(r2, 0.0))),
        )

    def within_limits(self, q: np.ndarray) -> bool:
        return bool(np.all(q >= np.array(self.lower)) and np.all(q <= np.array(self.upper)))

    def ik(self, T: np.ndarray, tol: float = 1e-7) -> np.ndarray:
        """All joint solutions (n, 6) in [-pi, pi] reaching the flange transform ``T``.

        Empty when the pose is out of reach. Near the wrist singularity q6 is set to 0.
        """
        d4, d6 = self.d[3], self.d[5]
        a2, a3 = self.a[1], self.a[2]
        T = np.asarray(T, dtype=float)
        p05 = T @ np.array([0.0, 0.0, -d6, 1.0])
        r = float(np.hypot(p05[0], p05[1]))
        if r < abs(d4):
            return np.zeros((0, 6))
        psi = np.arctan2(p05[1], p05[0])
        phi = np.arccos(np.clip(d4 / r, -1.0, 1.0))
        T60 = np.linalg.inv(T)
        X, Y = T60[:3, 0], T60[:3, 1]
        solutions = []
        for t1 in (psi + phi + np.pi / 2, psi - phi + np.pi / 2):
            s1, c1 = np.sin(t1), np.cos(t1)
            c5 = (T[0, 3] * s1 - T[1, 3] * c1 - d4) / d6
            if abs(c5) > 1.0 + 1e-9:
                continue
            a5 = np.arccos(np.clip(c5, -1.0, 1.0))
            for t5 in (a5, -a5):
                s5 = np.sin(t5)
                if abs(s5) < 1e-9:
                    t6 = 0.0
                else:
                    t6 = np.arctan2((-X[1] * s1 + Y[1] * c1) / s5, (X[0] * s1 - Y[0] * c1) / s5)
                T14 = (
                    np.linalg.inv(self.link_transform(0, t1))
                    @ T
                    @ np.linalg.inv(self.link_transform(4, t5) @ self.link_transform(5, t6))
                )
                p13 = (T14 @ np.array([0.0, -d4, 0.0, 1.0]))[:3]
                n = float(np.linalg.norm(p13))
                c3 = (n * n - a2 * a2 - a3 * a3) / (2 * a2 * a3)
                if abs(c3) > 1.0 + 1e-9:
                    continue
                a3_ = np.arccos(np.clip(c3, -1.0, 1.0))
                for t3 in (a3_, -a3_):
                    t2 = -np.arctan2(p13[1], -p13[0]) + np.arcsin(
                        np.clip(a3 * np.sin(t3) / n, -1.0, 1.0)
                    )
                    T34 = np.linalg.inv(
                        self.link_transform(1, t2) @ self.link_transform(2, t3)
                    ) @ T14
                    t4 = np.arctan2(T34[1, 0], T34[0, 0])
                    q = np.array([t1, t2, t3, t4, t5, t6])
                    q = (q + np.pi) % (2 * np.pi) - np.pi
                    if np.max(np.abs(self.fk(q) - T)) < tol * 10 + 1e-6:
                        solutions.append(q)
        if not solutions:
            return np.zeros((0, 6))
        return np.unique(np.round(np.array(solutions), 9), axis=0)

    def ik_closest(self, T: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        """The solution nearest to ``seed`` (each joint unwrapped by 2 pi towards it), or None."""
        seed = np.asarray(seed, dtype=float)
        best, best_cost = None, np.inf
        lower, upper = np.array(self.lower), np.array(self.upper)
        for q in self.ik(T):
            q = q + 2 * np.pi * np.round((seed - q) / (2 * np.pi))
            q = np.where(q > upper, q - 2 * np.pi, q)
            q = np.where(q < lower, q + 2 * np.pi, q)
            if not self.within_limits(q):
                continue
            cost = float(np.sum((q - seed) ** 2))
            if cost < best_cost:
                best, best_cost = q, cost
        return best


#: CB-series UR5 (Universal Robots' published DH table).
UR5 = DHParameters(
    name="ur5",
    d=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
    a=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
    alpha=(np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0),
)

#: e-Series UR5e (for the MuJoCo Menagerie model).
UR5E = DHParameters(
    name="ur5e",
    d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    alpha=(np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0),
)
