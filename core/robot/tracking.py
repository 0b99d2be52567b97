"""End-effector marker detection in camera frames and a Kalman filter that tracks it.

The paper marked the end effector as one distinguishable point. :func:`detect_marker`
finds it by colour (the centroid of pixels close to the marker colour); a constant-velocity
Kalman filter (filterpy) smooths the detections, bridges frames where the marker is hidden,
and rejects outliers, so the overlay can be checked against where the arm really is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

__all__ = ["Detection", "MarkerTracker", "TrackState", "detect_marker"]

#: Stride of the coarse search pass and half-size of the refined window (pixels).
COARSE = 4
ROI_HALF = 48


@dataclass(frozen=True)
class Detection:
    x: float
    y: float
    n_pixels: int


def detect_marker(
    image: np.ndarray,
    colour: Sequence[int] = (230, 13, 13),
    tolerance: float = 0.12,
    min_brightness: int = 20,
    min_pixels: int = 6,
) -> Detection | None:
    """Centroid of the marker-coloured pixels; None when fewer than ``min_pixels``.

    ``image`` is (height, width, 3) uint8 RGB. Pixels match by chromaticity (RGB divided
    by its sum, so shading of a lit sphere does not matter) within ``tolerance`` of
    ``colour``'s, and must be brighter than ``min_brightness`` (sum / 3). The centroid is
    taken over the densest blob (pixels near the median) so stray pixels of a similar
    colour elsewhere do not pull it away. Coordinates: (0, 0) is the image's top-left
    corner, pixel centres are at .5 (as in :mod:`errloop.core.robot.overlay`).
    """
    if image.ndim != 3 or image.shape[2] < 3:
        raise ValueError(f"detect_marker needs an (h, w, 3) RGB image, got {image.shape}")
    ref = np.asarray(colour[:3], dtype=np.float32)
    ref = ref / max(float(ref.sum()), 1.0)

    def mask(region: np.ndarray) -> np.ndarray:
        rgb = region[:, :, :3].astype(np.float32)
        total = rgb.sum(axis=2)
        chroma = rgb / np.maximum(total, 1.0)[:, :, None]
        return (np.linalg.norm(chroma - ref, axis=2) <= tolerance) & (total >= 3 * min_brightness)

    # a coarse pass on every 4th pixel finds the blob; the full-resolution pass looks only
    # around it (about 10x faster on a 640x480 frame); a marker too small for the coarse
    # grid falls back to the full image
    x0 = y0 = 0
    region = image
    ys, xs = np.nonzero(mask(image[::COARSE, ::COARSE]))
    if len(xs):
        cx, cy = np.median(xs) * COARSE, np.median(ys) * COARSE
        y0, x0 = max(0, int(cy) - ROI_HALF), max(0, int(cx) - ROI_HALF)
        region = image[y0:int(cy) + ROI_HALF, x0:int(cx) + ROI_HALF]
    ys, xs = np.nonzero(mask(region))
    if len(xs) < min_pixels and region is not image:
        x0 = y0 = 0
        ys, xs = np.nonzero(mask(image))
    if len(xs) < min_pixels:
        return None
    mx, my = np.median(xs), np.median(ys)
    dist = np.hypot(xs - mx, ys - my)
    keep = dist <= max(3.0 * np.median(dist), 2.0)
    if keep.sum() < min_pixels:
        return None
    return Detection(float(xs[keep].mean()) + 0.5 + x0, float(ys[keep].mean()) + 0.5 + y0,
                     int(keep.sum()))


@dataclass(frozen=True)
class TrackState:
    t: float
    x: float
    y: float
    vx: float
    vy: float
    detected: bool  # this update used a detection (False: prediction only or rejected)


class MarkerTracker:
    """Constant-velocity Kalman filter on the marker's pixel position.

    ``measurement_std`` is the detector's noise in pixels, ``accel_std`` the expected
    acceleration (pixels/s²) of the marker in the image; detections further than
    ``gate`` standard deviations from the prediction are rejected as outliers.
    """

    def __init__(
        self, measurement_std: float = 1.0, accel_std: float = 400.0, gate: float = 5.0
    ) -> None:
        if measurement_std <= 0 or accel_std <= 0 or gate <= 0:
            raise ValueError("measurement_std, accel_std and gate must be > 0")
        self.measurement_std, self.accel_std, self.gate = measurement_std, accel_std, gate
        self._kf: KalmanFilter | None = None
        self._t: float | None = None
        self.rejected = 0

    @property
    def initialised(self) -> bool:
        return self._kf is not None

    def _start(self, t: float, x: float, y: float) -> TrackState:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([x, y, 0.0, 0.0])
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        kf.R = np.eye(2) * self.measurement_std**2
        kf.P = np.diag([self.measurement_std**2] * 2 + [1e4, 1e4])
        self._kf, self._t = kf, t
        return TrackState(t, x, y, 0.0, 0.0, True)

    def _predict(self, t: float) -> None:
        assert self._kf is not None and self._t is not None
        dt = t - self._t
        if dt < 0:
            raise ValueError(f"tracker update at t={t} is before the last one ({self._t})")
        kf = self._kf
        kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
        q = self.accel_std**2
        g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * q
        kf.Q = np.zeros((4, 4))
        kf.Q[np.ix_([0, 2], [0, 2])] = g
        kf.Q[np.ix_([1, 3], [1, 3])] = g
        kf.predict()
        self._t = t

    def update(self, t: float, detection: Detection | None) -> TrackState | None:
        """Advance the filter to frame time ``t`` with this frame's detection (or None)."""
        if self._kf is None:
            if detection is None:
                return None
            return self._start(t, detection.x, detection.y)
        self._predict(t)
        kf = self._kf
        used = False
        if detection is not None:
            z = np.array([detection.x, detection.y])
            innovation = z - kf.H @ kf.x
            s = kf.H @ kf.P @ kf.H.T + kf.R
            mahalanobis = float(np.sqrt(innovation @ np.linalg.solve(s, innovation)))
            if mahalanobis <= self.gate:
                kf.update(z)
                used = True
            else:
                self.rejected += 1
        x, y, vx, vy = (float(v) for v in kf.x)
        return TrackState(t, x, y, vx, vy, used)
