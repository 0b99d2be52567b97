"""The cuff controller wire protocol (see ``docs/cuff-protocol.md``).

One message model, two transports. A :class:`Message` is ``(seq, command, payload)`` with at
most :data:`MAX_PAYLOAD` payload bytes, so that every message fits one classic CAN frame.
On a serial line a message travels in a frame::

    0xA5 | LEN | SEQ | CMD | PAYLOAD (LEN bytes) | CRC16 (little-endian)

with CRC-16/CCITT-FALSE over ``LEN..PAYLOAD``. On CAN it is the frame
``id = base + node``, ``data = CMD | SEQ | PAYLOAD``. Both ends (the driver and the
emulator) use this module, so they cannot disagree about the format. The numbers, the
frame layout and the resynchronising parser are the firmware's own
(:mod:`errloop.firmware.cuff_core`, which runs on the board); the host only swaps in
``binascii.crc_hqx`` for the CRC, the same function in C.
"""

from __future__ import annotations

import binascii
import enum
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from errloop.core.runtime.errors import DeviceError
from errloop.firmware import cuff_core as core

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
    "encode_frame",
    "encode_vibrate",
    "mask_to_sites",
    "message_from_can",
    "sites_to_mask",
    "unwrap_u32",
]

START = core.START
MAX_PAYLOAD = core.MAX_PAYLOAD
ACK_FLAG = core.ACK_FLAG
#: CAN identifiers: commands go to ``CAN_COMMAND_BASE + node``, replies come from
#: ``CAN_REPLY_BASE + node`` (11-bit standard ids, node 0-127).
CAN_COMMAND_BASE = 0x300
CAN_REPLY_BASE = 0x380
U32 = 1 << 32


class ProtocolError(DeviceError, ValueError):
    """Bytes or a payload that do not follow the cuff protocol."""


class Command(enum.IntEnum):
    VIBRATE = core.VIBRATE  # payload: site mask u8, intensity u8 (0-255), duration ms u16
    STOP_ALL = core.STOP_ALL  # payload: none
    PING = core.PING  # payload: none
    STATUS = core.STATUS  # payload: none
    VERSION = core.VERSION  # payload: none
    ERROR = core.ERROR  # reply only: controller time u32, failed command u8, ErrorCode u8


class ErrorCode(enum.IntEnum):
    UNKNOWN_COMMAND = core.UNKNOWN_COMMAND
    BAD_LENGTH = core.BAD_LENGTH
    BAD_SITE = core.BAD_SITE
    BAD_ARGUMENT = core.BAD_ARGUMENT
    MOTOR_FAULT = core.MOTOR_FAULT  # none of the requested motors could start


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


def decode_ack(payload: bytes, data_len: int) -> Ack:
    if len(payload) != 4 + data_len:
        raise ProtocolError(f"reply payload has {len(payload)} bytes, expected {4 + data_len}")
    (controller_us,) = struct.unpack_from("<I", payload)
    return Ack(controller_us, payload[4:])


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


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); ``crc16(b"123456789") == 0x29B1``.

    ``binascii.crc_hqx`` with initial value 0xFFFF is exactly this CRC, in C; the board
    computes it with :func:`errloop.firmware.cuff_core.crc16` (tested to agree).
    """
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(message: Message) -> bytes:
    return core.encode_frame(message.seq, message.command, message.payload, crc16)


#: What a :class:`FrameDecoder` saw (frames, crc_errors, bad_lengths, discarded_bytes).
DecoderStats = core.FrameStats


class FrameDecoder(core.FrameParser):
    """The firmware's resynchronising frame parser, with the host's CRC, giving Messages.

    Bytes before a start byte are skipped; a frame with an impossible length or a wrong
    CRC costs only its start byte, so a valid frame right after garbage is never lost.
    """

    def __init__(self) -> None:
        super().__init__(crc16)

    def feed(self, data: bytes | bytearray) -> list[Message]:  # type: ignore[override]
        return [Message(seq, command, payload) for seq, command, payload in super().feed(data)]


# ---------------------------------------------------------------------------- CAN mapping


def can_data(message: Message) -> bytes:
    """CAN payload of a message: ``CMD | SEQ | PAYLOAD`` (2-8 bytes)."""
    return bytes((message.command, message.seq)) + message.payload


def message_from_can(data: bytes | bytearray) -> Message:
    if not 2 <= len(data) <= 2 + MAX_PAYLOAD:
        raise ProtocolError(f"CAN data of {len(data)} bytes; expected 2-{2 + MAX_PAYLOAD}")
    return Message(seq=data[1], command=data[0], payload=bytes(data[2:]))
