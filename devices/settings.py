"""What a driver knows of the session it serves, given at construction.

Drivers never see the whole session config: the assembler builds one
:class:`DeviceSettings` from it, and every driver reads the few fields it needs (where the
cells are, which cells a move may go to, how long a move takes, who the subject is). A
driver built without a session (a test, a bench) gets the defaults of an empty config.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpace, session_cells
from errloop.core.runtime.config import SessionConfig

__all__ = ["DeviceSettings"]


def _default_cells() -> tuple[Cell, ...]:
    return tuple(session_cells(SessionConfig()))


@dataclass(frozen=True)
class DeviceSettings:
    #: Where each grid cell is in the robot's base frame, and the joint limits.
    space: TaskSpace = field(default_factory=TaskSpace)
    #: Every cell a move may go to: those of the session's grids.
    cells: tuple[Cell, ...] = field(default_factory=_default_cells)
    #: Seconds per move between two cells (``[feedback] move_duration_s``).
    move_duration_s: float = 1.0
    #: The subject's id; a simulated amplifier takes its synthetic preset from it.
    subject: str = "S01"
    #: The feedback condition ("V" or "VT"); None outside a session (a simulated
    #: amplifier then keeps its preset's own).
    condition: str | None = None
    #: The session's seed (``[session] seed``); None outside a session. Simulated devices
    #: draw from it, so two sessions of different seeds never share their randomness.
    seed: int | None = None

    @classmethod
    def from_config(cls, config: SessionConfig) -> DeviceSettings:
        """The settings of a session with this config."""
        return cls(
            space=TaskSpace.from_config(config.robot),
            cells=tuple(session_cells(config)),
            move_duration_s=config.feedback.move_duration_s,
            subject=config.session.subject,
            condition=config.session.condition,
            seed=config.session.seed,
        )
