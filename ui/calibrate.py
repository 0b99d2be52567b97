"""Overlay calibration against the real arm, and choosing the overlay a session shows.

:func:`calibrate_overlay` moves the manipulator to reference cells (by default the
diamond's four tips and its centre), finds the end-effector marker in the camera image
once the arm has arrived, and fits the cell -> pixel homography. The same routine runs
on the lab's arm and camera and on the simulated ones. It is a set-up step, run before a
session and not from the GUI: the GUI never moves the robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.overlay import Homography, default_homography
from errloop.core.robot.tracking import detect_marker
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.devices.base import Camera, DeviceError, Frame, Manipulator
from errloop.devices.capabilities import CalibratesOverlay

__all__ = ["CalibrationResult", "calibrate_overlay", "reference_cells", "session_overlay"]


def reference_cells(radius: int = 3) -> list[Cell]:
    """The diamond's tips and centre: far apart, not collinear, all reachable by design."""
    return [(0, radius), (radius, 0), (0, 0), (-radius, 0), (0, -radius)]


@dataclass(frozen=True)
class CalibrationResult:
    homography: Homography
    cells: list[Cell]
    pixels: list[tuple[float, float]]
    errors_px: list[float]  # per cell: fitted projection vs detected marker

    @property
    def max_error_px(self) -> float:
        return max(self.errors_px)


def _frame_after(camera: Camera, t: float, timeout: float) -> Frame:
    """The first frame exposed at or after session time ``t``."""
    while True:
        frame = camera.read(timeout)
        if frame.t >= t:
            return frame


def calibrate_overlay(
    manipulator: Manipulator,
    camera: Camera,
    clock: Clock,
    cells: Sequence[Cell] | None = None,
    frames_per_cell: int = 3,
    settle_s: float = 0.3,
    move_timeout: float = 15.0,
    colour: Sequence[int] = (230, 13, 13),
) -> CalibrationResult:
    """Move to each cell, detect the marker in ``frames_per_cell`` frames, fit the homography.

    Raises ``DeviceError`` naming the cell when the arm does not arrive or the marker is
    not found (wrong colour, out of view, occluded).
    """
    cells = list(cells if cells is not None else reference_cells())
    pixels: list[tuple[float, float]] = []
    for trial, cell in enumerate(cells, start=1):
        manipulator.move_to_cell(cell, trial=0)
        if not manipulator.wait_until_arrived(move_timeout):
            raise DeviceError(f"calibration: the arm did not reach {cell} within {move_timeout} s")
        settled = clock.now() + settle_s
        found = []
        for _ in range(frames_per_cell):
            frame = _frame_after(camera, settled, timeout=5.0)
            detection = detect_marker(frame.image, colour)
            if detection is not None:
                found.append((detection.x, detection.y))
        if not found:
            raise DeviceError(
                f"calibration: no marker of colour {tuple(colour)} in the image at cell {cell} "
                f"(reference point {trial} of {len(cells)}); is it in view?")
        u, v = np.median(np.asarray(found), axis=0)
        pixels.append((float(u), float(v)))
    spread = np.ptp(np.asarray(pixels), axis=0)
    if max(spread) < 5.0:
        raise DeviceError(
            f"calibration: the marker appeared at the same place ({pixels[0][0]:.0f}, "
            f"{pixels[0][1]:.0f}) px for every cell; is the camera watching this arm?")
    homography = Homography.fit(cells, pixels, camera.resolution)
    projected = homography.project(cells)
    errors = [float(np.hypot(*(p - np.asarray(q)))) for p, q in zip(projected, pixels,
                                                                     strict=True)]
    manipulator.move_to_cell((0, 0), trial=0)
    manipulator.wait_until_arrived(move_timeout)
    return CalibrationResult(homography, cells, pixels, errors)


def session_overlay(config: SessionConfig, camera: Camera | None,
                    manipulator: Manipulator | None = None) -> Homography:
    """The overlay a session shows: the calibrated file, else the simulated camera's own
    projection, else a plain layout sized to the camera (or 640x480)."""
    if config.gui.overlay:
        path = Path(config.gui.overlay)
        if not path.is_file():
            raise FileNotFoundError(f"gui.overlay: {path} does not exist; run "
                                    "'errloop calibrate-overlay' to make it")
        homography = Homography.load(path)
        if camera is not None and tuple(homography.size) != tuple(camera.resolution):
            raise ValueError(f"gui.overlay {path} was calibrated for {homography.size}, the "
                             f"camera delivers {camera.resolution}; calibrate again")
        return homography
    if isinstance(camera, CalibratesOverlay):
        return camera.overlay_homography(manipulator)
    size = camera.resolution if camera is not None else (640, 480)
    return default_homography(size, config.testing.grid_radius)

