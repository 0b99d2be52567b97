"""The transport seam: what drivers send and receive through, real or in memory.

A driver never opens a socket, a serial port or a CAN bus itself; it asks the
:class:`Network` in its :class:`~errloop.devices.base.DeviceContext` (``context.network``)
for one of four small things, each with a timeout on every blocking call:

* :class:`DatagramEndpoint` — UDP-like: ``send(data, peer)``, ``recv(timeout)`` ->
  ``(data, peer)`` or None; loss and reordering are the protocol's problem.
* :class:`ByteStream` — TCP- or serial-like: ``write(data, timeout)``,
  ``read(max_bytes, timeout)`` -> bytes (``b""``: nothing within the timeout); a closed or
  unplugged line raises :class:`TransportError`. A :class:`StreamListener` accepts them.
* :class:`FrameChannel` — CAN frames (``can.Message``) on one bus: ``send(frame, timeout)``,
  ``recv(timeout)`` -> frame or None; every member of a bus hears every other member.

Every one has ``close()`` (idempotent) and a ``description`` of the peer, for conditions
and summaries (``udp 127.0.0.1:30010``, ``serial /dev/ttyUSB0``, ``can virtual:0``).

Two networks hand them out:

* :class:`RealNetwork` (the default): UDP/TCP sockets on the given address, pyserial's
  ``serial_for_url`` for serial ports (so any pyserial URL works: ``socket://``,
  ``rfc2217://``, ``loop://``), python-can buses. Its waits are real waits: it needs the
  wall clock (:attr:`Network.wall_clock_only`).
* :class:`MemoryNetwork` ``(clock)``: the same four things as in-memory pairs wired by
  address, so a lab config's addresses can be served by emulators bound to the very same
  addresses (``memory.datagram(("192.168.1.10", 30010))`` on the emulator side,
  ``memory.serve_serial("/dev/ttyUSB0")`` for a board on a serial line). Every blocking
  read waits on the session clock's events, so it works on the
  :class:`~errloop.core.runtime.clock.VirtualClock` (time advances only when every
  participant waits; deterministic per seed) as on the
  :class:`~errloop.core.runtime.clock.WallClock`. Optional one-way ``latency_s`` (delivery
  through ``clock.call_later``) and datagram ``loss`` (seeded) stand in for a real line.

CAN goes through :class:`FrameChannel` on this seam rather than python-can's own
``virtual`` interface: that bus waits in real time on its own queues, which a virtual clock
cannot drive; frames stay ``can.Message`` objects, so drivers build and parse them with
python-can either way.
"""

from __future__ import annotations

import collections
import contextlib
import socket
import termios
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import can
import numpy as np
import serial

from errloop.core.runtime.clock import Clock
from errloop.devices.base import DeviceError

__all__ = [
    "ArrivalLoop",
    "ByteStream",
    "DatagramEndpoint",
    "FrameChannel",
    "MemoryNetwork",
    "Network",
    "Peer",
    "RealNetwork",
    "StreamListener",
    "TransportError",
]

#: A network address: (host, port).
Peer = tuple[str, int]

_MAX_DATAGRAM = 65507
_WILDCARD = ("", "0.0.0.0")


class TransportError(DeviceError):
    """The socket, port or bus failed, was closed or unplugged, or is not there."""


# ------------------------------------------------------------------------ interfaces


class DatagramEndpoint(ABC):
    """A bound datagram socket."""

    description: str = ""

    @property
    @abstractmethod
    def address(self) -> Peer:
        """The local address it is bound to."""

    @abstractmethod
    def send(self, data: bytes, peer: Peer) -> None:
        """Send one datagram (never blocks; a datagram nobody receives is lost)."""

    @abstractmethod
    def recv(self, timeout: float) -> tuple[bytes, Peer] | None:
        """The next datagram and its sender, or None if none arrived within ``timeout``."""

    @abstractmethod
    def close(self) -> None: ...


class ArrivalLoop:
    """A task's receive loop on an in-memory datagram endpoint, in virtual time, as clock
    callbacks (:meth:`~errloop.core.runtime.clock.VirtualClock.wait_then`)::

        while not stopping:
            got = endpoint.recv(before(clock.now()))
            if got is not None:
                handle(*got)

    ``before(now)`` holds the loop's duties and returns the receive timeout. Each step
    runs where the task's would, to the bit (its waits are the same clock waits, made
    without a thread), so a stream of datagrams wakes no thread and the session's timeline
    is the task's. :meth:`stop` waits, as joining the task would, until the loop ends at
    its next datagram (still handled) or timeout. What a step raises goes to ``fail`` and
    ends the loop.
    """

    def __init__(self, clock: Clock, before: Callable[[float], float],
                 handle: Callable[[bytes, Peer], None],
                 fail: Callable[[BaseException], None]) -> None:
        self.clock, self.before, self.handle, self.fail = clock, before, handle, fail
        self.stopping = False
        self.done = clock.new_event()
        self._endpoint: _MemoryDatagram | None = None
        self._wait_then: Callable[..., None] = lambda *_: None
        self._deadline = 0.0  # of the receive under way

    def start(self, endpoint: DatagramEndpoint) -> bool:
        """Run on ``endpoint``: True if it is in memory and the clock virtual (else nothing
        starts; run the loop as a task)."""
        wait_then = getattr(self.clock, "wait_then", None)
        if not isinstance(endpoint, _MemoryDatagram) or wait_then is None or endpoint.closed:
            return False
        self._endpoint, self._wait_then = endpoint, wait_then
        wait_then(None, 0.0, self._resume_top)  # runnable now, as a task just spawned
        return True

    def stop(self, timeout: float) -> bool:
        """End the loop where the task would end; False if that took over ``timeout``."""
        ended = True
        if not self.done.is_set():
            self.stopping = True
            ended = self.clock.wait(self.done, timeout)
        self.done.set()
        return ended

    def _resume_top(self, _by_event: bool) -> None:
        self._step(self._top)

    def _resume_receive(self, _by_event: bool) -> None:
        self._step(lambda: self._receive() or self._top())

    def _step(self, step: Callable[[], object]) -> None:
        if self.done.is_set():
            return
        try:
            step()
        except BaseException as exc:
            self.done.set()
            self.fail(exc)

    def _top(self) -> None:
        """The loop from its top until it waits (or ends)."""
        while True:
            if self.stopping:
                self.done.set()
                return
            self._deadline = self.clock.now() + max(0.0, self.before(self.clock.now()))
            if self._receive():
                return

    def _receive(self) -> bool:
        """The receive (:meth:`_Inbox.get`) until it waits: True; False when it returned
        (a datagram, then handled, or nothing within its timeout)."""
        endpoint = self._endpoint
        assert endpoint is not None
        endpoint._check_open(endpoint.description)
        inbox = endpoint.inbox
        with inbox._lock:
            item = inbox._items.popleft() if inbox._items else None
            if item is None:
                if inbox.broken is not None:
                    raise TransportError(inbox.broken)
                inbox._ready.clear()
        if item is not None:
            self.handle(*item)
            return False
        remaining = self._deadline - self.clock.now()
        if remaining <= 0:
            return False
        self._wait_then(inbox._ready, remaining, self._resume_receive)
        return True


class ByteStream(ABC):
    """An ordered, reliable byte stream (a TCP connection or a serial line)."""

    description: str = ""

    @abstractmethod
    def write(self, data: bytes, timeout: float) -> None:
        """Write all of ``data`` within ``timeout`` or raise :class:`TransportError`."""

    @abstractmethod
    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Up to ``max_bytes`` bytes; ``b""`` if none came within ``timeout``.

        A stream closed by the other side, or an unplugged line, raises TransportError.
        """

    @abstractmethod
    def close(self) -> None: ...


class StreamListener(ABC):
    """Accepts byte streams on a bound address."""

    @property
    @abstractmethod
    def address(self) -> Peer: ...

    @abstractmethod
    def accept(self, timeout: float) -> ByteStream | None:
        """The next connection, or None if none came within ``timeout``."""

    @abstractmethod
    def close(self) -> None: ...


class FrameChannel(ABC):
    """One member of a CAN bus."""

    description: str = ""

    @abstractmethod
    def send(self, frame: can.Message, timeout: float) -> None: ...

    @abstractmethod
    def recv(self, timeout: float) -> can.Message | None:
        """The next frame passing the channel's filter, or None within ``timeout``."""

    @abstractmethod
    def close(self) -> None: ...


class Network(ABC):
    """Hands out transports by address."""

    #: True when its waits are real waits (the session must run on the wall clock).
    wall_clock_only: bool = False

    @abstractmethod
    def datagram(self, bind: Peer) -> DatagramEndpoint:
        """A datagram endpoint bound to ``bind`` (port 0: any free port)."""

    @abstractmethod
    def connect(self, peer: Peer, timeout: float) -> ByteStream:
        """A stream connection to ``peer`` (TCP)."""

    @abstractmethod
    def listen(self, bind: Peer) -> StreamListener:
        """Accept stream connections on ``bind`` (port 0: any free port)."""

    @abstractmethod
    def serial(self, port: str, baudrate: int = 115200) -> ByteStream:
        """Open the serial port ``port`` (exclusively)."""

    @abstractmethod
    def can_bus(
        self, interface: str, channel: str, receive_ids: Sequence[int] | None = None,
        bitrate: int | None = None,
    ) -> FrameChannel:
        """Join CAN bus ``interface:channel``; only frames with ``receive_ids`` (None:
        all) are received."""

    def close(self) -> None:  # noqa: B027 - nothing to release by default
        """The session is over (after its devices closed): stop what serves it."""


# ---------------------------------------------------------------------- real network


class _SocketDatagram(DatagramEndpoint):
    def __init__(self, bind: Peer) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"cannot bind udp {bind[0]}:{bind[1]}: {exc}") from exc
        self._address: Peer = self._sock.getsockname()[:2]
        self.description = f"udp {self._address[0]}:{self._address[1]}"
        self._timeout: float | None = None

    @property
    def address(self) -> Peer:
        return self._address

    def send(self, data: bytes, peer: Peer) -> None:
        try:
            self._sock.sendto(data, peer)
        except OSError as exc:  # unreachable peers and full buffers lose the datagram
            if self._sock.fileno() < 0:
                raise TransportError(f"{self.description} is closed") from exc

    def recv(self, timeout: float) -> tuple[bytes, Peer] | None:
        timeout = max(0.0, timeout)
        try:
            if timeout != self._timeout:  # set only when it changes: one syscall saved
                self._sock.settimeout(timeout)
                self._timeout = timeout
            data, peer = self._sock.recvfrom(_MAX_DATAGRAM + 1)
        except (TimeoutError, BlockingIOError, ConnectionRefusedError):
            return None  # refused: an ICMP answer to an earlier send, the peer is not up yet
        except OSError as exc:
            raise TransportError(f"{self.description}: {exc}") from exc
        return data, peer[:2]

    def close(self) -> None:
        self._sock.close()


class _SocketStream(ByteStream):
    def __init__(self, sock: socket.socket, description: str) -> None:
        self._sock, self.description = sock, description

    def write(self, data: bytes, timeout: float) -> None:
        try:
            self._sock.settimeout(max(timeout, 1e-6))
            self._sock.sendall(data)
        except OSError as exc:
            raise TransportError(f"{self.description}: {exc}") from exc

    def read(self, max_bytes: int, timeout: float) -> bytes:
        try:
            self._sock.settimeout(max(timeout, 1e-6))
            data = self._sock.recv(max_bytes)
        except TimeoutError:
            return b""
        except OSError as exc:
            raise TransportError(f"{self.description}: {exc}") from exc
        if not data:
            raise TransportError(f"{self.description}: closed by the peer")
        return data

    def close(self) -> None:
        self._sock.close()


class _SocketListener(StreamListener):
    def __init__(self, bind: Peer) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind(bind)
            self._sock.listen()
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"cannot listen on tcp {bind[0]}:{bind[1]}: {exc}") from exc
        self._address: Peer = self._sock.getsockname()[:2]

    @property
    def address(self) -> Peer:
        return self._address

    def accept(self, timeout: float) -> ByteStream | None:
        try:
            self._sock.settimeout(max(timeout, 1e-6))
            conn, peer = self._sock.accept()
        except TimeoutError:
            return None
        except OSError as exc:
            raise TransportError(f"tcp listener {self.address}: {exc}") from exc
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return _SocketStream(conn, f"tcp {peer[0]}:{peer[1]}")

    def close(self) -> None:
        self._sock.close()


_SERIAL_ERRORS = (serial.SerialException, OSError, termios.error, ValueError, TypeError)


class _SerialStream(ByteStream):
    def __init__(self, port: str, baudrate: int) -> None:
        self.description = f"serial {port}"
        try:
            self._port = serial.serial_for_url(port, baudrate=baudrate, timeout=0.0,
                                               write_timeout=1.0, exclusive=True)
        except _SERIAL_ERRORS as exc:
            raise TransportError(f"cannot open {port}: {exc}") from exc

    def write(self, data: bytes, timeout: float) -> None:
        try:
            if self._port.write_timeout != timeout:  # reconfigures the port: only on change
                self._port.write_timeout = timeout
            self._port.write(data)
        except _SERIAL_ERRORS as exc:
            raise TransportError(f"{self.description}: {exc}") from exc

    def read(self, max_bytes: int, timeout: float) -> bytes:
        try:
            if self._port.timeout != timeout:
                self._port.timeout = timeout
            data = self._port.read(1)
            if data and (waiting := min(self._port.in_waiting, max_bytes - 1)):
                data += self._port.read(waiting)
        except _SERIAL_ERRORS as exc:
            raise TransportError(f"{self.description}: {exc}") from exc
        return data

    def close(self) -> None:
        with contextlib.suppress(*_SERIAL_ERRORS):  # unplugged: nothing left to release
            self._port.close()


_CAN_ERRORS = (can.CanError, OSError, ValueError)


class _CanChannel(FrameChannel):
    def __init__(self, interface: str, channel: str, receive_ids: Sequence[int] | None,
                 bitrate: int | None) -> None:
        self.description = f"can {interface}:{channel}"
        filters = None if receive_ids is None else [
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive_ids]
        kwargs: dict[str, Any] = {"bitrate": bitrate} if bitrate else {}
        try:
            self._bus = can.Bus(interface=interface, channel=channel, can_filters=filters,
                                **kwargs)
        except (*_CAN_ERRORS, ImportError) as exc:
            raise TransportError(f"cannot open {self.description}: {exc}") from exc

    def send(self, frame: can.Message, timeout: float) -> None:
        try:
            self._bus.send(frame, timeout=timeout)
        except _CAN_ERRORS as exc:
            raise TransportError(f"{self.description}: {exc}") from exc

    def recv(self, timeout: float) -> can.Message | None:
        try:
            return self._bus.recv(max(0.0, timeout))
        except _CAN_ERRORS as exc:
            raise TransportError(f"{self.description}: {exc}") from exc

    def close(self) -> None:
        with contextlib.suppress(*_CAN_ERRORS):  # already gone: nothing left to release
            self._bus.shutdown()


class RealNetwork(Network):
    """Real sockets, serial ports and CAN buses (the hardware path)."""

    wall_clock_only = True

    def datagram(self, bind: Peer) -> DatagramEndpoint:
        return _SocketDatagram(bind)

    def connect(self, peer: Peer, timeout: float) -> ByteStream:
        try:
            sock = socket.create_connection(peer, timeout=timeout)
        except OSError as exc:
            raise TransportError(f"cannot connect to tcp {peer[0]}:{peer[1]}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return _SocketStream(sock, f"tcp {peer[0]}:{peer[1]}")

    def listen(self, bind: Peer) -> StreamListener:
        return _SocketListener(bind)

    def serial(self, port: str, baudrate: int = 115200) -> ByteStream:
        return _SerialStream(port, baudrate)

    def can_bus(self, interface: str, channel: str, receive_ids: Sequence[int] | None = None,
                bitrate: int | None = None) -> FrameChannel:
        return _CanChannel(interface, channel, receive_ids, bitrate)


# -------------------------------------------------------------------- memory network


class _Inbox:
    """A queue whose ``get`` waits on the session clock."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._items: collections.deque[Any] = collections.deque()
        self._lock = threading.Lock()
        self._ready = clock.new_event()
        self.broken: str | None = None  # why every further get fails

    def put(self, item: Any) -> None:
        with self._lock:
            self._items.append(item)
            self._ready.set()

    def break_(self, reason: str) -> None:
        with self._lock:
            self.broken = reason
            self._ready.set()

    def get(self, timeout: float, take: int = 1) -> list[Any]:
        """Up to ``take`` items (at least one unless the timeout passed first)."""
        deadline = self._clock.now() + max(0.0, timeout)
        while True:
            with self._lock:
                if self._items:
                    return [self._items.popleft() for _ in range(min(take, len(self._items)))]
                if self.broken is not None:
                    raise TransportError(self.broken)
                self._ready.clear()
            remaining = deadline - self._clock.now()
            if remaining <= 0:
                return []
            self._clock.wait(self._ready, remaining)


class _Closable:
    """An in-memory end: its inbox, whether it is closed."""

    closed = False
    inbox: _Inbox

    def _check_open(self, description: str) -> None:
        if self.closed:
            raise TransportError(f"{description} is closed")

    def _next(self, description: str, timeout: float) -> Any:
        """The next item of the inbox, or None within ``timeout``."""
        self._check_open(description)
        got = self.inbox.get(timeout)
        return got[0] if got else None

    def _shut(self, description: str) -> bool:
        """Close the inbox; True the first time."""
        if self.closed:
            return False
        self.closed = True
        self.inbox.break_(f"{description} is closed")
        return True


class _MemoryDatagram(DatagramEndpoint, _Closable):
    def __init__(self, network: MemoryNetwork, address: Peer) -> None:
        self._net, self._address = network, address
        self.description = f"memory udp {address[0]}:{address[1]}"
        self.inbox = _Inbox(network.clock)

    @property
    def address(self) -> Peer:
        return self._address

    def send(self, data: bytes, peer: Peer) -> None:
        self._check_open(self.description)
        self._net._route_datagram(bytes(data), self._address, peer)

    def recv(self, timeout: float) -> tuple[bytes, Peer] | None:
        return self._next(self.description, timeout)

    def close(self) -> None:
        if self._shut(self.description):
            self._net._datagrams.pop(self._address, None)


class _MemoryStream(ByteStream, _Closable):
    """One end of an in-memory byte pipe pair."""

    def __init__(self, network: MemoryNetwork, description: str, line: bool = False) -> None:
        self._net, self.description = network, description
        #: A serial line: bytes written with nobody at the other end are lost, and the
        #: host closing its port leaves the device's end usable.
        self.line = line
        #: Closing does not end the other side (a host closing its serial port).
        self.quiet_close = False
        self.inbox = _Inbox(network.clock)
        self.peer: _MemoryStream | None = None
        self._rest = b""

    def write(self, data: bytes, timeout: float) -> None:
        self._check_open(self.description)
        peer = self.peer
        if peer is None or peer.closed:
            if self.line:
                return
            raise TransportError(f"{self.description}: the other end is gone")
        if data:
            self._net._deliver(peer.inbox, bytes(data))

    def read(self, max_bytes: int, timeout: float) -> bytes:
        self._check_open(self.description)
        if not self._rest:
            chunks = self.inbox.get(timeout, take=64)
            self._rest = b"".join(chunks)
        data, self._rest = self._rest[:max_bytes], self._rest[max_bytes:]
        return data

    def close(self) -> None:
        if self._shut(self.description) and self.peer is not None and not self.quiet_close:
            self._net._deliver_break(self.peer.inbox, f"{self.peer.description}: "
                                                      "closed by the peer")


class _MemoryListener(StreamListener, _Closable):
    def __init__(self, network: MemoryNetwork, address: Peer) -> None:
        self._net, self._address = network, address
        self.inbox = _Inbox(network.clock)

    @property
    def address(self) -> Peer:
        return self._address

    def accept(self, timeout: float) -> ByteStream | None:
        return self._next(f"memory tcp listener {self._address}", timeout)

    def close(self) -> None:
        if self._shut(f"memory tcp listener {self._address}"):
            self._net._listeners.pop(self._address, None)


class _MemoryCan(FrameChannel, _Closable):
    def __init__(self, network: MemoryNetwork, bus: tuple[str, str],
                 receive_ids: Sequence[int] | None) -> None:
        self._net, self._bus = network, bus
        self.receive_ids = None if receive_ids is None else frozenset(receive_ids)
        self.description = f"memory can {bus[0]}:{bus[1]}"
        self.inbox = _Inbox(network.clock)

    def send(self, frame: can.Message, timeout: float) -> None:
        self._check_open(self.description)
        for member in self._net._can_buses.get(self._bus, []):
            if member is not self and (member.receive_ids is None
                                       or frame.arbitration_id in member.receive_ids):
                copy = can.Message(arbitration_id=frame.arbitration_id, data=bytes(frame.data),
                                   is_extended_id=frame.is_extended_id,
                                   timestamp=self._net.clock.now())
                self._net._deliver(member.inbox, copy)

    def recv(self, timeout: float) -> can.Message | None:
        return self._next(self.description, timeout)

    def close(self) -> None:
        if self._shut(self.description):
            members = self._net._can_buses.get(self._bus, [])
            if self in members:
                members.remove(self)


class MemoryNetwork(Network):
    """In-memory transports on the session clock, wired by address (see the module doc).

    Emulators take the other side of the same calls (bind the address a driver sends to,
    listen where it connects, join its CAN bus); a serial line's device end is
    :meth:`serve_serial`, and closing that end unplugs the line.
    """

    def __init__(self, clock: Clock, latency_s: float = 0.0, loss: float = 0.0,
                 seed: int = 0) -> None:
        if latency_s < 0 or not 0 <= loss < 1:
            raise ValueError(f"need latency_s >= 0 and 0 <= loss < 1, got {latency_s}, {loss}")
        self.clock, self.latency_s, self.loss = clock, latency_s, loss
        self._rng = np.random.default_rng(seed)
        self._datagrams: dict[Peer, _MemoryDatagram] = {}
        self._listeners: dict[Peer, _MemoryListener] = {}
        self._serial: dict[str, _MemoryStream] = {}  # port -> the device's end
        self._can_buses: dict[tuple[str, str], list[_MemoryCan]] = {}
        self._next_port = 40000
        #: datagrams sent to an address nobody is bound to, or dropped by ``loss``
        self.lost_datagrams = 0
        #: of those, the ones ``loss`` dropped
        self.dropped_datagrams = 0
        self._on_first_use: list[Callable[[], None]] = []
        self._on_close: list[Callable[[], None]] = []

    def on_first_use(self, start: Callable[[], None]) -> None:
        """Run ``start`` (e.g. start the emulators) when the first transport is asked for.

        A session opens its devices as a participant of its clock, which is where an
        emulator's task must be spawned in virtual time.
        """
        self._on_first_use.append(start)

    def on_close(self, stop: Callable[[], None]) -> None:
        """Run ``stop`` (e.g. stop the emulators) at :meth:`close`."""
        self._on_close.append(stop)

    def close(self) -> None:
        while self._on_close:
            self._on_close.pop()()

    def _first_use(self) -> None:
        while self._on_first_use:
            self._on_first_use.pop(0)()

    # -- delivery ----------------------------------------------------------------------

    def _deliver(self, inbox: _Inbox, item: Any) -> None:
        if self.latency_s:
            self.clock.call_later(self.latency_s, lambda: inbox.put(item))
        else:
            inbox.put(item)

    def _deliver_break(self, inbox: _Inbox, reason: str) -> None:
        if self.latency_s:
            self.clock.call_later(self.latency_s, lambda: inbox.break_(reason))
        else:
            inbox.break_(reason)

    def _route_datagram(self, data: bytes, source: Peer, peer: Peer) -> None:
        target = self._datagrams.get(peer) or self._datagrams.get(("0.0.0.0", peer[1]))
        dropped = target is not None and bool(self.loss) and self._rng.random() < self.loss
        if target is None or dropped:
            self.lost_datagrams += 1
            self.dropped_datagrams += dropped
            return
        self._deliver(target.inbox, (data, source))

    def _free_port(self, host: str, taken: dict[Peer, Any]) -> Peer:
        while (host, self._next_port) in taken:
            self._next_port += 1
        self._next_port += 1
        return host, self._next_port - 1

    # -- the Network API ---------------------------------------------------------------

    def datagram(self, bind: Peer) -> DatagramEndpoint:
        self._first_use()
        host = "127.0.0.1" if bind[0] in _WILDCARD and not bind[1] else bind[0] or "0.0.0.0"
        address = (host, bind[1]) if bind[1] else self._free_port(host, self._datagrams)
        if address in self._datagrams:
            raise TransportError(f"memory udp {address[0]}:{address[1]} is already bound")
        endpoint = self._datagrams[address] = _MemoryDatagram(self, address)
        return endpoint

    def connect(self, peer: Peer, timeout: float) -> ByteStream:
        self._first_use()
        listener = self._listeners.get(peer)
        if listener is None:
            raise TransportError(f"cannot connect to memory tcp {peer[0]}:{peer[1]}: "
                                 "connection refused (nobody listens there)")
        client = _MemoryStream(self, f"memory tcp {peer[0]}:{peer[1]}")
        server = _MemoryStream(self, f"memory tcp client of {peer[0]}:{peer[1]}")
        client.peer, server.peer = server, client
        listener.inbox.put(server)
        return client

    def listen(self, bind: Peer) -> StreamListener:
        self._first_use()
        address = bind if bind[1] else self._free_port(bind[0], self._listeners)
        if address in self._listeners:
            raise TransportError(f"memory tcp {address[0]}:{address[1]} is already listening")
        listener = self._listeners[address] = _MemoryListener(self, address)
        return listener

    def serial(self, port: str, baudrate: int = 115200) -> ByteStream:
        self._first_use()
        device = self._serial.get(port)
        if device is None or device.closed:
            raise TransportError(f"cannot open {port}: no such device (nothing plugged in)")
        if device.peer is not None and not device.peer.closed:
            raise TransportError(f"cannot open {port}: already open (exclusive)")
        host = _MemoryStream(self, f"memory serial {port}", line=True)
        host.quiet_close = True
        host.peer, device.peer = device, host
        return host

    def serve_serial(self, port: str) -> ByteStream:
        """Plug a device in at ``port``: the returned stream is its end of the line.

        Closing it unplugs the device (the host's reads and writes fail); serving the
        port again plugs one in.
        """
        old = self._serial.get(port)
        if old is not None and not old.closed:
            raise TransportError(f"memory serial {port} already has a device")
        device = self._serial[port] = _MemoryStream(self, f"memory serial device {port}",
                                                    line=True)
        return device

    def can_bus(self, interface: str, channel: str, receive_ids: Sequence[int] | None = None,
                bitrate: int | None = None) -> FrameChannel:
        self._first_use()
        member = _MemoryCan(self, (interface, channel), receive_ids)
        self._can_buses.setdefault((interface, channel), []).append(member)
        return member
