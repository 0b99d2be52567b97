"""The BoardAmp-8 serial framing: one frame format both ways, resynchronising on damage.

A frame is ``A5 5A | type | length | payload (length bytes) | checksum``; the checksum is
the sum of type, length and payload bytes modulo 256. Types:

========  =========  ==============================================================
``Q``     host       query the board: it answers with ``I``
``S``     host       start streaming ``D`` frames
``X``     host       stop streaming
``I``     board      info: rate (uint16 LE, Hz), then the channel names, ASCII, comma-separated
``D``     board      one sample: counter (uint32 LE, counts samples since start), then one
                     int16 LE per channel in units of 0.1 µV
========  =========  ==============================================================
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SYNC = b"\xa5\x5a"
QUERY, START, STOP, INFO, DATA = b"Q", b"S", b"X", b"I", b"D"
#: Microvolts per count of a ``D`` frame's samples.
UV_PER_COUNT = 0.1
MAX_PAYLOAD = 255


class FramingError(ValueError):
    """A frame that cannot be built or a payload that does not parse."""


def encode(kind: bytes, payload: bytes = b"") -> bytes:
    if len(kind) != 1 or len(payload) > MAX_PAYLOAD:
        raise FramingError(f"frame type {kind!r} with {len(payload)} payload bytes")
    body = kind + bytes([len(payload)]) + payload
    return SYNC + body + bytes([sum(body) & 0xFF])


class Decoder:
    """Frames from a byte stream in any chunking; damaged bytes are skipped and counted."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[tuple[bytes, bytes]]:
        """The complete ``(type, payload)`` frames in what arrived so far."""
        self._buffer += data
        frames = []
        while True:
            start = self._buffer.find(SYNC)
            if start < 0:
                keep = 1 if self._buffer.endswith(SYNC[:1]) else 0
                self.skipped += len(self._buffer) - keep
                del self._buffer[:len(self._buffer) - keep]
                return frames
            self.skipped += start
            del self._buffer[:start]
            if len(self._buffer) < 4:
                return frames
            end = 4 + self._buffer[3] + 1
            if len(self._buffer) < end:
                return frames
            body = bytes(self._buffer[2:end - 1])
            if sum(body) & 0xFF != self._buffer[end - 1]:
                self.skipped += 1
                del self._buffer[:1]  # not a frame after all: look for the next sync
                continue
            frames.append((body[:1], body[2:]))
            del self._buffer[:end]


@dataclass(frozen=True)
class BoardInfo:
    rate: float
    channels: tuple[str, ...]


def info_payload(info: BoardInfo) -> bytes:
    return struct.pack("<H", round(info.rate)) + ",".join(info.channels).encode("ascii")


def parse_info(payload: bytes) -> BoardInfo:
    if len(payload) < 3:
        raise FramingError(f"info frame of {len(payload)} bytes")
    (rate,) = struct.unpack_from("<H", payload)
    names = tuple(payload[2:].decode("ascii", "replace").split(","))
    if rate == 0 or not all(names):
        raise FramingError(f"info frame with rate {rate} and channels {names}")
    return BoardInfo(float(rate), names)


def data_payload(counter: int, microvolts: Sequence[float]) -> bytes:
    counts = np.clip(np.round(np.asarray(microvolts) / UV_PER_COUNT), -32768, 32767)
    return struct.pack("<I", counter & 0xFFFFFFFF) + counts.astype("<i2").tobytes()


def parse_data(payload: bytes, n_channels: int) -> tuple[int, np.ndarray]:
    """(counter, µV per channel) of a ``D`` frame."""
    if len(payload) != 4 + 2 * n_channels:
        raise FramingError(f"data frame of {len(payload)} bytes for {n_channels} channels")
    (counter,) = struct.unpack_from("<I", payload)
    return counter, np.frombuffer(payload, "<i2", offset=4).astype(np.float32) * UV_PER_COUNT
