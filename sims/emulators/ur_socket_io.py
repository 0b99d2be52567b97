"""The simulated UR controller's ports as loopback TCP sockets (``errloop ur-sim``).

One thread owns every socket: a selector accepts, reads, hands each connection and each
chunk of bytes to the controller, and retries output a client's socket buffer could not
take yet (the controller drops an RTDE client whose queue overflows). The sockets bind
loopback only: the simulated controller is never on a lab network.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
from typing import TYPE_CHECKING

from errloop.sims.emulators.ur_connections import ClientConn, ControllerIO, DashboardConn
from errloop.sims.emulators.ur_programs import SCRIPT_QUIET_S

if TYPE_CHECKING:
    from errloop.sims.emulators.ur_controller import SimURController

__all__ = ["SocketIO"]

log = logging.getLogger(__name__)


class SocketIO(ControllerIO):
    """The sockets on ``host`` (a loopback address) and the thread that serves them."""

    def __init__(self, host: str) -> None:
        if not host.startswith("127."):
            raise ValueError(f"the simulated controller binds loopback only, not {host!r}")
        self.host = host
        self._listeners: dict[socket.socket, str] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def listen(self, port: int, tag: str) -> int:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, port))
        except OSError:
            sock.close()
            raise
        sock.listen(8)
        sock.setblocking(False)
        self._listeners[sock] = tag
        return sock.getsockname()[1]

    def serve(self, controller: SimURController) -> None:
        def run() -> None:
            try:
                self._loop(controller)
            except BaseException as exc:  # surfaced by the controller's check() / close()
                log.exception("ur-sim-io failed")
                controller.fail(exc)

        self._thread = threading.Thread(target=run, name="ur-sim-io", daemon=True)
        self._thread.start()

    def close(self, timeout: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError(f"ur-sim-io did not stop within {timeout} s")
            self._thread = None
        for sock in self._listeners:
            sock.close()
        self._listeners.clear()

    def _loop(self, ctrl: SimURController) -> None:
        sel = selectors.DefaultSelector()
        for sock, tag in self._listeners.items():
            sel.register(sock, selectors.EVENT_READ, tag)
        dashboards: list[socket.socket] = []
        waiting = False  # a program text is arriving on a client interface
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=SCRIPT_QUIET_S / 2 if waiting else 0.05):
                    sock, conn = key.fileobj, key.data
                    if isinstance(conn, str):
                        self._accept(ctrl, sock, conn, sel, dashboards)  # type: ignore[arg-type]
                        continue
                    data = _receive(sock)  # type: ignore[arg-type]
                    if data is not None and not ctrl.received(conn, data):
                        _unregister(sel, sock)  # type: ignore[arg-type]
                waiting = ctrl.poll_scripts()
                for key in list(sel.get_map().values()):  # retry queued output, forget dropped
                    if isinstance(key.data, ClientConn) and not ctrl.flush(key.data):
                        _unregister(sel, key.fileobj)  # type: ignore[arg-type]
        finally:
            for sock in dashboards:
                sock.close()
            sel.close()

    def _accept(self, ctrl: SimURController, listener: socket.socket, tag: str,
                sel: selectors.BaseSelector, dashboards: list[socket.socket]) -> None:
        try:
            sock, addr = listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if tag != "dashboard":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, ctrl.max_pending)
        conn = ctrl.accepted(sock, f"{addr[0]}:{addr[1]}", tag)
        if conn is None:
            return
        if isinstance(conn, DashboardConn):
            dashboards.append(sock)
        sel.register(sock, selectors.EVENT_READ, conn)


def _receive(sock: socket.socket) -> bytes | None:
    """What arrived (b"" when the peer closed or the link broke; None: nothing yet)."""
    try:
        return sock.recv(65536)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return b""


def _unregister(sel: selectors.BaseSelector, sock: socket.socket) -> None:
    try:
        sel.unregister(sock)
    except (KeyError, ValueError):
        pass
