"""The simulated UR controller's ports on an in-memory network, at a lab's address.

Each port is a :class:`~errloop.devices.transport.StreamListener` of the network, and each
listener and each connection has a task of the session clock that accepts or reads (every
wait with a timeout, on the clock's events), so the controller runs in virtual time with
the real driver connecting to the lab's own address. A stall of the controller
(:meth:`~errloop.sims.emulators.ur_controller.SimURController.stall`) holds these tasks as
it holds the control loop: what clients send meanwhile waits in the network, then is read.

An in-memory stream takes whatever is written, so a client that stops reading is never
dropped here (the socket I/O's overflow check has nothing to count).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from errloop.core.runtime.clock import Clock, Task
from errloop.devices.transport import ByteStream, Network, StreamListener, TransportError
from errloop.sims.emulators.ur_connections import ClientConn, ControllerIO, DashboardConn
from errloop.sims.emulators.ur_programs import SCRIPT_QUIET_S

if TYPE_CHECKING:
    from errloop.sims.emulators.ur_controller import SimURController

__all__ = ["MemoryIO"]

#: How long an idle task waits before looking again whether it should end.
_IDLE_S = 1.0


class _StreamChannel:
    """A :class:`ByteStream` as the controller's non-blocking channel."""

    def __init__(self, stream: ByteStream) -> None:
        self.stream = stream

    def send(self, data: bytes, /) -> int:
        try:
            self.stream.write(data, 0.0)
        except TransportError as exc:
            raise ConnectionError(str(exc)) from exc
        return len(data)

    def close(self) -> None:
        self.stream.close()


class MemoryIO(ControllerIO):
    """The controller's ports at ``host`` on ``network``, served on ``clock``'s tasks."""

    def __init__(self, network: Network, host: str, clock: Clock) -> None:
        self.network, self.host, self.clock = network, host, clock
        self._listeners: dict[str, StreamListener] = {}
        self._streams: list[ByteStream] = []
        self._tasks: list[Task] = []
        self._stopping = False

    def listen(self, port: int, tag: str) -> int:
        listener = self.network.listen((self.host, port))
        self._listeners[tag] = listener
        return listener.address[1]

    def serve(self, controller: SimURController) -> None:
        for tag, listener in self._listeners.items():
            self._spawn(controller, lambda t=tag, li=listener: self._accept(controller, li, t),
                        f"ur-sim-{tag}")

    def close(self, timeout: float) -> None:
        self._stopping = True
        for listener in self._listeners.values():
            listener.close()  # ends the accepting tasks' waits
        for stream in list(self._streams):
            stream.close()  # and the reading ones'
        for task in self._tasks:
            self.clock.join(task, timeout)
        self._tasks.clear()

    def _spawn(self, ctrl: SimURController, loop: Callable[[], None], name: str) -> None:
        def run() -> None:
            try:
                loop()
            except BaseException as exc:  # surfaced by the controller's check() / close()
                ctrl.fail(exc)

        self._tasks = [task for task in self._tasks if not task.done]  # connections gone
        self._tasks.append(self.clock.spawn(run, name))

    def _accept(self, ctrl: SimURController, listener: StreamListener, tag: str) -> None:
        while not self._stopping:
            try:
                stream = listener.accept(_IDLE_S)
            except TransportError:
                return  # closed: the controller is closing
            if stream is None:
                continue
            ctrl.wait_out_stall()
            if self._stopping:
                return
            conn = ctrl.accepted(_StreamChannel(stream), stream.description, tag)
            if conn is not None:
                self._streams.append(stream)
                self._spawn(ctrl, lambda s=stream, c=conn: self._read(ctrl, s, c),
                            f"ur-sim-{tag}-client")

    def _read(self, ctrl: SimURController, stream: ByteStream,
              conn: ClientConn | DashboardConn) -> None:
        script = conn if isinstance(conn, ClientConn) and conn.kind != "rtde" else None
        try:
            while not self._stopping:
                waiting = script is not None and bool(script.script)
                gone = False
                try:
                    data = stream.read(65536, SCRIPT_QUIET_S / 2 if waiting else _IDLE_S)
                except TransportError:  # closed by the client, or by the controller
                    data, gone = b"", True
                ctrl.wait_out_stall()
                if self._stopping:
                    return
                # (b"" from a stream still open: nothing within the timeout)
                if (data or gone) and not ctrl.received(conn, data):
                    return
                if script is not None:
                    ctrl.poll_scripts()
        finally:
            self._streams.remove(stream)
