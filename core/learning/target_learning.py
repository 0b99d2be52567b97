"""Target learning from ErrPs: the paper's Algorithm 2 (spec §5), one step at a time.

The learner is not told which target the person has in mind. Each iteration it starts from
a random guess g and moves greedily on the route map Q[g] of a :class:`RouteLearner`.
After each move, with m_t the mean of Q[t](s, k) over the neighbours k ≠ s' of s:

- on an ErrP, rt(:, g) ← rt(:, g) − (Q[g](s, s') − m_g) (penalise keeping the guess) and,
  for every other target w, rt(:, w) ← rt(:, w) + (m_w − Q[w](s, s')) (reward switching;
  ``switch_reward_sign = "listing"`` flips this term);
- Qt(g, ·) ← (1 − α) Qt(g, ·) + α [rt(g, ·) + γ max Qt(·', ·)], α = ``target_alpha``, γ =
  ``target_gamma`` (0): the row of the current guess, every next guess;
- g ← argmax Qt(g, ·), keeping g on ties;
- if g did not change, the route map Q[g], r[g] learns this step as in Algorithm 1 with
  γ = ``gamma_target_learning`` (0.9);
- a step without a decision (``errp`` None, its EEG window lost) changes neither rt nor r;
  Qt and the route map still take their every-step updates;
- at the person's target, that target's r gets the +100 of Algorithm 1 and the iteration
  ends; call :meth:`TargetLearner.start_iteration` for the next one (Qt, rt zeroed, new guess).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.learning.route_learning import RouteLearner

__all__ = ["TargetLearner", "neighbour_means"]


def neighbour_means(q_rows: np.ndarray, neighbours: np.ndarray, moved_to: int) -> np.ndarray:
    """m_t for every target: mean of ``q_rows[t, k]`` over ``neighbours`` k ≠ ``moved_to``
    (0 when there are none, e.g. a move out of a tip)."""
    others = neighbours[neighbours != moved_to]
    if len(others) == 0:
        return np.zeros(q_rows.shape[0])
    return q_rows[:, others].mean(axis=1)


class TargetLearner:
    """Algorithm 2 on top of the route maps of ``routes`` (which it keeps updating).

    Per iteration: ``start_iteration()``, then repeatedly ``next = choose(state)``, move,
    ``update(state, next, errp, at_target)`` where ``at_target`` says the person's target was
    reached (the protocol knows it; the learner does not). ``guess`` is the current guess.
    """

    def __init__(self, routes: RouteLearner, rng: np.random.Generator | None = None) -> None:
        if len(routes.targets) < 2:
            raise ValueError("target learning needs at least two targets")
        self.routes = routes
        self.rng = routes.rng if rng is None else rng
        m = len(routes.targets)
        self.qt = np.zeros((m, m))
        self.rt = np.zeros((m, m))
        self.g: int | None = None
        #: Completed iterations and steps of the current one.
        self.iterations = 0
        self.steps = 0

    @property
    def guess(self) -> Cell:
        """The currently guessed target."""
        return self.routes.targets[self._guess_index()]

    def start_iteration(self) -> Cell:
        """Zero Qt and rt and draw a random guess; returns it."""
        self.qt[:] = 0.0
        self.rt[:] = 0.0
        self.g = int(self.rng.integers(len(self.routes.targets)))
        self.steps = 0
        return self.guess

    def choose(self, state: Cell) -> Cell:
        """The next cell: ε-greedy (ε = ``epsilon_target_learning``, 0) on the guess's map."""
        g = self._guess_index()
        return self.routes.choose(state, self.routes.targets[g],
                                  epsilon=self.routes.params.epsilon_target_learning)

    def update(self, state: Cell, next_state: Cell, errp: bool | None, at_target: bool) -> bool:
        """Learn from the move ``state -> next_state``; True when the guess changed.

        ``at_target`` means ``next_state`` is the person's target: the iteration ends.
        ``errp`` None: no decision for this move (its EEG window was lost).
        """
        routes, p = self.routes, self.routes.params
        g = self._guess_index()
        s, s2 = routes.move_indices(state, next_state)
        reached = routes.target_index(next_state) if at_target else -1
        if errp is True:
            nbrs = routes.neighbour_indices[s]
            means = neighbour_means(routes.q[:, s, :], nbrs, s2)
            moved = routes.q[:, s, s2]
            sign = 1.0 if p.switch_reward_sign == "text" else -1.0
            for w in range(len(routes.targets)):
                if w == g:
                    self.rt[:, w] -= moved[w] - means[w]
                else:
                    self.rt[:, w] += sign * (means[w] - moved[w])
        future = self.qt.max(axis=1)
        self.qt[g] = (1.0 - p.target_alpha) * self.qt[g] + p.target_alpha * (
            self.rt[g] + p.target_gamma * future)
        row = self.qt[g]
        new_g = g if row[g] == row.max() else int(np.argmax(row))
        if new_g == g:
            routes.learn(g, s, s2, errp, p.gamma_target_learning, reached == g)
        if at_target and not (new_g == g and reached == g):
            routes.r[reached, s, s2] = p.target_reward
        self.g = new_g
        self.steps += 1
        if at_target:
            self.iterations += 1
            self.g = None
        return new_g != g

    def state_dict(self) -> dict[str, Any]:
        """Target-learning state plus the route maps, as plain JSON-able data."""
        return {"routes": self.routes.state_dict(), "qt": self.qt.tolist(),
                "rt": self.rt.tolist(), "g": self.g, "iterations": self.iterations,
                "steps": self.steps, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.routes.load_state_dict(state["routes"])
        qt, rt = np.asarray(state["qt"], dtype=float), np.asarray(state["rt"], dtype=float)
        if qt.shape != self.qt.shape or rt.shape != self.rt.shape:
            raise ValueError(f"target state has shape {qt.shape}, expected {self.qt.shape}")
        self.qt, self.rt = qt, rt
        self.g = None if state["g"] is None else int(state["g"])
        self.iterations, self.steps = int(state["iterations"]), int(state["steps"])
        self.rng.bit_generator.state = state["rng"]

    def _guess_index(self) -> int:
        if self.g is None:
            raise RuntimeError("no target-learning iteration running: call start_iteration()")
        return self.g
