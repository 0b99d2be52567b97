"""Control-side driver of the UDP robot link: ``ur5+udp://HOST:PORT?key=...``.

The driver talks through a datagram endpoint of the context's
:class:`~errloop.devices.transport.Network` (a UDP socket on hardware; in memory against the
robot server in simulation), and its link task, waits and timers go through the session
clock, so the same code runs on the wall clock and in virtual time (where, on an in-memory
endpoint, the link task's loop runs as clock callbacks: the same timeline, no thread woken
for each STATE). It first learns the
server's run and a session id (HELLO -> WELCOME, signed with the shared key); everything
else is signed with that run's key. Commands (move to a cell or pose, stop, re-arm) are
sent with a fresh sequence number and retransmitted every ``rto_ms`` until the robot
server acknowledges them (it executes each once, however many copies arrive), one at a
time, through the reliable-request engine the cuff link uses too
(:mod:`errloop.devices.reliable`); each copy carries a fresh send time. A heartbeat every
``heartbeat_ms`` keeps the server's watchdog quiet; while the link is lost, or the server
reports it does not hear us, a HELLO goes with it, so a restarted server (or a dropped
session) is found again by itself. The server streams STATE
reports; from them the driver

* maps the robot side's clock (the ACKs' four timestamps, :mod:`errloop.devices.clock_sync`), so
  every event is on the session clock;
* runs an :class:`~errloop.core.robot.onset.OnsetDetector` (Kalman filter) on the tool position
  and publishes :class:`MovementOnset` at the time the arm really started moving;
* publishes :class:`ArrivalEvent` at the server's settle time, and a
  :class:`DeviceCondition` when the link is lost or restored or the arm stops for safety
  (including the server's watchdog stop: the move is over and the next one is accepted).

URL parameters: ``key`` (shared secret, required; ``hex:...`` or a passphrase),
``move_s`` (the session's ``feedback.move_duration_s``), ``rto_ms`` (20), ``ack_timeout_s``
(1.0), ``heartbeat_ms`` (50), ``link_timeout_s`` (0.5), ``noise_m`` (position noise for the
onset filter, 1e-5).
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import socket
import threading
from typing import Any, Self

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.onset import OnsetDetector
from errloop.core.runtime.clock import Task
from errloop.core.runtime.events import ArrivalEvent, Condition, DeviceCondition, MovementOnset
from errloop.devices.base import (
    DeviceContext,
    DeviceError,
    Manipulator,
    ManipulatorState,
    SafetyState,
)
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.reliable import Pending, RequestEngine, RequestTimeout, counter
from errloop.devices.transport import ArrivalLoop, DatagramEndpoint, TransportError
from errloop.devices.ur.robot_link import (
    ACK_OK,
    DEFAULT_PORT,
    MAX_DATAGRAM,
    REST_STATE_PERIOD_S,
    Datagram,
    LinkRejected,
    MsgType,
    ReplayWindow,
    State,
    check_header,
    decode,
    encode,
    key_from_text,
    session_key,
)
from errloop.devices.url import DeviceURL

__all__ = ["UR5UDPManipulator"]

log = logging.getLogger("errloop.ur5_udp")


class _Move:
    def __init__(self, seq: int, trial: int, cell: Cell | None) -> None:
        self.seq, self.trial, self.cell = seq, trial, cell
        self.executed_at: float | None = None  # server time it was received and started
        self.onset_published = False


class UR5UDPManipulator(Manipulator):
    scheme = "ur5+udp"
    summary = "UR5 via `errloop robot-server` over UDP (ur5+udp://HOST:30010?key=SECRET)"

    def __init__(
        self,
        context: DeviceContext,
        host: str,
        port: int,
        key: bytes,
        move_duration: float = 1.0,
        rto_s: float = 0.02,
        ack_timeout_s: float = 1.0,
        heartbeat_s: float = 0.05,
        link_timeout_s: float = 0.5,
        noise_m: float = 1e-5,
        name: str = "ur5-udp",
    ) -> None:
        super().__init__(context, name)
        self.server = (host, port)
        self._key = key
        self.move_duration = move_duration
        self.rto_s = rto_s
        self.ack_timeout_s = ack_timeout_s
        self.heartbeat_s = heartbeat_s
        self.link_timeout_s = link_timeout_s
        self.detector = OnsetDetector(noise_m=noise_m)
        self._rng = np.random.default_rng()
        #: The session id the server assigned (the ``sender`` of our datagrams); 0: none yet.
        self.sender = 0
        self._nonces: collections.deque[int] = collections.deque(maxlen=8)
        self.rejected: collections.Counter[str] = collections.Counter()
        #: datagrams sent, by message type (retransmissions included)
        self.sent: collections.Counter[str] = collections.Counter()
        #: the robot server's clock on the session clock, from the ACKs' four timestamps
        self.clock_map = DeviceClockMap()
        self.last_rtt = float("nan")
        clock = context.clock
        self.requests = RequestEngine(clock, rto_s, counter(1), deadline_s=ack_timeout_s,
                                      serialize=True)
        self._det_lock = threading.Lock()
        self._window = ReplayWindow()
        self._server_id: int | None = None
        self._run_key: bytes | None = None
        #: session time of the first STATE saying the server does not hear us (None: it does)
        self._unheard_since: float | None = None
        self._endpoint: DatagramEndpoint | None = None
        self._task: Task | None = None
        self._loop: ArrivalLoop | None = None  # the link task's loop as clock callbacks
        self._next_heartbeat = 0.0
        self._stopping = clock.new_event()
        self._first_state = clock.new_event()
        self._error: BaseException | None = None
        self._state: State | None = None
        self._state_t = 0.0  # session time of the last STATE
        self._link_ok = True
        self._safety = "normal"
        self._feedback_ok = True
        self._move: _Move | None = None
        self._cell: Cell | None = None
        self._arrived = context.clock.new_event()
        self._arrived.set()
        self._aborted = False

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params(
            {
                "key",
                "move_s",
                "rto_ms",
                "ack_timeout_s",
                "heartbeat_ms",
                "link_timeout_s",
                "noise_m",
            }
        )
        host, port = url.require_host(DEFAULT_PORT)
        try:
            key = key_from_text(url.param("key", str))
        except ValueError as exc:
            raise url.error(f"parameter 'key': {exc}") from None
        move = url.param("move_s", float, context.settings.move_duration_s)
        if not 0.05 <= move <= 10:
            raise url.error(f"parameter 'move_s'={move}: expected 0.05-10 s")
        rto = url.param("rto_ms", float, 20.0) / 1e3
        heartbeat = url.param("heartbeat_ms", float, 50.0) / 1e3
        if not 0.001 <= rto <= 1 or not 0.005 <= heartbeat <= 1:
            raise url.error("parameters 'rto_ms' (1-1000) and 'heartbeat_ms' (5-1000) out of range")
        link_timeout = url.param("link_timeout_s", float, 0.5)
        if not 3 * REST_STATE_PERIOD_S <= link_timeout <= 60:
            raise url.error(f"parameter 'link_timeout_s'={link_timeout}: expected "
                            f"{3 * REST_STATE_PERIOD_S:g}-60 s (several of the robot server's "
                            "reports at rest)")
        return cls(
            context,
            host,
            port,
            key,
            move_duration=move,
            rto_s=rto,
            ack_timeout_s=url.param("ack_timeout_s", float, 1.0),
            heartbeat_s=heartbeat,
            link_timeout_s=link_timeout,
            noise_m=url.param("noise_m", float, 1e-5),
        )

    # -- lifecycle ----------------------------------------------------------------------

    @property
    def retransmissions(self) -> int:
        return self.requests.retransmissions

    def _open(self, timeout: float) -> None:
        network, clock = self.context.network, self.context.clock
        if network.wall_clock_only and not clock.realtime:
            raise DeviceError(f"{self.name}: a network robot needs a real-time session clock "
                              "(in virtual time, give the context an in-memory network)")
        bind = "0.0.0.0"
        if network.wall_clock_only:
            try:
                host = socket.gethostbyname(self.server[0])
            except OSError as exc:
                raise DeviceError(
                    f"{self.name}: cannot resolve {self.server[0]!r}: {exc}") from exc
            bind = "127.0.0.1" if ipaddress.ip_address(host).is_loopback else bind
        try:
            self._endpoint = network.datagram((bind, 0))
        except TransportError as exc:
            raise DeviceError(f"{self.name}: {exc}") from exc
        self._stopping.clear()
        self._next_heartbeat = clock.now()
        loop = ArrivalLoop(clock, self._duties, lambda data, _sender: self._take(data),
                           self._fail)
        if loop.start(self._endpoint):  # virtual time: no thread woken for each STATE
            self._loop = loop
        else:
            self._task = clock.spawn(self._run, f"{self.name}-link")
        self._hello()
        deadline = clock.now() + timeout
        while not clock.wait(self._first_state, min(0.1, max(0.0, deadline - clock.now()))):
            if self.context.clock.now() >= deadline:
                self._shutdown()
                raise DeviceError(
                    f"{self.name}: no STATE from the robot server at {self.server[0]}:"
                    f"{self.server[1]} within {timeout} s (is `errloop robot-server` running, "
                    "with the same key?)"
                )
            if self._run_key is None:
                self._hello()
            else:
                self._send(MsgType.QUERY_STATE)

    def _close(self) -> None:
        try:
            if self._link_ok and self._error is None:
                self._request(MsgType.STOP)
        except DeviceError as exc:
            log.warning("%s: stop on close failed: %s", self.name, exc)
        finally:
            self._shutdown()
            self._abort_move()  # the STOP (or the server's watchdog) ends a pending move

    def _shutdown(self) -> None:
        self._stopping.set()
        if self._loop is not None:
            loop, self._loop = self._loop, None
            if self._error is None and not loop.stop(2.0):
                log.warning("%s: the link did not stop within 2 s", self.name)
        if self._task is not None:
            task, self._task = self._task, None
            try:
                self.context.clock.join(task, 2.0)
            except TimeoutError:
                log.warning("%s: the link task did not stop within 2 s", self.name)
        if self._endpoint is not None:
            self._endpoint.close()
            self._endpoint = None

    def _check(self) -> None:
        self._require_open()
        if self._error is not None:
            raise DeviceError(f"{self.name}: link thread failed: {self._error!r}") from self._error

    # -- sending ------------------------------------------------------------------------

    def _next_seq(self) -> int:
        return self.requests.next_seq()

    def _sendto(self, data: bytes) -> bool:
        endpoint = self._endpoint
        if endpoint is None:
            return False
        endpoint.send(data, self.server)
        return True

    def _hello(self) -> None:
        """Ask the server for its run and a session (answered by WELCOME)."""
        nonce = int.from_bytes(self._rng.bytes(8), "big")
        self._nonces.append(nonce)
        data = encode(self._key, MsgType.HELLO, 0, self._next_seq(), self.context.clock.now(),
                      (nonce,))
        self._sendto(data)

    def _send(self, msg_type: MsgType, fields: tuple = (), seq: int | None = None) -> int:
        key = self._run_key
        if key is None:  # no session yet
            return 0
        seq = self._next_seq() if seq is None else seq
        data = encode(key, msg_type, self.sender, seq, self.context.clock.now(), fields)
        if self._sendto(data):
            self.sent[msg_type.name] += 1
        return seq

    def _request(self, msg_type: MsgType, fields: tuple = (), seq: int | None = None) -> Datagram:
        """Send a command until acknowledged; raises DeviceError if rejected or unanswered."""
        key, session = self._run_key, self.sender
        if key is None:
            raise DeviceError(f"{self.name}: no session with the robot server")
        clock = self.context.clock

        def transmit(pending: Pending) -> float:
            if self._endpoint is None:
                raise DeviceError(f"{self.name} is closed")
            if self.sender != session:  # never re-sent in another session (or run)
                raise DeviceError(f"{self.name}: robot link lost during "
                                  f"{msg_type.name} (seq {pending.seq})")
            # same seq, fresh send time: the server drops datagrams that are not fresh
            now = clock.now()
            self._sendto(encode(key, msg_type, session, pending.seq, now, fields))
            self.sent[msg_type.name] += 1
            return now

        pending = self.requests.register(msg_type, seq)
        try:
            ack: Datagram = self.requests.call(pending, transmit).reply
        except RequestTimeout as exc:
            raise DeviceError(
                f"{self.name}: no ACK for {msg_type.name} (seq {pending.seq}) within "
                f"{self.ack_timeout_s} s after {exc.sends} sends: robot link lost?"
            ) from None
        if ack.fields[2] != ACK_OK:
            raise DeviceError(
                f"{self.name}: robot server rejected {msg_type.name}: {ack.reason}"
            )
        return ack

    # -- receiving ----------------------------------------------------------------------

    def _run(self) -> None:
        endpoint = self._endpoint
        assert endpoint is not None
        try:
            while not self._stopping.is_set():
                try:
                    got = endpoint.recv(self._duties(self.context.clock.now()))
                except TransportError:
                    if self._stopping.is_set():
                        return
                    raise
                if got is not None:
                    self._take(got[0])
        except BaseException as exc:  # re-raised to the caller by _check()
            self._fail(exc)

    def _duties(self, now: float) -> float:
        """The heartbeat when due (with a HELLO when the session needs one) and the link
        watch; returns how long to wait for a datagram."""
        if now >= self._next_heartbeat:
            self._send(MsgType.HEARTBEAT)
            if self._needs_session():  # restarted server or dropped session
                self._hello()
            self._next_heartbeat = now + self.heartbeat_s
        self._watch_link(now)
        return max(0.001, self._next_heartbeat - now)

    def _take(self, data: bytes) -> None:
        if len(data) <= MAX_DATAGRAM:
            self._receive(data)
        else:
            self.rejected["too_long"] += 1

    def _fail(self, exc: BaseException) -> None:
        self._error = exc
        log.error("%s: link failed", self.name, exc_info=exc)
        self._arrived.set()

    def _needs_session(self) -> bool:
        """No session, no STATE for a while, or the server has not heard us for a while.

        A short silence (the server's watchdog) is not a reason: it hears us again on the
        same session; a long one means the server dropped our session.
        """
        unheard = self._unheard_since
        return (self._run_key is None or not self._link_ok
                or (unheard is not None and self._state_t - unheard > self.link_timeout_s))

    def _receive(self, data: bytes) -> None:
        try:
            msg_type, sender = check_header(data)
            if msg_type is MsgType.WELCOME:
                self._on_welcome(decode(self._key, data))
                return
            if msg_type not in (MsgType.ACK, MsgType.STATE):
                raise LinkRejected("unexpected_type", msg_type.name)
            if self._run_key is None or sender != self._server_id:
                raise LinkRejected("unknown_server", f"server id {sender:#x}")
            dg = decode(self._run_key, data)
            if self._window.check(dg.seq) == "duplicate":
                raise LinkRejected("duplicate")
            self._window.mark(dg.seq)
        except LinkRejected as exc:
            self.rejected[exc.reason] += 1
            log.debug("%s: dropped datagram: %s", self.name, exc)
            return
        t_recv = self.context.clock.now()
        if dg.type is MsgType.ACK:
            self._on_ack(dg, t_recv)
        else:
            self._on_state(State.from_fields(dg.time, dg.fields), t_recv)

    def _on_welcome(self, dg: Datagram) -> None:
        nonce, session = dg.fields
        if nonce not in self._nonces:  # a late answer, or a replay
            raise LinkRejected("unknown_nonce", "WELCOME for no HELLO outstanding")
        self._nonces.clear()
        if not self._needs_session():
            return  # an answer to an earlier HELLO; the session we have works
        if self._server_id is not None and dg.sender != self._server_id:
            log.warning("%s: robot server restarted (new id)", self.name)
        self._server_id, self._run_key = dg.sender, session_key(self._key, dg.sender)
        self._window = ReplayWindow()
        self._unheard_since = None
        self.sender = session
        self._send(MsgType.QUERY_STATE)

    def _on_ack(self, dg: Datagram, t_recv: float) -> None:
        seq, sent, status, planned, received = dg.fields
        if sent <= t_recv:  # (a command sent in an earlier run of this driver: no sample)
            # NTP's estimate: the server's own processing time is not part of the round trip
            self.last_rtt = self.clock_map.add_exchange(sent, t_recv, received, dg.time).rtt
        move = self._move
        if move is not None and move.seq == seq and status == ACK_OK:
            with self._det_lock:
                self.detector.set_duration(float(planned))
        self.requests.deliver(seq, dg, t_recv)

    @property
    def clock_offset(self) -> float:
        """Server time minus session time."""
        return self.clock_map.offset

    def _session(self, server_t: float) -> float:
        return server_t - self.clock_map.offset

    def _on_state(self, state: State, t_recv: float) -> None:
        bus = self.context.bus
        self._state, self._state_t = state, t_recv
        if not state.link_lost:
            self._unheard_since = None
        elif self._unheard_since is None:
            self._unheard_since = t_recv
        self._first_state.set()
        if not self._link_ok:
            self._link_ok = True
            bus.publish(
                DeviceCondition(
                    t=t_recv, device=self.name, condition=Condition.OK,
                    detail="robot link restored",
                )
            )
        if state.safety != self._safety:
            previous, self._safety = self._safety, state.safety
            detail = ("the robot server's watchdog stopped the arm"
                      if state.safety == "link_lost" else f"was {previous}")
            # published first: whoever waits for the arrival finds the session paused
            bus.publish(
                DeviceCondition(
                    t=self._session(state.time),
                    device=self.name,
                    condition=SafetyState(state.safety).condition,
                    detail=detail,
                )
            )
            if state.safety != "normal":  # the server stopped the arm: that move is over
                self._abort_move()
        if state.feedback_ok != self._feedback_ok:
            self._feedback_ok = state.feedback_ok
            bus.publish(
                DeviceCondition(
                    t=self._session(state.time),
                    device=self.name,
                    condition=Condition.OK if state.feedback_ok else Condition.FEEDBACK_LOST,
                    detail="" if state.feedback_ok else "joint and tool readings are frozen",
                )
            )
        t = self._session(state.time)
        with self._det_lock:
            onset = self.detector.update(t, np.array(state.tool))
        move = self._move
        if move is None or state.last_seq < move.seq:
            return
        if onset is not None and not move.onset_published and move.cell is not None:
            move.onset_published = True
            bus.publish(MovementOnset(t=onset, trial=move.trial, cell=move.cell))
        if not state.moving and state.arrived_seq >= move.seq:
            if not move.onset_published and move.cell is not None and move.executed_at:
                # too small a move to see: the server's start time is the best estimate
                bus.publish(
                    MovementOnset(
                        t=self._session(move.executed_at), trial=move.trial, cell=move.cell
                    )
                )
            with self._det_lock:
                self.detector.disarm()
            self._move = None
            self._cell = state.cell
            if move.cell is not None:
                bus.publish(
                    ArrivalEvent(
                        t=self._session(state.arrived_time), trial=move.trial, cell=move.cell
                    )
                )
            self._arrived.set()
        elif not state.moving:
            # the server ended the move short of its target with its arm in a normal safety
            # state: its watchdog stopped it and heard us again between two STATEs this side
            # received (the STATEs saying so were lost) — the same fault, reported late
            for condition, detail in ((Condition.LINK_LOST, "the robot server's watchdog "
                                       "stopped the arm (seen from the move's end)"),
                                      (Condition.OK, "the robot server heard us again")):
                bus.publish(DeviceCondition(t=t, device=self.name, condition=condition,
                                            detail=detail))
            self._abort_move()

    def _abort_move(self) -> None:
        self._move = None
        with self._det_lock:
            self.detector.disarm()
        self._aborted = True
        self._arrived.set()

    def _watch_link(self, now: float) -> None:
        if (
            self._link_ok
            and self._first_state.is_set()
            and now - self._state_t > self.link_timeout_s
        ):
            self._link_ok = False
            self.context.bus.publish(  # first: whoever waits for the arrival sees it
                DeviceCondition(
                    t=now,
                    device=self.name,
                    condition=Condition.LINK_LOST,
                    detail=f"no STATE for {now - self._state_t:.3f} s",
                )
            )
            self._abort_move()  # the robot side's watchdog stops the arm

    # -- Manipulator API ----------------------------------------------------------------

    def _start_move(
        self, msg_type: MsgType, fields: tuple[Any, ...], trial: int, cell: Cell | None
    ) -> None:
        self._check()
        if self._move is not None:
            raise DeviceError(f"{self.name}: move to {cell} commanded while still moving")
        move = _Move(self._next_seq(), trial, cell)
        self._aborted = False
        self._arrived.clear()
        with self._det_lock:
            self.detector.arm(self.context.clock.now())
        self._cell = None
        self._move = move
        try:
            ack = self._request(msg_type, fields, seq=move.seq)
        except BaseException:
            self._abort_move()
            raise
        move.executed_at = ack.fields[4]

    def move_to_cell(self, cell: Cell, trial: int = 0) -> None:
        cell = (int(cell[0]), int(cell[1]))
        self._start_move(
            MsgType.MOVE_CELL, (cell[0], cell[1], trial, self.move_duration), trial, cell
        )

    def move_to_pose(self, position: tuple[float, float, float], trial: int = 0) -> None:
        x, y, z = (float(v) for v in position)
        self._start_move(MsgType.MOVE_POSE, (x, y, z, trial, self.move_duration), trial, None)

    def stop(self) -> None:
        self._check()
        self._abort_move()  # first: the STOP's own effect must not read as a fault
        self._request(MsgType.STOP)

    def rearm(self) -> None:
        self._check()
        self._request(MsgType.REARM)

    def state(self) -> ManipulatorState:
        self._check()
        s = self._state
        assert s is not None  # open() waited for the first STATE
        safety = SafetyState(s.safety) if self._link_ok else SafetyState.LINK_LOST
        return ManipulatorState(
            t=self._session(s.time),
            joint_positions=s.q,
            tool_position=s.tool,
            moving=s.moving or self._move is not None,
            safety=safety,
            cell=self._cell,
        )

    def tool_velocity(self) -> np.ndarray:
        """The Kalman-filtered tool velocity (m/s)."""
        return self.detector.velocity

    def wait_until_arrived(self, timeout: float) -> bool:
        self._check()
        arrived = self.context.clock.wait(self._arrived, timeout)
        self._check()
        return arrived and not self._aborted
