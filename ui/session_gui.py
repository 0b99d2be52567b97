"""The GUI as a session observer: ``errloop run --ui`` passes one to the session runner.

It serves :class:`~errloop.ui.server.UiServer` (person's and operator's views, see
``[gui]``) on the session's bus, controls and devices from the moment they are open, and
hands it the EEG, the device health and the learners as the session reports them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from errloop.core.learning.grids import Cell, Grid
from errloop.devices.base import Amplifier, SampleChunk
from errloop.protocol.assembly import SessionRig
from errloop.protocol.observer import SessionObserver
from errloop.ui.server import UiServer

__all__ = ["SessionGui"]


class SessionGui(SessionObserver):
    def __init__(self, **options: Any) -> None:
        #: :meth:`UiServer.for_session` overrides (``host=``, ``port=``, ``token=``...).
        self.options = options
        self.server: UiServer | None = None

    def _serving(self) -> UiServer:
        if self.server is None:
            raise RuntimeError("the session GUI is told about a session it was not started for")
        return self.server

    def started(self, rig: SessionRig) -> None:
        self.server = UiServer.for_session(rig.config, rig.bus, rig.control, rig.clock,
                                           rig.devices, **self.options)
        self.server.start()

    def eeg(self, chunk: SampleChunk, amplifier: Amplifier, recorded: int) -> None:
        server = self._serving()
        server.push_eeg(chunk.data, chunk.timestamps, amplifier.channel_names,
                        amplifier.sampling_rate)
        server.set_health(amplifier.name, stream=amplifier.stream_state.value,
                          samples=recorded, gap=bool(chunk.gap_before))

    def learners(self, qmaps: Mapping[Cell, np.ndarray], grid: Grid,
                 guessed: Cell | None) -> None:
        self._serving().push_qmaps(qmaps, grid, guessed)

    def stopped(self) -> None:
        if self.server is not None:
            self.server.stop()
