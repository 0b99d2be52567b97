"""A Gymnasium environment for the grid reaching task with a simulated ErrP critic.

So that other RL agents can be tried on the paper's task: the agent moves the end effector
across the grid (default: the 25-cell diamond) towards a target it is not shown; the only
feedback is the simulated person's ErrP after each move (reward ``errp_reward``, -1) and
``target_reward`` (+100) on arrival, which ends the episode.

- observation: the current cell's index (``Discrete(N)``, the grid numbering minus one);
- action: ``Discrete(4)``: right, left, up, down; a move off the grid leaves the end
  effector where it is and counts as an error move for the critic;
- info: ``cell``, ``target``, ``error`` (the move was wrong), ``errp`` (the critic's bit).

Registered as ``errloop/GridReach-v0`` by ``import errloop`` (errloop/__init__.py).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from errloop.core.learning.critic import errp_bits
from errloop.core.learning.grids import DIRECTIONS, Cell, Grid, diamond_grid

__all__ = ["ENV_ID", "GridReachEnv"]

ENV_ID = "errloop/GridReach-v0"


class GridReachEnv(gym.Env[np.int64, np.int64]):
    """Reach a hidden target on a grid from ErrP feedback alone."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        grid: Grid | None = None,
        target: Cell | str = "random",
        targets: str | int = "vertical",
        accuracy: float = 1.0,
        correct_rate: float | None = None,
        error_rate: float | None = None,
        errp_reward: float = -1.0,
        target_reward: float = 100.0,
        max_steps: int = 500,
        render_mode: str | None = None,
    ) -> None:
        self.grid = grid if grid is not None else diamond_grid(3)
        self.pair = self.grid.targets(targets)
        if target != "random" and tuple(target) not in self.grid:
            raise ValueError(f"target {target} is not a cell of grid {self.grid.name!r}")
        self.fixed_target = None if target == "random" else tuple(target)
        self.correct_rate = accuracy if correct_rate is None else correct_rate
        self.error_rate = accuracy if error_rate is None else error_rate
        for name, v in (("correct_rate", self.correct_rate), ("error_rate", self.error_rate)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.errp_reward, self.target_reward = errp_reward, target_reward
        self.max_steps, self.render_mode = max_steps, render_mode
        self.observation_space = spaces.Discrete(len(self.grid))
        self.action_space = spaces.Discrete(len(DIRECTIONS))
        self._steps = list(DIRECTIONS.values())
        self.cell: Cell = self.grid.start
        self.target: Cell = self.pair[0]
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.int64, dict[str, Any]]:
        super().reset(seed=seed)
        chosen = (options or {}).get("target", self.fixed_target)
        if chosen is None:
            chosen = self.pair[int(self.np_random.integers(len(self.pair)))]
        if tuple(chosen) not in self.grid:
            raise ValueError(f"target {chosen} is not a cell of grid {self.grid.name!r}")
        self.target, self.cell, self.steps = tuple(chosen), self.grid.start, 0
        return self._obs(), {"cell": self.cell, "target": self.target}

    def step(self, action: Any) -> tuple[np.int64, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}: expected 0..3 (right, left, up, down)")
        dx, dy = self._steps[int(action)]
        nxt = (self.cell[0] + dx, self.cell[1] + dy)
        if nxt in self.grid:
            error = self.grid.is_error(self.cell, nxt, self.target)
        else:
            nxt, error = self.cell, True
        errp = bool(errp_bits(np.bool_(error), np.float64(self.np_random.random()),
                              self.correct_rate, self.error_rate))
        self.cell = nxt
        self.steps += 1
        arrived = nxt == self.target
        reward = (self.errp_reward if errp else 0.0) + (self.target_reward if arrived else 0.0)
        truncated = not arrived and self.steps >= self.max_steps
        info = {"cell": nxt, "target": self.target, "error": error, "errp": errp}
        return self._obs(), float(reward), arrived, truncated, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        xs = [c[0] for c in self.grid.cells]
        ys = [c[1] for c in self.grid.cells]
        lines = []
        for y in range(max(ys), min(ys) - 1, -1):
            row = []
            for x in range(min(xs), max(xs) + 1):
                c = (x, y)
                row.append("R" if c == self.cell else "T" if c == self.target
                           else "." if c in self.grid else " ")
            lines.append(" ".join(row).rstrip())
        return "\n".join(lines) + "\n"

    def _obs(self) -> np.int64:
        return np.int64(self.grid.index[self.cell])
