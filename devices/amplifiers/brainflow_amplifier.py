"""BrainFlow amplifier: the boards BrainFlow supports (OpenBCI Cyton/Ganglion, Muse, ...).

``brainflow://?board=cyton&serial_port=/dev/ttyUSB0`` (``board``: a BrainFlow board name
such as ``synthetic``, ``cyton``, ``ganglion``, ``cyton_daisy``, or its numeric id; the
other parameters are BrainFlow's ``BrainFlowInputParams``). Channel names, rate and which
rows are EEG come from BrainFlow's board description; its EEG rows are in microvolts for
every board. ``channels=Fz,FCz,...`` renames them as the electrodes are actually placed.

A reader thread polls the board into a bounded queue. BrainFlow stamps samples with the
host's Unix clock when they arrive; :class:`~errloop.devices.clock_sync.DeviceClockMap`
maps that clock onto the session clock from round trips measured every second, and
:class:`~errloop.devices.amplifiers.dejitter.Dejitter` turns the bursty arrival times into the
board's even sampling times (counting packages the counter says were lost). A skipped
package counter or a stall (no samples for ``stall_s``: a ``stream_lost`` condition,
then ``ok``) marks a gap;
a reader that falls behind the ``buffer_s`` buffer loses the oldest samples, counted and
marked. BrainFlow's errors (a port that will not open, a board that stops answering)
are raised by ``open()`` or ``read()`` with BrainFlow's own message.

Needs ``pip install 'errloop[brainflow]'``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any, Self

import numpy as np

from errloop.core.runtime.events import Condition, DeviceCondition
from errloop.devices.amplifiers.dejitter import Dejitter
from errloop.devices.amplifiers.sample_queue import SampleQueue, stream_params
from errloop.devices.base import Amplifier, DeviceContext, DeviceError, SampleChunk, StreamState
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.url import DeviceURL, DeviceURLError

__all__ = ["BOARD_PARAMS", "BrainFlowAmplifier", "board_id"]

#: URL parameters passed on to ``BrainFlowInputParams`` (name -> type).
BOARD_PARAMS: dict[str, type] = {
    "serial_port": str, "mac_address": str, "ip_address": str, "ip_port": int,
    "ip_protocol": int, "other_info": str, "serial_number": str, "file": str,
    "master_board": str,
}
#: BrainFlow's boards that replay another board's data: their rows are the master board's.
_REPLAY_BOARDS = ("PLAYBACK_FILE_BOARD", "STREAMING_BOARD")
_U32 = 1 << 32
SYNC_PERIOD_S = 1.0
POLL_S = 0.01


def _brainflow() -> Any:
    try:
        from brainflow import board_shim
    except ImportError as exc:
        raise DeviceURLError("brainflow:// needs BrainFlow: pip install 'errloop[brainflow]' "
                             f"({exc})") from None
    return board_shim


def board_id(name: str) -> int:
    """BrainFlow's id of a board given by name (``cyton``, ``CYTON_BOARD``) or number."""
    ids = _brainflow().BoardIds
    if name.lstrip("-").isdigit():
        return ids(int(name)).value
    key = name.strip().upper()
    for candidate in (key, f"{key}_BOARD"):
        if candidate in ids.__members__:
            return ids[candidate].value
    known = sorted(n.removesuffix("_BOARD").lower() for n in ids.__members__)
    raise ValueError(f"unknown BrainFlow board {name!r}; known: {', '.join(known)}")


def _unix_us(t: float) -> int:
    """Unix seconds as the 32-bit wrapping µs count :class:`DeviceClockMap` unwraps."""
    return round(t * 1e6) % _U32


class BrainFlowAmplifier(Amplifier):
    scheme = "brainflow"
    summary = ("EEG from a BrainFlow board (brainflow://?board=synthetic|cyton|ganglion|..."
               "&serial_port=...&channels=Fz,...)")

    def __init__(self, context: DeviceContext, board: int, params: dict[str, Any] | None = None,
                 channels: Sequence[str] | None = None, stall_s: float = 1.0,
                 buffer_s: float = 30.0, name: str = "") -> None:
        bf = _brainflow()
        self.board = board
        self.params = dict(params or {})
        descr_board = board
        if bf.BoardIds(board).name in _REPLAY_BOARDS:
            if "master_board" not in self.params:
                raise ValueError("a playback or streaming board needs master_board=")
            descr_board = self.params["master_board"]
        super().__init__(context, name or f"brainflow:{bf.BoardIds(board).name.lower()}")
        descr = bf.BoardShim.get_board_descr(descr_board)
        self._rows = list(descr["eeg_channels"])
        self._ts_row = int(descr["timestamp_channel"])
        self._counter_row = descr.get("package_num_channel")
        self._rate = float(descr["sampling_rate"])
        names = [n.strip() for n in descr.get("eeg_names", "").split(",") if n.strip()]
        if len(names) != len(self._rows):
            names = [f"EEG{i + 1}" for i in range(len(self._rows))]
        if channels is not None:
            if len(channels) != len(self._rows):
                raise ValueError(f"{len(channels)} channel names for the "
                                 f"{len(self._rows)} EEG channels of {descr['name']}")
            names = list(channels)
        self._channels = tuple(names)
        self.stall_s = stall_s
        self.buffer_s = buffer_s
        self.clock_map = DeviceClockMap()
        self._queue = self._new_queue()
        self._shim: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._state = StreamState.OK
        self._dejitter = Dejitter(self._rate)
        self._last_index = -1  # sample count of the last sample on the dejitter's line
        self._counter_step: int | None = None
        self._last_counter: int | None = None
        self.counter_gaps = 0  # places where the board's package counter skipped

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"board", "channels", "stall_s", "buffer_s", *BOARD_PARAMS})
        try:
            board = board_id(url.param("board", str, "synthetic"))
            params: dict[str, Any] = {k: url.param(k, tp) for k, tp in BOARD_PARAMS.items()
                                      if k in url.params}
            if "master_board" in params:
                params["master_board"] = board_id(params["master_board"])
        except ValueError as exc:
            raise url.error(str(exc)) from None
        channels = None
        if "channels" in url.params:
            channels = [c.strip() for c in url.param("channels", str).split(",") if c.strip()]
        stall, buffer_s = stream_params(url, stall_default=1.0)
        try:
            return cls(context, board, params, channels, stall, buffer_s)
        except ValueError as exc:
            raise url.error(str(exc)) from None

    # ------------------------------------------------------------------ properties

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self._channels

    @property
    def sampling_rate(self) -> float:
        return self._rate

    @property
    def units(self) -> str:
        return "microvolts"

    @property
    def stream_state(self) -> StreamState:
        return self._state

    @property
    def lost_samples(self) -> int:
        return self._queue.lost_samples

    # -------------------------------------------------------------------- lifecycle

    def _open(self, timeout: float) -> None:
        if not self.context.clock.realtime:
            raise DeviceError(f"{self.name}: a BrainFlow board runs in real time; "
                              "use the wall clock")
        bf = _brainflow()
        bf.BoardShim.disable_board_logger()
        inputs = bf.BrainFlowInputParams()
        for key, value in self.params.items():
            setattr(inputs, key, value)
        inputs.timeout = max(1, int(np.ceil(timeout)))
        shim = bf.BoardShim(self.board, inputs)
        try:
            shim.prepare_session()
            shim.start_stream(max(1000, int(2 * self.buffer_s * self._rate)))
        except bf.BrainFlowError as exc:
            if shim.is_prepared():
                shim.release_session()
            raise DeviceError(f"{self.name}: BrainFlow cannot start the board: {exc}") from None
        self._shim = shim
        self._sync()
        self._stop.clear()
        if self._queue.failed:
            self._queue = self._new_queue()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-poll", daemon=True)
        self._thread.start()

    def _close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        shim, self._shim = self._shim, None
        if shim is not None and shim.is_prepared():
            try:
                shim.stop_stream()
            finally:
                shim.release_session()
        if thread is not None and thread.is_alive():
            raise DeviceError(f"{self.name}: the poll thread did not stop within 5 s")

    # ---------------------------------------------------------------- poll thread

    def _sync(self) -> None:
        """One round trip between the session clock and the Unix clock BrainFlow stamps with."""
        clock = self.context.clock
        sent = clock.now()
        unix = time.time()
        self.clock_map.add(sent, clock.now(), _unix_us(unix))

    def _condition(self, condition: Condition, detail: str) -> None:
        self.context.bus.publish(DeviceCondition(t=self.context.clock.now(), device=self.name,
                                                 condition=condition, detail=detail))

    def _new_queue(self) -> SampleQueue:
        return SampleQueue(self.name, int(self.buffer_s * self._rate), len(self._rows),
                           self.context.clock, on_overflow=lambda lost: self._condition(
                               Condition.OVERFLOW,
                               f"{lost} samples overwritten before they were read"),
                           thread="poll")

    def _run(self) -> None:
        try:
            self._poll_loop()
        except BaseException as exc:  # noqa: BLE001 - surfaced to the reader by read()
            self._queue.fail(exc)

    def _poll_loop(self) -> None:
        last_data = time.monotonic()
        next_sync = last_data + SYNC_PERIOD_S
        while not self._stop.wait(POLL_S):
            now = time.monotonic()
            if now >= next_sync:
                next_sync = now + SYNC_PERIOD_S
                self._sync()
            if self._shim.get_board_data_count() == 0:
                if now - last_data > self.stall_s and self._state is StreamState.OK:
                    self._state = StreamState.LOST
                    self._condition(Condition.STREAM_LOST,
                                    f"no samples from the board for {self.stall_s:g} s")
                continue
            last_data = now
            self._ingest(self._shim.get_board_data())

    def _counter_steps(self, counters: np.ndarray) -> np.ndarray:
        """Per sample: packages since the previous sample by the board's 8-bit package
        counter (1 unless some were lost; its usual step, 1 on most boards, is the
        commonest one in the first chunk)."""
        previous, self._last_counter = self._last_counter, int(counters[-1])
        steps = np.diff(counters if previous is None else np.r_[previous, counters]) % 256
        if previous is None:
            steps = np.r_[0, steps]
        if self._counter_step is None:
            if len(steps) < 2:
                return np.ones(len(counters), dtype=int)
            values, counts = np.unique(steps[1:], return_counts=True)
            self._counter_step = int(values[np.argmax(counts)])
        packages = np.maximum(steps // self._counter_step, 1)
        if previous is None:
            packages[0] = 1
        return packages

    def _ingest(self, rows: np.ndarray) -> None:
        data = rows[self._rows].T
        unix = rows[self._ts_row]
        shift = self.clock_map.to_session(_unix_us(unix[0]), self.context.clock.now()) - unix[0]
        resumed = self._state is StreamState.LOST
        steps = (self._counter_steps(rows[self._counter_row].astype(int))
                 if self._counter_row is not None else np.ones(len(unix), dtype=int))
        gaps = steps > 1
        if resumed:  # after a stall the board's pace is measured anew
            self._dejitter.reset()
            self._last_index, steps[0] = -1, 1
        indices = self._last_index + np.cumsum(steps)
        self._last_index = int(indices[-1])
        stamps = self._dejitter(indices, unix + shift)
        self.counter_gaps += int(gaps.sum())
        gaps[0] |= resumed
        starts = [0, *np.flatnonzero(gaps[1:]) + 1, len(stamps)]
        for lo, hi in zip(starts[:-1], starts[1:], strict=True):
            self._queue.put(data[lo:hi], stamps[lo:hi], gap_before=bool(gaps[lo]))
        if resumed:
            self._state = StreamState.OK
            self._condition(Condition.OK, "samples flow again")

    # ------------------------------------------------------------------------- read

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        return self._queue.read(timeout)
