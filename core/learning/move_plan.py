"""The pre-programmed moves of the training phase (paper §2), shared by the protocol and the
simulated streams that mimic it."""

from __future__ import annotations

import numpy as np

from errloop.core.learning.grids import Cell, Grid

__all__ = ["plan_move"]


def plan_move(
    grid: Grid, cell: Cell, target: Cell, error_rate: float, rng: np.random.Generator
) -> Cell:
    """The pre-programmed next cell: away from the target with ``error_rate``, else towards.

    An error that would leave the grid is drawn again as a correct move (spec resolution).
    """
    towards = [n for n in grid.neighbours(cell) if not grid.is_error(cell, n, target)]
    away = [n for n in grid.neighbours(cell) if grid.is_error(cell, n, target)]
    if rng.random() < error_rate and away:
        return away[int(rng.integers(len(away)))]
    return towards[int(rng.integers(len(towards)))]
