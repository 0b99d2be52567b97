"""The client connections of the simulated UR controller and the socket reads they share.

One :class:`ClientConn` per socket a client opened on the RTDE port or on a client interface
(30001-30003): what was queued for it, its RTDE recipes, and the program text it is sending.
"""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass, field
from typing import Any

from errloop.devices.ur.rtde_protocol import FrameReader, Recipe

__all__ = ["ClientConn", "OutputStream", "receive", "unregister"]

_REQUEST_LIMIT = 8192  # no client request is longer than a full variable list


@dataclass
class OutputStream:
    recipe: Recipe
    frequency: float
    credit: float = 0.0


@dataclass(eq=False)
class ClientConn:
    sock: socket.socket
    peer: str
    reader: FrameReader = field(default_factory=lambda: FrameReader(_REQUEST_LIMIT))
    outputs: dict[int, OutputStream] = field(default_factory=dict)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    next_output_id: int = 1
    next_input_id: int = 1
    version_ok: bool = False
    started: bool = False
    pending: bytearray = field(default_factory=bytearray)
    closed: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    #: "rtde", or the client interface ("primary", "secondary", "realtime") it came in on.
    kind: str = "rtde"
    script: bytearray = field(default_factory=bytearray)  # program text being received
    script_at: float = 0.0  # clock time of its last bytes


def receive(sock: socket.socket) -> bytes | None:
    """What arrived (b"" when the peer closed or the link broke; None: nothing yet)."""
    try:
        return sock.recv(65536)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return b""


def unregister(sel: Any, sock: socket.socket) -> None:
    try:
        sel.unregister(sock)
    except (KeyError, ValueError):
        pass
