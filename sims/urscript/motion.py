"""Joint trajectories with the controller's acceleration/velocity semantics.

``movej(q, a, v)`` is a trapezoid in joint space: the joint with the longest way runs at
``a`` and ``v``, the others are scaled so that every joint starts and ends together.
``speedj`` ramps to a joint speed at ``a``; ``stopj(a)`` ramps to standstill. All of them
are :class:`AccelerationProfile`: constant-acceleration pieces from a start state.
``movel`` is a straight tool line (:class:`SampledPath`, the joints solved at every
control tick). Each trajectory offers ``evaluate(t) -> (q, qd, qdd)``, ``t_end`` and
``target``, what :meth:`~errloop.sims.mujoco_ur5.MujocoUR5Backend.follow` needs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = ["AccelerationProfile", "SampledPath", "movel_path", "speed_profile", "stop_profile",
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


def movel_path(
    t0: float,
    dt: float,
    q0: np.ndarray,
    pose0: np.ndarray,
    pose1: np.ndarray,
    a: float,
    v: float,
    duration: float,
    solve: Callable[[np.ndarray, np.ndarray], np.ndarray | None],
) -> SampledPath:
    """A straight tool line from ``pose0`` to ``pose1`` with a trapezoid along it.

    ``a``/``v`` are m/s^2 and m/s along the line (rad/s^2, rad/s for a pure rotation);
    ``solve(pose, q_near)`` gives joints or None, which ends the move with a ValueError.
    """
    pose0, pose1 = np.asarray(pose0, float), np.asarray(pose1, float)
    rotations = Rotation.from_rotvec([pose0[3:], pose1[3:]])
    length = float(np.linalg.norm(pose1[:3] - pose0[:3]))
    if length < 1e-9:
        length = float((rotations[0].inv() * rotations[1]).magnitude())
    if length < 1e-12:
        return SampledPath(t0, dt, np.asarray([q0], float))
    profile = trapezoid(t0, np.zeros(1), np.array([length]), a, v, duration)
    slerp = Slerp([0.0, 1.0], rotations)
    steps = max(1, int(np.ceil((profile.t_end - t0) / dt)))
    qs = [np.asarray(q0, float)]
    for k in range(1, steps + 1):
        s = float(profile.evaluate(t0 + k * dt)[0][0]) / length
        pose = np.concatenate([pose0[:3] + s * (pose1[:3] - pose0[:3]),
                               slerp([s]).as_rotvec()[0]])  # fmt: skip
        q = solve(pose, qs[-1])
        if q is None:
            raise ValueError(f"no joint solution on the line at {np.round(pose[:3], 4).tolist()}")
        qs.append(q)
    return SampledPath(t0, dt, np.array(qs))
