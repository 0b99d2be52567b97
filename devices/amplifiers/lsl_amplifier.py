"""LSL amplifier: any EEG stream on the lab network behind the ``Amplifier`` interface.

``lsl://?name=gUSBamp&type=EEG&source_id=...`` resolves the stream (within the open
timeout), checks it against the configured montage (channel count, labels, rate, format)
and pulls small chunks on its own thread into a bounded ring buffer. Timestamps are
mapped to the session clock with ``time_correction()`` (offsets refreshed and kept in
:attr:`LSLAmplifier.clock_offsets`). A stream that stalls or vanishes is reported within
``stall_s`` as a ``stream_lost`` :class:`DeviceCondition` and :attr:`stream_state` LOST;
the driver keeps looking for it, reconnects when it is back (``ok``) and marks the gap
(``SampleChunk.gap_before``). A stream found but refused (another montage under the same
name) is asked again only every ``retry_s`` (URL parameter, default 2 s), so the refusal —
a ``montage_mismatch`` condition — comes at most once per period. Non-finite samples are
delivered as NaN and reported as a ``bad_samples`` condition, never silently.

The stream comes through the context's network (``network.sample_streams()``): liblsl on
the lab network, or the in-memory streams of a
:class:`~errloop.devices.transport.MemoryNetwork` where an emulator publishes in virtual
time. The pull loop is a task of the session clock and every wait is the clock's, so this
same code runs on the wall clock against hardware and on the virtual clock. In memory, in
virtual time, the loop runs as clock callbacks while the stream flows (the same waits at
the same moments, without a thread hand-off per chunk); a stalled or lost stream hands it
to the task, which searches.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

import numpy as np
import pylsl
from pylsl.util import LostError
from pylsl.util import TimeoutError as LSLTimeoutError

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime.clock import ClockEvent, Task, VirtualClock
from errloop.core.runtime.errors import MontageMismatchError
from errloop.core.runtime.events import Condition, DeviceCondition
from errloop.devices.amplifiers.sample_queue import SampleQueue, stream_params
from errloop.devices.base import Amplifier, DeviceContext, DeviceError, SampleChunk, StreamState
from errloop.devices.lsl.sample_streams import Pulled, SampleInlet
from errloop.devices.url import DeviceURL

__all__ = ["ClockOffset", "LSLAmplifier"]

_UNIT_SCALE = {"": 1.0, "uv": 1.0, "µv": 1.0, "microvolts": 1.0, "microvolt": 1.0,
               "mv": 1e3, "millivolts": 1e3, "v": 1e6, "volts": 1e6, "volt": 1e6}
#: The longest a pull waits for the first sample (liblsl's ``pull_chunk`` timeout).
PULL_TIMEOUT_S = 0.02
_FORMATS = {pylsl.cf_float32: "float32", pylsl.cf_double64: "double64",
            pylsl.cf_int32: "int32", pylsl.cf_int16: "int16", pylsl.cf_int8: "int8",
            pylsl.cf_int64: "int64", pylsl.cf_string: "string"}


@dataclass(frozen=True)
class ClockOffset:
    """``time_correction()`` measured at local time ``t``: remote + offset = local."""

    t: float
    offset: float


def _stream_labels(info: pylsl.StreamInfo) -> list[str]:
    labels = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        labels.append(ch.child_value("label"))
        ch = ch.next_sibling("channel")
    return labels


def _stream_units(info: pylsl.StreamInfo) -> set[str]:
    units = set()
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        units.add(ch.child_value("unit").strip().lower())
        ch = ch.next_sibling("channel")
    return units


class LSLAmplifier(Amplifier):
    scheme = "lsl"
    #: How often the pull thread records liblsl's current clock offset estimate, seconds.
    offset_refresh_s = 5.0
    summary = ("EEG from a Lab Streaming Layer stream "
               "(lsl://?name=...&type=EEG&source_id=...&channels=Fz,...&rate=256)")

    def __init__(
        self,
        context: DeviceContext,
        stream_name: str = "",
        stream_type: str = "EEG",
        source_id: str = "",
        channels: Sequence[str] = PAPER_MONTAGE,
        rate: float = 256.0,
        check_labels: bool = True,
        stall_s: float = 0.5,
        buffer_s: float = 30.0,
        name: str = "",
        retry_s: float = 2.0,
    ) -> None:
        super().__init__(context, name or f"lsl:{stream_name or source_id or stream_type}")
        if not (stream_name or stream_type or source_id):
            raise ValueError("an LSL amplifier needs a stream name, type or source_id")
        self.stream_name, self.stream_type, self.source_id = stream_name, stream_type, source_id
        self._channels = tuple(channels)
        self._rate = float(rate)
        self.check_labels = check_labels
        self.stall_s = stall_s
        self.buffer_s = buffer_s
        self.retry_s = retry_s
        self._retry_at = 0.0  # session time before which a refused stream is not re-asked
        self._streams = context.network.sample_streams
        self._queue = self._new_queue()
        self._stop = context.clock.new_event()
        self._thread: Task | None = None
        self._callbacks_done: ClockEvent | None = None  # set when the callback loop ended
        self._max_chunk = max(1, int(self._rate * 0.1))
        self._last_data = self._next_offset = self._next_search = 0.0  # the pull loop's
        self._inlet: SampleInlet | None = None
        self._uid = ""
        self._scale = 1.0
        self._state = StreamState.OK
        self._last_stamp: float | None = None
        self._in_bad_run = False
        self.bad_samples = 0
        self.clock_offsets: list[ClockOffset] = []
        self.stream_info: pylsl.StreamInfo | None = None

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"name", "type", "source_id", "channels", "rate", "check_labels",
                          "stall_s", "buffer_s", "retry_s"})
        stream_name = url.param("name", str, "")
        stream_type = url.param("type", str, "EEG" if not stream_name else "")
        source_id = url.param("source_id", str, "")
        if not (stream_name or stream_type or source_id):
            raise url.error("give the stream's name, type or source_id, e.g. lsl://?name=gUSBamp")
        channels = PAPER_MONTAGE
        if "channels" in url.params:
            channels = tuple(c.strip() for c in url.param("channels", str).split(",") if c.strip())
            if not channels:
                raise url.error("parameter 'channels' is empty")
        rate = url.param("rate", float, 256.0)
        if rate <= 0:
            raise url.error(f"parameter 'rate'={rate}: expected > 0 Hz")
        stall, buffer_s = stream_params(url, stall_default=0.5)
        retry = url.param("retry_s", float, 2.0)
        if not 0.05 <= retry <= 600:
            raise url.error(f"parameter 'retry_s'={retry}: expected 0.05-600 s")
        return cls(context, stream_name, stream_type, source_id, channels, rate,
                   url.param("check_labels", bool, True), stall, buffer_s, retry_s=retry)

    # ------------------------------------------------------------------ properties

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self._channels

    @property
    def sampling_rate(self) -> float:
        return self._rate

    @property
    def source_header_xml(self) -> str | None:
        return self.stream_info.as_xml() if self.stream_info is not None else None

    @property
    def stream_state(self) -> StreamState:
        return self._state

    @property
    def lost_samples(self) -> int:
        """Samples overwritten in the buffer before they were read."""
        return self._queue.lost_samples

    def _new_queue(self) -> SampleQueue:
        return SampleQueue(self.name, int(self.buffer_s * self._rate), len(self._channels),
                           self.context.clock, on_overflow=lambda lost: self._condition(
                               Condition.OVERFLOW,
                               f"{lost} samples overwritten before they were read"),
                           thread="pull")

    @property
    def predicate(self) -> str:
        """The XPath predicate the stream is resolved by."""
        parts = [f"{key}='{value}'" for key, value in (
            ("name", self.stream_name), ("type", self.stream_type),
            ("source_id", self.source_id)) if value]
        return " and ".join(parts)

    # -------------------------------------------------------------------- lifecycle

    def _open(self, timeout: float) -> None:
        if self.context.network.wall_clock_only and not self.context.clock.realtime:
            raise DeviceError(f"{self.name}: an LSL stream on the lab network runs in real "
                              "time; use the wall clock (in virtual time, give the context "
                              "an in-memory network)")
        found = self._streams().resolve(self.predicate, timeout)
        if not found:
            raise DeviceError(f"{self.name}: no LSL stream matching {self.predicate} "
                              f"within {timeout} s")
        self._connect(found[0], timeout)
        self._stop.clear()
        if self._queue.failed:
            self._queue = self._new_queue()
        self._start_pulling()

    def _connect(self, found: pylsl.StreamInfo, timeout: float) -> None:
        # liblsl buffers at least 10 s, so a slow pull loop never drops samples unseen
        inlet = self._streams().inlet(found, max_buflen=max(10, int(np.ceil(self.buffer_s))))
        try:
            info = inlet.info(timeout)
            self._scale = self.check_montage(info)
            inlet.open_stream(timeout)
            self._measure_offset(inlet, timeout=min(timeout, 1.0))
        except BaseException:
            del inlet
            raise
        self.stream_info = info
        self._uid = info.uid()
        self._inlet = inlet

    def check_montage(self, info: pylsl.StreamInfo) -> float:
        """Raise :class:`MontageMismatchError` listing every difference; return the unit scale."""
        problems = []
        if info.channel_count() != len(self._channels):
            problems.append(f"{info.channel_count()} channels, configured "
                            f"{len(self._channels)}")
        labels = _stream_labels(info)
        if self.check_labels and info.channel_count() == len(self._channels):
            if not labels:
                problems.append("the stream has no channel labels (desc/channels)")
            else:
                wrong = [f"#{i + 1} {got!r} (expected {want!r})" for i, (got, want) in
                         enumerate(zip(labels, self._channels, strict=False))
                         if got.lower() != want.lower()]
                if len(labels) != len(self._channels):
                    wrong.append(f"{len(labels)} labels for {len(self._channels)} channels")
                if wrong:
                    problems.append("channel labels differ: " + ", ".join(wrong))
        if abs(info.nominal_srate() - self._rate) > 1e-6 * self._rate:
            problems.append(f"rate {info.nominal_srate():g} Hz, configured {self._rate:g} Hz")
        fmt = info.channel_format()
        if fmt not in (pylsl.cf_float32, pylsl.cf_double64):
            problems.append(f"format {_FORMATS.get(fmt, fmt)}, expected float32 or double64")
        units = _stream_units(info)
        unknown = sorted(u for u in units if u not in _UNIT_SCALE)
        if unknown or len({_UNIT_SCALE.get(u) for u in units}) > 1:
            problems.append(f"channel units {sorted(units)}: expected one of microvolts, "
                            "millivolts, volts")
        if problems:
            raise MontageMismatchError(f"{self.name}: stream {info.name()!r} "
                                  f"({info.source_id() or 'no source_id'}) does not match "
                                  "the configured montage: " + "; ".join(problems))
        return _UNIT_SCALE[next(iter(units))] if units else 1.0

    def _measure_offset(self, inlet: SampleInlet, timeout: float) -> None:
        try:
            offset = inlet.time_correction(timeout)
        except (LSLTimeoutError, LostError):
            return
        self.clock_offsets.append(ClockOffset(self.context.clock.now(), float(offset)))

    @property
    def clock_offset(self) -> float:
        """The latest ``time_correction()``, seconds (0 before the first measurement)."""
        return self.clock_offsets[-1].offset if self.clock_offsets else 0.0

    def _close(self) -> None:
        self._stop.set()
        done = self._callbacks_done
        if done is not None and not self.context.clock.wait(done, 5.0):
            raise DeviceError(f"{self.name}: the pull loop did not stop within 5 s")
        self._callbacks_done = None
        thread, self._thread = self._thread, None
        if thread is not None and not self.context.clock.wait(thread.done_event, 5.0):
            raise DeviceError(f"{self.name}: the pull thread did not stop within 5 s")
        self._inlet = None  # inlets go before any outlet of the same process

    # ----------------------------------------------------------------- pull thread

    def _condition(self, condition: Condition, detail: str) -> None:
        self.context.bus.publish(DeviceCondition(t=self.context.clock.now(), device=self.name,
                                                 condition=condition, detail=detail))

    def _start_pulling(self) -> None:
        """The pull loop from its top: as clock callbacks where the inlet can wait without
        a thread (in memory, in virtual time), else as a task."""
        clock = self.context.clock
        self._last_data = clock.now()
        self._next_offset = self._last_data + self.offset_refresh_s
        self._next_search = -np.inf
        if isinstance(clock, VirtualClock) and hasattr(self._inlet, "pull_chunk_then"):
            self._callbacks_done = clock.new_event()
            clock.wait_then(None, 0.0, lambda _: self._pull_callbacks())
        else:
            self._thread = clock.spawn(self._run, f"{self.name}-pull")

    def _run(self) -> None:
        try:
            self._pull_loop()
        except BaseException as exc:  # noqa: BLE001 - surfaced to the reader by read()
            self._queue.fail(exc)

    def _pull_loop(self) -> None:
        clock = self.context.clock
        while not self._stop.is_set():
            now = clock.now()
            if self._inlet is None or (self._state is StreamState.LOST
                                       and now >= self._next_search):
                if now >= self._next_search:
                    self._next_search = now + 0.25
                    if self._search(allow_same=self._inlet is None):
                        self._last_data = clock.now()
                    self._next_search = max(self._next_search, self._retry_at)
                if self._inlet is None:  # nothing to pull: wait for the next search
                    clock.wait(self._stop, max(0.0, min(self._next_search - clock.now(), 0.05)))
                    continue
            try:
                pulled: Pulled = self._inlet.pull_chunk(
                    timeout=PULL_TIMEOUT_S, max_samples=self._max_chunk, min_samples=1,
                    as_numpy=True)
            except LostError as exc:
                pulled = exc
            self._pulled(now, pulled)

    def _pull_callbacks(self) -> None:
        """:meth:`_pull_loop` while the stream flows, its waits those of the clock without
        a thread (the same moments: the session's timeline is the task's); a lost stream
        hands the loop on to a task, which searches for it."""
        assert self._callbacks_done is not None
        clock = self.context.clock
        try:
            while not self._stop.is_set():
                if self._inlet is None or self._state is StreamState.LOST:
                    self._thread = clock.spawn(self._run, f"{self.name}-pull")
                    break
                now = clock.now()
                pulled = self._inlet.pull_chunk_then(  # type: ignore[attr-defined]
                    PULL_TIMEOUT_S, self._max_chunk, 1, lambda p, now=now: self._resume(now, p))
                if pulled is None:
                    return  # waits; _resume carries on
                self._pulled(now, pulled)
        except BaseException as exc:  # noqa: BLE001 - surfaced to the reader by read()
            self._queue.fail(exc)
        self._callbacks_done.set()

    def _resume(self, now: float, pulled: Pulled) -> None:
        try:
            self._pulled(now, pulled)
        except BaseException as exc:  # noqa: BLE001 - surfaced to the reader by read()
            self._queue.fail(exc)
            assert self._callbacks_done is not None
            self._callbacks_done.set()
            return
        self._pull_callbacks()

    def _pulled(self, now: float, pulled: Pulled) -> None:
        """One pull's outcome (begun at ``now``): samples in, a stall or loss reported, the
        clock offset refreshed."""
        if isinstance(pulled, LostError):
            self._inlet = None
            self._lost("the stream vanished (LSL connection lost)")
            return
        data, stamps = pulled
        if len(stamps):
            self._last_data = now
            self._ingest(np.asarray(data, dtype=float).reshape(-1, len(self._channels)),
                         np.asarray(stamps, dtype=float))
        elif now - self._last_data > self.stall_s and self._state is StreamState.OK:
            self._lost(f"no samples for {self.stall_s:g} s")
        if now >= self._next_offset and self._inlet is not None:
            self._next_offset = now + self.offset_refresh_s
            # liblsl refreshes the estimate on its own thread: read it, never wait for it
            # here, where a wait would hold back the samples behind it
            self._measure_offset(self._inlet, timeout=0.0)

    def _lost(self, detail: str) -> None:
        if self._state is StreamState.LOST:
            return
        self._state = StreamState.LOST
        self._condition(Condition.STREAM_LOST, detail)

    def _search(self, allow_same: bool) -> bool:
        """Look for the stream again; connect to a new instance of it (True if so)."""
        found = self._streams().resolve(self.predicate, 0.2)
        fresh = [f for f in found if allow_same or f.uid() != self._uid]
        if not fresh:
            return False
        try:
            self._inlet = None
            self._connect(fresh[0], timeout=1.0)
        except MontageMismatchError as exc:
            self._retry_at = self.context.clock.now() + self.retry_s  # not again before
            self._condition(Condition.MONTAGE_MISMATCH, str(exc))
            return False
        except (LSLTimeoutError, LostError):
            return False
        self._queue.mark_gap()
        self._last_stamp = None
        self._state = StreamState.OK
        self._condition(Condition.OK, f"reconnected to {self.predicate}")
        return True

    def _ingest(self, data: np.ndarray, stamps: np.ndarray) -> None:
        stamps = stamps + self.clock_offset
        if self._scale != 1.0:
            data = data * self._scale
        finite = np.isfinite(data).all(axis=1)
        if not finite.all():
            data = np.where(np.isfinite(data), data, np.nan)
            self.bad_samples += int((~finite).sum())
            if not self._in_bad_run:
                self._in_bad_run = True
                bad_channels = [self._channels[i] for i in
                                np.flatnonzero(~np.isfinite(data).all(axis=0))]
                self._condition(Condition.BAD_SAMPLES, f"NaN/inf samples on {bad_channels} "
                                f"(delivered as NaN; {self.bad_samples} so far)")
        elif self._in_bad_run:
            self._in_bad_run = False
            self._condition(Condition.OK, "finite samples again")
        skipped = (self._last_stamp is not None
                   and stamps[0] - self._last_stamp > 2.5 / self._rate)  # the source skipped
        self._last_stamp = float(stamps[-1])
        if self._state is StreamState.LOST:
            self._state = StreamState.OK
            self._condition(Condition.OK, "samples flow again")
        self._queue.put(data, stamps, gap_before=skipped)

    # ------------------------------------------------------------------------- read

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        return self._queue.read(timeout)
