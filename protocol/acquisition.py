"""The session's acquisition: EEG into the recording, the filter and the decoder; the robot
sampled into the recording; stream losses published as device conditions.

It runs as a task for the whole run, on ticks of :data:`ACQUISITION_PERIOD_S` of session
time that lie at the same instants in an interrupted and in a resumed run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from errloop.core.runtime.clock import ClockEvent, Task, spawn_loop
from errloop.core.runtime.events import DeviceCondition, MovementOnset
from errloop.devices.base import Amplifier, SampleChunk, StreamState
from errloop.protocol.run_state import RunState

__all__ = ["ACQUISITION_PERIOD_S", "acquire"]

ACQUISITION_PERIOD_S = 0.1


def acquire(s: RunState, stop: ClockEvent) -> Task:
    """Start moving EEG into the recording and the filter, sampling the robot and watching
    the stream, until ``stop``; the task of it (its error: what ended the acquisition).

    The robot is sampled every period while it moves (from its onset event until a sample
    shows it still) and once a second otherwise: its state is costly to read on a simulated
    arm and does not change at rest. In virtual time the ticks are clock callbacks
    (:func:`~errloop.core.runtime.clock.spawn_loop`): ten a second of session time, none
    wakes a thread.
    """
    acquisition = _Acquisition(s)
    return spawn_loop(s.clock, stop, acquisition.first, acquisition.step, "acquisition")


class _Acquisition:
    def __init__(self, s: RunState) -> None:
        self.s, self.amplifier, self.clock = s, s.devices.amplifier, s.clock
        self.state = StreamState.OK
        self.moving = True
        self.last_robot_t = -np.inf
        self.tick = 0
        self._unsubscribe: Callable[[], None] | None = None

    def _on_onset(self, _event: MovementOnset) -> None:
        self.moving = True

    def first(self) -> float:
        """Everything the amplifier holds (after a resume: the EEG since the interruption);
        the wait until the first tick."""
        self._unsubscribe = self.s.bus.subscribe(MovementOnset, self._on_onset)
        with self._failing():
            while len(chunk := self.amplifier.read(timeout=0.0)):
                _take_eeg(self.s, self.amplifier, chunk)
            self.tick = _tick_index(self.clock.now())
        return self._until_tick()

    def step(self, stopped: bool) -> float | None:
        """One tick (the last once ``stopped``); the wait until the next, or None."""
        with self._failing():
            self._tick()
        if stopped:
            self._end()
            return None
        return self._until_tick()

    def _until_tick(self) -> float:
        return max(0.0, (self.tick + 0.5) * ACQUISITION_PERIOD_S - self.clock.now())

    def _tick(self) -> None:
        s, amplifier, clock = self.s, self.amplifier, self.clock
        self.tick = max(self.tick + 1, _tick_index(clock.now()))  # wall clock: skip missed
        chunk = amplifier.read(timeout=0.0)
        if len(chunk):
            _take_eeg(s, amplifier, chunk)
        if self.moving or clock.now() - self.last_robot_t >= 1.0:
            robot = s.devices.manipulator.state()
            s.recorder.robot(robot.t, robot.tool_position, robot.moving, robot.cell,
                             robot.safety.value)
            self.moving, self.last_robot_t = robot.moving, robot.t
        s.recorder.flush_due(clock.now())
        if amplifier.stream_state is not self.state:
            self.state = amplifier.stream_state
            s.bus.publish(DeviceCondition(t=clock.now(), device=amplifier.name,
                                          condition=self.state.value))

    @contextmanager
    def _failing(self) -> Iterator[None]:
        try:
            yield
        except BaseException as exc:
            # without EEG no trial can be completed: stop the protocol before its next step
            self.s.ctx.control.abort(f"acquisition failed: {exc!r}")
            self._end()
            raise

    def _end(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None


def _tick_index(t: float) -> int:
    """The first acquisition tick after ``t``: ticks lie at ``(k + 0.5) * period`` of session
    time, the same in an interrupted and in a resumed run, and between the protocol's own
    instants (a simulated session's are multiples of 0.5 s), so no tie decides who runs first."""
    return math.floor(t / ACQUISITION_PERIOD_S - 0.5) + 1


def _take_eeg(s: RunState, amplifier: Amplifier, chunk: SampleChunk) -> None:
    """One chunk into the recording, the filter and the decoder (each sample once)."""
    if not np.all(np.isfinite(chunk.data)):
        raise ValueError(f"{amplifier.name} delivered NaN or infinite samples")
    # the recording holds float32: the filter and the decoder see exactly what it holds,
    # so a resume that re-reads it continues them bit for bit
    data = chunk.data.astype(np.float32)
    s.recorder.eeg(data, chunk.timestamps)
    keep = chunk.timestamps > s.fed_until  # a resumed run's filter already holds the rest
    if keep.any():
        data, stamps = data[keep], chunk.timestamps[keep]
        gap = chunk.gap_before and bool(keep[0])
        if s.check_seam:
            gap = gap or stamps[0] - s.fed_until > 1.5 / amplifier.sampling_rate
            s.check_seam = False
        with s.feed_lock:
            filtered = s.signal.feed(data, stamps, gap)
            if s.decoder is not None:  # warm-started from the session's filter
                s.decoder.feed_filtered(filtered, stamps, s.signal.preprocessor, gap)
        s.fed_until = float(stamps[-1])
    if s.observer is not None:
        s.observer.eeg(chunk, amplifier, s.recorder.n_samples)
