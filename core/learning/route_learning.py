"""Route learning from ErrPs: the paper's Algorithm 1 (spec §4), one step at a time.

Per target the learner keeps Q and r, (N, N) matrices indexed (state, next state). A step:

1. :meth:`RouteLearner.choose`: ε-greedy on Q(s, ·) over the neighbours of s; the argmax's
   ties are broken uniformly at random (``tie_break = "first"``: the first maximum in the
   order right, left, up, down, as MATLAB's ``max`` does).
2. :meth:`RouteLearner.update` with the ErrP bit: on an ErrP r(s, s') ← 0.9 r(s, s') − 1;
   then, at every step, Q(s, s') ← (1 − α) Q(s, s') + α [r(s, s') + γ max_s'' Q(s', s'')];
   on arrival r(s, s') ← 100 (after that update by default; ``reward_before_update`` flag)
   and the next iteration starts at the start cell.

Schedules, per target, one-way: ε = ``epsilon_first`` (0) in the first iteration, then
``epsilon`` (0.4), ``epsilon_after_best`` (0.2) once the best route is learned; γ =
``gamma`` (0.5), ``gamma_after_best`` (0.9) once it is learned. "Learned" is checked at the
end of every iteration: every greedy route from the start (whichever way its ties are broken)
reaches the target in the minimum number of steps (see :func:`greedy_routes`).

The ErrP bit may be ``None``: no decision (the step's EEG window was lost,
:class:`~errloop.core.runtime.events.ErrPWindowLost`). Such a step carries no evidence: r is left as
it is, while the every-step Q update of step 3 and the arrival reward still apply (they do not
depend on the EEG), so the maps change exactly as without an ErrP.

With ``use_errp = False`` the ErrP bit is ignored: the paper's simple Q-learning baseline.
This scalar learner is the reference implementation; :mod:`errloop.sims.study.simulation` runs the
same
rules vectorised across simulations.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from errloop.core.learning.grids import DIRECTIONS, Cell, Grid, diamond_grid, manhattan
from errloop.core.runtime.config import LearningConfig, SessionConfig

__all__ = [
    "RouteLearner",
    "greedy_moves",
    "greedy_optimal",
    "greedy_route_lengths",
    "greedy_routes",
    "tie_break",
]

STATE_VERSION = 1


def tie_break(values: np.ndarray, rng: np.random.Generator) -> int:
    """Index of the maximum of ``values``; ties broken uniformly at random."""
    best = np.flatnonzero(values == values.max())
    return int(best[0]) if len(best) == 1 else int(best[rng.integers(len(best))])


def greedy_moves(q: np.ndarray, grid: Grid, targets: np.ndarray, first: bool = False
                 ) -> np.ndarray:
    """(B, N, N) bool: the moves with the maximal Q from each cell (none from the target).

    These are what the learner does at ε = 0: any of them, ties broken uniformly at random,
    or with ``first`` only the first in neighbour order (``tie_break = "first"``).
    """
    adjacency = grid.adjacency
    masked = np.where(adjacency, q, -np.inf)
    greedy = adjacency & (masked == masked.max(axis=-1, keepdims=True))
    if first:
        ranked = np.where(greedy, grid.neighbour_rank, len(DIRECTIONS))
        greedy &= ranked == ranked.min(axis=-1, keepdims=True)
    greedy[np.arange(len(q)), targets, :] = False  # a walk ends at its target
    return greedy


def greedy_optimal(greedy: np.ndarray, start: int, distances: np.ndarray) -> np.ndarray:
    """(B,) bool: every greedy walk from ``start`` takes the minimum number of steps, i.e.
    each greedy move it can meet lowers the distance (``distances`` (B, N)) to the target.

    This is the paper's "best route learned", which switches the schedules.
    """
    batch, n, _ = greedy.shape
    frontier = np.zeros((batch, n), dtype=bool)
    frontier[:, start] = True
    detour = np.zeros(batch, dtype=bool)
    uphill = distances[:, None, :] >= distances[:, :, None]
    for _ in range(int(distances[:, start].max())):
        moves = frontier[:, :, None] & greedy
        detour |= (moves & uphill).any(axis=(1, 2))
        frontier = moves.any(axis=1)
    return ~detour


#: The greedy walk is solved with this chance per step of ending, so that the system stays
#: regular when the walk can get stuck: cells of a closed loop away from the target then get
#: an expectation of exactly 1 / _LEAK, far above any real route's.
_LEAK = 1e-10
_STUCK = 1e6


def greedy_route_lengths(greedy: np.ndarray, start: int, targets: np.ndarray) -> np.ndarray:
    """(B,) expected steps of the greedy walk (``greedy`` from :func:`greedy_moves`) from
    ``start`` to ``targets`` from a linear solve (no random draws; relative error below
    1e-10 x the length, rounded to 4 decimals); NaN when the walk can get stuck away from the
    target (no route yet)."""
    batch, n, _ = greedy.shape
    reach = np.zeros((batch, n), dtype=bool)
    reach[:, start] = True
    for _ in range(n):
        grown = reach | (reach[:, :, None] & greedy).any(axis=1)
        if np.array_equal(grown, reach):
            break
        reach = grown
    # E = 1 + mean of E over the greedy moves, E(target) = 0.
    transition = greedy / np.maximum(greedy.sum(axis=2, keepdims=True), 1)
    ones = np.ones((batch, n, 1))
    ones[np.arange(batch), targets] = 0.0
    expected = np.linalg.solve(np.eye(n) - (1.0 - _LEAK) * transition, ones)[:, :, 0]
    stuck = (reach & (expected > _STUCK)).any(axis=1)
    return np.where(stuck, np.nan, np.round(expected[:, start], 4))


def greedy_routes(
    q: np.ndarray, grid: Grid, targets: np.ndarray, distances: np.ndarray,
    first: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The current best route of a batch of Q matrices: its length and whether it is optimal.

    ``q`` is (B, N, N), ``targets`` (B,) cell indices, ``distances`` (B, N) every cell's
    distance to its target. Length: :func:`greedy_route_lengths`; optimal:
    :func:`greedy_optimal`.
    """
    start = grid.index[grid.start]
    greedy = greedy_moves(q, grid, targets, first)
    return greedy_route_lengths(greedy, start, targets), greedy_optimal(greedy, start, distances)


class RouteLearner:
    """Algorithm 1 for a set of targets, each with its own Q, r and schedules.

    Drive it with ``next = choose(state, target)``, move, then
    ``update(state, next, target, errp)``; ``update`` returns True when the target was
    reached (the iteration ended; the next one starts at ``grid.start``).
    """

    def __init__(
        self,
        grid: Grid,
        targets: Sequence[Cell],
        params: LearningConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if rng is None:
            raise ValueError("RouteLearner needs an explicit rng (np.random.default_rng(seed))")
        self.targets = tuple(tuple(t) for t in targets)
        if not self.targets:
            raise ValueError("RouteLearner needs at least one target")
        for t in self.targets:
            if t not in grid:
                raise ValueError(f"target {t} is not a cell of grid {grid.name!r}")
            if t == grid.start:
                raise ValueError(f"target {t} is the start cell")
        self.grid = grid
        self.params = params if params is not None else LearningConfig()
        self.rng = rng
        n, m = len(grid), len(self.targets)
        self.q = np.zeros((m, n, n))
        self.r = np.zeros((m, n, n))
        #: Completed iterations, steps in the current iteration, best route learned: per target.
        self.iterations = [0] * m
        self.steps = [0] * m
        self.best_found = [False] * m
        #: Neighbour cell indices of each cell (in the grid's neighbour order).
        self.neighbour_indices = [np.array([grid.index[c] for c in grid.neighbours(cell)])
                            for cell in grid.cells]

    @classmethod
    def for_session(cls, config: SessionConfig, rng: np.random.Generator) -> RouteLearner:
        """The testing phase's learner: the diamond of ``[testing]``, its target pair and the
        ``[learning]`` parameters."""
        grid = diamond_grid(config.testing.grid_radius)
        return cls(grid, grid.targets(config.testing.targets), config.learning, rng)

    # ------------------------------------------------------------------ schedules
    def target_index(self, target: Cell) -> int:
        try:
            return self.targets.index(tuple(target))
        except ValueError:
            raise ValueError(f"{target} is not one of the learner's targets {self.targets}")\
                from None

    def epsilon(self, target: Cell) -> float:
        t, p = self.target_index(target), self.params
        if self.iterations[t] == 0:
            return p.epsilon_first
        return p.epsilon_after_best if self.best_found[t] else p.epsilon

    def gamma(self, target: Cell) -> float:
        t, p = self.target_index(target), self.params
        return p.gamma_after_best if self.best_found[t] else p.gamma

    def optimum(self, target: Cell) -> int:
        """Steps of the shortest route from the start."""
        return manhattan(self.grid.start, tuple(target))

    # ---------------------------------------------------------------------- steps
    def choose(self, state: Cell, target: Cell, epsilon: float | None = None) -> Cell:
        """Step 1: the next cell, ε-greedy on the target's Q (ε from the schedule unless given)."""
        t = self.target_index(target)
        s = self._cell(state)
        eps = self.epsilon(target) if epsilon is None else epsilon
        nbrs = self.neighbour_indices[s]
        if eps > 0.0 and self.rng.random() < eps:
            j = int(self.rng.integers(len(nbrs)))
        else:
            j = self._greedy(self.q[t, s, nbrs])
        return self.grid.cells[nbrs[j]]

    def _greedy(self, values: np.ndarray) -> int:
        if self.params.tie_break == "first":
            return int(np.argmax(values))
        return tie_break(values, self.rng)

    def update(self, state: Cell, next_state: Cell, target: Cell, errp: bool | None) -> bool:
        """Steps 2–4 after the move ``state -> next_state``; True when the target was reached.

        ``errp`` None: no decision for this move (window lost), r is not touched."""
        t = self.target_index(target)
        s, s2 = self.move_indices(state, next_state)
        arrived = tuple(next_state) == self.targets[t]
        self.learn(t, s, s2, errp, self.gamma(target), arrived)
        self.steps[t] += 1
        if arrived:
            self._end_iteration(t)
        return arrived

    def learn(self, t: int, s: int, s2: int, errp: bool | None, gamma: float, arrived: bool
              ) -> None:
        """The update of one step on target ``t``'s maps (cell indices), without schedules.

        Shared with target learning, which runs it with its own γ.
        """
        p = self.params
        r, q = self.r[t], self.q[t]
        if errp is True and p.use_errp:
            r[s, s2] = p.errp_decay * r[s, s2] - 1.0
        if arrived and p.reward_before_update:
            r[s, s2] = p.target_reward
        future = q[s2, self.neighbour_indices[s2]].max()
        q[s, s2] = (1.0 - p.alpha) * q[s, s2] + p.alpha * (r[s, s2] + gamma * future)
        if arrived and not p.reward_before_update:
            r[s, s2] = p.target_reward

    def _end_iteration(self, t: int) -> None:
        self.iterations[t] += 1
        self.steps[t] = 0
        if not self.best_found[t]:
            self.best_found[t] = self.best_route(self.targets[t])[1]

    def best_route(self, target: Cell) -> tuple[float | None, bool]:
        """(expected steps of the greedy route from the start or None when there is none,
        whether it is the best route); see :func:`greedy_routes`."""
        t = self.target_index(target)
        lengths, optimal = greedy_routes(
            self.q[t][None], self.grid, np.array([self.grid.index[self.targets[t]]]),
            self.grid.distances(self.targets[t])[None], self.params.tie_break == "first")
        return (None if np.isnan(lengths[0]) else float(lengths[0])), bool(optimal[0])

    def best_route_length(self, target: Cell) -> float | None:
        """Expected steps of the current greedy route from the start; None when there is none."""
        return self.best_route(target)[0]

    # ---------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Everything learned, as plain JSON-able data (resume with :meth:`load_state_dict`)."""
        return {
            "version": STATE_VERSION,
            "grid": self.grid.name,
            "cells": [list(c) for c in self.grid.cells],
            "targets": [list(t) for t in self.targets],
            "q": self.q.tolist(),
            "r": self.r.tolist(),
            "iterations": list(self.iterations),
            "steps": list(self.steps),
            "best_found": list(self.best_found),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` data; the grid and targets must be the same."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported route-learner state version {state.get('version')!r}")
        if [tuple(c) for c in state["cells"]] != list(self.grid.cells):
            raise ValueError(f"state is for grid {state.get('grid')!r}, not {self.grid.name!r}")
        if tuple(tuple(t) for t in state["targets"]) != self.targets:
            raise ValueError(f"state is for targets {state['targets']}, not {self.targets}")
        q, r = np.asarray(state["q"], dtype=float), np.asarray(state["r"], dtype=float)
        if q.shape != self.q.shape or r.shape != self.r.shape:
            raise ValueError(f"state matrices have shape {q.shape}, expected {self.q.shape}")
        self.q, self.r = q, r
        self.iterations = [int(v) for v in state["iterations"]]
        self.steps = [int(v) for v in state["steps"]]
        self.best_found = [bool(v) for v in state["best_found"]]
        self.rng.bit_generator.state = state["rng"]

    # -------------------------------------------------------------------- helpers
    def _cell(self, cell: Cell) -> int:
        try:
            return self.grid.index[tuple(cell)]
        except KeyError:
            raise ValueError(f"{cell} is not a cell of grid {self.grid.name!r}") from None

    def move_indices(self, state: Cell, next_state: Cell) -> tuple[int, int]:
        """Cell indices of a move; a ValueError unless it is between neighbours."""
        s, s2 = self._cell(state), self._cell(next_state)
        if not self.grid.adjacency[s, s2]:
            raise ValueError(f"{state} -> {next_state} is not a move between neighbours")
        return s, s2
