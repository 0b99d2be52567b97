"""What watches a running session from outside the protocol (the GUI).

The protocol names no user interface: whoever starts a session (the CLI) passes an
observer, and the session tells it what it shows. Calls come from the session's threads
(acquisition, phases) and must not block.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from errloop.core.learning.grids import Cell, Grid
from errloop.devices.base import Amplifier, SampleChunk

if TYPE_CHECKING:
    from errloop.protocol.assembly import SessionRig

__all__ = ["SessionObserver"]


class SessionObserver(ABC):
    @abstractmethod
    def started(self, rig: SessionRig) -> None:
        """The session's devices are open and it is about to run (serve, subscribe...)."""

    @abstractmethod
    def eeg(self, chunk: SampleChunk, amplifier: Amplifier, recorded: int) -> None:
        """A chunk the session took; ``recorded``: samples in the recording so far."""

    @abstractmethod
    def learners(self, qmaps: Mapping[Cell, np.ndarray], grid: Grid,
                 guessed: Cell | None) -> None:
        """The route learner's Q-maps per target after a testing step, and the target
        learner's guess once it has one."""

    @abstractmethod
    def stopped(self) -> None:
        """The session ended (finished or not); release what :meth:`started` took."""
