"""Optional device interfaces the session runner calls when a device declares them.

A device opts in by subclassing the interface as well as its kind; the runner checks with
``isinstance``, so what a device can do is written in its class, not guessed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable
from typing import ClassVar

from errloop.core.runtime.events import Event

__all__ = ["ReplaysHistory"]


class ReplaysHistory(ABC):
    """A device whose output depends on what the session showed before (a simulated
    amplifier's simulated person): a resumed session replays the recorded events of
    :attr:`replayed_events` to it, before it continues, so the device goes on in the state
    the interrupted run left it in. Nothing the replay causes reaches the session."""

    #: The event types the device wants replayed (the others are not even decoded).
    replayed_events: ClassVar[tuple[type[Event], ...]]

    @abstractmethod
    def replay(self, events: Iterable[Event]) -> int:
        """Take the recorded ``events`` (in order) as if they happened; returns how many."""
