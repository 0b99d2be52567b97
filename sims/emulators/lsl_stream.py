"""A live synthetic "amplifier" on LSL: synthetic EEG plus the task's markers, in real time.

A simulated person watches a training-like task (a move every ``interval_s`` on the 1-D
grid, 25 % errors); the synthetic EEG with their responses goes out as an LSL EEG
stream and every task event as an LSL marker stream, both timestamped on LSL's clock.
Any LSL tool - a recorder, a viewer, mne-lsl, errloop's own ``lsl://`` amplifier - sees
a lab amplifier with stimulus markers.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from errloop.core.learning.grids import line_grid
from errloop.core.learning.move_plan import plan_move
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import CursorShown, EventBus, MoveCommanded, TrialStarted
from errloop.devices.base import DeviceContext
from errloop.devices.lsl.lsl_outlet import EEGOutlet, EventMarkerOutlet
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.person import PersonModel, SimulatedPerson
from errloop.sims.subjects.presets import subject_eeg

__all__ = ["SimStreamer", "StreamSettings"]


@dataclass(frozen=True)
class StreamSettings:
    name: str = "errloop-sim"
    subject: str = "S01"
    seed: int = 1
    rate: float = 256.0
    interval_s: float = 2.5  # between moves
    error_rate: float = 0.25
    markers: bool = True
    chunk_s: float = 0.02  # push period
    lead_s: float = 1.0  # EEG before the first move


class SimStreamer:
    """Runs the synthetic amplifier and task on its own thread until :meth:`stop`."""

    def __init__(self, settings: StreamSettings, person: PersonModel | None = None) -> None:
        self.settings = settings
        self.clock = WallClock()
        self.bus = EventBus()
        generator = subject_eeg(settings.subject, settings.seed, sampling_rate=settings.rate)
        self.amplifier = SimAmplifier(DeviceContext(self.clock, self.bus), generator)
        # a stream runs indefinitely: no attention drift unless asked for
        self.person = SimulatedPerson(self.bus, self.amplifier,
                                      person or PersonModel(lapse_end=None, task_change=None))
        self.eeg = EEGOutlet(settings.name, generator.channel_names, settings.rate,
                             source_id=f"{settings.name}-eeg")
        self.markers = (EventMarkerOutlet(self.bus, f"{settings.name}-markers",
                                          source_id=f"{settings.name}-markers")
                        if settings.markers else None)
        self.trials = 0
        self._rng = np.random.default_rng([settings.seed, 5])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def start(self) -> None:
        self.amplifier.open()
        self._thread = threading.Thread(target=self._guarded, name="errloop-sim-stream",
                                        daemon=True)
        self._thread.start()

    def _guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - re-raised by stop() / check()
            self._error = exc

    def _run(self) -> None:
        s = self.settings
        grid = line_grid(7, "horizontal")
        cell, target = grid.start, grid.target_pairs[0][0]
        next_move = self.amplifier.t0 + s.lead_s
        while not self._stop.is_set():
            now = self.clock.now()
            while now >= next_move:  # events first, so responses precede their samples
                if cell == target:
                    cell = grid.start
                    target = grid.target_pairs[0][int(self._rng.integers(2))]
                nxt = plan_move(grid, cell, target, s.error_rate, self._rng)
                self.trials += 1
                t = next_move
                self.bus.publish(TrialStarted(t=t, phase="stream", trial=self.trials,
                                              iteration=0))
                self.bus.publish(MoveCommanded(
                    t=t, phase="stream", trial=self.trials, from_cell=cell, to_cell=nxt,
                    direction=grid.direction(cell, nxt), target=target,
                    is_error=grid.is_error(cell, nxt, target)))
                self.bus.publish(CursorShown(t=t, trial=self.trials, cell=nxt))
                cell = nxt
                next_move += s.interval_s
            chunk = self.amplifier.read(timeout=0.0)
            self.eeg.push(chunk.data, chunk.timestamps)
            self._stop.wait(s.chunk_s)

    def check(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"the synthetic stream failed: {self._error!r}") from self._error

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise RuntimeError("the synthetic stream did not stop within 5 s")
            self._thread = None
        self.person.close()
        if self.markers is not None:
            self.markers.close()
        self.eeg.close()
        self.amplifier.close()
        self.check()
