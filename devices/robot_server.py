"""The robot-side program of the UDP link: executes authenticated commands on a backend.

One thread owns the socket and the backend. It answers every datagram, runs the backend's
control tick (125 Hz by default), streams a STATE report to the control side every tick,
and enforces safety:

* only configured grid cells, or poses inside the safety box, are accepted;
* moves are stretched to respect the joint speed and acceleration limits;
* a protective stop rejects moves until an explicit REARM;
* if the control side is silent for longer than the watchdog timeout, the arm is stopped.

Every rejected datagram (malformed, unauthenticated, replayed, out of range) is counted in
:attr:`RobotServer.rejected` by reason and logged (rate-limited); nothing a sender does
can raise out of the receive loop. Duplicates of a command are answered with the cached
ACK and never executed twice.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from errloop.core.clock import Clock, WallClock
from errloop.core.grids import Cell
from errloop.core.task_space import TaskSpace, TaskSpaceError

from .base import SafetyState
from .robot_backend import RobotBackend
from .robot_link import (
    ACK_OK,
    ACK_REJECTED,
    DEFAULT_PORT,
    MAX_DATAGRAM,
    RELIABLE,
    Datagram,
    LinkRejected,
    MsgType,
    ReplayWindow,
    decode,
    encode,
    peek_type,
    session_key,
    state_fields,
)

__all__ = ["ExecutedCommand", "RobotServer"]

log = logging.getLogger("errloop.robot_server")

MAX_PEERS = 16
ACK_CACHE = 1024
MAX_MOVE_S = 30.0
_LOG_FIRST = 20


@dataclass(frozen=True)
class ExecutedCommand:
    t: float
    sender: int
    seq: int
    type: MsgType
    fields: tuple


@dataclass
class _Peer:
    window: ReplayWindow = field(default_factory=ReplayWindow)
    acks: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    last_heard: float = 0.0
    addr: tuple[str, int] | None = None
    last_seq: int = 0


class RobotServer:
    """Serve one arm on ``host:port`` (loopback by default); :meth:`start`, then :meth:`close`."""

    def __init__(
        self,
        backend: RobotBackend,
        space: TaskSpace,
        cells: Iterable[Cell],
        key: bytes,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        watchdog_s: float = 0.25,
        period_s: float = 0.008,
        move_duration: float = 1.0,
        clock: Clock | None = None,
    ) -> None:
        self.backend = backend
        self.space = space
        self.cells = frozenset((int(x), int(y)) for x, y in cells)
        self._key = key
        self._bind = (host, port)
        self.watchdog_s = watchdog_s
        self.period_s = period_s
        self.move_duration = move_duration
        self.clock = clock or WallClock()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.accepted: collections.Counter[str] = collections.Counter()
        self.executed: list[ExecutedCommand] = []
        self.watchdog_stops = 0
        #: (last heard, stopped at) on the server clock, one per watchdog stop.
        self.watchdog_log: list[tuple[float, float]] = []
        self.link_lost = False
        self._peers: collections.OrderedDict[int, _Peer] = collections.OrderedDict()
        self._controller: _Peer | None = None
        self._cell: Cell | None = None
        self._move_cell: Cell | None = None
        self._was_moving = False
        self._move_seq = 0
        self._arrived_seq = 0
        self._arrived_time = 0.0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._error: BaseException | None = None
        self._t0 = 0.0
        self._advanced = 0.0  # seconds handed to backend.advance so far
        self._planned = 0.0  # duration of the move the last command started
        self._seq = 0
        self._sender = int.from_bytes(np.random.default_rng().bytes(8), "big")
        #: What commands must be signed with: bound to this run (see ``session_key``).
        self._command_key = session_key(key, self._sender)

    # -- lifecycle ----------------------------------------------------------------------

    @property
    def server_id(self) -> int:
        """Random id of this run; the ``sender`` of everything the server sends."""
        return self._sender

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("robot server is not started")
        return self._sock.getsockname()[:2]

    def start(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self._bind)
        except OSError as exc:
            sock.close()
            raise OSError(
                f"robot server cannot bind {self._bind[0]}:{self._bind[1]}: {exc}"
            ) from exc
        self._sock = sock
        self._t0 = self.clock.now() - self.backend.now()
        self._thread = threading.Thread(target=self._run, name="errloop-robot-server", daemon=True)
        self._thread.start()
        log.info("robot server listening on %s:%d", *self.address)

    def check(self) -> None:
        """Re-raise a failure of the server thread (it never fails on bad input)."""
        if self._error is not None:
            raise RuntimeError(f"robot server failed: {self._error!r}") from self._error

    def close(self, timeout: float = 2.0) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"robot server thread did not stop within {timeout} s")
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.check()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- loop ---------------------------------------------------------------------------

    def _run(self) -> None:
        assert self._sock is not None
        sock = self._sock
        next_tick = self.clock.now()
        try:
            while not self._stopping.is_set():
                now = self.clock.now()
                sock.settimeout(max(0.0005, min(next_tick - now, 0.05)))
                try:
                    data, addr = sock.recvfrom(MAX_DATAGRAM + 1)
                except TimeoutError:
                    pass
                except ConnectionRefusedError:  # ICMP from a peer that went away
                    self.rejected["peer_unreachable"] += 1
                else:
                    self.handle(data, addr)
                now = self.clock.now()
                if now >= next_tick:
                    self._tick(now)
                    next_tick += self.period_s
                    if now - next_tick > 10 * self.period_s:  # fell behind: do not burst
                        next_tick = now + self.period_s
        except BaseException as exc:  # surfaced by check()/close()
            self._error = exc
            log.exception("robot server loop failed")
            self.backend.stop()

    def _tick(self, now: float) -> None:
        dt = max(0.0, now - self._t0 - self._advanced)
        self._advanced += dt
        self.backend.advance(dt)
        if self.backend.safety_state() is not SafetyState.NORMAL:
            self._cancel_move()  # a protective stop ends the move where it is
        moving = self.backend.is_moving()
        if self._was_moving and not moving:
            # a simulator knows the tick it settled at; a real arm: this tick
            settled = getattr(self.backend, "arrivals", None)
            self._arrived_time = self._t0 + (settled[-1] if settled else self.backend.now())
            self._arrived_seq = self._move_seq
            self._cell = self._move_cell
        self._was_moving = moving
        peer = self._controller
        if peer is None:
            return
        if not self.link_lost and now - peer.last_heard > self.watchdog_s:
            self.link_lost = True
            self.watchdog_stops += 1
            self.watchdog_log.append((peer.last_heard, now))
            self.backend.stop()
            self._cancel_move()
            log.warning(
                "control side silent for %.0f ms: arm stopped", 1e3 * (now - peer.last_heard)
            )
        if peer.addr is not None:
            self._send(self._state_datagram(peer), peer.addr)

    # -- datagrams ----------------------------------------------------------------------

    def _reject(self, reason: str, addr: tuple[str, int], detail: str = "") -> None:
        self.rejected[reason] += 1
        count = self.rejected[reason]
        if count <= _LOG_FIRST or count % 1000 == 0:
            log.warning(
                "rejected datagram from %s:%d: %s %s (%d so far)",
                addr[0],
                addr[1],
                reason,
                detail,
                count,
            )

    def handle(self, data: bytes, addr: tuple[str, int]) -> None:
        """Process one received datagram (public for tests that feed it directly)."""
        try:
            self._handle(data, addr)
        except LinkRejected as exc:
            self._reject(exc.reason, addr, str(exc))
        except Exception as exc:  # a bug must not take the arm's server down
            self._reject("internal_error", addr, repr(exc))
            log.exception("error while handling a datagram")

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        # only a state query may use the bare shared key (the client learns our id from the
        # answer); anything that moves the arm or feeds the watchdog is bound to this run
        key = self._key if peek_type(data) == MsgType.QUERY_STATE else self._command_key
        dg = decode(key, data)
        if dg.type in (MsgType.ACK, MsgType.STATE):
            raise LinkRejected("unexpected_type", f"{dg.type.name} is sent by the robot side")
        peer = self._peers.get(dg.sender)
        if peer is None:
            peer = _Peer()
            self._peers[dg.sender] = peer
            while len(self._peers) > MAX_PEERS:
                self._peers.popitem(last=False)
        if peer.window.check(dg.seq) == "duplicate":
            cached = peer.acks.get(dg.seq)
            self.accepted["duplicate"] += 1
            if cached is not None:
                self._send(cached, addr)
            return
        peer.window.mark(dg.seq)
        now = self.clock.now()
        peer.last_heard, peer.addr = now, addr
        self._controller = peer
        if self.link_lost:
            self.link_lost = False
            log.info("control side heard again")
        self.accepted[dg.type.name] += 1
        if dg.type is MsgType.QUERY_STATE:
            self._send(self._state_datagram(peer), addr)
        elif dg.type in RELIABLE:
            self._planned = 0.0
            status, reason = self._execute(dg)
            if status == ACK_OK:
                peer.last_seq = max(peer.last_seq, dg.seq)
                self.executed.append(ExecutedCommand(now, dg.sender, dg.seq, dg.type, dg.fields))
            ack = self._encode(MsgType.ACK, (dg.seq, dg.time, status, self._planned, now), reason)
            peer.acks[dg.seq] = ack
            while len(peer.acks) > ACK_CACHE:
                peer.acks.popitem(last=False)
            self._send(ack, addr)

    def _execute(self, dg: Datagram) -> tuple[int, str]:
        try:
            if dg.type is MsgType.MOVE_CELL:
                x, y, _trial, duration = dg.fields
                cell = (x, y)
                if cell not in self.cells:
                    raise LinkRejected("out_of_range", f"cell {cell} is not a configured grid cell")
                self._move(self.space.joints_for_cell(cell), duration)
                self._move_cell, self._cell, self._move_seq = cell, None, dg.seq
            elif dg.type is MsgType.MOVE_POSE:
                x, y, z, _trial, duration = dg.fields
                self._move(self.space.joints_for_position((x, y, z)), duration)
                self._move_cell, self._cell, self._move_seq = None, None, dg.seq
            elif dg.type is MsgType.STOP:
                self.backend.stop()
                self._cancel_move()
            elif dg.type is MsgType.REARM:
                self.backend.rearm()
        except TaskSpaceError as exc:
            self.rejected["out_of_range"] += 1
            return ACK_REJECTED, str(exc)
        except LinkRejected as exc:
            self.rejected[exc.reason] += 1
            return ACK_REJECTED, str(exc)
        except ValueError as exc:  # the backend refused (limits, protective stop)
            self.rejected["refused"] += 1
            return ACK_REJECTED, str(exc)
        return ACK_OK, ""

    def _cancel_move(self) -> None:
        """The current move will not reach its target: its arrival is never reported."""
        self._move_cell = None
        self._move_seq = 0

    def _move(self, q: np.ndarray, duration: float) -> None:
        if not math.isfinite(duration) or duration < 0 or duration > MAX_MOVE_S:
            raise LinkRejected("out_of_range", f"move duration {duration} s is not 0-{MAX_MOVE_S}")
        if self.backend.safety_state() is not SafetyState.NORMAL:
            raise LinkRejected(
                "refused", f"arm is in {self.backend.safety_state().value}; send REARM first"
            )
        requested = duration or self.move_duration
        planned = self.space.move_duration(self.backend.joint_positions(), q, requested)
        self.backend.move_joints(q, planned)
        self._planned = planned
        self._was_moving = True

    # -- sending ------------------------------------------------------------------------

    def _encode(self, msg_type: MsgType, fields: tuple, reason: str = "") -> bytes:
        self._seq += 1
        return encode(
            self._key, msg_type, self._sender, self._seq, self.clock.now(), fields, reason
        )

    def _state_datagram(self, peer: _Peer) -> bytes:
        b = self.backend
        safety = b.safety_state().value
        if self.link_lost and safety == "normal":
            safety = SafetyState.LINK_LOST.value
        feedback_ok = not getattr(b, "feedback_lost", False)
        fields = state_fields(
            self._t0 + b.now(),
            b.joint_positions(),
            b.joint_velocities(),
            b.tool_pose(),
            safety,
            b.is_moving() or self._was_moving,
            feedback_ok,
            self.link_lost,
            self._cell,
            peer.last_seq,
            self._arrived_seq,
            self._arrived_time,
        )
        return self._encode(MsgType.STATE, fields)

    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(data, addr)
        except OSError as exc:  # an unreachable peer must not stop the arm's server
            self.rejected["send_failed"] += 1
            log.debug("send to %s failed: %s", addr, exc)
