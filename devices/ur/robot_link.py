"""The UDP robot link (version 2): datagram format, HMAC-SHA256 authentication, replay window.

Both ends use this module: the control-side driver (:mod:`.ur5_udp`) and the robot-side
server (:mod:`.robot_server`). The wire format is specified in ``docs/udp-protocol.md``;
in short, every datagram is::

    header (32 bytes, big-endian) | payload | HMAC-SHA256 tag (32 bytes)
    header = magic "ELRL", version u8, type u8, sender u64, seq u64, time f64, length u16

The tag covers header and payload. Only the HELLO/WELCOME handshake uses the shared key;
everything else, both ways, is signed with a key bound to one run of the server
(:func:`session_key`), so nothing recorded before a server restart is valid after it.
:func:`check_header` rejects by the header alone (size, magic, version, type, length)
before any HMAC work, so a flood of junk costs little; :func:`decode` then checks the tag
(constant time) and the payload layout; every failure raises :class:`LinkRejected` with a
short ``reason`` the receiver counts. :class:`ReplayWindow` then tells new datagrams from
duplicates and replays (a 1024-wide sliding window per session, as in IPsec).
"""

from __future__ import annotations

import enum
import hmac
import math
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from errloop.core.runtime.errors import DeviceError

__all__ = [
    "DEFAULT_PORT",
    "HEADER",
    "MAX_DATAGRAM",
    "PROTOCOL_VERSION",
    "TAG_SIZE",
    "Datagram",
    "LinkRejected",
    "MsgType",
    "ReplayWindow",
    "State",
    "check_header",
    "decode",
    "header_problem",
    "encode",
    "key_from_text",
    "session_key",
]

PROTOCOL_VERSION = 2
DEFAULT_PORT = 30010
MAGIC = b"ELRL"
HEADER = struct.Struct("!4sBBQQdH")
TAG_SIZE = 32
MAX_DATAGRAM = 1024
#: How often the robot server reports STATE while the arm rests (every control tick while it
#: moves): the stream is then the link's keep-alive, so a driver's link timeout spans several.
REST_STATE_PERIOD_S = 0.04
REPLAY_WINDOW = 1024
_MAX_REASON = 200


class MsgType(enum.IntEnum):
    # control side -> robot side; the first four are acknowledged (and retransmitted)
    MOVE_CELL = 0x01
    MOVE_POSE = 0x02
    STOP = 0x03
    REARM = 0x04
    HEARTBEAT = 0x10
    QUERY_STATE = 0x11
    HELLO = 0x12  # the only control-side message signed with the shared key
    # robot side -> control side
    ACK = 0x81
    STATE = 0x82
    WELCOME = 0x83  # the only robot-side message signed with the shared key


#: Commands that change the arm; each is acknowledged and executed exactly once.
RELIABLE = frozenset({MsgType.MOVE_CELL, MsgType.MOVE_POSE, MsgType.STOP, MsgType.REARM})

_PAYLOADS: dict[MsgType, struct.Struct] = {
    MsgType.MOVE_CELL: struct.Struct("!iiIf"),  # cell x, cell y, trial, duration (0: default)
    MsgType.MOVE_POSE: struct.Struct("!dddIf"),  # x, y, z (m), trial, duration
    MsgType.STOP: struct.Struct(""),
    MsgType.REARM: struct.Struct(""),
    MsgType.HEARTBEAT: struct.Struct(""),
    MsgType.QUERY_STATE: struct.Struct(""),
    MsgType.HELLO: struct.Struct("!Q"),  # the client's fresh random nonce
    MsgType.WELCOME: struct.Struct("!QQ"),  # echoed nonce, the session id assigned
    # acked seq, echoed command time, status (0 ok, 1 rejected), planned move duration (s,
    # 0 for other commands), server time the command was received; then a UTF-8 reason
    MsgType.ACK: struct.Struct("!QdBfd"),
    # reading time, q[6], qd[6], tool xyz, safety, flags, cell x, cell y, last executed seq,
    # seq of the move the arm last settled after, the time it settled
    MsgType.STATE: struct.Struct("!d6d6d3dBBiiQQd"),
}

def _float_fields(layout: struct.Struct) -> Callable[[tuple[Any, ...]], list[float]]:
    """The floats (``d``, ``f``) of a payload unpacked with ``layout`` (no ``s``/``x``)."""
    runs = re.findall(r"(\d*)(\D)", layout.format.lstrip("!"))
    assert not {code for _, code in runs} & set("spx"), layout.format
    kinds = [code for count, code in runs for _ in range(int(count or 1))]
    where = [i for i, code in enumerate(kinds) if code in "df"]
    return lambda fields: [fields[i] for i in where]


_FLOAT_FIELDS = {t: _float_fields(layout) for t, layout in _PAYLOADS.items()}

#: Signed with the shared key: the handshake that learns the server run and a session.
HANDSHAKE = frozenset({MsgType.HELLO, MsgType.WELCOME})

ACK_OK, ACK_REJECTED = 0, 1
_TYPE_CODES = {int(t): t for t in MsgType}

#: Bits of the STATE flags byte.
FLAG_MOVING, FLAG_FEEDBACK_OK, FLAG_HAS_CELL, FLAG_LINK_LOST = 1, 2, 4, 8
SAFETY_CODES = {"normal": 0, "protective_stop": 1, "emergency_stop": 2, "link_lost": 3}
SAFETY_NAMES = {v: k for k, v in SAFETY_CODES.items()}


class LinkRejected(DeviceError, ValueError):
    """A datagram that must not be acted on; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def session_key(key: bytes, server_id: int) -> bytes:
    """The key of every non-handshake datagram, both ways, for one run of one robot server.

    Derived from the shared key and the server's random id (the ``sender`` of its
    WELCOME), so datagrams recorded before a server restart are not valid after it.
    """
    return hmac.digest(key, b"errloop-link-v2" + server_id.to_bytes(8, "big"), "sha256")


def header_problem(data: bytes) -> str | None:
    """The reject reason the header alone gives (None: plausible), without raising.

    The cheapest check there is, run on every datagram of a flood before anything else.
    """
    n = len(data)
    if n < HEADER.size + TAG_SIZE:
        return "too_short"
    if n > MAX_DATAGRAM:
        return "too_long"
    if data[:4] != MAGIC:
        return "bad_magic"
    if data[4] != PROTOCOL_VERSION:
        return "bad_version"
    if data[5] not in _TYPE_CODES:
        return "unknown_type"
    if int.from_bytes(data[30:32], "big") != n - HEADER.size - TAG_SIZE:
        return "bad_length"
    return None


def check_header(data: bytes) -> tuple[MsgType, int]:
    """Type and sender from the header alone, before any HMAC work; raises LinkRejected."""
    if header_problem(data) is None:
        return _TYPE_CODES[data[5]], int.from_bytes(data[6:14], "big")
    n = len(data)
    if n < HEADER.size + TAG_SIZE:
        raise LinkRejected("too_short", f"{n} bytes")
    if n > MAX_DATAGRAM:
        raise LinkRejected("too_long", f"{n} bytes")
    magic, version, type_code, sender, _seq, _time, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise LinkRejected("bad_magic")
    if version != PROTOCOL_VERSION:
        raise LinkRejected("bad_version", f"version {version}, expected {PROTOCOL_VERSION}")
    if type_code not in _TYPE_CODES:
        raise LinkRejected("unknown_type", f"type 0x{type_code:02x}")
    if length != n - HEADER.size - TAG_SIZE:
        raise LinkRejected("bad_length", f"header says {length}, payload has "
                                         f"{n - HEADER.size - TAG_SIZE}")
    return _TYPE_CODES[type_code], sender


def key_from_text(text: str) -> bytes:
    """The shared key from its text form: ``hex:...`` or a passphrase (>= 8 characters)."""
    if text.startswith("hex:"):
        try:
            key = bytes.fromhex(text[4:])
        except ValueError:
            raise ValueError("key 'hex:...' is not valid hexadecimal") from None
    else:
        key = text.encode("utf-8")
    if len(key) < 8:
        raise ValueError(f"the shared key must be at least 8 bytes, got {len(key)}")
    return key


@dataclass(frozen=True)
class Datagram:
    type: MsgType
    sender: int
    seq: int
    time: float
    fields: tuple[Any, ...]
    reason: str = ""  # ACK only: why a command was rejected


@dataclass(frozen=True)
class State:
    """A decoded STATE report."""

    time: float
    q: tuple[float, ...]
    qd: tuple[float, ...]
    tool: tuple[float, float, float]
    safety: str
    moving: bool
    feedback_ok: bool
    link_lost: bool
    cell: tuple[int, int] | None
    last_seq: int  # highest command seq the server executed for this sender
    arrived_seq: int  # seq of the move command the arm last settled after (0: none)
    arrived_time: float  # server time the arm last settled (0: never)

    @classmethod
    def from_fields(cls, time: float, f: tuple[Any, ...]) -> State:
        q, qd, tool = f[1:7], f[7:13], f[13:16]
        safety, flags, cx, cy, last_seq, arrived_seq, arrived = f[16:23]
        return cls(
            time=f[0],
            q=tuple(q),
            qd=tuple(qd),
            tool=(tool[0], tool[1], tool[2]),
            safety=SAFETY_NAMES[safety],
            moving=bool(flags & FLAG_MOVING),
            feedback_ok=bool(flags & FLAG_FEEDBACK_OK),
            link_lost=bool(flags & FLAG_LINK_LOST),
            cell=(cx, cy) if flags & FLAG_HAS_CELL else None,
            last_seq=last_seq,
            arrived_seq=arrived_seq,
            arrived_time=arrived,
        )


def _floats(values: Any) -> list[float]:
    """Python floats of a sequence (an array's ``tolist`` gives the same, faster)."""
    return values.tolist() if isinstance(values, np.ndarray) and values.dtype == np.float64 \
        else [float(v) for v in values]


def state_fields(
    time: float,
    q: Any,
    qd: Any,
    tool: Any,
    safety: str,
    moving: bool,
    feedback_ok: bool,
    link_lost: bool,
    cell: tuple[int, int] | None,
    last_seq: int,
    arrived_seq: int,
    arrived_time: float,
) -> tuple[Any, ...]:
    flags = (
        (FLAG_MOVING if moving else 0)
        | (FLAG_FEEDBACK_OK if feedback_ok else 0)
        | (FLAG_HAS_CELL if cell is not None else 0)
        | (FLAG_LINK_LOST if link_lost else 0)
    )
    cx, cy = cell if cell is not None else (0, 0)
    return (
        float(time), *_floats(q), *_floats(qd), *_floats(tool[:3]),
        SAFETY_CODES[safety], flags, int(cx), int(cy), int(last_seq), int(arrived_seq),
        float(arrived_time),
    )


def encode(
    key: bytes,
    msg_type: MsgType,
    sender: int,
    seq: int,
    time: float,
    fields: tuple[Any, ...] = (),
    reason: str = "",
) -> bytes:
    """One authenticated datagram."""
    payload = _PAYLOADS[msg_type].pack(*fields)
    if msg_type is MsgType.ACK:
        payload += reason.encode("utf-8")[:_MAX_REASON]
    header = HEADER.pack(MAGIC, PROTOCOL_VERSION, int(msg_type), sender, seq, time, len(payload))
    body = header + payload
    return body + hmac.digest(key, body, "sha256")


def decode(key: bytes, data: bytes) -> Datagram:
    """Parse and authenticate one datagram; raises :class:`LinkRejected`."""
    msg_type, sender = check_header(data)
    body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    if not hmac.compare_digest(hmac.digest(key, body, "sha256"), tag):
        raise LinkRejected("bad_hmac")
    seq, time = HEADER.unpack_from(body)[4:6]
    payload = body[HEADER.size:]
    layout = _PAYLOADS[msg_type]
    if msg_type is MsgType.ACK:
        if len(payload) < layout.size:
            raise LinkRejected("bad_payload", f"ACK needs >= {layout.size} bytes")
        try:
            reason = payload[layout.size:].decode("utf-8")
        except UnicodeDecodeError:
            raise LinkRejected("bad_payload", "ACK reason is not UTF-8") from None
        fields = layout.unpack_from(payload)
    else:
        if len(payload) != layout.size:
            raise LinkRejected(
                "bad_payload", f"{msg_type.name} needs {layout.size} bytes, got {len(payload)}"
            )
        fields, reason = layout.unpack(payload), ""
    floats = _FLOAT_FIELDS[msg_type]
    if not math.isfinite(time) or not all(map(math.isfinite, floats(fields))):
        raise LinkRejected("not_finite", f"{msg_type.name} carries NaN or infinity")
    if msg_type is MsgType.STATE and fields[16] not in SAFETY_NAMES:
        raise LinkRejected("bad_payload", f"unknown safety code {fields[16]}")
    return Datagram(msg_type, sender, seq, time, fields, reason)


class ReplayWindow:
    """Per-sender sliding window of seen sequence numbers.

    :meth:`check` answers "new", "duplicate" (seen within the window: a retransmission or a
    replay, never executed twice) or raises ``LinkRejected("replayed")`` for a sequence
    number older than the window.
    """

    def __init__(self, size: int = REPLAY_WINDOW) -> None:
        self.size = size
        self.highest = -1
        self._bits = 0  # bit i: highest - i was seen

    def check(self, seq: int) -> str:
        if seq > self.highest:
            return "new"
        offset = self.highest - seq
        if offset >= self.size:
            raise LinkRejected("replayed", f"seq {seq} is older than the window")
        return "duplicate" if self._bits >> offset & 1 else "new"

    def mark(self, seq: int) -> None:
        if seq > self.highest:
            shift = seq - self.highest
            self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1)
            self.highest = seq
        else:
            self._bits |= 1 << (self.highest - seq)
