"""Online ErrP decoding: live samples + onset events in, one decision per move out.

Usage (the same on the wall clock and in virtual time)::

    decoder = OnlineDecoder(model, bus, clock, amp.channel_names, amp.sampling_rate)
    while running:
        decoder.pump(amp, timeout=0.5)     # or decoder.feed(chunk) with chunks you read
    decoder.close()

The decoder subscribes to the onset event type (``MoveCommanded`` by default, or
``CursorShown``) on the bus and remembers each onset ``t``. Every chunk fed is
pre-processed with carried filter state (:class:`StreamingPreprocessor` — the very filter
the calibration data went through), buffered, and every pending move whose window
``[t + delay, t + delay + window)`` is now complete is classified immediately. It
publishes :class:`~errloop.core.runtime.events.ErrPDecision` stamped with ``clock.now()`` and
``latency`` = decision time − timestamp of the window's last sample, or
:class:`~errloop.core.runtime.events.ErrPWindowLost` with the reason when the window cannot be
had (gap in the stream, onset older than the buffer). It owns no thread: it runs in the
thread that feeds it, so in a :class:`VirtualClock` session it is driven by the chunks.

With an ``adaptation`` (:class:`~errloop.core.decoding.adaptation.FeatureAdaptation`) the features
of each decided move's windows (one per window offset the adaptation tracks; the decision
combines their copies' scores, :meth:`FeatureAdaptation.decision`, and ``delay`` is the
calibrated delay plus the offsets' weighted mean) are kept until the protocol calls
:meth:`OnlineDecoder.learn` with the move's label (route learning) or None (target
learning), after the decision; the update is published as
:class:`~errloop.core.runtime.events.DecoderUpdated` (and so recorded).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from errloop.core.decoding.adaptation import FeatureAdaptation
from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.decoding.epochs import find_window
from errloop.core.decoding.model import ErrPModel
from errloop.core.decoding.preprocessing import StreamingPreprocessor
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.events import (
    DecoderUpdated,
    ErrPDecision,
    ErrPWindowLost,
    Event,
    EventBus,
    MoveCommanded,
)

__all__ = ["OnlineDecoder"]


@dataclass
class _Pending:
    trial: int
    onset: float


class OnlineDecoder:
    """Classifies the window at the model's delay after every onset event.

    ``dtype`` is that of the filtered samples kept for the windows (a session keeps float32,
    as its calibration epochs are).
    """

    def __init__(
        self,
        model: ErrPModel,
        bus: EventBus,
        clock: Clock,
        channel_names: Sequence[str],
        sampling_rate: float,
        onset_event: type[Event] = MoveCommanded,
        buffer_s: float = 10.0,
        band: tuple[float, float] = (1.0, 10.0),
        adaptation: FeatureAdaptation | None = None,
        dtype: type = np.float64,
    ) -> None:
        model.check_stream(channel_names, sampling_rate)
        self.model = model
        self.bus = bus
        self.clock = clock
        self.sampling_rate = float(sampling_rate)
        n_channels = len(model.channel_names)
        self._pre = StreamingPreprocessor(self.sampling_rate, n_channels, band)
        self._source: StreamingPreprocessor | None = None  # checked by feed_filtered
        #: window offsets (samples after the delay) an adaptation tracks; decisions wait for
        #: the latest one's window
        self._offsets = adaptation.offsets if adaptation is not None else (0,)
        self._span = model.window_samples + self._offsets[-1]
        needed = model.start_sample + self._span
        capacity = max(int(buffer_s * self.sampling_rate), needed + int(self.sampling_rate))
        self._buffer = SampleRingBuffer(capacity, n_channels, dtype=dtype)
        self._piece = capacity - needed
        self._window_offset = model.delay
        self._window_end = model.delay + self._span / self.sampling_rate
        self._pending: list[_Pending] = []
        self._lock = threading.Lock()
        self._gap_at: list[float] = []  # timestamps of the first sample after each gap
        self.decisions: list[ErrPDecision] = []
        self.lost: list[ErrPWindowLost] = []
        self.adaptation = adaptation
        #: prepared features of decided windows not yet learned from (adaptive decoding only)
        self._features: dict[int, np.ndarray] = {}
        self._model_lock = threading.Lock()  # decisions (feeding thread) vs updates (protocol)
        self._unsubscribe = bus.subscribe(onset_event, self._on_event)

    def _on_event(self, event: Event) -> None:
        self.add_onset(event.t, int(getattr(event, "trial", 0)))

    def add_onset(self, t: float, trial: int) -> None:
        """Register a move whose onset (time zero of the epoch) was at ``t``."""
        with self._lock:
            self._pending.append(_Pending(trial, float(t)))

    def warm_start(self, preprocessor: StreamingPreprocessor, filtered: np.ndarray,
                   timestamps: np.ndarray, gaps: Sequence[float] = ()) -> None:
        """Continue from a filter that already ran over the stream (the session's own):
        its state, the newest of its ``filtered`` samples and the stream's gap times.

        A decoder started this way decides exactly as one fed the whole stream would, so a
        resumed session's decoder is the uninterrupted session's.
        """
        _check_same_filter(preprocessor, self._pre)
        self._pre.load_state(preprocessor)
        keep = min(len(timestamps), self._buffer.capacity)
        if keep:
            self._buffer.append(filtered[-keep:], timestamps[-keep:])
        self._gap_at = [float(g) for g in gaps]

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def feed(
        self, data: np.ndarray, timestamps: np.ndarray, gap_before: bool = False
    ) -> list[ErrPDecision]:
        """Add samples (n, channels) with their timestamps; returns the decisions made."""
        data = np.asarray(data, dtype=float)
        timestamps = np.asarray(timestamps, dtype=float)
        if len(timestamps) == 0:
            return []
        if gap_before:
            # the carried filter state belongs to samples before the gap
            self._pre.reset()
            self._gap_at.append(float(timestamps[0]))
        return self._take_filtered(self._pre.process(data), timestamps)

    def feed_filtered(self, filtered: np.ndarray, timestamps: np.ndarray,
                      preprocessor: StreamingPreprocessor,
                      gap_before: bool = False) -> list[ErrPDecision]:
        """Add samples that ``preprocessor`` — the decoder's band-pass over the same stream,
        which the decoder was warm-started from (:meth:`warm_start`) — just filtered; the
        decisions are those :meth:`feed` of the raw samples makes, without filtering twice."""
        timestamps = np.asarray(timestamps, dtype=float)
        if len(timestamps) == 0:
            return []
        if preprocessor is not self._source:
            _check_same_filter(preprocessor, self._pre)
            self._source = preprocessor
        if gap_before:
            self._gap_at.append(float(timestamps[0]))
        self._pre.load_state(preprocessor)  # where the stream is, should it be fed raw again
        return self._take_filtered(np.asarray(filtered, dtype=float), timestamps)

    def _take_filtered(self, filtered: np.ndarray, timestamps: np.ndarray) -> list[ErrPDecision]:
        made: list[ErrPDecision] = []
        # a chunk longer than the buffer's slack is taken in pieces, so no window in it is lost
        for i in range(0, len(filtered), self._piece):
            self._buffer.append(filtered[i : i + self._piece], timestamps[i : i + self._piece])
            made.extend(self._decide())
        horizon = float(timestamps[-1]) - self._buffer.capacity / self.sampling_rate - 1.0
        self._gap_at = [g for g in self._gap_at if g > horizon]
        return made

    def feed_chunk(self, chunk) -> list[ErrPDecision]:
        """Feed a :class:`~errloop.devices.base.SampleChunk`."""
        return self.feed(chunk.data, chunk.timestamps, chunk.gap_before)

    def pump(self, amplifier, timeout: float) -> list[ErrPDecision]:
        """Read one chunk from ``amplifier`` (waiting at most ``timeout``) and feed it."""
        return self.feed_chunk(amplifier.read(timeout))

    def _decide(self) -> list[ErrPDecision]:
        last = self._buffer.last_timestamp()
        if last is None:
            return []
        period = 1.0 / self.sampling_rate
        with self._lock:
            ready = [p for p in self._pending if p.onset + self._window_end - period <= last + 1e-9]
            self._pending = [p for p in self._pending if p not in ready]
        if not ready:
            return []
        # only the tail that reaches back to the earliest window start (plus jitter margin)
        earliest = min(p.onset for p in ready) + self._window_offset
        n_back = int(np.ceil((last - earliest) * self.sampling_rate)) + 16
        data, stamps = self._buffer.latest(min(n_back, len(self._buffer)))
        made = []
        n, w = self._span, self.model.window_samples
        for p in sorted(ready, key=lambda p: p.onset):
            start_t = p.onset + self._window_offset
            reason = ""
            i0 = -1
            if len(stamps) and stamps[0] > start_t + period / 2:
                reason = "window start is no longer buffered"
            elif np.searchsorted(stamps, start_t - 1e-9 * period) + n > len(stamps):
                with self._lock:  # not all samples yet (timestamps jitter): wait for more
                    self._pending.append(p)
                continue
            else:
                i0, reason = find_window(stamps, start_t, n, self.sampling_rate)
            if not reason and any(start_t - 1.0 < g <= start_t + n * period for g in self._gap_at):
                reason = "stream gap within 1 s before or inside the window (filter restarted)"
            if reason:
                lost = ErrPWindowLost(t=self.clock.now(), trial=p.trial, reason=reason)
                self.lost.append(lost)
                self.bus.publish(lost)
                continue
            span = data[i0 : i0 + n].T
            decoder = self.model.decoder
            with self._model_lock:
                features = decoder.prepare(np.stack([span[:, o : o + w] for o in self._offsets]))
                if self.adaptation is None:
                    offset, score = 0.0, float(decoder.decision_function(features)[0])
                else:
                    offset, score = self.adaptation.offset, self.adaptation.decision(features)
                    self._features[p.trial] = features
            now = self.clock.now()
            decision = ErrPDecision(
                t=now,
                trial=p.trial,
                is_error=score > 0,
                score=score,
                delay=self.model.delay + offset / self.sampling_rate,
                latency=now - float(stamps[i0 + n - 1]),
            )
            self.decisions.append(decision)
            made.append(decision)
            self.bus.publish(decision)
        return made

    def learn(self, trial: int, label: bool | None) -> DecoderUpdated | None:
        """After ``trial``'s decision: adapt on its window with the move's label (None when
        unknown). Nothing happens without an adaptation, for a lost window, or when the mode
        does not use such a window; returns the published update."""
        if self.adaptation is None:
            return None
        with self._model_lock:
            features = self._features.pop(trial, None)
            self._features = {k: v for k, v in self._features.items() if k > trial}
            if features is None:
                return None
            step = self.adaptation.update(features, label)
        if step is None:
            return None
        event = DecoderUpdated(t=self.clock.now(), trial=trial, kind=step.kind,
                               label=step.label, size=step.size,
                               updates=self.adaptation.updates,
                               offset_s=self.adaptation.offset / self.sampling_rate)
        self.bus.publish(event)
        return event

    def close(self) -> None:
        """Stop listening for onsets; moves still pending are reported lost."""
        self._unsubscribe()
        with self._lock:
            pending, self._pending = self._pending, []
        for p in pending:
            lost = ErrPWindowLost(t=self.clock.now(), trial=p.trial, reason="decoder closed")
            self.lost.append(lost)
            self.bus.publish(lost)


def _check_same_filter(given: StreamingPreprocessor, own: StreamingPreprocessor) -> None:
    if given.sos.shape != own.sos.shape or not np.array_equal(given.sos, own.sos):
        raise ValueError("the decoder continues only from a preprocessor with its own "
                         "band-pass")
