"""The cuff controller wire protocol (see ``docs/cuff-protocol.md``).

One message model, two transports. A :class:`Message` is ``(seq, command, payload)`` with at
most :data:`MAX_PAYLOAD` payload bytes, so that every message fits one classic CAN frame.
On a serial line a message travels in a frame::

    0xA5 | LEN | SEQ | CMD | PAYLOAD (LEN bytes) | CRC16 (little-endian)

with CRC-16/CCITT-FALSE over ``LEN..PAYLOAD``. On CAN it is the frame
``id = base + node``, ``data = CMD | SEQ | PAYLOAD``. Both ends (the driver and the
emulator) use this module, so they cannot disagree about the format.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

__all__ = [
    "ACK_DATA_LEN",
    "ACK_FLAG",
    "CAN_COMMAND_BASE",
    "CAN_REPLY_BASE",
    "MAX_PAYLOAD",
    "START",
    "Ack",
    "Command",
    "DecoderStats",
    "ErrorCode",
    "FrameDecoder",
    "Message",
    "ProtocolError",
    "StatusReply",
    "VibrateRequest",
    "can_data",
    "crc16",
    "decode_ack",
    "decode_vibrate",
    "encode_ack",
    "encode_error",
    "encode_frame",
    "encode_vibrate",
    "mask_to_sites",
    "message_from_can",
    "sites_to_mask",
    "unwrap_u32",
]

START = 0xA5
MAX_PAYLOAD = 6
ACK_FLAG = 0x80
#: CAN identifiers: commands go to ``CAN_COMMAND_BASE + node``, replies come from
#: ``CAN_REPLY_BASE + node`` (11-bit standard ids, node 0-127).
CAN_COMMAND_BASE = 0x300
CAN_REPLY_BASE = 0x380
U32 = 1 << 32


class ProtocolError(ValueError):
    """Bytes or a payload that do not follow the cuff protocol."""


class Command(enum.IntEnum):
    VIBRATE = 0x01  # payload: site mask u8, intensity u8 (0-255), duration ms u16
    STOP_ALL = 0x02  # payload: none
    PING = 0x03  # payload: none
    STATUS = 0x04  # payload: none
    VERSION = 0x05  # payload: none
    ERROR = 0x7F  # reply only: controller time u32, failed command u8, ErrorCode u8


class ErrorCode(enum.IntEnum):
    UNKNOWN_COMMAND = 1
    BAD_LENGTH = 2
    BAD_SITE = 3
    BAD_ARGUMENT = 4
    MOTOR_FAULT = 5  # none of the requested motors could start


@dataclass(frozen=True)
class Message:
    seq: int
    command: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        if not 0 <= self.seq <= 0xFF or not 0 <= self.command <= 0xFF:
            raise ProtocolError(f"seq and command are bytes, got {self.seq}, {self.command}")
        if len(self.payload) > MAX_PAYLOAD:
            raise ProtocolError(f"payload of {len(self.payload)} bytes exceeds {MAX_PAYLOAD}")

    @property
    def is_reply(self) -> bool:
        return bool(self.command & ACK_FLAG) or self.command == Command.ERROR

    @property
    def request_command(self) -> int:
        """For a reply: the command it answers (an error names it in its payload)."""
        if self.command == Command.ERROR and len(self.payload) == 6:
            return self.payload[4]
        return self.command & ~ACK_FLAG


# ------------------------------------------------------------------------------ payloads


@dataclass(frozen=True)
class VibrateRequest:
    mask: int
    intensity: int  # 0-255
    duration_ms: int  # 1-65535


def encode_vibrate(mask: int, intensity: float, duration_s: float) -> bytes:
    """Payload of VIBRATE; intensity 0-1 and duration in seconds are quantised here."""
    if not 0 < mask <= 0xFF:
        raise ProtocolError(f"site mask {mask:#x} must select 1-8 sites")
    if not 0.0 <= intensity <= 1.0:
        raise ProtocolError(f"intensity {intensity} outside 0-1")
    duration_ms = round(duration_s * 1000)
    if not 1 <= duration_ms <= 0xFFFF:
        raise ProtocolError(f"duration {duration_s} s outside 0.001-65.535 s")
    return struct.pack("<BBH", mask, round(intensity * 255), duration_ms)


def decode_vibrate(payload: bytes) -> VibrateRequest:
    if len(payload) != 4:
        raise ProtocolError(f"VIBRATE payload has {len(payload)} bytes, expected 4")
    mask, intensity, duration_ms = struct.unpack("<BBH", payload)
    return VibrateRequest(mask, intensity, duration_ms)


@dataclass(frozen=True)
class Ack:
    """A reply: the controller's clock (µs, wraps at 2**32) and the command's data."""

    controller_us: int
    data: bytes


def encode_ack(controller_us: int, data: bytes = b"") -> bytes:
    if len(data) > MAX_PAYLOAD - 4:
        raise ProtocolError(f"ack data of {len(data)} bytes exceeds {MAX_PAYLOAD - 4}")
    return struct.pack("<I", controller_us % U32) + data


def decode_ack(payload: bytes, data_len: int) -> Ack:
    if len(payload) != 4 + data_len:
        raise ProtocolError(f"reply payload has {len(payload)} bytes, expected {4 + data_len}")
    (controller_us,) = struct.unpack_from("<I", payload)
    return Ack(controller_us, payload[4:])


def encode_error(controller_us: int, command: int, code: ErrorCode) -> bytes:
    return encode_ack(controller_us, bytes((command & 0xFF, int(code))))


@dataclass(frozen=True)
class StatusReply:
    active_mask: int  # motors running now
    fault_mask: int  # motors that failed to start (stalled, broken lead)


#: Reply data length (after the 4-byte timestamp) per command.
ACK_DATA_LEN = {
    Command.VIBRATE: 1,  # mask of the motors that actually started
    Command.STOP_ALL: 0,
    Command.PING: 0,
    Command.STATUS: 2,  # active mask, fault mask
    Command.VERSION: 2,  # major, minor
}


def sites_to_mask(sites: Sequence[str], all_sites: Sequence[str]) -> int:
    """Bit ``i`` is ``all_sites[i]``; unknown sites raise ``ValueError``."""
    mask = 0
    for site in sites:
        if site not in all_sites:
            raise ValueError(f"unknown site {site!r}; sites are {list(all_sites)}")
        mask |= 1 << list(all_sites).index(site)
    return mask


def mask_to_sites(mask: int, all_sites: Sequence[str]) -> tuple[str, ...]:
    return tuple(s for i, s in enumerate(all_sites) if mask >> i & 1)


def unwrap_u32(raw: int, reference: int) -> int:
    """The value ``raw + k * 2**32`` closest to ``reference`` (for the wrapping µs clock)."""
    base = reference - (reference % U32) + raw
    candidates = (base - U32, base, base + U32)
    return min(candidates, key=lambda v: abs(v - reference))


# ------------------------------------------------------------------------ serial framing


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); ``crc16(b"123456789") == 0x29B1``."""
    crc = 0xFFFF
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[(crc >> 8) ^ byte]
    return crc


def encode_frame(message: Message) -> bytes:
    body = bytes((len(message.payload), message.seq, message.command)) + message.payload
    return bytes((START,)) + body + crc16(body).to_bytes(2, "little")


@dataclass
class DecoderStats:
    frames: int = 0
    crc_errors: int = 0
    bad_lengths: int = 0
    discarded_bytes: int = 0  # bytes skipped while looking for a valid frame


@dataclass
class FrameDecoder:
    """Incremental frame parser that resynchronises after garbage or a corrupted frame.

    Bytes before a start byte are skipped; a frame with an impossible length or a wrong
    CRC costs only its start byte, and scanning resumes at the next byte, so a valid frame
    right after garbage is never lost. The buffer never holds more than one frame.
    """

    stats: DecoderStats = field(default_factory=DecoderStats)
    _buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes | bytearray) -> list[Message]:
        buf = self._buffer
        buf.extend(data)
        out: list[Message] = []
        while buf:
            start = buf.find(START)
            if start < 0:
                self.stats.discarded_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.stats.discarded_bytes += start
                del buf[:start]
            if len(buf) < 2:
                break
            length = buf[1]
            if length > MAX_PAYLOAD:
                self.stats.bad_lengths += 1
                self._skip_start()
                continue
            total = 6 + length
            if len(buf) < total:
                break
            body = bytes(buf[1 : 4 + length])
            if crc16(body) != int.from_bytes(buf[4 + length : total], "little"):
                self.stats.crc_errors += 1
                self._skip_start()
                continue
            out.append(Message(seq=body[1], command=body[2], payload=body[3:]))
            self.stats.frames += 1
            del buf[:total]
        return out

    def _skip_start(self) -> None:
        self.stats.discarded_bytes += 1
        del self._buffer[:1]

    def reset(self) -> None:
        self._buffer.clear()


# ---------------------------------------------------------------------------- CAN mapping


def can_data(message: Message) -> bytes:
    """CAN payload of a message: ``CMD | SEQ | PAYLOAD`` (2-8 bytes)."""
    return bytes((message.command, message.seq)) + message.payload


def message_from_can(data: bytes | bytearray) -> Message:
    if not 2 <= len(data) <= 2 + MAX_PAYLOAD:
        raise ProtocolError(f"CAN data of {len(data)} bytes; expected 2-{2 + MAX_PAYLOAD}")
    return Message(seq=data[1], command=data[0], payload=bytes(data[2:]))
