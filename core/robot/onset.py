"""Movement onset from a streamed tool position: a Kalman filter and a back-extrapolation.

The command time is not when the arm moves: the robot side adds latency and a smooth
(quintic) start moves the tool by micrometres in its first tens of milliseconds. A
constant-velocity Kalman filter on the 3-D tool position gives a clean velocity;
once the speed exceeds a threshold the move is certain, and the onset is found by going
back: the displacement from rest is fitted with the minimum-jerk profile of the planned
duration, or, when the duration is unknown, its cube root (the profile starts as
``(t - t0)^3``) with a straight line whose zero is ``t0``.

The filter runs on every STATE the robot streams (125 a second in motion), so it is written out in
closed form (:class:`ConstantVelocityFilter`) rather than as filterpy's generic 6x6 matrix
products: its axes are independent and share one 2x2 covariance. It computes filterpy's
``KalmanFilter`` (predict, then the Joseph-form update) with the same model, to rounding.
"""

from __future__ import annotations

import collections
import math

import numpy as np

__all__ = ["ConstantVelocityFilter", "OnsetDetector"]

_MODELS_KEPT = 64  # distinct sample intervals whose process noise is kept


class ConstantVelocityFilter:
    """A constant-velocity Kalman filter of a 3-D position, each axis (position, velocity).

    The model is filterpy's ``KalmanFilter(dim_x=6, dim_z=3)`` with state ``x, vx, y, vy,
    z, vz``, ``F`` the constant-velocity step, ``Q = Q_discrete_white_noise(2, dt,
    acceleration_noise**2, block_size=3)``, ``R = noise_m**2 I`` and an initial covariance
    ``diag(noise_m**2 + 1e-12, 1e-6)`` per axis. Every matrix of it is block diagonal with
    three equal blocks, so the covariance stays so: one 2x2 block ``[[a, b], [b, c]]`` serves
    all three axes, and a step is a few scalar products instead of 6x6 matrix ones.
    """

    def __init__(self, noise_m: float, acceleration_noise: float) -> None:
        self.r = noise_m**2
        self.variance = acceleration_noise**2
        self.position = [0.0, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.covariance = (0.0, 0.0, 0.0)  # a, b, c of the shared block
        self._noise: dict[float, tuple[float, float, float]] = {}

    def start(self, z: tuple[float, float, float]) -> None:
        """At rest at the first measurement, position known to its noise."""
        self.position = [float(z[0]), float(z[1]), float(z[2])]
        self.velocity = [0.0, 0.0, 0.0]
        self.covariance = (self.r + 1e-12, 0.0, 1e-6)

    def _process_noise(self, dt: float) -> tuple[float, float, float]:
        """filterpy's discrete white-noise ``Q`` for ``dt``, kept for the dts of a stream."""
        q = self._noise.get(dt)
        if q is None:
            if len(self._noise) >= _MODELS_KEPT:
                self._noise.clear()
            v = self.variance
            q = self._noise[dt] = (0.25 * dt**4 * v, 0.5 * dt**3 * v, dt**2 * v)
        return q

    def step(self, dt: float, z: tuple[float, float, float]) -> None:
        """Predict ``dt`` ahead, then update with the measured position ``z``."""
        q11, q12, q22 = self._process_noise(dt)
        a, b, c = self.covariance
        # predict: P = F P F' + Q
        a, b = (a + dt * b) + (b + dt * c) * dt + q11, (b + dt * c) + q12
        c = c + q22
        # update: gain K = P H' / (H P H' + R); Joseph form (I - KH) P (I - KH)' + K R K'
        s = a + self.r
        k1, k2 = a / s, b / s
        m = 1.0 - k1
        self.covariance = (
            m * a * m + self.r * k1 * k1,
            -(m * a * k2) + m * b + self.r * k1 * k2,
            (k2 * a - b) * k2 + (c - k2 * b) + self.r * k2 * k2,
        )
        p, v = self.position, self.velocity
        for i in range(3):
            predicted = p[i] + dt * v[i]
            residual = z[i] - predicted
            p[i] = predicted + k1 * residual
            v[i] = v[i] + k2 * residual

    @property
    def speed(self) -> float:
        v = self.velocity
        return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


class OnsetDetector:
    """Feed :meth:`update` with (time, position); :meth:`arm` before each commanded move."""

    def __init__(
        self,
        noise_m: float = 2e-5,
        acceleration_noise: float = 0.5,
        speed_threshold: float = 0.02,
        confirm_samples: int = 3,
        fit_span_m: float = 1e-3,
        model_span_m: float = 6e-3,
        order: int = 3,
        rest_samples: int = 4,
    ) -> None:
        self.noise_m = noise_m
        self.acceleration_noise = acceleration_noise
        self.speed_threshold = speed_threshold
        self.confirm_samples = confirm_samples
        #: Fit the samples whose displacement lies between the noise floor and this
        #: (the cubic term alone; the whole profile when the duration is known).
        self.fit_span_m = max(fit_span_m, 10 * self.floor)
        self.model_span_m = max(model_span_m, 10 * self.floor)
        self.order = order
        self._kf = ConstantVelocityFilter(noise_m, acceleration_noise)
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
        self._duration: float | None = None

    @property
    def floor(self) -> float:
        """Displacements below this are noise (4 sigma of the position noise)."""
        return max(4.0 * self.noise_m, 1e-6)

    @property
    def velocity(self) -> np.ndarray:
        """Filtered tool velocity (m/s)."""
        return np.array(self._kf.velocity)

    @property
    def position(self) -> np.ndarray:
        return np.array(self._kf.position)

    def arm(self, t_command: float | None = None, duration: float | None = None) -> None:
        """A move was commanded at ``t_command``: the next onset belongs to it.

        The onset is never placed before ``t_command``. With the move's planned
        ``duration`` (also settable later, :meth:`set_duration`) the onset is fitted with
        the whole minimum-jerk start instead of its cubic term alone.
        """
        self._armed = True
        self._t_command = t_command
        self._duration = duration
        self._rest = np.mean([p for _, p in self._recent], axis=0) if self._recent else None
        self._since_arm = []
        self._above = 0
        self._detected_t = None

    def set_duration(self, duration: float) -> None:
        """The planned duration of the armed move, once the robot side has told it."""
        self._duration = duration if duration > 0 else None

    def disarm(self) -> None:
        self._armed = False

    def update(self, t: float, position: np.ndarray) -> float | None:
        """Add a sample; returns the onset time once per armed move, else None.

        The answer comes once the move is certain (the filtered speed above the threshold
        for ``confirm_samples`` samples) and has left the noise by ``fit_span_m``.
        """
        z = np.asarray(position, dtype=float)
        if self._t is None:
            self._kf.start(z.tolist())
        else:
            dt = t - self._t
            if dt <= 0:
                return None
            self._kf.step(dt, z.tolist())
        self._t = t
        if not self._armed:
            self._recent.append((t, z))
            return None
        if self._rest is None:
            self._rest = z.copy()
        self._since_arm.append((t, z))
        if self._detected_t is None:
            if self._kf.speed < self.speed_threshold:
                self._above = 0
                return None
            self._above += 1
            if self._above < self.confirm_samples:
                return None
            self._detected_t = t
        span = self.model_span_m if self._duration else self.fit_span_m
        if np.linalg.norm(z - self._rest) < span and t - self._detected_t < 0.25:
            return None
        self._armed = False
        return self._back_extrapolate()

    def _back_extrapolate(self) -> float:
        """The onset from the samples between the noise floor and ``fit_span_m``.

        ``s`` is the displacement from rest projected on the direction of motion (its noise
        stays zero-mean, unlike a distance). With a known duration T the samples (up to
        ``model_span_m``) are fitted
        with ``h * m((t - t0) / T)``, m the minimum-jerk profile (t0 on a 0.25 ms grid, h
        linear); without, the cube root of ``s`` (its leading term, up to ``fit_span_m``) is
        fitted with a line,
        weighted by ``s^(2/3)`` since the root amplifies the noise of small displacements.
        """
        ts = np.array([t for t, _ in self._since_arm])
        p = np.array([p for _, p in self._since_arm]) - self._rest
        direction = p[-1] / max(float(np.linalg.norm(p[-1])), 1e-12)
        s = p @ direction
        at_rest = np.nonzero(s <= self.floor)[0]
        first = int(at_rest[-1]) + 1 if len(at_rest) else 0
        tt, ss = ts[first:], s[first:]
        keep = ss <= (self.model_span_m if self._duration else self.fit_span_m)
        tt, ss = tt[keep], ss[keep]
        earliest = self._t_command if self._t_command is not None else ts[0] - 0.1
        earliest = min(earliest, tt[0]) if len(tt) else earliest
        if len(tt) < 3:
            return float(ts[first - 1]) if first > 0 else float(ts[0])
        if self._duration:
            # every sample since the command: those at rest pin t0 down from below
            t_all, s_all = ts[: first + len(tt)], s[: first + len(tt)]
            t0 = np.arange(earliest, tt[0], 2.5e-4)
            if not len(t0):
                return float(tt[0])
            # every candidate at once: a row of the profile per t0
            u = np.clip((t_all - t0[:, None]) / self._duration, 0.0, 1.0)
            m = u**3 * (10 - 15 * u + 6 * u**2)
            h = (m @ s_all) / np.maximum(np.einsum("ij,ij->i", m, m), 1e-30)
            cost = np.sum((h[:, None] * m - s_all) ** 2, axis=1)
            return float(t0[np.argmin(cost)])  # the first of equal costs, as in time order
        slope, intercept = np.polyfit(tt, ss ** (1.0 / self.order), 1, w=ss ** (2.0 / 3.0))
        if slope <= 0:
            return float(tt[0])
        return float(np.clip(-intercept / slope, earliest, tt[0]))
