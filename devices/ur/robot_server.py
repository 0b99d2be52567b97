"""The robot-side program of the UDP link: executes authenticated commands on a backend.

One thread owns the socket and the backend. It answers every datagram, runs the backend's
control tick (125 Hz by default), streams a STATE report to the control side every tick
while the arm moves, on the tick it settles and whenever what it reports of the arm's
condition changes (safety, link, feedback, cell, arrival, the controller's address) — each
such report repeated on the next ``EAGER_TICKS`` ticks, in case the one datagram is lost —
and every ``idle_state_period_s`` (:data:`REST_STATE_PERIOD_S`, 25 Hz) while it rests: the
driver's onset detection needs the full rate only in motion, and at rest the stream is the
link's keep-alive. It enforces safety:

* only configured grid cells, or poses inside the safety box, are accepted;
* moves are stretched to respect the joint speed and acceleration limits;
* a protective stop rejects moves until an explicit REARM;
* if the control side is silent for longer than the watchdog timeout, the arm is stopped.

Every rejected datagram (malformed, unauthenticated, replayed, stale, out of range) is
counted in :attr:`RobotServer.rejected` by reason and logged (rate-limited); nothing a
sender does can raise out of the receive loop. Duplicates of a command are answered with
the cached ACK and never executed twice.

Replay protection survives any number of senders with bounded memory: the server hands
out session ids in order (HELLO -> WELCOME) and keeps at most :data:`MAX_PEERS` sessions;
when a new one would exceed that, the *oldest* is dropped and every id at or below it is
refused from then on (one integer, :attr:`RobotServer.session_floor`), so no window is
ever reset while its captures could still be replayed. Only fresh traffic (newer than the
watchdog timeout, relative to the sender's smallest observed one-way delay) feeds the
watchdog. A flood cannot starve a session: each session gets its own socket on the
server's port, connected to the session's address, so the kernel queues its datagrams
apart from everything else and the loop serves them first; the shared socket is drained
in batches, junk refused by its header before any HMAC work, and the control tick keeps
its pace.

The loop is a task of the server's session clock. On a :class:`~errloop.devices.transport.
MemoryNetwork` (simulation, rehearsal) the server binds the same address in memory and
serves from one endpoint (no kernel queues to keep apart there), in virtual time or on the
wall clock; the duplicate cache is the reliable-request engine's
(:class:`~errloop.devices.reliable.ReplyCache`). In virtual time the control tick is a
timer of the clock rather than a wake-up of the server's task (the same ticks at the same
session times, without a thread hand-off for each STATE).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Self

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpace, TaskSpaceError
from errloop.core.runtime.clock import Clock, Task, WallClock
from errloop.devices.base import SafetyState
from errloop.devices.reliable import ReplyCache
from errloop.devices.transport import (
    ArrivalLoop,
    DatagramEndpoint,
    Network,
    RealNetwork,
    TransportError,
)
from errloop.devices.ur.robot_backend import RobotBackend
from errloop.devices.ur.robot_link import (
    ACK_OK,
    ACK_REJECTED,
    DEFAULT_PORT,
    MAX_DATAGRAM,
    RELIABLE,
    REST_STATE_PERIOD_S,
    Datagram,
    LinkRejected,
    MsgType,
    ReplayWindow,
    check_header,
    decode,
    encode,
    header_problem,
    session_key,
    state_fields,
)

__all__ = ["ExecutedCommand", "RobotServer"]

log = logging.getLogger("errloop.robot_server")

MAX_PEERS = 16
ACK_CACHE = 1024
#: Ticks after a change (or the end of a motion) that report too, whatever the rest rate: a
#: lost datagram of the change is repeated 8 ms later, as when every tick reported.
EAGER_TICKS = 3
#: The slowest rest rate allowed: drivers' link timeouts (0.5 s by default) must span several.
_MAX_REST_PERIOD_S = 0.1
MAX_MOVE_S = 30.0
_LOG_FIRST = 20
_BATCH = 256  # datagrams read from the shared socket per wake-up
#: In virtual time, how often the receiving task looks whether the server is stopping.
_VIRTUAL_POLL_S = 0.25
#: HMAC checks per second for datagrams that claim a session from elsewhere than its
#: address (a roaming client, or a forger)
_STRANGER_HMAC_RATE = 200.0
#: Kernel receive timestamps (Linux's value where Python does not name it).
_SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29 if sys.platform == "linux" else None)
_TIMEVAL = struct.Struct("@qq")


class _Budget:
    """A token bucket: ``rate`` per second, bursts of as many."""

    def __init__(self, rate: float) -> None:
        self.rate, self.tokens, self.t = rate, rate, -math.inf

    def take(self, now: float) -> bool:
        self.tokens = min(self.rate, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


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
    acks: ReplyCache = field(default_factory=lambda: ReplyCache(ACK_CACHE))
    last_heard: float = 0.0
    addr: tuple[str, int] | None = None
    last_seq: int = 0
    #: smallest (receive time - send time) seen: the one-way delay plus the clock offset
    min_delay: float = math.inf
    #: the session's own socket on the server port, connected to ``addr``
    sock: socket.socket | None = None

    def connect(self, addr: tuple[str, int], bind: tuple[str, int]) -> None:
        """(Re)connect the session's socket to ``addr``: its traffic is queued apart."""
        if self.sock is not None and addr == self.addr:
            return
        self.close()
        sock = _reusable_socket()
        try:
            sock.bind(bind)
            sock.connect(addr)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        if _SO_TIMESTAMP is not None:
            with contextlib.suppress(OSError):  # without them a stall counts as silence
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
        self.sock = sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _reusable_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    return sock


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
        idle_state_period_s: float = REST_STATE_PERIOD_S,
        move_duration: float = 1.0,
        clock: Clock | None = None,
        network: Network | None = None,
    ) -> None:
        self.backend = backend
        self.space = space
        self.cells = frozenset((int(x), int(y)) for x, y in cells)
        self._key = key
        self._bind = (host, port)
        self.watchdog_s = watchdog_s
        self.period_s = period_s
        if not period_s <= idle_state_period_s <= _MAX_REST_PERIOD_S:
            raise ValueError(f"idle_state_period_s {idle_state_period_s}: expected from the "
                             f"tick period ({period_s} s) to {_MAX_REST_PERIOD_S} s")
        self.idle_state_period_s = idle_state_period_s
        self.move_duration = move_duration
        self.clock = clock or WallClock()
        self.network = network or RealNetwork()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.accepted: collections.Counter[str] = collections.Counter()
        self.executed: list[ExecutedCommand] = []
        self.watchdog_stops = 0
        #: (last heard, stopped at) on the server clock, one per watchdog stop.
        self.watchdog_log: list[tuple[float, float]] = []
        self.link_lost = False
        self._peers: dict[int, _Peer] = {}
        self._next_session = 1
        self._strangers = _Budget(_STRANGER_HMAC_RATE)
        #: Session ids below this were dropped (or never used): refused before any HMAC.
        self.session_floor = 1
        self._controller: _Peer | None = None
        self._cell: Cell | None = None
        self._move_cell: Cell | None = None
        self._was_moving = False
        #: what the last STATE said of the arm's condition, and when it went (rest: idle rate)
        self._reported: tuple[object, ...] | None = None
        self._reported_t = -math.inf
        self._eager = 0  # ticks left that report whatever the rest rate (after a change)
        self._move_seq = 0
        self._arrived_seq = 0
        self._arrived_time = 0.0
        self._sock: socket.socket | None = None
        self._endpoint: DatagramEndpoint | None = None  # a network other than sockets
        self._task: Task | None = None
        self._arrivals: ArrivalLoop | None = None  # the virtual-time loop as clock callbacks
        self._ticking = False  # the virtual-time tick timers run
        self._stalled_until = -math.inf
        self._stopping = threading.Event()
        self._generation = 0  # of the virtual-time tick timers: one chain per start()
        #: in virtual time, datagrams that arrived while stalled (handled when it ends)
        self._frozen: collections.deque[tuple[bytes, tuple[str, int]]] = collections.deque()
        self._error: BaseException | None = None
        self._t0 = 0.0
        self._advanced = 0.0  # seconds handed to backend.advance so far
        self._planned = 0.0  # duration of the move the last command started
        self._seq = 0
        self._sender = int.from_bytes(np.random.default_rng().bytes(8), "big")
        #: What everything but the handshake is signed with: bound to this run.
        self._run_key = session_key(key, self._sender)

    # -- lifecycle ----------------------------------------------------------------------

    @property
    def server_id(self) -> int:
        """Random id of this run; the ``sender`` of everything the server sends."""
        return self._sender

    @property
    def address(self) -> tuple[str, int]:
        if self._endpoint is not None:
            return self._endpoint.address
        if self._sock is None:
            raise RuntimeError("robot server is not started")
        return self._sock.getsockname()[:2]

    def start(self) -> None:
        if not self.network.wall_clock_only:
            try:
                self._endpoint = self.network.datagram(self._bind)
            except TransportError as exc:
                raise OSError(f"robot server cannot bind {self._bind[0]}:{self._bind[1]}: "
                              f"{exc}") from exc
            self._begin(self._run_endpoint if self.clock.realtime else self._serve_virtual)
            return
        try:
            if self._bind[1]:  # a busy port must fail, even though we bind it shared
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                    probe.bind(self._bind)
            sock = _reusable_socket()
            try:
                sock.bind(self._bind)
            except OSError:
                sock.close()
                raise
        except OSError as exc:
            raise OSError(
                f"robot server cannot bind {self._bind[0]}:{self._bind[1]}: {exc}"
            ) from exc
        self._sock = sock
        self._begin(self._run)

    def _begin(self, loop: Callable[[], None]) -> None:
        self._stopping.clear()
        self._advanced = self.backend.now()  # a restarted server goes on from where it is
        self._t0 = self.clock.now() - self._advanced
        self._ticking = False
        arrivals = ArrivalLoop(self.clock, self._virtual_duties, self._arrival, self._fail)
        if loop == self._serve_virtual and self._endpoint is not None and arrivals.start(
                self._endpoint):  # each datagram handled on arrival, no thread woken for it
            self._arrivals = arrivals
        else:
            self._task = self.clock.spawn(loop, "errloop-robot-server")
        log.info("robot server listening on %s:%d", *self.address)

    def stall(self, seconds: float) -> None:
        """Freeze the loop for ``seconds`` as a stopped process would (SIGSTOP, then
        SIGCONT): nothing is read, ticked or sent meanwhile. In-memory networks only."""
        if self._endpoint is None:
            raise RuntimeError("stall() needs the server on an in-memory network")
        self._stalled_until = self.clock.now() + seconds

    def check(self) -> None:
        """Re-raise a failure of the server thread (it never fails on bad input)."""
        if self._error is not None:
            raise RuntimeError(f"robot server failed: {self._error!r}") from self._error

    def close(self, timeout: float = 2.0) -> None:
        self._stopping.set()
        if self._arrivals is not None:
            arrivals, self._arrivals = self._arrivals, None
            if self._error is None and not arrivals.stop(timeout):
                raise TimeoutError(f"robot server did not stop within {timeout} s")
        if self._task is not None:
            task, self._task = self._task, None
            try:
                self.clock.join(task, timeout)
            except TimeoutError:
                raise TimeoutError(f"robot server did not stop within {timeout} s") from None
        for peer in self._peers.values():
            peer.close()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._endpoint is not None:
            self._endpoint.close()
            self._endpoint = None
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
        sock.setblocking(False)
        next_tick = self.clock.now()
        try:
            while not self._stopping.is_set():
                now = self.clock.now()
                sessions = [p.sock for p in self._peers.values() if p.sock is not None]
                ready = select.select([sock, *sessions], [], [],
                                      max(0.0, min(next_tick - now, 0.05)))[0]
                for session in ready:  # sessions first: a flood waits, they do not
                    if session is not sock:
                        self._drain_session(session)
                if sock in ready:
                    self._drain(sock)
                now = self.clock.now()
                if now >= next_tick:
                    self._tick(now)
                    next_tick += self.period_s
                    if now - next_tick > 10 * self.period_s:  # fell behind: do not burst
                        next_tick = now + self.period_s
        except BaseException as exc:  # surfaced by check()/close()
            self._fail(exc)

    def _run_endpoint(self) -> None:
        """The loop on an endpoint of another network: receive until the next tick, tick."""
        endpoint = self._endpoint
        assert endpoint is not None
        next_tick = self.clock.now()
        try:
            while not self._stopping.is_set():
                if self._stalled_until > self.clock.now():  # frozen: datagrams queue up
                    self.clock.sleep_until(self._stalled_until)
                got = endpoint.recv(max(0.0, min(next_tick - self.clock.now(), 0.05)))
                for _ in range(_BATCH):
                    if got is None:
                        break
                    self.handle(*got)
                    got = endpoint.recv(0.0)
                now = self.clock.now()
                if now >= next_tick:
                    self._tick(now)
                    next_tick += self.period_s
                    if now - next_tick > 10 * self.period_s:  # fell behind: do not burst
                        next_tick = now + self.period_s
        except BaseException as exc:  # surfaced by check()/close()
            self._fail(exc)

    def _serve_virtual(self) -> None:
        """The loop in virtual time: the task only receives; the control tick is a timer
        of the clock, run by whichever participant hands the baton on. A STATE then costs
        no wake-up of this task. Where the endpoint hands datagrams over on arrival (a line
        latency), this loop runs as clock callbacks instead (:class:`ArrivalLoop`): nor
        does a heartbeat or a command wake a thread."""
        endpoint = self._endpoint
        assert endpoint is not None
        try:
            while not self._stopping.is_set():
                got = endpoint.recv(self._virtual_duties(self.clock.now()))
                while got is not None:
                    self._arrival(*got)
                    got = endpoint.recv(0.0)
        except BaseException as exc:  # surfaced by check()/close()
            self._fail(exc)

    def _virtual_duties(self, now: float) -> float:
        """In virtual time: the tick timers start with the loop; how long to receive."""
        if not self._ticking:
            self._ticking = True
            self._generation += 1
            self._schedule_tick(now, self._generation)
        return _VIRTUAL_POLL_S

    def _arrival(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._stalled_until > self.clock.now():
            self._frozen.append((data, addr))  # read when the process wakes up
        else:
            self.handle(data, addr)

    def _schedule_tick(self, t: float, generation: int) -> None:
        """The control tick at ``t`` (then every ``period_s``), until the server stops or
        is started again (another ``generation``). A stall defers it; what arrived meanwhile
        is handled first, as a process woken by SIGCONT drains its socket before it ticks."""

        def tick() -> None:
            if self._stopping.is_set() or generation != self._generation or self._error:
                return
            now = self.clock.now()
            if self._stalled_until > now:
                self._schedule_tick(self._stalled_until, generation)
                return
            try:
                while self._frozen:
                    self.handle(*self._frozen.popleft())
                self._tick(now)
            except Exception as exc:  # surfaced by check()/close()
                self._fail(exc)
                return
            self._schedule_tick(t + self.period_s if t + self.period_s > now
                                else now + self.period_s, generation)

        self.clock.call_at(t, tick)

    def _fail(self, exc: BaseException) -> None:
        self._error = exc
        log.error("robot server loop failed", exc_info=exc)
        self.backend.stop()

    def _drain(self, sock: socket.socket) -> None:
        """Handle what is queued, at most one batch: a flood never starves the tick."""
        for _ in range(_BATCH):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM + 1)
            except BlockingIOError:
                return
            except ConnectionRefusedError:  # ICMP from a peer that went away
                self.rejected["peer_unreachable"] += 1
            except OSError:  # a session socket closed while its datagrams were queued
                return
            else:
                self.handle(data, addr)

    def _drain_session(self, sock: socket.socket) -> None:
        """A session's datagrams, each with how long it waited in the kernel's queue.

        The watchdog asks whether the control side was silent, not whether this thread
        was scheduled: a datagram that arrived in time counts from its arrival.
        """
        for _ in range(_BATCH):
            try:
                data, ancillary, _flags, addr = sock.recvmsg(MAX_DATAGRAM + 1, 64)
            except BlockingIOError:
                return
            except OSError:  # refused (ICMP) or closed while queued
                self.rejected["peer_unreachable"] += 1
                return
            queued = 0.0
            for level, kind, stamp in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMP:
                    sec, usec = _TIMEVAL.unpack_from(stamp)
                    # the kernel stamps on the real-time clock; only the difference is used
                    queued = max(0.0, time.time() - (sec + usec * 1e-6))
            self.handle(data, addr, queued)

    def _tick(self, now: float) -> None:
        dt = max(0.0, now - self._t0 - self._advanced)
        self._advanced += dt
        self.backend.advance(dt)
        if self.backend.safety_state() is not SafetyState.NORMAL:
            self._cancel_move()  # a protective stop ends the move where it is
        moving = self.backend.is_moving()
        in_motion = moving or self._was_moving  # the settling tick reports too
        if self._was_moving and not moving:
            # a simulator knows the tick it settled at; a real arm: this tick
            settled = self.backend.settled_at()
            self._arrived_time = self._t0 + (settled if settled is not None else self.backend.now())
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
        if peer.addr is None:
            return
        condition = (peer.addr, self.backend.safety_state(), self.backend.feedback_lost,
                     self.link_lost, self._cell, self._arrived_seq)
        if in_motion or condition != self._reported:
            self._eager = EAGER_TICKS + 1
        # half a tick of slack: on the wall clock a tick wakes a little after its grid time
        if self._eager or now - self._reported_t >= self.idle_state_period_s - self.period_s / 2:
            self._eager = max(0, self._eager - 1)
            self._reported, self._reported_t = condition, now
            self._send(self._state_datagram(peer), peer.addr, peer)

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

    def handle(self, data: bytes, addr: tuple[str, int], queued_s: float = 0.0) -> None:
        """Process one datagram that arrived ``queued_s`` ago (public for tests)."""
        junk = header_problem(data)
        if junk is not None:  # the flood's fast path: no exception, no formatting
            self._reject(junk, addr)
            return
        try:
            self._handle(data, addr, queued_s)
        except LinkRejected as exc:
            self._reject(exc.reason, addr, str(exc))
        except Exception as exc:  # a bug must not take the arm's server down
            self._reject("internal_error", addr, repr(exc))
            log.exception("error while handling a datagram")

    def _handle(self, data: bytes, addr: tuple[str, int], queued_s: float) -> None:
        msg_type, sender = check_header(data)  # no HMAC work for junk
        if msg_type is MsgType.HELLO:
            self._welcome(decode(self._key, data), addr)
            return
        if msg_type in (MsgType.ACK, MsgType.STATE, MsgType.WELCOME):
            raise LinkRejected("unexpected_type", f"{msg_type.name} is sent by the robot side")
        peer = self._peers.get(sender)
        if peer is None:
            if sender < self.session_floor:
                raise LinkRejected("expired_session", f"session {sender} was dropped")
            if sender >= self._next_session:
                raise LinkRejected("unknown_session", f"session {sender} was never issued")
        if peer is not None and addr != peer.addr and not self._strangers.take(self.clock.now()):
            # a session's own traffic comes from its address (its own socket): the rest
            # gets a bounded amount of HMAC work, so forged headers cannot buy CPU time
            raise LinkRejected("rate_limited", f"session {sender} from {addr[0]}:{addr[1]}")
        dg = decode(self._run_key, data)
        if peer is None:
            peer = self._open_session(sender)
        if peer.window.check(dg.seq) == "duplicate":
            cached = peer.acks.get(dg.seq)
            self.accepted["duplicate"] += 1
            if cached is not None:
                self._send(cached, addr, peer)
            return
        now = self.clock.now() - queued_s  # when it arrived
        age = now - dg.time
        peer.min_delay = min(peer.min_delay, age)
        if age - peer.min_delay > self.watchdog_s:  # held back or replayed late: not fresh
            raise LinkRejected("stale", f"{age - peer.min_delay:.3f} s late")
        peer.window.mark(dg.seq)
        if self._sock is not None:
            peer.connect(addr, self.address)
        peer.last_heard, peer.addr = now, addr
        self._controller = peer
        if self.link_lost:
            self.link_lost = False
            log.info("control side heard again")
        self.accepted[dg.type.name] += 1
        if dg.type is MsgType.QUERY_STATE:
            self._send(self._state_datagram(peer), addr, peer)
        elif dg.type in RELIABLE:
            self._planned = 0.0
            status, reason = self._execute(dg)
            if status == ACK_OK:
                peer.last_seq = max(peer.last_seq, dg.seq)
                self.executed.append(ExecutedCommand(now, dg.sender, dg.seq, dg.type, dg.fields))
            ack = self._encode(MsgType.ACK, (dg.seq, dg.time, status, self._planned, now), reason)
            peer.acks.put(dg.seq, ack)
            self._send(ack, addr, peer)

    def _welcome(self, hello: Datagram, addr: tuple[str, int]) -> None:
        """Issue the next session id; nothing else changes (a replayed HELLO is harmless)."""
        session = self._next_session
        self._next_session += 1
        self.accepted["HELLO"] += 1
        self._send(self._encode(MsgType.WELCOME, (hello.fields[0], session)), addr)

    def _open_session(self, session: int) -> _Peer:
        """A session's first authenticated datagram; drops the oldest beyond MAX_PEERS."""
        peer = self._peers[session] = _Peer()
        while len(self._peers) > MAX_PEERS:
            oldest = min(self._peers)
            self._peers.pop(oldest).close()
            self.session_floor = max(self.session_floor, oldest + 1)
            log.info("session %d dropped (more than %d sessions)", oldest, MAX_PEERS)
        return peer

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
        key = self._key if msg_type is MsgType.WELCOME else self._run_key
        return encode(key, msg_type, self._sender, self._seq, self.clock.now(), fields, reason)

    def _state_datagram(self, peer: _Peer) -> bytes:
        b = self.backend
        safety = b.safety_state().value
        if self.link_lost and safety == "normal":
            safety = SafetyState.LINK_LOST.value
        feedback_ok = not b.feedback_lost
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

    def _send(self, data: bytes, addr: tuple[str, int], peer: _Peer | None = None) -> None:
        if self._endpoint is not None:
            try:
                self._endpoint.send(data, addr)
            except TransportError:
                self.rejected["send_failed"] += 1
            return
        if self._sock is None:
            return
        try:
            if peer is not None and peer.sock is not None and addr == peer.addr:
                peer.sock.send(data)  # from the session's own socket: the same port
            else:
                self._sock.sendto(data, addr)
        except OSError as exc:  # an unreachable peer must not stop the arm's server
            self.rejected["send_failed"] += 1
            log.debug("send to %s failed: %s", addr, exc)
