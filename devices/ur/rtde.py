"""RTDE protocol v2 client: a Universal Robots controller's state stream and input registers.

:class:`RTDEClient` connects to port 30004, negotiates protocol version 2, reads the
controller version (which fixes the top rate: 500 Hz e-Series, 125 Hz CB-series), sets up
one output recipe and any number of input recipes, starts, and then receives data packages
on a background task of its clock. When the link breaks (connection closed, no data for
``stall_timeout``, a malformed packet) it reconnects and sends its recipes again, as a
controller forgets them with the connection; the caller hears about both through
``on_link``. The connection is a byte stream of its network
(:mod:`errloop.devices.transport`: a TCP socket by default) and every wait is its clock's.
"""

from __future__ import annotations

import logging
import struct
import threading
from collections.abc import Callable, Sequence
from typing import Any, Self

from errloop.core.runtime.clock import Clock, Task, WallClock
from errloop.devices.base import DeviceError
from errloop.devices.transport import ByteStream, Network, RealNetwork, TransportError
from errloop.devices.ur.rtde_protocol import (
    PROTOCOL_VERSION,
    FrameReader,
    Packet,
    PacketType,
    Recipe,
    RTDEProtocolError,
    decode_accepted,
    decode_setup_reply,
    decode_text_message,
    decode_version_reply,
    encode_packet,
    encode_setup_inputs_request,
    encode_setup_outputs_request,
)

__all__ = ["RTDEClient", "RTDEError"]

log = logging.getLogger(__name__)

StateCallback = Callable[[dict[str, Any], float], None]
LinkCallback = Callable[[bool, str], None]


class RTDEError(DeviceError):
    """The controller refused a request or the link failed; the message says which."""


class RTDEClient:
    """One RTDE connection with its recipes; reconnects on its own after a link loss.

    ``frequency=None`` asks for the controller's top rate. ``on_state(values, t)`` runs on the
    receive thread for every data package, ``t`` being the clock time it arrived;
    ``on_link(up, detail)`` when the link is lost or back. ``network``: where the TCP
    connection comes from (default: real sockets).
    """

    def __init__(
        self,
        host: str,
        port: int = 30004,
        *,
        outputs: Sequence[str],
        inputs: Sequence[Sequence[str]] = (),
        frequency: float | None = None,
        timeout: float = 2.0,
        stall_timeout: float = 0.5,
        reconnect: bool = True,
        clock: Clock | None = None,
        on_state: StateCallback | None = None,
        on_link: LinkCallback | None = None,
        network: Network | None = None,
    ) -> None:
        if not outputs:
            raise ValueError("an RTDE client needs at least one output variable")
        self.host, self.port = host, port
        self.output_names = tuple(outputs)
        self.input_names = [tuple(r) for r in inputs]
        self.requested_frequency = frequency
        self.timeout = timeout
        self.stall_timeout = stall_timeout
        self.reconnect = reconnect
        self.clock = clock or WallClock()
        self.network = network or RealNetwork()
        self.on_state = on_state
        self.on_link = on_link
        self.controller_version: tuple[int, int, int, int] | None = None
        self.frequency = 0.0
        self.text_messages: list[tuple[str, str, int]] = []
        self.reconnects = 0
        self._sock: ByteStream | None = None
        self._reader = FrameReader()
        self._output: Recipe | None = None
        self._inputs: list[Recipe] = []
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._state_news = self.clock.new_event()  # set by a package or a loss
        self._state: dict[str, Any] = {}
        self._state_count = 0
        self._stop = self.clock.new_event()
        self._thread: Task | None = None
        self._error: BaseException | None = None
        self._connected = False

    # ------------------------------------------------------------------ lifecycle

    def connect(self) -> None:
        """Connect, set up the recipes, start, and begin receiving (raises on failure)."""
        if self._thread is not None:
            return
        self._session()
        self._stop.clear()
        self._thread = self.clock.spawn(self._run, "rtde-receive")

    def close(self) -> None:
        self._stop.set()
        self._close_socket()
        if self._thread is not None:
            done = self.clock.wait(self._thread.done_event,
                                   self.timeout + self.stall_timeout + 1.0)
            self._thread = None
            if not done:
                raise RTDEError("the RTDE receive thread did not stop")
        self.check()

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def check(self) -> None:
        """Re-raise what the receive thread died of."""
        if self._error is not None:
            raise RTDEError(f"RTDE link to {self.host}:{self.port} failed") from self._error

    @property
    def connected(self) -> bool:
        return self._connected

    # ---------------------------------------------------------------- handshake

    def _session(self) -> None:
        """One connection with every setup step; leaves the link started."""
        self._close_socket()
        try:
            sock = self.network.connect((self.host, self.port), self.timeout)
        except TransportError as exc:
            raise RTDEError(f"cannot connect to RTDE at {self.host}:{self.port}: {exc}") from exc
        self._sock, self._reader = sock, FrameReader()
        try:
            self._handshake()
        except (OSError, RTDEProtocolError) as exc:
            self._close_socket()
            raise RTDEError(f"RTDE setup with {self.host}:{self.port} failed: {exc}") from exc
        except RTDEError:
            self._close_socket()
            raise
        self._connected = True

    def _handshake(self) -> None:
        reply = self._request(
            encode_packet(PacketType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", PROTOCOL_VERSION))
        )
        if not decode_accepted(reply):
            raise RTDEError(f"{self.host}: the controller refused RTDE protocol version 2")
        version = decode_version_reply(
            self._request(encode_packet(PacketType.GET_URCONTROL_VERSION))
        )
        self.controller_version = version
        top = 500.0 if version[0] >= 5 else 125.0
        frequency = self.requested_frequency or top
        if not 0 < frequency <= top:
            raise RTDEError(
                f"output frequency {frequency} Hz: controller {'.'.join(map(str, version))} "
                f"streams at most {top:g} Hz"
            )
        self.frequency = frequency
        reply = self._request(encode_setup_outputs_request(frequency, self.output_names))
        recipe_id, types = decode_setup_reply(reply)
        self._output = self._recipe(recipe_id, self.output_names, types, "output")
        self._inputs = []
        for names in self.input_names:
            recipe_id, types = decode_setup_reply(self._request(encode_setup_inputs_request(names)))
            self._inputs.append(self._recipe(recipe_id, names, types, "input"))
        if not decode_accepted(self._request(encode_packet(PacketType.START))):
            raise RTDEError(f"{self.host}: the controller refused to start synchronisation")

    def _recipe(self, recipe_id: int, names: Sequence[str], types: list[str], what: str) -> Recipe:
        if len(types) != len(names):
            raise RTDEError(f"{what} recipe: {len(names)} names but {len(types)} types in reply")
        refused = [
            f"{n} ({t})" for n, t in zip(names, types, strict=True) if t in ("NOT_FOUND", "IN_USE")
        ]
        if refused or recipe_id == 0:
            raise RTDEError(
                f"{self.host}: {what} recipe refused: {', '.join(refused) or 'recipe id 0'}"
            )
        return Recipe(recipe_id, tuple(names), tuple(types))

    def _request(self, data: bytes) -> Packet:
        """Send one request and wait for its reply (text messages in between are kept)."""
        if self._sock is None:
            raise ConnectionError(f"the RTDE connection to {self.host}:{self.port} is closed")
        try:
            self._sock.write(data, self.timeout)
        except TransportError as exc:
            raise ConnectionError(str(exc)) from exc
        expected = data[2]
        deadline = self.clock.now() + self.timeout
        while True:
            for packet in self._receive(deadline):
                if packet.type == PacketType.TEXT_MESSAGE:
                    self._text(packet)
                elif packet.type == expected:
                    return packet
                elif packet.type != PacketType.DATA_PACKAGE:
                    raise RTDEProtocolError(
                        f"expected a {chr(expected)!r} reply, got {packet.type_name!r}"
                    )

    def _receive(self, deadline: float) -> list[Packet]:
        """The packets of the next chunk of bytes; raises ``TimeoutError`` at the deadline."""
        sock = self._sock
        if sock is None:
            raise ConnectionError(f"the RTDE connection to {self.host}:{self.port} is closed")
        remaining = deadline - self.clock.now()
        if remaining <= 0:
            raise TimeoutError(f"no reply from {self.host}:{self.port} within {self.timeout} s")
        try:
            data = sock.read(65536, remaining)
        except TransportError as exc:
            raise ConnectionError(f"{self.host}:{self.port} closed the RTDE connection "
                                  f"({exc})") from exc
        if not data:
            raise TimeoutError(f"no data from {self.host}:{self.port} in time")
        return list(self._reader.feed(data))

    def _text(self, packet: Packet) -> None:
        message = decode_text_message(packet.payload)
        self.text_messages.append(message)
        log.log(logging.ERROR if message[2] <= 1 else logging.INFO, "controller: %s", message)

    # ------------------------------------------------------------- receive thread

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    self._pump()
                except (OSError, RTDEProtocolError) as exc:
                    if self._stop.is_set():
                        return
                    self._lost(str(exc))
                    if not self.reconnect:
                        raise
                    self._reconnect()
        except BaseException as exc:  # surfaced by check()
            log.exception("RTDE receive thread for %s:%d failed", self.host, self.port)
            self._error = exc
            self._state_news.set()

    def _pump(self) -> None:
        assert self._output is not None
        recipe_id = self._output.recipe_id
        stall = max(self.stall_timeout, 3.0 / self.frequency)  # slow recipes are not stalls
        while not self._stop.is_set():
            packets = self._receive(self.clock.now() + stall)
            now = self.clock.now()
            for packet in packets:
                if packet.type == PacketType.DATA_PACKAGE:
                    if not packet.payload or packet.payload[0] != recipe_id:
                        raise RTDEProtocolError(
                            f"data package for unknown recipe {packet.payload[:1]!r}"
                        )
                    values = self._output.unpack(packet.payload)
                    with self._state_lock:
                        self._state = values
                        self._state_count += 1
                        self._state_news.set()
                    if self.on_state is not None:
                        self.on_state(values, now)
                elif packet.type == PacketType.TEXT_MESSAGE:
                    self._text(packet)
                else:
                    raise RTDEProtocolError(
                        f"unexpected {packet.type_name!r} packet while streaming"
                    )

    def _lost(self, detail: str) -> None:
        was = self._connected
        self._connected = False
        self._close_socket()
        log.warning("RTDE link to %s:%d lost: %s", self.host, self.port, detail)
        if was and self.on_link is not None:
            self.on_link(False, detail)
        self._state_news.set()  # whoever waits for a package learns of the loss now

    def _reconnect(self) -> None:
        delay = 0.05
        while not self._stop.is_set():
            try:
                self._session()
            except RTDEError as exc:
                log.info("RTDE reconnect failed: %s", exc)
                self.clock.wait(self._stop, delay)
                delay = min(delay * 2, 1.0)
                continue
            self.reconnects += 1
            if self.on_link is not None:
                self.on_link(True, f"reconnected, recipes sent again ({self.reconnects})")
            return

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()  # wakes a read blocked in the receive task

    # ------------------------------------------------------------------ data

    def latest(self) -> tuple[dict[str, Any], int]:
        """The newest output values and how many packages arrived so far."""
        with self._state_lock:
            return self._state, self._state_count

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], timeout: float
    ) -> dict[str, Any]:
        """Block until a package satisfies ``predicate``; ``TimeoutError`` otherwise."""
        deadline = self.clock.now() + timeout
        while True:
            with self._state_lock:
                state = self._state
                if state and predicate(state):
                    return state
                self._state_news.clear()
            self.check()
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                raise TimeoutError(f"RTDE state condition not met within {timeout} s")
            self.clock.wait(self._state_news, min(remaining, 0.1))

    def send(self, index: int, values: dict[str, Any]) -> None:
        """Send input recipe ``index`` (in the order given to the constructor)."""
        self.check()
        if not self._connected or self._sock is None:
            raise RTDEError(f"RTDE link to {self.host}:{self.port} is down")
        data = encode_packet(PacketType.DATA_PACKAGE, self._inputs[index].pack(values))
        with self._send_lock:
            sock = self._sock
            if sock is None:
                raise RTDEError(f"RTDE link to {self.host}:{self.port} is down")
            try:
                sock.write(data, self.timeout)
            except TransportError as exc:
                raise RTDEError(f"RTDE send to {self.host}:{self.port} failed: {exc}") from exc
