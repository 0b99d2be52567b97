"""The session's acquisition: EEG into the recording, the filter and the decoder; the robot
sampled into the recording; stream losses published as device conditions.

It runs in its own task for the whole run, on ticks of :data:`ACQUISITION_PERIOD_S` of
session time that lie at the same instants in an interrupted and in a resumed run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from errloop.core.runtime.clock import Clock, ClockEvent
from errloop.core.runtime.events import DeviceCondition, MovementOnset
from errloop.devices.base import Amplifier, SampleChunk, StreamState
from errloop.protocol.run_state import RunState

__all__ = ["ACQUISITION_PERIOD_S", "acquire"]

ACQUISITION_PERIOD_S = 0.1


def acquire(s: RunState, stop: ClockEvent) -> None:
    """Move EEG into the recording and the filter; sample the robot; watch the stream.

    The robot is sampled every period while it moves (from its onset event until a sample
    shows it still) and once a second otherwise: its state is costly to read on a simulated
    arm and does not change at rest.
    """
    amplifier, clock = s.devices.amplifier, s.clock
    state = StreamState.OK
    moving = [True]
    unsubscribe = s.bus.subscribe(MovementOnset, lambda e: moving.__setitem__(0, True))
    last_robot_t = -np.inf
    try:
        _acquire_loop(s, stop, amplifier, clock, state, moving, last_robot_t)
    except BaseException as exc:
        # without EEG no trial can be completed: stop the protocol before its next step
        s.ctx.control.abort(f"acquisition failed: {exc!r}")
        raise
    finally:
        unsubscribe()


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


def _acquire_loop(s: RunState, stop: ClockEvent, amplifier: Any, clock: Clock,
                  state: StreamState, moving: list[bool], last_robot_t: float) -> None:
    # first everything the amplifier holds (after a resume: the EEG since the interruption)
    while len(chunk := amplifier.read(timeout=0.0)):
        _take_eeg(s, amplifier, chunk)
    tick = _tick_index(clock.now())
    while True:
        stopped = clock.wait(stop, max(0.0, (tick + 0.5) * ACQUISITION_PERIOD_S - clock.now()))
        tick = max(tick + 1, _tick_index(clock.now()))  # on the wall clock, skip missed ticks
        chunk = amplifier.read(timeout=0.0)
        if len(chunk):
            _take_eeg(s, amplifier, chunk)
        if moving[0] or clock.now() - last_robot_t >= 1.0:
            robot = s.devices.manipulator.state()
            s.recorder.robot(robot.t, robot.tool_position, robot.moving, robot.cell,
                             robot.safety.value)
            moving[0], last_robot_t = robot.moving, robot.t
        s.recorder.flush_due(clock.now())
        if amplifier.stream_state is not state:
            state = amplifier.stream_state
            s.bus.publish(DeviceCondition(t=clock.now(), device=amplifier.name,
                                          condition=state.value))
        if stopped:
            return
