"""Control-side driver of the UDP robot link: ``ur5+udp://HOST:PORT?key=...``.

Commands (move to a cell or pose, stop, re-arm) are sent with a fresh sequence number and
retransmitted every ``rto_ms`` until the robot server acknowledges them (it executes each
once, however many copies arrive). A heartbeat every ``heartbeat_ms`` keeps the server's
watchdog quiet. The server streams STATE reports; from them the driver

* estimates the robot side's clock offset (minimum round trip of the acknowledgements), so
  every event is on the session clock;
* runs an :class:`~errloop.core.onset.OnsetDetector` (Kalman filter) on the tool position
  and publishes :class:`MovementOnset` at the time the arm really started moving;
* publishes :class:`ArrivalEvent` at the server's settle time, and a
  :class:`DeviceCondition` when the link is lost or restored or the arm stops for safety.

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

from errloop.core.events import ArrivalEvent, DeviceCondition, MovementOnset
from errloop.core.grids import Cell
from errloop.core.onset import OnsetDetector

from .base import DeviceContext, DeviceError, Manipulator, ManipulatorState, SafetyState
from .robot_link import (
    ACK_OK,
    DEFAULT_PORT,
    MAX_DATAGRAM,
    Datagram,
    LinkRejected,
    MsgType,
    ReplayWindow,
    State,
    decode,
    encode,
    key_from_text,
    session_key,
)
from .url import DeviceURL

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
        self.sender = int.from_bytes(np.random.default_rng().bytes(8), "big")
        self.rejected: collections.Counter[str] = collections.Counter()
        self.retransmissions = 0
        self.clock_offset = 0.0  # server time - session time
        self._best_rtt = float("inf")
        self.last_rtt = float("nan")
        self._seq = 0
        self._lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._det_lock = threading.Lock()
        self._acks: dict[int, tuple[threading.Event, list[Datagram]]] = {}
        self._windows: dict[int, ReplayWindow] = {}
        self._server_id: int | None = None
        self._command_key: bytes | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._first_state = threading.Event()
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
        config = context.config
        move = url.param(
            "move_s", float, config.feedback.move_duration_s if config is not None else 1.0
        )
        if not 0.05 <= move <= 10:
            raise url.error(f"parameter 'move_s'={move}: expected 0.05-10 s")
        rto = url.param("rto_ms", float, 20.0) / 1e3
        heartbeat = url.param("heartbeat_ms", float, 50.0) / 1e3
        if not 0.001 <= rto <= 1 or not 0.005 <= heartbeat <= 1:
            raise url.error("parameters 'rto_ms' (1-1000) and 'heartbeat_ms' (5-1000) out of range")
        return cls(
            context,
            host,
            port,
            key,
            move_duration=move,
            rto_s=rto,
            ack_timeout_s=url.param("ack_timeout_s", float, 1.0),
            heartbeat_s=heartbeat,
            link_timeout_s=url.param("link_timeout_s", float, 0.5),
            noise_m=url.param("noise_m", float, 1e-5),
        )

    # -- lifecycle ----------------------------------------------------------------------

    def _open(self, timeout: float) -> None:
        if not self.context.clock.realtime:
            raise DeviceError(f"{self.name}: a network robot needs a real-time session clock")
        try:
            loopback = ipaddress.ip_address(socket.gethostbyname(self.server[0])).is_loopback
        except OSError as exc:
            raise DeviceError(f"{self.name}: cannot resolve {self.server[0]!r}: {exc}") from exc
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1" if loopback else "0.0.0.0", 0))
        self._sock = sock
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-link", daemon=True)
        self._thread.start()
        self._send(MsgType.QUERY_STATE)
        deadline = self.context.clock.now() + timeout
        while not self._first_state.wait(min(0.1, max(0.0, deadline - self.context.clock.now()))):
            if self.context.clock.now() >= deadline:
                self._shutdown()
                raise DeviceError(
                    f"{self.name}: no STATE from the robot server at {self.server[0]}:"
                    f"{self.server[1]} within {timeout} s (is `errloop robot-server` running, "
                    "with the same key?)"
                )
            self._send(MsgType.QUERY_STATE)

    def _close(self) -> None:
        try:
            if self._link_ok and self._error is None:
                self._request(MsgType.STOP)
        except DeviceError as exc:
            log.warning("%s: stop on close failed: %s", self.name, exc)
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _check(self) -> None:
        self._require_open()
        if self._error is not None:
            raise DeviceError(f"{self.name}: link thread failed: {self._error!r}") from self._error

    # -- sending ------------------------------------------------------------------------

    def _next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def _key_for(self, msg_type: MsgType) -> bytes | None:
        """QUERY_STATE goes with the shared key, the rest with the server run's key."""
        return self._key if msg_type is MsgType.QUERY_STATE else self._command_key

    def _send(self, msg_type: MsgType, fields: tuple = (), seq: int | None = None) -> int:
        key = self._key_for(msg_type)
        if key is None:  # the server's id is not known yet
            return 0
        seq = self._next_seq() if seq is None else seq
        data = encode(key, msg_type, self.sender, seq, self.context.clock.now(), fields)
        if self._sock is not None:
            self._sock.sendto(data, self.server)
        return seq

    def _request(self, msg_type: MsgType, fields: tuple = (), seq: int | None = None) -> Datagram:
        """Send a command until acknowledged; raises DeviceError if rejected or unanswered."""
        with self._cmd_lock:
            seq = self._next_seq() if seq is None else seq
            event, box = threading.Event(), []
            with self._lock:
                self._acks[seq] = (event, box)
            key = self._key_for(msg_type)
            if key is None:
                raise DeviceError(f"{self.name}: no STATE from the robot server yet")
            data = encode(key, msg_type, self.sender, seq, self.context.clock.now(), fields)
            clock = self.context.clock
            deadline = clock.now() + self.ack_timeout_s
            try:
                sends = 0
                while True:
                    if self._sock is None:
                        raise DeviceError(f"{self.name} is closed")
                    self._sock.sendto(data, self.server)
                    sends += 1
                    if event.wait(min(self.rto_s, max(0.0, deadline - clock.now()))):
                        break
                    if clock.now() >= deadline:
                        raise DeviceError(
                            f"{self.name}: no ACK for {msg_type.name} (seq {seq}) within "
                            f"{self.ack_timeout_s} s after {sends} sends: robot link lost?"
                        )
                self.retransmissions += sends - 1
            finally:
                with self._lock:
                    self._acks.pop(seq, None)
            ack = box[0]
            if ack.fields[2] != ACK_OK:
                raise DeviceError(
                    f"{self.name}: robot server rejected {msg_type.name}: {ack.reason}"
                )
            return ack

    # -- receiving ----------------------------------------------------------------------

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        next_heartbeat = self.context.clock.now()
        try:
            while not self._stopping.is_set():
                now = self.context.clock.now()
                if now >= next_heartbeat:
                    self._send(MsgType.HEARTBEAT)
                    if not self._link_ok:  # maybe the server restarted: ask who it is now
                        self._send(MsgType.QUERY_STATE)
                    next_heartbeat = now + self.heartbeat_s
                self._watch_link(now)
                sock.settimeout(max(0.001, next_heartbeat - now))
                try:
                    data, _ = sock.recvfrom(MAX_DATAGRAM + 1)
                except (TimeoutError, ConnectionRefusedError):  # refused: server not up yet
                    continue
                except OSError:
                    if self._stopping.is_set():
                        return
                    raise
                self._receive(data)
        except BaseException as exc:  # re-raised to the caller by _check()
            self._error = exc
            log.exception("%s: link thread failed", self.name)
            self._arrived.set()

    def _receive(self, data: bytes) -> None:
        try:
            dg = decode(self._key, data)
            if dg.type not in (MsgType.ACK, MsgType.STATE):
                raise LinkRejected("unexpected_type", dg.type.name)
            window = self._windows.setdefault(dg.sender, ReplayWindow())
            if window.check(dg.seq) == "duplicate":
                raise LinkRejected("duplicate")
            window.mark(dg.seq)
        except LinkRejected as exc:
            self.rejected[exc.reason] += 1
            log.debug("%s: dropped datagram: %s", self.name, exc)
            return
        t_recv = self.context.clock.now()
        if dg.type is MsgType.STATE and dg.sender != self._server_id:
            if self._server_id is not None:
                log.warning("%s: robot server restarted (new id)", self.name)
            self._server_id = dg.sender
            self._command_key = session_key(self._key, dg.sender)
        if dg.type is MsgType.ACK:
            self._on_ack(dg, t_recv)
        else:
            self._on_state(State.from_fields(dg.time, dg.fields), t_recv)

    def _on_ack(self, dg: Datagram, t_recv: float) -> None:
        seq, sent, status, planned, received = dg.fields
        # NTP's estimate: the server's own processing time is not part of the round trip
        rtt = (t_recv - sent) - (dg.time - received)
        self.last_rtt = rtt
        if rtt <= 1.2 * self._best_rtt:  # near-minimal round trips bound the offset best
            self._best_rtt = min(self._best_rtt, rtt)
            self.clock_offset = ((received - sent) + (dg.time - t_recv)) / 2
        move = self._move
        if move is not None and move.seq == seq and status == ACK_OK:
            with self._det_lock:
                self.detector.set_duration(float(planned))
        with self._lock:
            waiter = self._acks.get(seq)
        if waiter is not None:
            waiter[1].append(dg)
            waiter[0].set()

    def _session(self, server_t: float) -> float:
        return server_t - self.clock_offset

    def _on_state(self, state: State, t_recv: float) -> None:
        bus = self.context.bus
        self._state, self._state_t = state, t_recv
        self._first_state.set()
        if not self._link_ok:
            self._link_ok = True
            bus.publish(
                DeviceCondition(
                    t=t_recv, device=self.name, condition="ok", detail="robot link restored"
                )
            )
        if state.safety != self._safety:
            previous, self._safety = self._safety, state.safety
            if state.safety in ("protective_stop", "emergency_stop"):
                self._abort_move()
            bus.publish(
                DeviceCondition(
                    t=self._session(state.time),
                    device=self.name,
                    condition="ok" if state.safety == "normal" else state.safety,
                    detail=f"was {previous}",
                )
            )
        if state.feedback_ok != self._feedback_ok:
            self._feedback_ok = state.feedback_ok
            bus.publish(
                DeviceCondition(
                    t=self._session(state.time),
                    device=self.name,
                    condition="ok" if state.feedback_ok else "feedback_lost",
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
            self._abort_move()  # the robot side's watchdog stops the arm
            self.context.bus.publish(
                DeviceCondition(
                    t=now,
                    device=self.name,
                    condition="link_lost",
                    detail=f"no STATE for {now - self._state_t:.3f} s",
                )
            )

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
        self._request(MsgType.STOP)
        self._abort_move()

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
