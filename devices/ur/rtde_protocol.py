"""Universal Robots RTDE protocol v2: packet framing, the variable catalogue, and codecs.

Pure functions shared by our client (:mod:`.rtde`) and the simulated controller
(:mod:`errloop.sims.emulators.ur_controller`). Every packet is ``>HB`` (total size including the
3-byte
header, type) followed by a payload whose layout depends on the type and on who sends it.
Decoders raise :class:`RTDEProtocolError` naming what is wrong; they never return garbage.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from errloop.core.runtime.errors import DeviceError

__all__ = [
    "HEADER",
    "INPUT_VARIABLES",
    "MAX_PACKET",
    "OUTPUT_VARIABLES",
    "PROTOCOL_VERSION",
    "TYPE_FORMATS",
    "FrameReader",
    "Packet",
    "PacketType",
    "RTDEProtocolError",
    "Recipe",
    "SafetyMode",
    "decode_text_message",
    "encode_packet",
    "encode_text_message",
    "parse_names",
]

HEADER = struct.Struct(">HB")
PROTOCOL_VERSION = 2
#: The size field is 16 bits; nothing larger can be framed.
MAX_PACKET = 0xFFFF


class RTDEProtocolError(DeviceError, ValueError):
    """A packet that violates the RTDE protocol (bad size, type, payload, or sequence)."""


class PacketType:
    REQUEST_PROTOCOL_VERSION = ord("V")
    GET_URCONTROL_VERSION = ord("v")
    TEXT_MESSAGE = ord("M")
    DATA_PACKAGE = ord("U")
    SETUP_OUTPUTS = ord("O")
    SETUP_INPUTS = ord("I")
    START = ord("S")
    PAUSE = ord("P")

    ALL = frozenset({86, 118, 77, 85, 79, 73, 83, 80})


class SafetyMode:
    """``safety_mode`` values and ``safety_status_bits`` bit numbers from the RTDE guide."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9

    BIT_NORMAL = 0
    BIT_REDUCED = 1
    BIT_PROTECTIVE_STOPPED = 2
    BIT_RECOVERY = 3
    BIT_SAFEGUARD_STOPPED = 4
    BIT_SYSTEM_EMERGENCY_STOPPED = 5
    BIT_ROBOT_EMERGENCY_STOPPED = 6
    BIT_EMERGENCY_STOPPED = 7
    BIT_VIOLATION = 8
    BIT_FAULT = 9
    BIT_STOPPED_DUE_TO_SAFETY = 10


#: RTDE type name -> struct format of one value (big endian, no header).
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}


def _registers(prefix: str, kind: str, count: int = 48) -> dict[str, str]:
    return {f"{prefix}_{i}": kind for i in range(count)}


#: Controller -> client variables (the subset of the RTDE guide a UR5 controller serves here).
OUTPUT_VARIABLES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "script_control_line": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    **_registers("output_int_register", "INT32"),
    **_registers("output_double_register", "DOUBLE"),
    **_registers("input_int_register", "INT32"),
    **_registers("input_double_register", "DOUBLE"),
}

#: Client -> controller variables.
INPUT_VARIABLES: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    **_registers("input_int_register", "INT32"),
    **_registers("input_double_register", "DOUBLE"),
}


def parse_names(text: str) -> list[str]:
    """Split a comma-separated variable list; a trailing comma is allowed, as on a real UR."""
    names = text.split(",")
    if names and names[-1] == "":
        names.pop()
    if not names:
        raise RTDEProtocolError("empty variable list")
    for name in names:
        if not name or name != name.strip() or not name.isascii():
            raise RTDEProtocolError(f"bad variable name {name!r} in {text!r}")
    return names


@dataclass(frozen=True)
class Recipe:
    """A numbered list of variables with their types; packs and unpacks data packages."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types):
            raise RTDEProtocolError(
                f"recipe {self.recipe_id}: {len(self.names)} names but {len(self.types)} types"
            )
        unknown = [t for t in self.types if t not in TYPE_FORMATS]
        if unknown:
            raise RTDEProtocolError(f"recipe {self.recipe_id}: unknown type(s) {unknown}")
        fmt = ">" + "".join(TYPE_FORMATS[t] for t in self.types)
        object.__setattr__(self, "_struct", struct.Struct(fmt))

    @property
    def size(self) -> int:
        return self._struct.size  # type: ignore[attr-defined]

    def pack(self, values: dict[str, Any]) -> bytes:
        """Payload of a data package (recipe id byte + values) for ``values[name]``."""
        flat: list[Any] = []
        for name, kind in zip(self.names, self.types, strict=True):
            value = values[name]
            if kind.startswith("VECTOR"):
                flat.extend(value)
            else:
                flat.append(value)
        try:
            return bytes([self.recipe_id]) + self._struct.pack(*flat)  # type: ignore[attr-defined]
        except struct.error as exc:
            raise RTDEProtocolError(f"recipe {self.recipe_id}: cannot pack values: {exc}") from exc

    def unpack(self, payload: bytes) -> dict[str, Any]:
        """Values of a data package payload (including its recipe id byte)."""
        if not payload or payload[0] != self.recipe_id:
            got = payload[0] if payload else None
            raise RTDEProtocolError(f"data package for recipe {got}, expected {self.recipe_id}")
        if len(payload) - 1 != self.size:
            raise RTDEProtocolError(
                f"data package for recipe {self.recipe_id} has {len(payload) - 1} bytes, "
                f"expected {self.size}"
            )
        flat = iter(self._struct.unpack_from(payload, 1))  # type: ignore[attr-defined]
        out: dict[str, Any] = {}
        for name, kind in zip(self.names, self.types, strict=True):
            n = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}.get(kind)
            out[name] = tuple(next(flat) for _ in range(n)) if n else next(flat)
        return out


@dataclass(frozen=True)
class Packet:
    type: int
    payload: bytes

    @property
    def type_name(self) -> str:
        return chr(self.type) if 32 <= self.type < 127 else f"0x{self.type:02x}"


def encode_packet(ptype: int, payload: bytes = b"") -> bytes:
    size = HEADER.size + len(payload)
    if size > MAX_PACKET:
        raise RTDEProtocolError(f"packet {chr(ptype)!r} of {size} bytes exceeds {MAX_PACKET}")
    return HEADER.pack(size, ptype) + payload


class FrameReader:
    """Incremental splitter of a byte stream into packets, with a size limit.

    ``feed`` bytes as they arrive, iterate the complete packets. A size below the header,
    a size above ``max_size``, or an unknown type raises :class:`RTDEProtocolError`; the
    stream cannot be resynchronised after that, so the connection must be dropped.
    """

    def __init__(self, max_size: int = MAX_PACKET) -> None:
        self.max_size = max_size
        self._buf = bytearray()

    def feed(self, data: bytes) -> Iterator[Packet]:
        self._buf += data
        while len(self._buf) >= HEADER.size:
            size, ptype = HEADER.unpack_from(self._buf)
            if size < HEADER.size:
                raise RTDEProtocolError(f"packet size {size} is smaller than the 3-byte header")
            if size > self.max_size:
                raise RTDEProtocolError(
                    f"packet {chr(ptype)!r} announces {size} bytes, more than {self.max_size}"
                )
            if ptype not in PacketType.ALL:
                raise RTDEProtocolError(f"unknown packet type 0x{ptype:02x}")
            if len(self._buf) < size:
                return
            payload = bytes(self._buf[HEADER.size : size])
            del self._buf[:size]
            yield Packet(ptype, payload)

    @property
    def pending(self) -> int:
        """Bytes of an incomplete packet held back."""
        return len(self._buf)


# ------------------------------------------------------------------ fixed-layout payloads


def expect_size(packet: Packet, size: int) -> None:
    if len(packet.payload) != size:
        raise RTDEProtocolError(
            f"{packet.type_name!r} packet has a {len(packet.payload)}-byte payload, expected {size}"
        )


def decode_ascii(data: bytes, what: str) -> str:
    try:
        return data.decode("ascii")
    except UnicodeDecodeError:
        raise RTDEProtocolError(f"{what} is not ASCII: {data[:40]!r}") from None


def encode_text_message(message: str, source: str, level: int) -> bytes:
    """Protocol v2 text message payload: len+message, len+source, warning level."""
    m, s = message.encode("utf-8")[:255], source.encode("utf-8")[:255]
    return bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level])


def decode_text_message(payload: bytes) -> tuple[str, str, int]:
    """(message, source, warning level: 0 exception, 1 error, 2 warning, 3 info)."""
    try:
        n = payload[0]
        message = payload[1 : 1 + n]
        k = payload[1 + n]
        source = payload[2 + n : 2 + n + k]
        level = payload[2 + n + k]
    except IndexError:
        raise RTDEProtocolError(f"truncated text message {payload[:40]!r}") from None
    if len(message) != n or len(source) != k or len(payload) != 3 + n + k:
        raise RTDEProtocolError(f"text message lengths do not add up: {payload[:40]!r}")
    if level > 3:
        raise RTDEProtocolError(f"text message warning level {level} (expected 0-3)")
    return (
        message.decode("utf-8", "replace"),
        source.decode("utf-8", "replace"),
        level,
    )


def types_for(names: Iterable[str], catalogue: dict[str, str]) -> list[str]:
    """Types of ``names`` in ``catalogue``; unknown names get ``NOT_FOUND`` like a real UR."""
    return [catalogue.get(n, "NOT_FOUND") for n in names]


def join_names(names: Sequence[str]) -> bytes:
    return ",".join(names).encode("ascii")


# ------------------------------------------------------------- requests (client -> server)


def decode_protocol_request(packet: Packet) -> int:
    expect_size(packet, 2)
    return struct.unpack(">H", packet.payload)[0]


def decode_setup_outputs_request(packet: Packet) -> tuple[float, list[str]]:
    """(frequency in Hz, variable names) of a v2 ``O`` request."""
    if len(packet.payload) < 9:
        raise RTDEProtocolError(
            f"'O' request of {len(packet.payload)} bytes: expected a frequency and names"
        )
    (frequency,) = struct.unpack_from(">d", packet.payload)
    if not 0 < frequency < float("inf"):
        raise RTDEProtocolError(f"'O' request with output frequency {frequency}")
    return frequency, parse_names(decode_ascii(packet.payload[8:], "'O' variable names"))


def decode_setup_inputs_request(packet: Packet) -> list[str]:
    return parse_names(decode_ascii(packet.payload, "'I' variable names"))


def encode_setup_outputs_request(frequency: float, names: Sequence[str]) -> bytes:
    return encode_packet(PacketType.SETUP_OUTPUTS, struct.pack(">d", frequency) + join_names(names))


def encode_setup_inputs_request(names: Sequence[str]) -> bytes:
    return encode_packet(PacketType.SETUP_INPUTS, join_names(names))


# ---------------------------------------------------------------- replies (server -> client)


def encode_accepted(ptype: int, accepted: bool) -> bytes:
    return encode_packet(ptype, bytes([1 if accepted else 0]))


def decode_accepted(packet: Packet) -> bool:
    expect_size(packet, 1)
    if packet.payload[0] > 1:
        raise RTDEProtocolError(f"{packet.type_name!r} reply {packet.payload[0]} is not 0/1")
    return packet.payload[0] == 1


def encode_version_reply(version: tuple[int, int, int, int]) -> bytes:
    return encode_packet(PacketType.GET_URCONTROL_VERSION, struct.pack(">IIII", *version))


def decode_version_reply(packet: Packet) -> tuple[int, int, int, int]:
    expect_size(packet, 16)
    return struct.unpack(">IIII", packet.payload)


def encode_setup_reply(ptype: int, recipe_id: int, types: Sequence[str]) -> bytes:
    return encode_packet(ptype, bytes([recipe_id]) + join_names(types))


def decode_setup_reply(packet: Packet) -> tuple[int, list[str]]:
    """(recipe id, one type per requested name, ``NOT_FOUND``/``IN_USE`` for refused ones)."""
    if len(packet.payload) < 2:
        raise RTDEProtocolError(f"{packet.type_name!r} reply of {len(packet.payload)} bytes")
    types = parse_names(decode_ascii(packet.payload[1:], "recipe types"))
    allowed = set(TYPE_FORMATS) | {"NOT_FOUND", "IN_USE"}
    bad = [t for t in types if t not in allowed]
    if bad:
        raise RTDEProtocolError(f"{packet.type_name!r} reply with unknown type(s) {bad[:5]}")
    return packet.payload[0], types
