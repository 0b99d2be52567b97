"""Optional device capabilities: what some devices can do beyond their kind's interface.

A caller asks ``isinstance(device, MapsCells)`` instead of probing for an attribute by
name, so the capability is named, typed and checked in one place. The protocols are
structural: a driver has the capability by having the method, with no base to add.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.overlay import Homography
from errloop.devices.base import Manipulator

__all__ = ["CalibratesOverlay", "MapsCells"]


@runtime_checkable
class MapsCells(Protocol):
    """A manipulator that knows where its tool is at each cell (its own task space)."""

    def cell_position(self, cell: Cell) -> np.ndarray:
        """The tool position (metres, robot base frame) at ``cell``."""
        ...


@runtime_checkable
class CalibratesOverlay(Protocol):
    """A camera that knows its own cell -> pixel map (a simulated camera sees its scene)."""

    def overlay_homography(self, manipulator: Manipulator | None = None) -> Homography:
        """The overlay's homography, from where ``manipulator`` puts the tool at each cell."""
        ...
