"""What the person sees, derived from session events: the grid, the target, the cursor.

Rules (paper §2): training shows the 1-D line (its orientation follows the moves), route
learning and target learning show the diamond; the target is green except in target
learning, where the person keeps it in mind and it is hidden; the red cursor jumps to the
commanded cell at command time (the protocol's ``CursorShown``), and follows the robot
back to the start between iterations (not a trial, so no report).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from typing import Any

from errloop.core.learning.grids import Cell, Grid, diamond_grid, line_grid
from errloop.core.robot.overlay import Homography
from errloop.core.runtime.events import (
    CursorShown,
    Event,
    MoveCommanded,
    MovementOnset,
    PhaseChanged,
)
from errloop.core.runtime.phases import ControlState, Machine, MachineState, SessionPhase

__all__ = ["PersonScene", "SceneState", "grid_layout", "phase_of"]

#: Phases in which the target is hidden from the person.
HIDDEN_TARGET_PHASES = frozenset({SessionPhase.TARGET_LEARNING})
DIAMOND_PHASES = frozenset({SessionPhase.ROUTE_LEARNING, SessionPhase.TARGET_LEARNING,
                            Machine.TESTING})


def phase_of(event: PhaseChanged) -> str | None:
    """The protocol phase of a ``PhaseChanged`` (a machine's state counts as its machine's
    name: training.ready -> "training"); None for control-state changes."""
    phase = event.phase
    if isinstance(phase, ControlState):
        return None
    return phase.machine.value if isinstance(phase, MachineState) else phase.value


@dataclass(frozen=True)
class SceneState:
    grid: Grid
    phase: str
    target: Cell | None
    target_visible: bool
    cursor: Cell | None
    cursor_seq: int  # increments on every reported cursor change
    trial: int

    def to_message(self) -> dict[str, Any]:
        return {
            "type": "scene",
            "grid": self.grid.name,
            "phase": self.phase,
            "target": list(self.target) if self.target and self.target_visible else None,
            "cursor": list(self.cursor) if self.cursor is not None else None,
            "cursor_seq": self.cursor_seq,
            "trial": self.trial,
        }


def grid_layout(grid: Grid, homography: Homography) -> dict[str, Any]:
    """The grid in pixels for the browser: cell positions and the edges between neighbours."""
    pixels = homography.project(grid.cells)
    index = grid.index
    edges = sorted(
        {tuple(sorted((index[c], index[n]))) for c in grid.cells for n in grid.neighbours(c)}
    )
    return {
        "type": "layout",
        "grid": grid.name,
        "size": list(homography.size),
        "cells": [list(c) for c in grid.cells],
        "pixels": [[round(float(u), 2), round(float(v), 2)] for u, v in pixels],
        "edges": [list(e) for e in edges],
    }


class PersonScene:
    """Thread-safe scene model; :meth:`apply` returns the new state when it changed."""

    def __init__(self, line_length: int = 7, diamond_radius: int = 3) -> None:
        self.line_length, self.diamond_radius = line_length, diamond_radius
        self._lock = threading.Lock()
        self._state = SceneState(grid=line_grid(line_length, "horizontal"), phase="idle",
                                 target=None, target_visible=True, cursor=(0, 0),
                                 cursor_seq=0, trial=0)

    @property
    def state(self) -> SceneState:
        return self._state

    def show(
        self, grid: Grid | None = None, target: Cell | None = None,
        target_visible: bool | None = None,
    ) -> SceneState:
        """Set the scene explicitly (the session runner's override of the event rules)."""
        with self._lock:
            s = self._state
            self._state = replace(
                s, grid=grid or s.grid, target=target if target is not None else s.target,
                target_visible=s.target_visible if target_visible is None else target_visible,
            )
            return self._state

    def _grid_for(self, phase: str, move: MoveCommanded | None, current: Grid) -> Grid:
        if phase in DIAMOND_PHASES:
            return current if current.name.startswith("diamond") else diamond_grid(
                self.diamond_radius)
        if move is not None:
            vertical = move.direction in ("up", "down")
            orientation = "vertical" if vertical else "horizontal"
            wanted = line_grid(self.line_length, orientation)
            return current if current.name == wanted.name else wanted
        return current

    def apply(self, event: Event) -> SceneState | None:
        with self._lock:
            s = self._state
            new = s
            if isinstance(event, PhaseChanged):
                phase = phase_of(event)
                if phase is not None and phase != s.phase:
                    new = replace(s, phase=phase, grid=self._grid_for(phase, None, s.grid),
                                  target_visible=phase not in HIDDEN_TARGET_PHASES)
            elif isinstance(event, MoveCommanded):
                phase = event.phase
                new = replace(s, phase=phase, target=tuple(event.target),
                              grid=self._grid_for(phase, event, s.grid),
                              target_visible=phase not in HIDDEN_TARGET_PHASES)
            elif isinstance(event, CursorShown) and event.source == "protocol":
                new = replace(s, cursor=tuple(event.cell), cursor_seq=s.cursor_seq + 1,
                              trial=event.trial)
            elif isinstance(event, MovementOnset) and event.trial == 0:
                new = replace(s, cursor=tuple(event.cell))
            if new == s:
                return None
            self._state = new
            return new
