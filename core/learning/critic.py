"""Where the learners' ErrP bit comes from.

The learners (:mod:`errloop.core.learning.route_learning`,
:mod:`errloop.core.learning.target_learning`) take
the bit as a plain ``bool`` per step, so any source works: the online decoder in a session,
or the simulated critic here, which stands in for a person plus decoder with a given
accuracy. The accuracy is per class: ``error_rate`` = P(ErrP | error move) (the paper's E),
``correct_rate`` = P(no ErrP | correct move) (its C). The paper's simulations use one
accuracy p for both, independent per step (spec §6).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from errloop.core.learning.grids import Cell, Grid

__all__ = ["ErrPCritic", "SimulatedCritic", "errp_bits"]


class ErrPCritic(Protocol):
    """Anything that says, after a move, whether an ErrP was detected."""

    def errp(self, from_cell: Cell, to_cell: Cell, target: Cell) -> bool: ...


def errp_bits(
    is_error: np.ndarray, u: np.ndarray, correct_rate: np.ndarray | float,
    error_rate: np.ndarray | float,
) -> np.ndarray:
    """The simulated critic's bits for many moves at once, from uniform draws ``u`` in [0, 1).

    An error move gives an ErrP when ``u < error_rate``; a correct move gives a (false) ErrP
    when ``u >= correct_rate``. Shared by the scalar critic and the vectorised study so the
    two draw bits identically.
    """
    return np.where(is_error, u < error_rate, u >= correct_rate)


class SimulatedCritic:
    """A person + decoder whose ErrP detection has the given per-class accuracy."""

    def __init__(
        self,
        grid: Grid,
        accuracy: float = 1.0,
        *,
        correct_rate: float | None = None,
        error_rate: float | None = None,
        rng: np.random.Generator,
    ) -> None:
        self.correct_rate = accuracy if correct_rate is None else correct_rate
        self.error_rate = accuracy if error_rate is None else error_rate
        for name, value in (("correct_rate", self.correct_rate), ("error_rate", self.error_rate)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"critic {name} must be in [0, 1], got {value}")
        self.grid = grid
        self.rng = rng

    def errp(self, from_cell: Cell, to_cell: Cell, target: Cell) -> bool:
        """One bit: was an ErrP detected after the move ``from_cell -> to_cell``?"""
        wrong = self.grid.is_error(from_cell, to_cell, target)
        return bool(errp_bits(np.bool_(wrong), np.float64(self.rng.random()),
                              self.correct_rate, self.error_rate))
