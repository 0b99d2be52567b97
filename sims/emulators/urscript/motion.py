"""Joint trajectories with the controller's acceleration/velocity semantics.

``movej(q, a, v)`` is a trapezoid in joint space: the joint with the longest way runs at
``a`` and ``v``, the others are scaled so that every joint starts and ends together.
``speedj`` ramps to a joint speed at ``a``; ``stopj(a)`` ramps to standstill. All of them
are :class:`AccelerationProfile`: constant-acceleration pieces from a start state.
``movel`` is a straight tool line (:class:`ToolLine`, the joints solved as the arm goes);
``servoj`` a joint line (:class:`SampledPath`). Each trajectory offers ``evaluate(t) ->
(q, qd, qdd)``, ``t_end`` and ``target``, what
:meth:`~errloop.sims.arm.mujoco_ur5.MujocoUR5Backend.follow` needs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from errloop.core.robot.ur5_kinematics import DHParameters, pose_to_matrix

__all__ = ["AccelerationProfile", "SampledPath", "ToolLine", "speed_profile", "stop_profile",
           "trapezoid"]  # fmt: skip


class AccelerationProfile:
    """From ``(q0, v0)`` at ``t0``: pieces of ``(duration, acceleration vector)``."""

    def __init__(
        self,
        t0: float,
        q0: np.ndarray,
        v0: np.ndarray,
        pieces: Sequence[tuple[float, np.ndarray]],
    ) -> None:
        self.t0 = float(t0)
        self._starts: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        q, v, t = np.asarray(q0, float).copy(), np.asarray(v0, float).copy(), self.t0
        for duration, acc in pieces:
            if duration <= 0:
                continue
            acc = np.asarray(acc, float)
            self._starts.append((t, q.copy(), v.copy(), acc))
            q = q + v * duration + 0.5 * acc * duration**2
            v = v + acc * duration
            t += duration
        self.t_end = t
        self.target = q
        self.final_velocity = v

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zero = np.zeros_like(self.target)
        if t >= self.t_end or not self._starts:
            return self.target.copy(), self.final_velocity.copy(), zero
        start = self._starts[0]
        for piece in self._starts:
            if piece[0] > t:
                break
            start = piece
        t_start, q, v, acc = start
        tau = max(t - t_start, 0.0)
        return q + v * tau + 0.5 * acc * tau**2, v + acc * tau, acc.copy()


def _trapezoid_times(distance: float, a: float, v: float) -> tuple[float, float]:
    """(accelerating time, cruising time) of a rest-to-rest trapezoid."""
    if distance * a >= v * v:
        return v / a, (distance - v * v / a) / v
    return float(np.sqrt(distance / a)), 0.0


def trapezoid(
    t0: float, q0: np.ndarray, q1: np.ndarray, a: float, v: float, duration: float = 0.0
) -> AccelerationProfile:
    """A synchronised joint trapezoid; ``duration > 0`` overrides ``a`` and ``v``."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    delta = q1 - q0
    span = float(np.max(np.abs(delta)))
    zero = np.zeros_like(q0)
    if span == 0.0:
        return AccelerationProfile(t0, q0, zero, [])
    if duration > 0:  # a quarter of the time accelerating, a quarter braking
        ramp = duration / 4
        v = span / (duration - ramp)
        a = v / ramp
    if a <= 0 or v <= 0:
        raise ValueError(f"acceleration and speed must be > 0 (a={a:g}, v={v:g})")
    ramp, cruise = _trapezoid_times(span, a, v)
    acc = delta / span * a
    return AccelerationProfile(t0, q0, zero, [(ramp, acc), (cruise, zero), (ramp, -acc)])


def speed_profile(
    t0: float, q0: np.ndarray, v0: np.ndarray, qd: np.ndarray, a: float, hold: float
) -> AccelerationProfile:
    """Ramp from ``v0`` to ``qd`` at ``a`` (largest joint change), hold, then ramp to rest."""
    if a <= 0:
        raise ValueError(f"acceleration must be > 0, got {a:g}")
    v0, qd = np.asarray(v0, float), np.asarray(qd, float)
    change = float(np.max(np.abs(qd - v0)))
    ramp_up = change / a
    up = (qd - v0) / ramp_up if ramp_up > 0 else np.zeros_like(qd)
    top = float(np.max(np.abs(qd)))
    ramp_down = top / a
    down = -qd / ramp_down if ramp_down > 0 else np.zeros_like(qd)
    return AccelerationProfile(
        t0, q0, v0, [(ramp_up, up), (max(hold - ramp_up, 0.0), np.zeros_like(qd)),
                     (ramp_down, down)]
    )  # fmt: skip


def stop_profile(t0: float, q0: np.ndarray, v0: np.ndarray, a: float) -> AccelerationProfile:
    """Decelerate every joint to rest together, the fastest at ``a``."""
    if a <= 0:
        raise ValueError(f"deceleration must be > 0, got {a:g}")
    v0 = np.asarray(v0, float)
    top = float(np.max(np.abs(v0)))
    if top == 0.0:
        return AccelerationProfile(t0, q0, v0, [])
    ramp = top / a
    return AccelerationProfile(t0, q0, v0, [(ramp, -v0 / ramp)])


class SampledPath:
    """Joint positions at every control tick, linear in between (a solved tool path)."""

    def __init__(self, t0: float, dt: float, q: np.ndarray) -> None:
        self.t0, self.dt = float(t0), float(dt)
        self.q = np.asarray(q, float)
        self.t_end = self.t0 + self.dt * (len(self.q) - 1)
        self.target = self.q[-1].copy()

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zero = np.zeros_like(self.target)
        if t >= self.t_end or len(self.q) < 2:
            return self.target.copy(), zero, zero.copy()
        x = max(t - self.t0, 0.0) / self.dt
        i = min(int(x), len(self.q) - 2)
        frac = x - i
        v = (self.q[i + 1] - self.q[i]) / self.dt
        return self.q[i] + frac * (self.q[i + 1] - self.q[i]), v, zero


class ToolLine:
    """``movel``: the tool on a straight line (slerped orientation), a trapezoid along it.

    ``a``/``v`` are m/s^2 and m/s along the line (rad/s^2, rad/s for a pure rotation). The
    joints are solved where they are asked for, by Newton steps from the last solution, as a
    controller does each cycle; poses are of the flange (the caller removes the TCP offset).
    """

    def __init__(
        self,
        t0: float,
        q0: np.ndarray,
        pose0: np.ndarray,
        pose1: np.ndarray,
        a: float,
        v: float,
        duration: float,
        kinematics: DHParameters,
    ) -> None:
        self.kinematics = kinematics
        self.p0, self.p1 = np.asarray(pose0[:3], float), np.asarray(pose1[:3], float)
        r0, r1 = Rotation.from_rotvec(pose0[3:]), Rotation.from_rotvec(pose1[3:])
        self.r0 = r0
        self.turn = (r1 * r0.inv()).as_rotvec()  # base-frame rotation from start to end
        length = float(np.linalg.norm(self.p1 - self.p0)) or float(np.linalg.norm(self.turn))
        self.length = length
        self.profile = trapezoid(t0, np.zeros(1), np.array([max(length, 1e-12)]), a, v, duration)
        self.t_end = self.profile.t_end if length > 0 else t0
        goal = kinematics.ik_closest(pose_to_matrix(np.asarray(pose1, float)), q0)
        if goal is None:
            raise ValueError(f"no joint solution for the pose {np.round(pose1, 4).tolist()}")
        self.target = goal
        self._last = (t0, np.asarray(q0, float).copy())

    def _pose(self, fraction: float) -> tuple[np.ndarray, np.ndarray]:
        position = self.p0 + fraction * (self.p1 - self.p0)
        rotation = Rotation.from_rotvec(fraction * self.turn) * self.r0
        return position, rotation.as_matrix()

    def _solve(self, fraction: float, q: np.ndarray) -> np.ndarray:
        position, rot = self._pose(fraction)
        for _ in range(3):
            frames = self.kinematics.frames(q)
            end = frames[-1]
            error = np.concatenate(
                [position - end[:3, 3], Rotation.from_matrix(rot @ end[:3, :3].T).as_rotvec()]
            )
            if np.max(np.abs(error)) < 1e-9:
                break
            q = q + np.linalg.solve(self.kinematics.jacobian(q), error)
        return q

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zero = np.zeros_like(self.target)
        if t >= self.t_end or self.length == 0:
            return self.target.copy(), zero, zero.copy()
        s, sd, _ = (x[0] for x in self.profile.evaluate(t))
        fraction = s / self.length
        t_last, q_last = self._last
        q = q_last if t == t_last else self._solve(fraction, q_last)
        self._last = (t, q)
        rate = sd / self.length
        twist = np.concatenate([(self.p1 - self.p0) * rate, self.turn * rate])
        return q.copy(), np.linalg.solve(self.kinematics.jacobian(q), twist), zero
