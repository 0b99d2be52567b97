"""Movement onset from a streamed tool position: a Kalman filter and a back-extrapolation.

The command time is not when the arm moves: the robot side adds latency and a smooth
(quintic) start moves the tool by micrometres in its first tens of milliseconds. A
constant-velocity Kalman filter (filterpy) on the 3-D tool position gives a clean velocity;
once the speed exceeds a threshold the move is certain, and the onset is found by going
back: near its start a quintic move's displacement grows as ``(t - t0)^3``, so the cube
root of the displacement from rest is a straight line in time whose zero is ``t0``. The
line is fitted to the samples between the noise floor and the detection.
"""

from __future__ import annotations

import collections

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

__all__ = ["OnsetDetector"]


class OnsetDetector:
    """Feed :meth:`update` with (time, position); :meth:`arm` before each commanded move."""

    def __init__(
        self,
        noise_m: float = 2e-5,
        acceleration_noise: float = 0.5,
        speed_threshold: float = 0.02,
        confirm_samples: int = 3,
        fit_span_m: float = 2e-3,
        order: int = 3,
        rest_samples: int = 4,
    ) -> None:
        self.noise_m = noise_m
        self.acceleration_noise = acceleration_noise
        self.speed_threshold = speed_threshold
        self.confirm_samples = confirm_samples
        #: Fit the samples whose displacement lies between the noise floor and this.
        self.fit_span_m = max(fit_span_m, 10 * self.floor)
        self.order = order
        self._kf = KalmanFilter(dim_x=6, dim_z=3)  # state ordered x, vx, y, vy, z, vz
        self._kf.H = np.zeros((3, 6))
        self._kf.H[0, 0] = self._kf.H[1, 2] = self._kf.H[2, 4] = 1.0
        self._kf.R *= noise_m**2
        self._t: float | None = None
        self._recent: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=rest_samples
        )
        self._armed = False
        self._above = 0
        self._detected_t: float | None = None
        self._since_arm: list[tuple[float, np.ndarray]] = []
        self._rest: np.ndarray | None = None
        self._t_command: float | None = None

    @property
    def floor(self) -> float:
        """Displacements below this are noise (4 sigma of the position noise)."""
        return max(4.0 * self.noise_m, 1e-6)

    @property
    def velocity(self) -> np.ndarray:
        """Filtered tool velocity (m/s)."""
        return self._kf.x[[1, 3, 5], 0].copy()

    @property
    def position(self) -> np.ndarray:
        return self._kf.x[[0, 2, 4], 0].copy()

    def arm(self, t_command: float | None = None) -> None:
        """A move was commanded at ``t_command``: the next onset belongs to it.

        The onset is never placed before ``t_command``.
        """
        self._armed = True
        self._t_command = t_command
        self._rest = np.mean([p for _, p in self._recent], axis=0) if self._recent else None
        self._since_arm = []
        self._above = 0
        self._detected_t = None

    def disarm(self) -> None:
        self._armed = False

    def update(self, t: float, position: np.ndarray) -> float | None:
        """Add a sample; returns the onset time once per armed move, else None.

        The answer comes once the move is certain (the filtered speed above the threshold
        for ``confirm_samples`` samples) and has left the noise by ``fit_span_m``.
        """
        z = np.asarray(position, dtype=float)
        if self._t is None:
            self._kf.x = np.array([[z[0]], [0.0], [z[1]], [0.0], [z[2]], [0.0]])
            self._kf.P = np.diag([self.noise_m**2 + 1e-12, 1e-6] * 3)
        else:
            dt = t - self._t
            if dt <= 0:
                return None
            self._kf.F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
            self._kf.Q = Q_discrete_white_noise(2, dt, self.acceleration_noise**2, block_size=3)
            self._kf.predict()
            self._kf.update(z.reshape(3, 1))
        self._t = t
        if not self._armed:
            self._recent.append((t, z))
            return None
        if self._rest is None:
            self._rest = z.copy()
        self._since_arm.append((t, z))
        if self._detected_t is None:
            if np.linalg.norm(self.velocity) < self.speed_threshold:
                self._above = 0
                return None
            self._above += 1
            if self._above < self.confirm_samples:
                return None
            self._detected_t = t
        if np.linalg.norm(z - self._rest) < self.fit_span_m and t - self._detected_t < 0.25:
            return None
        self._armed = False
        return self._back_extrapolate()

    def _back_extrapolate(self) -> float:
        """Zero of the line through the cube root of the displacement along the motion.

        ``s`` is the displacement from rest projected on the direction of motion (its noise
        stays zero-mean, unlike a distance); the fit uses the samples between the noise
        floor and ``fit_span_m``, where the quintic's cubic term dominates.
        """
        ts = np.array([t for t, _ in self._since_arm])
        p = np.array([p for _, p in self._since_arm]) - self._rest
        direction = p[-1] / max(float(np.linalg.norm(p[-1])), 1e-12)
        s = p @ direction
        at_rest = np.nonzero(s <= self.floor)[0]
        first = int(at_rest[-1]) + 1 if len(at_rest) else 0
        tt, ss = ts[first:], s[first:]
        keep = ss <= self.fit_span_m
        tt, ss = tt[keep], ss[keep]
        if len(tt) >= 3:
            slope, intercept = np.polyfit(tt, ss ** (1.0 / self.order), 1)
            if slope > 0:  # the zero of the line, no later than the first moving sample
                earliest = self._t_command if self._t_command is not None else ts[0] - 0.1
                return float(np.clip(-intercept / slope, min(earliest, tt[0]), tt[0]))
        return float(ts[first - 1]) if first > 0 else float(ts[0])
