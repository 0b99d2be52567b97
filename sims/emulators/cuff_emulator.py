"""Cuff controller emulators on real transports: a pty (serial) and python-can's bus.

The real drivers are what talk to these. :class:`PtyCuffEmulator` owns the master side
of a pseudo-terminal and publishes the slave under a stable symlink (as udev's
``/dev/serial/by-id`` does), so a :meth:`~PtyCuffEmulator.disconnect` makes the port
vanish like an unplugged USB adapter and :meth:`~PtyCuffEmulator.reconnect` brings it back
under the same name. :class:`CanCuffEmulator` is a node on a CAN bus. Both run the
:class:`~errloop.sims.emulators.cuff_controller.CuffController` logic (the firmware's own; the pty
side also frames with the firmware's parser and CRC) in their own thread, which does
every I/O on its transport and lets the firmware check its timers between reads; its
failure is re-raised by :meth:`check` and ``close``.

:class:`MemorySerialCuffEmulator` and :class:`MemoryCanCuffEmulator` are the same board on
an in-memory serial line or CAN bus (:class:`~errloop.devices.transport.MemoryNetwork`), at
the port or bus a lab config names: the loop is a task of the controller's session clock,
so the real drivers and the board run together in virtual time, deterministic per seed.
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import threading
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Self

import can
import numpy as np

from errloop.core.runtime.clock import Task
from errloop.devices.cuffs.cuff_protocol import (
    CAN_COMMAND_BASE,
    CAN_REPLY_BASE,
    Message,
    ProtocolError,
    can_data,
    message_from_can,
)
from errloop.devices.transport import ByteStream, FrameChannel, MemoryNetwork, TransportError
from errloop.firmware import cuff_core
from errloop.sims.emulators.cuff_controller import CuffController

__all__ = ["CanCuffEmulator", "CuffEmulator", "MemoryCanCuffEmulator",
           "MemorySerialCuffEmulator", "PtyCuffEmulator"]

_POLL_S = 0.05  # upper bound on how long the thread sleeps before checking its requests
#: In memory, the board waits for bytes until its firmware has work (a vibration ending,
#: the host's silence timing the link out), at most this long: the host pings a quiet line
#: more often than that (every 0.5 s by default), so the wait ends on its traffic.
_QUIET_S = 1.0


class CuffEmulator(ABC):
    """A controller front-end thread; requests to it run in that thread, in order."""

    def __init__(self, controller: CuffController, seed: int = 0) -> None:
        self.controller = controller
        self.rng = np.random.default_rng(seed)
        self.connected = False
        self._requests: queue.Queue[tuple[Callable[[], None], threading.Event]] = queue.Queue()
        self._stop = threading.Event()
        self._task: Task | None = None
        self._error: BaseException | None = None

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        self._attach()
        self.connected = True
        self._stop.clear()
        self._task = self.controller.clock.spawn(self._run, type(self).__name__)

    def close(self) -> None:
        self._stop.set()
        self._interrupt()
        if self._task is not None:
            task, self._task = self._task, None
            try:
                self.controller.clock.join(task, timeout=2.0)
            except TimeoutError:
                raise RuntimeError(f"{type(self).__name__} did not stop within 2 s") from None
        if self.connected:
            self.connected = False
            self._detach()
        self.check()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def check(self) -> None:
        """Re-raise what the emulator thread died of, if it did."""
        if self._error is not None:
            raise RuntimeError(f"{type(self).__name__} failed: {self._error!r}") from self._error

    # -- faults run in the thread -------------------------------------------------------

    def _call(self, fn: Callable[[], None], timeout: float = 2.0) -> None:
        self.check()
        if not self.controller.clock.realtime:  # the caller holds the clock: the loop waits
            fn()
            return
        done = threading.Event()
        self._requests.put((fn, done))
        self._wake()
        if not done.wait(timeout):
            self.check()
            raise TimeoutError(f"{type(self).__name__} did not run the request within {timeout} s")

    def disconnect(self) -> None:
        """The controller vanishes from the transport (cable pulled)."""
        def run() -> None:
            if self.connected:
                self.connected = False
                self._detach()
        self._call(run)

    def reconnect(self, reboot: bool = True) -> None:
        """The controller comes back (plugged in again; by default it rebooted, too)."""
        def run() -> None:
            if not self.connected:
                if reboot:
                    self.controller.reboot()
                self._attach()
                self.connected = True
        self._call(run)

    # -- thread -------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                while True:
                    try:
                        fn, done = self._requests.get_nowait()
                    except queue.Empty:
                        break
                    fn()
                    done.set()
                self.controller.poll()
                if not self.connected:
                    self._idle()
                    continue
                for message in self._receive():
                    reply = self.controller.handle(message)
                    if reply is None or self.controller.faults.take("drop_acks"):
                        continue
                    self._send(reply, corrupt=self.controller.faults.take("corrupt_replies"))
        except BaseException as exc:  # stored; check() and close() re-raise it
            self._error = exc

    @abstractmethod
    def _attach(self) -> None: ...

    @abstractmethod
    def _detach(self) -> None: ...

    @abstractmethod
    def _idle(self) -> None:
        """Wait (bounded) while disconnected."""

    @abstractmethod
    def _wake(self) -> None:
        """Interrupt the thread's wait so that a request runs now."""

    def _interrupt(self) -> None:
        """End the thread's wait for good: it is to stop."""
        self._wake()

    @abstractmethod
    def _receive(self) -> list[Message]: ...

    @abstractmethod
    def _send(self, reply: Message, corrupt: bool) -> None: ...


class PtyCuffEmulator(CuffEmulator):
    """The controller on the far end of a pty; the driver opens :attr:`port`."""

    def __init__(
        self, controller: CuffController, link_dir: str | Path, seed: int = 0,
        link_name: str = "ttyCUFF0",
    ) -> None:
        super().__init__(controller, seed)
        self.port = str(Path(link_dir) / link_name)
        self.decoder = cuff_core.FrameParser()
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r, self._wake_w = os.pipe()

    def inject(self, data: bytes) -> None:
        """Write raw bytes onto the driver's line (noise, a half frame, garbage)."""
        self._call(lambda: self._write(data))

    def _attach(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, before the driver configures it
        self._master, self._slave = master, slave  # holding the slave avoids EIO on master
        tmp = f"{self.port}.tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)
        self.decoder.reset()

    def _detach(self) -> None:
        if os.path.lexists(self.port):
            os.unlink(self.port)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def close(self) -> None:
        try:
            super().close()
        finally:
            for fd in (self._wake_r, self._wake_w):
                with contextlib.suppress(OSError):  # already closed by an earlier close()
                    os.close(fd)

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # closed: the thread is gone already
            os.write(self._wake_w, b"!")

    def _drain_wake(self) -> None:
        os.read(self._wake_r, 4096)

    def _idle(self) -> None:
        readable, _, _ = select.select([self._wake_r], [], [], _POLL_S)
        if readable:
            self._drain_wake()

    def _receive(self) -> list[Message]:
        assert self._master is not None
        readable, _, _ = select.select([self._master, self._wake_r], [], [], _POLL_S)
        if self._wake_r in readable:
            self._drain_wake()
        if self._master not in readable:
            return []
        return [Message(*m) for m in self.decoder.feed(os.read(self._master, 4096))]

    def _send(self, reply: Message, corrupt: bool) -> None:
        self._write(_frame(reply, self.rng if corrupt else None))

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        view = memoryview(data)
        while view:
            _, writable, _ = select.select([], [self._master], [], 1.0)
            if not writable:
                raise TimeoutError("the pty did not accept data within 1 s")
            view = view[os.write(self._master, view):]


class CanCuffEmulator(CuffEmulator):
    """The controller as node ``node`` on a python-can bus (``virtual`` in tests).

    A corrupted CAN frame fails the bus CRC and never reaches the driver, so
    ``corrupt_replies`` drops the reply here.
    """

    def __init__(
        self, controller: CuffController, channel: str, node: int = 1,
        interface: str = "virtual", seed: int = 0,
    ) -> None:
        super().__init__(controller, seed)
        self.channel, self.node, self.interface = channel, node, interface
        self.malformed = 0
        self._bus: can.BusABC | FrameChannel | None = None

    def send_raw(self, *frames: bytes) -> None:
        """Put arbitrary frames with the reply id on the bus (malformed-input tests)."""
        def run() -> None:
            assert self._bus is not None
            for data in frames:
                self._bus.send(can.Message(arbitration_id=CAN_REPLY_BASE + self.node,
                                           data=data, is_extended_id=False), timeout=1.0)
        self._call(run)

    def _attach(self) -> None:
        self._bus = can.Bus(
            interface=self.interface, channel=self.channel,
            can_filters=[{"can_id": CAN_COMMAND_BASE + self.node, "can_mask": 0x7FF,
                          "extended": False}],
        )

    def _detach(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _wake(self) -> None:
        pass  # the thread polls its requests every _POLL_S at most

    def _idle(self) -> None:
        self._stop.wait(_POLL_S / 5)

    def _receive_timeout(self) -> float:
        return _POLL_S / 5

    def _receive(self) -> list[Message]:
        assert self._bus is not None
        frame = self._bus.recv(self._receive_timeout())
        if frame is None or frame.arbitration_id != CAN_COMMAND_BASE + self.node:
            return []
        try:
            return [message_from_can(frame.data)]
        except ProtocolError:
            self.malformed += 1
            return []

    def _send(self, reply: Message, corrupt: bool) -> None:
        if corrupt:
            return
        assert self._bus is not None
        self._bus.send(can.Message(arbitration_id=CAN_REPLY_BASE + self.node,
                                   data=can_data(reply), is_extended_id=False), timeout=1.0)


def _frame(reply: Message, corrupt_with: np.random.Generator | None) -> bytes:
    """The reply's serial frame; with a generator, one bit flipped (a line error)."""
    data = bytearray(cuff_core.encode_frame(reply.seq, reply.command, reply.payload))
    if corrupt_with is not None:
        i = int(corrupt_with.integers(1, len(data)))
        data[i] ^= 1 << int(corrupt_with.integers(8))
    return bytes(data)


class MemorySerialCuffEmulator(CuffEmulator):
    """The board on the in-memory serial line ``port`` (e.g. ``/dev/ttyUSB0``);
    :meth:`disconnect` unplugs it."""

    def __init__(self, controller: CuffController, network: MemoryNetwork, port: str,
                 seed: int = 0) -> None:
        super().__init__(controller, seed)
        self.network, self.port = network, port
        self.decoder = cuff_core.FrameParser()
        self._line: ByteStream | None = None

    def inject(self, data: bytes) -> None:
        """Write raw bytes onto the driver's line (noise, a half frame, garbage)."""
        self._call(lambda: self._line.write(data, 1.0) if self._line else None)

    def _attach(self) -> None:
        self._line = self.network.serve_serial(self.port)
        self.decoder.reset()

    def _detach(self) -> None:
        line, self._line = self._line, None
        if line is not None:
            line.close()

    def _wake(self) -> None:
        pass  # the loop waits at most _QUIET_S

    def _interrupt(self) -> None:
        if (line := self._line) is not None:
            line.close()  # the read in progress ends at once

    def _receive_timeout(self) -> float:
        return self.controller.quiet_s(_QUIET_S)

    def _idle(self) -> None:
        self.controller.clock.sleep(_POLL_S)

    def _receive(self) -> list[Message]:
        line = self._line
        assert line is not None
        try:
            data = line.read(4096, self._receive_timeout())
        except TransportError:
            if getattr(line, "closed", False):  # unplugged while the loop waited for bytes
                return []
            raise
        return [Message(*m) for m in self.decoder.feed(data)] if data else []

    def _send(self, reply: Message, corrupt: bool) -> None:
        line = self._line
        if line is None:
            return
        try:
            line.write(_frame(reply, self.rng if corrupt else None), 1.0)
        except TransportError:
            if not getattr(line, "closed", False):  # closed meanwhile: unplugged or closing
                raise


class MemoryCanCuffEmulator(CanCuffEmulator):
    """The board as node ``node`` of the in-memory CAN bus ``interface:channel``."""

    def __init__(self, controller: CuffController, network: MemoryNetwork, channel: str,
                 node: int = 1, interface: str = "virtual", seed: int = 0) -> None:
        super().__init__(controller, channel, node, interface, seed)
        self.network = network

    def _attach(self) -> None:
        self._bus = self.network.can_bus(self.interface, self.channel,
                                         [CAN_COMMAND_BASE + self.node])

    def _detach(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.close()  # type: ignore[union-attr]

    def _receive(self) -> list[Message]:
        bus = self._bus
        try:
            return super()._receive()
        except TransportError:
            if bus is None or getattr(bus, "closed", False):  # unplugged while it waited
                return []
            raise

    def _receive_timeout(self) -> float:
        return self.controller.quiet_s(_QUIET_S)

    def _interrupt(self) -> None:
        if (bus := self._bus) is not None:
            bus.close()  # type: ignore[union-attr]  # the receive in progress ends at once

    def _send(self, reply: Message, corrupt: bool) -> None:
        bus = self._bus
        try:
            super()._send(reply, corrupt)
        except TransportError:
            if bus is None or not getattr(bus, "closed", False):  # closed meanwhile
                raise

    def _idle(self) -> None:
        self.controller.clock.sleep(_POLL_S)
