"""What the operator sees: live EEG, running error/correct averages, decoder outputs, Q-maps,
learning curves, device health — gathered from the session's events and pushed data.

Everything here is plain data (JSON-ready dicts); :class:`~errloop.ui.server.UiServer`
sends it to the operator's browsers. Thread-safe: the session publishes from its threads.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.learning.grids import Cell, Grid
from errloop.core.runtime.events import (
    CursorShown,
    DeviceCondition,
    ErrPDecision,
    Event,
    IterationEnded,
    MoveCommanded,
    MovementOnset,
    PhaseChanged,
    TrialStarted,
    VibrationStarted,
)
from errloop.core.runtime.phases import ControlState, phase_label

__all__ = ["Dashboard", "RunningAverages"]


class RunningAverages:
    """Error and correct averages of one channel, epoched around each command.

    An epoch ``[t + start, t + stop)`` is added once the EEG covering it has arrived; it
    is resampled onto a fixed time axis so jittered sample times do not smear the average.
    """

    def __init__(self, rate: float, start: float = -0.2, stop: float = 1.0) -> None:
        if rate <= 0 or stop <= start:
            raise ValueError("RunningAverages needs rate > 0 and stop > start")
        self.axis = np.arange(start, stop, 1.0 / rate)
        self.start, self.stop = start, stop
        self.sums = {True: np.zeros(len(self.axis)), False: np.zeros(len(self.axis))}
        self.counts = {True: 0, False: 0}
        self._pending: deque[tuple[float, bool]] = deque()

    def command(self, t: float, is_error: bool) -> None:
        self._pending.append((t, is_error))

    def feed(self, buffer: SampleRingBuffer, channel: int) -> int:
        """Add every pending epoch the buffer now covers; returns how many were added."""
        last = buffer.last_timestamp()
        added = 0
        while self._pending and last is not None and self._pending[0][0] + self.stop <= last:
            t0, is_error = self._pending.popleft()
            data, stamps = buffer.since(t0 + self.start - 0.05)
            if len(stamps) < 2 or stamps[0] > t0 + self.start:
                continue  # the buffer no longer holds the start of this epoch
            epoch = np.interp(t0 + self.axis, stamps, data[:, channel])
            epoch = epoch - epoch[self.axis < 0].mean() if np.any(self.axis < 0) else epoch
            self.sums[is_error] += epoch
            self.counts[is_error] += 1
            added += 1
        return added

    def to_message(self, channel_name: str) -> dict[str, Any]:
        def mean(flag: bool) -> list[float] | None:
            n = self.counts[flag]
            return None if n == 0 else np.round(self.sums[flag] / n, 3).tolist()

        return {
            "type": "averages", "channel": channel_name,
            "axis": np.round(self.axis, 4).tolist(),
            "error": mean(True), "correct": mean(False),
            "n_error": self.counts[True], "n_correct": self.counts[False],
        }


class Dashboard:
    """Aggregates for the operator's view; every ``*_message`` method returns a JSON dict."""

    def __init__(self, eeg_seconds: float = 5.0, average_channel: str = "FCz",
                 max_decisions: int = 20, display_points: int = 500) -> None:
        self.eeg_seconds, self.average_channel = eeg_seconds, average_channel
        self.display_points = display_points
        self._lock = threading.Lock()
        self.phase = "idle"
        self.control = "running"
        self.trial = 0
        self.iteration = 0
        self.awaiting_start = False
        self.health: dict[str, dict[str, Any]] = {}
        self.decisions: deque[dict[str, Any]] = deque(maxlen=max_decisions)
        self.curves: dict[str, list[int]] = {}
        self.display_latency: deque[float] = deque(maxlen=200)
        self._commands: dict[int, float] = {}
        self.qmaps: dict[str, Any] | None = None
        self.channel_names: tuple[str, ...] = ()
        self.rate = 0.0
        self._eeg: SampleRingBuffer | None = None
        self.averages: RunningAverages | None = None
        self._early_commands: deque[tuple[float, bool]] = deque(maxlen=100)

    # -------------------------------------------------------------------- events

    def apply(self, event: Event) -> set[str]:
        """Fold an event in; returns the names of the messages that changed."""
        with self._lock:
            if isinstance(event, PhaseChanged):
                if isinstance(event.phase, ControlState):
                    self.control = event.phase.value
                else:
                    self.phase = phase_label(event.phase)
                return {"state"}
            if isinstance(event, TrialStarted):
                self.trial, self.iteration = event.trial, event.iteration
                return {"state"}
            if isinstance(event, MoveCommanded):
                self._commands[event.trial] = event.t
                if len(self._commands) > 100:
                    self._commands.pop(min(self._commands))
                if self.averages is not None:
                    self.averages.command(event.t, event.is_error)
                else:  # no EEG yet: epoch it once the rate is known
                    self._early_commands.append((event.t, event.is_error))
                return set()
            if isinstance(event, CursorShown) and event.source == "display":
                t_cmd = self._commands.get(event.trial)
                if t_cmd is not None:
                    self.display_latency.append(event.t - t_cmd)
                return {"health"}
            if isinstance(event, ErrPDecision):
                self.decisions.appendleft({
                    "t": event.t, "trial": event.trial, "is_error": event.is_error,
                    "score": round(event.score, 4), "delay": event.delay,
                    "latency": round(event.latency, 4),
                })
                return {"decisions"}
            if isinstance(event, IterationEnded):
                self.curves.setdefault(event.phase, []).append(event.steps)
                return {"curves"}
            if isinstance(event, VibrationStarted):  # the cuffs acknowledged a command
                entry = self.health.setdefault("cuffs", {})
                entry["acks"] = entry.get("acks", 0) + 1
                entry["ack_ms"] = round((event.t - event.sent_t) * 1e3, 1)
                return {"health"}
            if isinstance(event, MovementOnset) and event.trial > 0:
                entry = self.health.setdefault("arm", {})
                entry["moves"] = entry.get("moves", 0) + 1
                t_cmd = self._commands.get(event.trial)
                if t_cmd is not None:
                    entry["onset_ms"] = round((event.t - t_cmd) * 1e3, 1)
                return {"health"}
            if isinstance(event, DeviceCondition):
                entry = self.health.setdefault(event.device, {})
                entry.update(condition=event.condition, detail=event.detail, t=event.t)
                return {"health"}
        return set()

    def set_health(self, device: str, **fields: Any) -> None:
        """Device figures (stream rate, lost samples, link status, cuff acks, ...)."""
        with self._lock:
            self.health.setdefault(device, {}).update(fields)

    def set_qmaps(self, qmaps: Mapping[Cell, np.ndarray], grid: Grid,
                  guessed: Cell | None = None) -> None:
        """Route maps per target: per cell the best Q over its neighbours (what the learner
        would pick), plus the greedy next cell."""
        index = grid.index
        maps = []
        for target, q in qmaps.items():
            q = np.asarray(q, dtype=float)
            if q.shape != (len(grid), len(grid)):
                raise ValueError(f"Q-map for target {target}: expected shape "
                                 f"{(len(grid), len(grid))}, got {q.shape}")
            values, greedy = [], []
            for cell in grid.cells:
                nbrs = grid.neighbours(cell)
                row = [q[index[cell], index[n]] for n in nbrs]
                best = int(np.argmax(row))
                values.append(round(float(row[best]), 3))
                greedy.append(list(nbrs[best]))
            maps.append({"target": list(target), "values": values, "greedy": greedy})
        with self._lock:
            self.qmaps = {"type": "qmaps", "grid": grid.name,
                          "cells": [list(c) for c in grid.cells], "maps": maps,
                          "guessed": list(guessed) if guessed is not None else None}

    # ----------------------------------------------------------------------- EEG

    def push_eeg(self, data: np.ndarray, timestamps: np.ndarray,
                 channel_names: Sequence[str], rate: float) -> None:
        data = np.asarray(data, dtype=float)
        with self._lock:
            if self._eeg is None or tuple(channel_names) != self.channel_names:
                self.channel_names, self.rate = tuple(channel_names), float(rate)
                capacity = max(int(rate * max(self.eeg_seconds, 2.5)), 16)
                self._eeg = SampleRingBuffer(capacity, len(channel_names))
                self.averages = RunningAverages(rate)
                for t, is_error in self._early_commands:
                    self.averages.command(t, is_error)
                self._early_commands.clear()
            self._eeg.append(data, np.asarray(timestamps, dtype=float))
            if self.averages is not None and self.average_channel in self.channel_names:
                self.averages.feed(self._eeg, self.channel_names.index(self.average_channel))

    # ------------------------------------------------------------------ messages

    def state_message(self) -> dict[str, Any]:
        with self._lock:
            return {"type": "state", "phase": self.phase, "control": self.control,
                    "trial": self.trial, "iteration": self.iteration,
                    "awaiting_start": self.awaiting_start}

    def health_message(self) -> dict[str, Any]:
        with self._lock:
            lat = np.asarray(self.display_latency)
            display = None if not len(lat) else {
                "n": len(lat), "median_ms": round(float(np.median(lat)) * 1e3, 2),
                "max_ms": round(float(lat.max()) * 1e3, 2)}
            return {"type": "health", "devices": {k: dict(v) for k, v in self.health.items()},
                    "display_latency": display}

    def eeg_message(self) -> dict[str, Any] | None:
        with self._lock:
            if self._eeg is None or len(self._eeg) == 0:
                return None
            data, stamps = self._eeg.since((self._eeg.last_timestamp() or 0.0) - self.eeg_seconds)
            step = max(1, len(stamps) // self.display_points)
            data, stamps = data[::step], stamps[::step]
            return {"type": "eeg", "channels": list(self.channel_names),
                    "t": np.round(stamps - stamps[-1], 4).tolist(),
                    "data": np.round(data.T, 2).tolist(), "seconds": self.eeg_seconds}

    def averages_message(self) -> dict[str, Any] | None:
        with self._lock:
            if self.averages is None:
                return None
            return self.averages.to_message(self.average_channel)

    def decisions_message(self) -> dict[str, Any]:
        with self._lock:
            return {"type": "decisions", "latest": list(self.decisions)}

    def curves_message(self) -> dict[str, Any]:
        with self._lock:
            return {"type": "curves", "steps": {k: list(v) for k, v in self.curves.items()}}

    def qmaps_message(self) -> dict[str, Any] | None:
        with self._lock:
            return None if self.qmaps is None else dict(self.qmaps)

    def message(self, name: str) -> dict[str, Any] | None:
        """The message :meth:`apply` names as changed (``"state"``, ``"health"``, ...)."""
        return {"state": self.state_message, "health": self.health_message,
                "decisions": self.decisions_message, "curves": self.curves_message}[name]()

    def all_messages(self) -> list[dict[str, Any]]:
        out = [self.state_message(), self.health_message(), self.decisions_message(),
               self.curves_message()]
        for extra in (self.eeg_message(), self.averages_message(), self.qmaps_message()):
            if extra is not None:
                out.append(extra)
        return out

