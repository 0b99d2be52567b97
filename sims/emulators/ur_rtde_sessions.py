"""The RTDE sessions of the simulated UR controller: requests in, recipes out.

Each RTDE client negotiates the protocol version, sets up output and input recipes, starts
and pauses its output stream and writes input registers; the controller's control loop calls
:meth:`RTDESessions._stream` every cycle to send each started client its recipes at the rate
it asked for (capped by the controller's). The controller (``SimURController``) provides the
state this works on.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from errloop.devices.ur.rtde_protocol import (
    INPUT_VARIABLES,
    OUTPUT_VARIABLES,
    PROTOCOL_VERSION,
    Packet,
    PacketType,
    Recipe,
    RTDEProtocolError,
    decode_protocol_request,
    decode_setup_inputs_request,
    decode_setup_outputs_request,
    decode_text_message,
    encode_accepted,
    encode_packet,
    encode_setup_reply,
    encode_version_reply,
    expect_size,
    types_for,
)
from errloop.sims.emulators.ur_connections import ClientConn, OutputStream

__all__ = ["RTDESessions", "default_value"]

log = logging.getLogger(__name__)


def default_value(kind: str) -> Any:
    """The value of an RTDE variable of type ``kind`` before anything was written."""
    return {"VECTOR3D": (0.0,) * 3, "VECTOR6D": (0.0,) * 6}.get(
        kind, (0,) * 6 if kind.startswith("VECTOR6") else (0.0 if kind == "DOUBLE" else 0)
    )


_DEFAULTS = {n: default_value(k) for n, k in OUTPUT_VARIABLES.items()}


class RTDESessions:
    """The RTDE part of the simulated controller (a mixin of ``SimURController``)."""

    # provided by the controller
    _lock: threading.RLock
    _input_owner: dict[str, ClientConn]
    _written_at: dict[str, float]
    inputs: dict[str, Any]
    rate: float
    version: tuple[int, int, int, int]
    text_messages: list[tuple[str, str, int]]
    backend: Any
    _send: Callable[[ClientConn, bytes], None]
    _drop: Callable[[ClientConn, str | None], None]

    def _stream(self, conn: ClientConn, values: dict[str, Any]) -> None:
        if not conn.started:
            return
        for stream in conn.outputs.values():
            stream.credit += min(stream.frequency, self.rate) / self.rate
            if stream.credit >= 1.0 - 1e-9:
                stream.credit -= 1.0
                full = {n: values.get(n, _DEFAULTS[n]) for n in stream.recipe.names}
                self._send(conn, encode_packet(PacketType.DATA_PACKAGE, stream.recipe.pack(full)))

    def _rtde_received(self, conn: ClientConn, data: bytes) -> bool:
        """Handle what an RTDE client sent (b"": it closed); False once it is dropped."""
        if not data:
            with self._lock:
                self._drop(conn, None)
            return False
        try:
            for packet in conn.reader.feed(data):
                with self._lock:
                    self._handle(conn, packet)
        except RTDEProtocolError as exc:
            log.info("dropping RTDE client %s: %s", conn.peer, exc)
            with self._lock:
                self._drop(conn, f"protocol error: {exc}")
            return False
        except Exception as exc:  # one client's request must not take the controller down
            log.exception("request from RTDE client %s failed", conn.peer)
            with self._lock:
                self._drop(conn, f"internal error: {exc}")
            return False
        return True

    def _handle(self, conn: ClientConn, packet: Packet) -> None:
        t = packet.type
        if t == PacketType.REQUEST_PROTOCOL_VERSION:
            conn.version_ok = decode_protocol_request(packet) == PROTOCOL_VERSION
            self._send(conn, encode_accepted(t, conn.version_ok))
            return
        if t == PacketType.GET_URCONTROL_VERSION:
            expect_size(packet, 0)
            self._send(conn, encode_version_reply(self.version))
            return
        if t == PacketType.TEXT_MESSAGE:
            self.text_messages.append(decode_text_message(packet.payload))
            return
        if not conn.version_ok:
            raise RTDEProtocolError(
                f"{packet.type_name!r} before protocol version {PROTOCOL_VERSION} was accepted"
            )
        if t == PacketType.SETUP_OUTPUTS:
            frequency, names = decode_setup_outputs_request(packet)
            types = types_for(names, OUTPUT_VARIABLES)
            recipe_id = 0
            if "NOT_FOUND" not in types and conn.next_output_id < 256:
                recipe_id = conn.next_output_id
                conn.next_output_id += 1
                conn.outputs[recipe_id] = OutputStream(
                    Recipe(recipe_id, tuple(names), tuple(types)), frequency
                )
            self._send(conn, encode_setup_reply(t, recipe_id, types))
        elif t == PacketType.SETUP_INPUTS:
            names = decode_setup_inputs_request(packet)
            types = types_for(names, INPUT_VARIABLES)
            types = [
                "IN_USE" if self._input_owner.get(n, conn) is not conn and k != "NOT_FOUND" else k
                for n, k in zip(names, types, strict=True)
            ]
            recipe_id = 0
            if not {"NOT_FOUND", "IN_USE"} & set(types) and conn.next_input_id < 256:
                recipe_id = conn.next_input_id
                conn.next_input_id += 1
                conn.inputs[recipe_id] = Recipe(recipe_id, tuple(names), tuple(types))
                for name in names:
                    self._input_owner[name] = conn
            self._send(conn, encode_setup_reply(t, recipe_id, types))
        elif t == PacketType.START:
            expect_size(packet, 0)
            conn.started = bool(conn.outputs or conn.inputs)
            self._send(conn, encode_accepted(t, conn.started))
        elif t == PacketType.PAUSE:
            expect_size(packet, 0)
            conn.started = False
            self._send(conn, encode_accepted(t, True))
        elif t == PacketType.DATA_PACKAGE:
            if not packet.payload or packet.payload[0] not in conn.inputs:
                rid = packet.payload[0] if packet.payload else None
                raise RTDEProtocolError(f"data package for unknown input recipe {rid}")
            # like a real controller, inputs apply whether or not outputs are started
            # (ur-rtde's RTDEIOInterface never sends a start)
            values = conn.inputs[packet.payload[0]].unpack(packet.payload)
            self.inputs.update(values)
            now = float(self.backend.now())
            for name in values:
                self._written_at[name] = now
        else:
            raise RTDEProtocolError(f"{packet.type_name!r} is a reply, not a request")
