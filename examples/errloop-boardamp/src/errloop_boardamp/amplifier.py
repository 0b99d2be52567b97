"""The errloop driver of the BoardAmp-8: ``boardamp:///dev/ttyUSB0?baud=115200``.

A reader thread decodes the board's frames (:mod:`.framing`) and stamps each sample on the
session clock: the board's sample counter at its rate, placed by the least-delayed arrival
seen (the smallest host-minus-board offset), so bursty USB delivery does not jitter the
times. A counter that skips marks ``gap_before``; no sample for ``stall_s`` is the
``stream_lost`` condition; a port that fails is reopened every ``retry_s``.
"""

from __future__ import annotations

import threading
from typing import Self

import numpy as np
import serial

from errloop.core.runtime.events import DeviceCondition
from errloop.devices.amplifiers.dejitter import Dejitter
from errloop.devices.base import (
    Amplifier,
    DeviceContext,
    DeviceError,
    SampleChunk,
    StreamState,
)
from errloop.devices.url import DeviceURL
from errloop_boardamp.framing import (
    DATA,
    INFO,
    QUERY,
    START,
    STOP,
    BoardInfo,
    Decoder,
    FramingError,
    encode,
    parse_data,
    parse_info,
)

#: How long one serial read waits: bounds how fast close() and stall detection react.
READ_S = 0.02


class BoardAmplifier(Amplifier):
    scheme = "boardamp"
    summary = ("BoardAmp-8 serial EEG board, example plugin "
               "(boardamp:///dev/ttyUSB0?baud=115200&stall_s=0.5&retry_s=0.2)")

    def __init__(self, context: DeviceContext, port: str, baud: int = 115200,
                 stall_s: float = 0.5, retry_s: float = 0.2) -> None:
        super().__init__(context, f"boardamp:{port}")
        self.port, self.baud, self.stall_s, self.retry_s = port, baud, stall_s, retry_s
        self._info: BoardInfo | None = None
        self._serial: serial.Serial | None = None
        self._lock = threading.Lock()
        self._arrived = context.clock.new_event()
        self._pending: list[tuple[np.ndarray, float, bool]] = []
        self._state = StreamState.OK
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"baud", "stall_s", "retry_s"})
        if not url.path:
            raise url.error("expected the serial port, e.g. 'boardamp:///dev/ttyUSB0'")
        return cls(context, url.path, url.param("baud", int, 115200),
                   url.param("stall_s", float, 0.5), url.param("retry_s", float, 0.2))

    # ------------------------------------------------------------------ metadata

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self._require_info().channels

    @property
    def sampling_rate(self) -> float:
        return self._require_info().rate

    @property
    def stream_state(self) -> StreamState:
        return self._state

    def _require_info(self) -> BoardInfo:
        if self._info is None:
            raise DeviceError(f"{self.name}: open it first; the board reports its montage")
        return self._info

    # ----------------------------------------------------------------- lifecycle

    def _open(self, timeout: float) -> None:
        if not self.context.clock.realtime:
            raise DeviceError(f"{self.name} needs the real-time session clock")
        self._serial, self._info, decoder = self._connect(timeout)
        self._pending, self._state, self._error = [], StreamState.OK, None
        self._stop.clear()
        self._thread = threading.Thread(target=self._read_loop, args=(decoder,),
                                        name=f"{self.name}-reader", daemon=True)
        self._thread.start()
        self._publish("ok", "streaming")

    def _connect(self, timeout: float) -> tuple[serial.Serial, BoardInfo, Decoder]:
        """Open the port, ask the board for its montage, start it; within ``timeout``."""
        clock = self.context.clock
        deadline = clock.now() + timeout
        try:
            port = serial.serial_for_url(self.port, self.baud, timeout=READ_S)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"{self.name}: cannot open {self.port}: {exc}") from exc
        try:
            port.write(encode(QUERY))
            decoder = Decoder()
            while clock.now() < deadline:
                for kind, payload in decoder.feed(port.read(256)):
                    if kind == INFO:
                        info = parse_info(payload)
                        port.write(encode(START))
                        return port, info, decoder
            raise DeviceError(f"{self.name}: no INFO from the board on {self.port} within "
                              f"{timeout} s (powered, right port?)")
        except (serial.SerialException, OSError, FramingError) as exc:
            port.close()
            raise DeviceError(f"{self.name}: {self.port}: {exc}") from exc
        except BaseException:
            port.close()
            raise

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._serial is not None:
            try:
                self._serial.write(encode(STOP))
            except (serial.SerialException, OSError):
                pass  # the board is gone: nothing to stop
            self._serial.close()
            self._serial = None

    # ---------------------------------------------------------------------- read

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        clock = self.context.clock
        if not self._pending and self._error is None:
            clock.wait(self._arrived, timeout)
        with self._lock:  # up to the next gap: a chunk marks a gap only before its start
            cut = next((i for i, p in enumerate(self._pending) if i and p[2]),
                       len(self._pending))
            pending, self._pending = self._pending[:cut], self._pending[cut:]
            if not self._pending:
                self._arrived.clear()
        if self._error is not None:
            raise DeviceError(f"{self.name}: the reader failed: {self._error!r}") from self._error
        n = len(self.channel_names)
        if not pending:
            return SampleChunk(np.empty((0, n), np.float32), np.empty(0))
        return SampleChunk(np.stack([p[0] for p in pending]),
                           np.array([p[1] for p in pending]), gap_before=pending[0][2])

    # -------------------------------------------------------------- reader thread

    def _read_loop(self, decoder: Decoder) -> None:
        clock, info = self.context.clock, self._require_info()
        dejitter, last_counter, last_sample_t = Dejitter(info.rate), None, clock.now()
        gap = False
        try:
            while not self._stop.is_set():
                try:
                    data = self._serial.read(512) if self._serial is not None else b""
                except (serial.SerialException, OSError) as exc:
                    self._lost(f"{self.port}: {exc}")
                    decoder, last_counter, gap = self._reconnect(), None, True
                    dejitter.reset()  # the board counts from 0 again
                    last_sample_t = clock.now()
                    continue
                host_t = clock.now()
                samples = [parse_data(payload, len(info.channels))
                           for kind, payload in decoder.feed(data) if kind == DATA]
                if samples:
                    counters = np.array([c for c, _ in samples])
                    gap = gap or (last_counter is not None and counters[0] != last_counter + 1)
                    stamps = dejitter(counters, np.full(len(counters), host_t))
                    skipped = np.flatnonzero(np.diff(counters) != 1) + 1
                    self._deliver([v for _, v in samples], stamps, gap, skipped)
                    last_counter, last_sample_t, gap = int(counters[-1]), host_t, False
                    if self._state is StreamState.LOST:
                        self._state = StreamState.OK
                        self._publish("ok", "samples again")
                elif self._state is StreamState.OK and host_t - last_sample_t > self.stall_s:
                    self._lost(f"no sample for {host_t - last_sample_t:.2f} s")
                    gap = True
        except BaseException as exc:  # noqa: BLE001 - raised by the next read()
            self._error = exc
            self._arrived.set()

    def _deliver(self, values: list[np.ndarray], stamps: np.ndarray, gap: bool,
                 skipped: np.ndarray) -> None:
        """Queue samples for read(); a skip inside the batch starts a chunk with a gap."""
        flags = np.zeros(len(values), bool)
        flags[0], flags[skipped] = gap, True
        with self._lock:
            self._pending += zip(values, stamps.tolist(), flags.tolist(), strict=True)
            self._arrived.set()

    def _lost(self, detail: str) -> None:
        if self._state is StreamState.OK:
            self._state = StreamState.LOST
            self._publish("stream_lost", detail)

    def _reconnect(self) -> Decoder:
        """Reopen the port every ``retry_s`` until the board answers again (or close())."""
        if self._serial is not None:
            self._serial.close()
            self._serial = None
        while not self._stop.wait(self.retry_s):
            try:
                port, info, decoder = self._connect(self.retry_s)
            except DeviceError:
                continue
            if info != self._info:
                port.close()
                self._publish("stream_lost", f"the board now reports {info}; not reading it")
                continue
            self._serial = port
            return decoder
        return Decoder()

    def _publish(self, condition: str, detail: str) -> None:
        clock = self.context.clock
        self.context.bus.publish(DeviceCondition(t=clock.now(), device=self.name,
                                                 condition=condition, detail=detail))
