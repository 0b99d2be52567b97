"""The client connections of the simulated UR controller and the I/O seam they sit on.

One :class:`ClientConn` per connection a client opened on the RTDE port or on a client
interface (30001-30003): what was queued for it, its RTDE recipes, and the program text it
is sending; one :class:`DashboardConn` per dashboard connection. Each writes through a
:class:`Channel` (a non-blocking socket, or a stream of an in-memory network), so the
controller's logic never knows which: a :class:`ControllerIO` binds the ports, accepts,
reads, and hands the controller each connection and each chunk of bytes.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from errloop.devices.ur.rtde_protocol import FrameReader, Recipe

if TYPE_CHECKING:
    from errloop.sims.emulators.ur_controller import SimURController

__all__ = ["Channel", "ClientConn", "ControllerIO", "DashboardConn", "OutputStream"]

_REQUEST_LIMIT = 8192  # no client request is longer than a full variable list


class Channel(Protocol):
    """Where a connection's bytes go: ``send`` never blocks (it returns how many bytes it
    took, raises ``BlockingIOError`` when it takes none, ``OSError`` when the link broke)."""

    def send(self, data: bytes, /) -> int: ...

    def close(self) -> None: ...


@dataclass
class OutputStream:
    recipe: Recipe
    frequency: float
    credit: float = 0.0


@dataclass(eq=False)
class ClientConn:
    channel: Channel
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


@dataclass(eq=False)
class DashboardConn:
    channel: Channel
    buffer: bytearray = field(default_factory=bytearray)  # the command line being received


class ControllerIO(ABC):
    """The controller's ports and connections on one kind of network.

    :meth:`listen` binds a port (``tag``: "rtde", "dashboard" or a client interface) and
    returns the bound port; :meth:`serve` starts accepting and reading, handing the
    controller each connection (:meth:`SimURController.accepted`) and its bytes
    (:meth:`SimURController.received`); :meth:`close` stops that and closes the ports.
    """

    @abstractmethod
    def listen(self, port: int, tag: str) -> int: ...

    @abstractmethod
    def serve(self, controller: SimURController) -> None: ...

    @abstractmethod
    def close(self, timeout: float) -> None: ...
