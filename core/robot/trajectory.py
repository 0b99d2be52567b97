"""Quintic joint trajectories: smooth (zero velocity and acceleration at both ends) moves.

A quintic from rest to rest over ``T`` seconds peaks at 1.875 x the mean speed and at
10/sqrt(3) x distance/T^2 in acceleration, so the shortest duration that respects joint
speed and acceleration limits has a closed form (:func:`min_duration`). The general form
(:meth:`Quintic.between`) also starts from a moving state, which a controlled stop needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PEAK_ACCELERATION", "PEAK_VELOCITY", "Quintic", "min_duration"]

#: Peak |velocity| of a rest-to-rest quintic, in units of distance / duration.
PEAK_VELOCITY = 1.875
#: Peak |acceleration| of a rest-to-rest quintic, in units of distance / duration^2.
PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)


def min_duration(delta: np.ndarray, max_speed: float, max_acceleration: float) -> float:
    """Shortest rest-to-rest quintic duration for joint displacements ``delta``."""
    span = float(np.max(np.abs(delta))) if np.size(delta) else 0.0
    if span == 0.0:
        return 0.0
    return max(
        PEAK_VELOCITY * span / max_speed, np.sqrt(PEAK_ACCELERATION * span / max_acceleration)
    )


@dataclass(frozen=True)
class Quintic:
    """q(t) = sum c_k (t - t0)^k per joint, k = 0..5, for t0 <= t <= t0 + duration."""

    t0: float
    duration: float
    coefficients: np.ndarray  # (6, n_joints), row k multiplies (t - t0)^k
    target: np.ndarray

    @classmethod
    def between(
        cls,
        t0: float,
        duration: float,
        q0: np.ndarray,
        q1: np.ndarray,
        v0: np.ndarray | None = None,
        a0: np.ndarray | None = None,
    ) -> Quintic:
        """From (q0, v0, a0) at t0 to q1 at rest at t0 + duration."""
        if duration <= 0:
            raise ValueError(f"trajectory duration must be > 0, got {duration}")
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        v0 = np.zeros_like(q0) if v0 is None else np.asarray(v0, float)
        a0 = np.zeros_like(q0) if a0 is None else np.asarray(a0, float)
        T = duration
        h = q1 - q0
        c3 = (20 * h - (12 * v0) * T - (3 * a0) * T**2) / (2 * T**3)
        c4 = (-30 * h + (16 * v0) * T + (3 * a0) * T**2) / (2 * T**4)
        c5 = (12 * h - (6 * v0) * T - a0 * T**2) / (2 * T**5)
        coefficients = np.stack([q0, v0, a0 / 2, c3, c4, c5])
        return cls(t0, T, coefficients, q1.copy())

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def __post_init__(self) -> None:
        # the rows of the position, velocity and acceleration polynomials, ready for
        # Horner's scheme: a servo loop evaluates the plan every tick
        c = self.coefficients
        object.__setattr__(self, "_q_rows", tuple(c[k].copy() for k in range(6)))
        object.__setattr__(self, "_v_rows", (5 * c[5], 4 * c[4], 3 * c[3], 2 * c[2], c[1].copy()))
        object.__setattr__(self, "_a_rows", (20 * c[5], 12 * c[4], 6 * c[3], 2 * c[2]))

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at ``t``, clamped to the trajectory's span."""
        if t >= self.t_end:
            zero = np.zeros_like(self.target)
            return self.target.copy(), zero, zero.copy()
        tau = max(t - self.t0, 0.0)
        c0, c1, c2, c3, c4, c5 = self._q_rows
        v5, v4, v3, v2, v1 = self._v_rows
        a5, a4, a3, a2 = self._a_rows
        q = ((((c5 * tau + c4) * tau + c3) * tau + c2) * tau + c1) * tau + c0
        v = (((v5 * tau + v4) * tau + v3) * tau + v2) * tau + v1
        a = ((a5 * tau + a4) * tau + a3) * tau + a2
        return q, v, a

    def evaluate_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities), one row per time of ``ts``: the numbers :meth:`evaluate`
        gives at each (the same element-wise operations), for a plan followed tick by tick."""
        ts = np.asarray(ts, dtype=float)
        tau = np.maximum(ts - self.t0, 0.0)[:, None]
        c0, c1, c2, c3, c4, c5 = self._q_rows
        v5, v4, v3, v2, v1 = self._v_rows
        q = ((((c5 * tau + c4) * tau + c3) * tau + c2) * tau + c1) * tau + c0
        v = (((v5 * tau + v4) * tau + v3) * tau + v2) * tau + v1
        done = ts >= self.t_end
        q[done] = self.target
        v[done] = 0.0
        return q, v

    def peak_speed(self) -> float:
        """Largest joint speed along the trajectory (sampled finely)."""
        ts = self.t0 + np.linspace(0.0, self.duration, 201)
        return float(max(np.max(np.abs(self.evaluate(t)[1])) for t in ts))
