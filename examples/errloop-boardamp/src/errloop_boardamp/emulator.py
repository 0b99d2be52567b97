"""A BoardAmp-8 on the far end of a pty: answers queries, streams samples in real time.

The driver opens :attr:`BoardEmulator.port`, a symlink to the pty, as it would open
``/dev/ttyUSB0``. :meth:`mute` stops the samples (the board hangs), :meth:`unplug` takes the
pty away (the cable is pulled) and :meth:`plug_in` brings a new one under the same name.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from pathlib import Path

from errloop_boardamp.framing import (
    DATA,
    INFO,
    QUERY,
    START,
    STOP,
    BoardInfo,
    Decoder,
    data_payload,
    encode,
    info_payload,
)

DEFAULT_INFO = BoardInfo(250.0, ("Fz", "FC1", "FCz", "FC2", "C1", "Cz", "C2", "CPz"))
#: Samples written per burst (a USB-serial adapter delivers in bursts, too).
BURST = 5


class BoardEmulator:
    """The board in a thread; every sample is a 10 Hz sine of channel-dependent amplitude."""

    def __init__(self, folder: str | Path, info: BoardInfo = DEFAULT_INFO,
                 name: str = "ttyBOARD0") -> None:
        self.info = info
        self.port = str(Path(folder) / name)
        self.sent = 0  # samples streamed since the board was started
        self._streaming = False
        self._muted = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._fds: tuple[int, int] | None = None
        self._plugs = 0  # counts unplugs and plug-ins: a reused fd number is another pty
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self) -> BoardEmulator:
        self.plug_in()
        self._thread = threading.Thread(target=self._run, name="boardamp-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.unplug()
        if self.error is not None:
            raise RuntimeError(f"the board emulator failed: {self.error!r}") from self.error

    def mute(self) -> None:
        self._muted.set()

    def unmute(self) -> None:
        self._muted.clear()

    def unplug(self) -> None:
        with self._lock:
            if os.path.lexists(self.port):
                os.unlink(self.port)
            if self._fds is not None:
                for fd in self._fds:
                    os.close(fd)
            self._fds, self._streaming = None, False
            self._plugs += 1

    def plug_in(self) -> None:
        with self._lock:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._fds = (master, slave)  # holding the slave keeps the master readable
            self._plugs += 1
            tmp = f"{self.port}.tmp"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(os.ttyname(slave), tmp)
            os.replace(tmp, self.port)

    def _run(self) -> None:
        decoder, period = Decoder(), BURST / self.info.rate
        due = time.monotonic()
        try:
            while not self._stop.is_set():
                with self._lock:
                    master, plugs = (self._fds[0] if self._fds else None), self._plugs
                if master is None:
                    self._stop.wait(0.01)
                    continue
                wait = max(0.0, due - time.monotonic())
                try:
                    readable, _, _ = select.select([master], [], [], wait)
                except OSError:
                    with self._lock:
                        if self._plugs == plugs:
                            raise
                    continue  # unplugged between the look at the pty and the select
                with self._lock:
                    if self._plugs != plugs:
                        continue  # unplugged meanwhile
                    if readable:
                        for kind, _ in decoder.feed(os.read(master, 4096)):
                            self._handle(master, kind)
                    if time.monotonic() >= due:
                        due += period
                        burst = b"".join(self._sample() for _ in range(BURST))
                        if self._streaming and not self._muted.is_set():
                            os.write(master, burst)  # muted: it samples, nothing goes out
        except BaseException as exc:  # noqa: BLE001 - surfaced by close()
            self.error = exc

    def _handle(self, master: int, kind: bytes) -> None:
        if kind == QUERY:
            os.write(master, encode(INFO, info_payload(self.info)))
        elif kind == START:
            self._streaming, self.sent = True, 0
        elif kind == STOP:
            self._streaming = False

    def _sample(self) -> bytes:
        t = self.sent / self.info.rate
        values = [(10 + 2 * k) * math.sin(2 * math.pi * 10 * t) for k in
                  range(len(self.info.channels))]
        frame = encode(DATA, data_payload(self.sent, values))
        self.sent += 1
        return frame
