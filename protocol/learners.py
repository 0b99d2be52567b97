"""The testing phase's learners with a stepwise API: route learning (Algorithm 1) and
target learning (Algorithm 2) of the paper spec (§4-5), driven one robot step at a time.

``choose(cell) -> next cell`` then ``update(cell, next cell, errp)``; ``state_dict`` /
``load_state_dict`` capture everything (matrices, schedules, random state) as JSON-ready
data, so a resumed session continues exactly where the recording stopped.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from errloop.core.config import LearningConfig
from errloop.core.grids import Cell, Grid, manhattan

__all__ = ["RouteLearner", "TargetLearner"]


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return rng.bit_generator.state


class RouteLearner:
    """Algorithm 1, one Q/r pair per target; ε and γ schedules per target (one-way switches)."""

    def __init__(self, grid: Grid, targets: tuple[Cell, ...], config: LearningConfig,
                 rng: np.random.Generator) -> None:
        self.grid, self.targets, self.config, self.rng = grid, targets, config, rng
        n, k = len(grid), len(targets)
        self.Q = np.zeros((k, n, n))
        self.r = np.zeros((k, n, n))
        self.iterations = [0] * k
        self.best_found = [False] * k
        self._edges = np.argwhere(grid.adjacency)
        self._neighbours = {c: [grid.index[m] for m in grid.neighbours(c)] for c in grid.cells}

    # -- schedules ------------------------------------------------------------------------

    def epsilon(self, k: int) -> float:
        if self.iterations[k] == 0:
            return 0.0
        return self.config.epsilon_after_best if self.best_found[k] else self.config.epsilon

    def gamma(self, k: int) -> float:
        return self.config.gamma_after_best if self.best_found[k] else self.config.gamma

    # -- stepwise API ---------------------------------------------------------------------

    def greedy(self, cell: Cell, k: int) -> Cell:
        """Argmax of Q[k](cell, ·) over the neighbours, ties broken uniformly at random."""
        options = self._neighbours[cell]
        values = self.Q[k, self.grid.index[cell], options]
        best = [o for o, v in zip(options, values, strict=True) if v == values.max()]
        return self.grid.cells[best[int(self.rng.integers(len(best)))]]

    def choose(self, cell: Cell, k: int, epsilon: float | None = None) -> Cell:
        eps = self.epsilon(k) if epsilon is None else epsilon
        if eps > 0 and self.rng.random() < eps:
            options = self._neighbours[cell]
            return self.grid.cells[options[int(self.rng.integers(len(options)))]]
        return self.greedy(cell, k)

    def update(self, cell: Cell, nxt: Cell, errp: bool, k: int, gamma: float | None = None) -> None:
        """Steps 2-4: r on an ErrP, Q by Eq. 2 every step, +100 on the target afterwards."""
        c = self.config
        s, s2 = self.grid.index[cell], self.grid.index[nxt]
        if errp:
            self.r[k, s, s2] = c.errp_decay * self.r[k, s, s2] - 1.0
        at_target = nxt == self.targets[k]
        if at_target and c.reward_before_update:
            self.r[k, s, s2] = c.target_reward
        g = self.gamma(k) if gamma is None else gamma
        future = self.Q[k, s2, self._neighbours[nxt]].max()
        q = self.Q[k, s, s2]
        self.Q[k, s, s2] = (1 - c.alpha) * q + c.alpha * (self.r[k, s, s2] + g * future)
        if at_target:
            self.r[k, s, s2] = c.target_reward
            self.iterations[k] += 1
            if not self.best_found[k] and self.best_route_length(k) == manhattan(
                self.grid.start, self.targets[k]
            ):
                self.best_found[k] = True

    def best_route_length(self, k: int) -> int | None:
        """Steps of the greedy rollout from the start (first maximum), None if it loops."""
        cell, seen = self.grid.start, {self.grid.start}
        for step in range(1, len(self.grid) + 1):
            options = self._neighbours[cell]
            values = self.Q[k, self.grid.index[cell], options]
            if np.count_nonzero(values == values.max()) > 1:
                return None  # a tie is no learned route
            cell = self.grid.cells[options[int(np.argmax(values))]]
            if cell == self.targets[k]:
                return step
            if cell in seen:
                return None
            seen.add(cell)
        return None

    def state_dict(self) -> dict[str, Any]:
        e = self._edges
        return {
            "Q": [self.Q[k][e[:, 0], e[:, 1]].tolist() for k in range(len(self.targets))],
            "r": [self.r[k][e[:, 0], e[:, 1]].tolist() for k in range(len(self.targets))],
            "iterations": list(self.iterations),
            "best_found": list(self.best_found),
            "rng": _rng_state(self.rng),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        e = self._edges
        for k in range(len(self.targets)):
            self.Q[k][e[:, 0], e[:, 1]] = state["Q"][k]
            self.r[k][e[:, 0], e[:, 1]] = state["r"][k]
        self.iterations = list(state["iterations"])
        self.best_found = list(state["best_found"])
        self.rng.bit_generator.state = state["rng"]


class TargetLearner:
    """Algorithm 2 on top of a :class:`RouteLearner`: infer which target the person means."""

    def __init__(self, route: RouteLearner, config: LearningConfig) -> None:
        self.route, self.config = route, config
        k = len(route.targets)
        self.Qt = np.zeros((k, k))
        self.rt = np.zeros((k, k))
        self.guess = 0

    def start_iteration(self) -> None:
        k = len(self.route.targets)
        self.Qt, self.rt = np.zeros((k, k)), np.zeros((k, k))
        self.guess = int(self.route.rng.integers(k))

    def choose(self, cell: Cell) -> Cell:
        return self.route.greedy(cell, self.guess)

    def _mean_others(self, k: int, cell: Cell, nxt: Cell) -> float:
        grid = self.route.grid
        s = grid.index[cell]
        others = [grid.index[m] for m in grid.neighbours(cell) if m != nxt]
        return float(self.route.Q[k, s, others].mean()) if others else 0.0

    def update(self, cell: Cell, nxt: Cell, errp: bool) -> None:
        route, c, g = self.route, self.config, self.guess
        s, s2 = route.grid.index[cell], route.grid.index[nxt]
        if errp:
            self.rt[:, g] -= route.Q[g, s, s2] - self._mean_others(g, cell, nxt)
            sign = -1.0 if c.switch_sign == "listing" else 1.0
            for w in range(len(route.targets)):
                if w != g:
                    self.rt[:, w] += sign * (self._mean_others(w, cell, nxt) - route.Q[w, s, s2])
        self.Qt[g] = (1 - c.alpha) * self.Qt[g] + c.alpha * self.rt[g]
        row = self.Qt[g]
        best = int(np.argmax(row))
        if row[best] > row[g]:
            self.guess = best
        if nxt in route.targets:
            route.update(cell, nxt, errp, route.targets.index(nxt), gamma=c.gamma_after_best)
        elif self.guess == g:
            route.update(cell, nxt, errp, g, gamma=c.gamma_after_best)

    def state_dict(self) -> dict[str, Any]:
        return {"Qt": self.Qt.tolist(), "rt": self.rt.tolist(), "guess": self.guess}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.Qt = np.array(state["Qt"], dtype=float)
        self.rt = np.array(state["rt"], dtype=float)
        self.guess = int(state["guess"])
