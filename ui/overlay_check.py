"""Live check of the overlay against the arm: is the grid drawn where the marker really is?

Every video frame goes through marker detection and the Kalman tracker. Once the arm has
arrived at a cell (``ArrivalEvent``) and rests there, the tracked marker is compared with
the cell's overlay position. The operator sees the error in pixels; past ``tolerance_px``
the overlay is reported as misaligned (camera bumped, wrong calibration file).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.overlay import Homography
from errloop.core.robot.tracking import MarkerTracker, detect_marker
from errloop.devices.base import Frame

__all__ = ["OverlayCheck"]


class OverlayCheck:
    def __init__(self, homography: Homography, colour: Sequence[int] = (230, 13, 13),
                 tolerance_px: float = 5.0, settle_s: float = 0.2) -> None:
        self.homography, self.colour = homography, tuple(colour)
        self.tolerance_px, self.settle_s = tolerance_px, settle_s
        self.tracker = MarkerTracker()
        self._lock = threading.Lock()
        self._rest: tuple[Cell, float] | None = None  # cell the arm rests at, since when
        self.errors: list[float] = []
        self.last: dict[str, Any] = {}

    def arrived(self, cell: Cell, t: float) -> None:
        with self._lock:
            self._rest = (tuple(cell), t)  # type: ignore[assignment]

    def moving(self) -> None:
        with self._lock:
            self._rest = None

    def frame(self, frame: Frame) -> float | None:
        """Track the marker in ``frame``; returns the overlay error if the arm is at rest."""
        detection = detect_marker(frame.image, self.colour)
        state = self.tracker.update(frame.t, detection)
        with self._lock:
            rest = self._rest
        if state is None or rest is None or frame.t < rest[1] + self.settle_s:
            return None
        u, v = self.homography.project_cell(rest[0])
        error = float(np.hypot(state.x - u, state.y - v))
        with self._lock:
            self.errors = (self.errors + [error])[-300:]
            self.last = {"cell": list(rest[0]), "error_px": round(error, 2),
                         "detected": state.detected}
        return error

    def health(self) -> dict[str, Any]:
        """For the operator's health table (``condition`` ok / misaligned / no marker)."""
        with self._lock:
            if not self.last:
                return {"condition": "ok" if self.tracker.initialised else "no marker"}
            recent = float(np.median(self.errors[-15:]))
            return {"condition": "ok" if recent <= self.tolerance_px else "misaligned",
                    "error_px": round(recent, 2), "cell": self.last["cell"]}
