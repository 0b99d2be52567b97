"""A simulated UR controller: RTDE protocol v2 on TCP and a dashboard server, on a RobotBackend.

Real clients (ours, ``ur-rtde``) connect to it exactly as to a robot. It runs in real time: a
control loop at the controller's rate (500 Hz e-Series, 125 Hz CB-series) paced on absolute
deadlines steps the backend, runs the behaviour of the shipped URScript program
(:mod:`errloop.devices.ur5_program`) on the registers, and streams each client's output
recipes. Like a real controller: unknown names answer ``NOT_FOUND``, an input already taken
by another client ``IN_USE``, a name list may end with a comma, recipes are numbered from 1
in setup order, each request gets exactly one reply, input data packages apply with or
without a start, the output rate is capped by the controller series, and a client that stops
reading is dropped instead of buffered forever.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np

from errloop.core.buffer import SampleRingBuffer
from errloop.core.clock import Clock, WallClock
from errloop.core.task_space import TaskSpace
from errloop.devices import ur5_program as prog
from errloop.devices.base import SafetyState
from errloop.devices.robot_backend import RobotBackend
from errloop.devices.rtde_protocol import (
    INPUT_VARIABLES,
    OUTPUT_VARIABLES,
    PROTOCOL_VERSION,
    FrameReader,
    Packet,
    PacketType,
    Recipe,
    RTDEProtocolError,
    SafetyMode,
    decode_protocol_request,
    decode_setup_inputs_request,
    decode_setup_outputs_request,
    decode_text_message,
    encode_accepted,
    encode_packet,
    encode_setup_reply,
    encode_text_message,
    encode_version_reply,
    expect_size,
    types_for,
)

__all__ = ["SERIES_VERSIONS", "SimURController", "mujoco_controller"]

log = logging.getLogger(__name__)

#: Controller series -> (version reported by ``v``, control rate in Hz).
SERIES_VERSIONS: dict[str, tuple[tuple[int, int, int, int], float]] = {
    "e": ((5, 11, 0, 108000), 500.0),
    "cb": ((3, 15, 7, 106331), 125.0),
}

_ROBOT_MODE_RUNNING = 7
_JOINT_MODE_RUNNING = 253
_RUNTIME_STOPPED, _RUNTIME_PLAYING = 1, 2
_REQUEST_LIMIT = 8192  # no client request is longer than a full variable list

_SAFETY = {
    SafetyState.NORMAL: (SafetyMode.NORMAL, 1 << SafetyMode.BIT_NORMAL),
    SafetyState.PROTECTIVE_STOP: (
        SafetyMode.PROTECTIVE_STOP,
        (1 << SafetyMode.BIT_PROTECTIVE_STOPPED) | (1 << SafetyMode.BIT_STOPPED_DUE_TO_SAFETY),
    ),
    SafetyState.EMERGENCY_STOP: (
        SafetyMode.ROBOT_EMERGENCY_STOP,
        (1 << SafetyMode.BIT_ROBOT_EMERGENCY_STOPPED)
        | (1 << SafetyMode.BIT_EMERGENCY_STOPPED)
        | (1 << SafetyMode.BIT_STOPPED_DUE_TO_SAFETY),
    ),
}


def _default(kind: str) -> Any:
    return {"VECTOR3D": (0.0,) * 3, "VECTOR6D": (0.0,) * 6}.get(
        kind, (0,) * 6 if kind.startswith("VECTOR6") else (0.0 if kind == "DOUBLE" else 0)
    )


@dataclass
class _OutputStream:
    recipe: Recipe
    frequency: float
    credit: float = 0.0


@dataclass(eq=False)
class _Conn:
    sock: socket.socket
    peer: str
    reader: FrameReader = field(default_factory=lambda: FrameReader(_REQUEST_LIMIT))
    outputs: dict[int, _OutputStream] = field(default_factory=dict)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    next_output_id: int = 1
    next_input_id: int = 1
    version_ok: bool = False
    started: bool = False
    pending: bytearray = field(default_factory=bytearray)
    closed: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Program:
    """What ``errloop_rtde.urscript`` does on the registers, one control cycle at a time."""

    def __init__(self, inputs: dict[str, Any], outputs: dict[str, Any]) -> None:
        self.inputs, self.outputs = inputs, outputs
        self.last_seq = inputs[prog.CMD_SEQ]
        self.beat = inputs[prog.HEARTBEAT]
        self.quiet = 0.0
        self.tripped = False
        self.moving = False
        self.move_seq = 0
        outputs[prog.OUT_ACK] = outputs[prog.OUT_DONE] = self.last_seq
        outputs[prog.OUT_STATUS] = prog.Status.IDLE

    def _halt(self, backend: RobotBackend) -> None:
        if self.moving:
            backend.stop()
            self.moving = False

    def step(self, backend: RobotBackend, dt: float, safe: bool) -> None:
        out, inp = self.outputs, self.inputs
        if self.moving and not safe:
            self._halt(backend)
            out[prog.OUT_STATUS] = prog.Status.STOPPED
        if self.moving and not backend.is_moving():
            self.moving = False
            out[prog.OUT_DONE] = self.move_seq
            out[prog.OUT_STATUS] = prog.Status.IDLE
        # watchdog thread
        if inp[prog.HEARTBEAT] != self.beat:
            self.beat, self.quiet = inp[prog.HEARTBEAT], 0.0
            if self.tripped:
                self.tripped = False
                out[prog.OUT_STATUS] = prog.Status.IDLE
        else:
            self.quiet += dt
        if self.quiet > prog.WATCHDOG_S and not self.tripped:
            self.tripped = True
            self._halt(backend)
            out[prog.OUT_STATUS] = prog.Status.WATCHDOG_STOPPED
        # main loop
        seq = inp[prog.CMD_SEQ]
        if seq == self.last_seq:
            return
        self.last_seq = seq
        kind = inp[prog.CMD_KIND]
        if kind == prog.Command.STOP:
            self._halt(backend)
            out[prog.OUT_STATUS] = prog.Status.STOPPED
        elif kind == prog.Command.MOVE_JOINTS and not (self.moving or self.tripped or not safe):
            target = np.array([inp[name] for name in prog.TARGET])
            try:
                backend.move_joints(target, float(inp[prog.DURATION]))
            except ValueError as exc:  # limits, speed, safety: movej fails on the arm too
                log.info("move %d rejected: %s", seq, exc)
                out[prog.OUT_STATUS] = prog.Status.REJECTED
            else:
                self.moving, self.move_seq = True, seq
                out[prog.OUT_STATUS] = prog.Status.MOVING
        else:
            out[prog.OUT_STATUS] = prog.Status.REJECTED
        out[prog.OUT_ACK] = seq


class SimURController:
    """RTDE server (``host:port``, 30004 by default) plus dashboard server on a backend.

    ``series="cb"`` reports a CB3 controller (3.x, 125 Hz); ``"e"`` an e-Series (5.x, 500 Hz).
    ``port=0`` binds an ephemeral port (see :attr:`port`). ``max_pending`` bounds what is
    queued for a client that does not read; beyond it the client is dropped.
    """

    def __init__(
        self,
        backend: RobotBackend,
        host: str = "127.0.0.1",
        port: int = 30004,
        *,
        dashboard_port: int | None = 29999,
        series: str = "e",
        program_running: bool = True,
        unlock_delay: float = 5.0,
        max_pending: int = 64 * 1024,
        clock: Clock | None = None,
    ) -> None:
        if series not in SERIES_VERSIONS:
            raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
        if not host.startswith("127."):
            raise ValueError(f"the simulated controller binds loopback only, not {host!r}")
        self.backend = backend
        self.host = host
        self.series = series
        self.version, self.rate = SERIES_VERSIONS[series]
        self.program_running = program_running
        self.unlock_delay = unlock_delay
        self.max_pending = max_pending
        self.clock = clock or WallClock()
        self._requested = (port, dashboard_port)
        self.port = port
        self.dashboard_port = dashboard_port
        self._lock = threading.RLock()
        self._conns: list[_Conn] = []
        self._input_owner: dict[str, _Conn] = {}
        self.inputs: dict[str, Any] = {n: _default(k) for n, k in INPUT_VARIABLES.items()}
        self.registers: dict[str, Any] = {
            n: _default(k) for n, k in OUTPUT_VARIABLES.items() if n.startswith("output_")
        }
        self.program = _Program(self.inputs, self.registers)
        self._forced: SafetyState | None = None
        self._stopped_at = 0.0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._error: BaseException | None = None
        self._listeners: list[socket.socket] = []
        self._last_pose = np.zeros(6)
        #: Ground truth of the last 20 s: ``actual_q`` + ``actual_TCP_pose`` per cycle,
        #: stamped with the ``timestamp`` the clients receive.
        self.history = SampleRingBuffer(int(self.rate * 20), 12)
        #: Counters for tests and benchmarks.
        self.cycles = 0
        self.late_cycles = 0
        self.dropped_clients: list[str] = []
        self._dropped = threading.Event()
        self.text_messages: list[tuple[str, str, int]] = []

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> SimURController:
        port, dash = self._requested
        rtde_sock = self._listen(port)
        self.port = rtde_sock.getsockname()[1]
        if dash is not None:
            self.dashboard_port = self._listen(dash).getsockname()[1]
        self._spawn(self._control_loop, "ur-sim-control")
        self._spawn(self._io_loop, "ur-sim-io")
        return self

    def _listen(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, port))
        except OSError:
            sock.close()
            self.close()
            raise
        sock.listen(8)
        sock.setblocking(False)
        self._listeners.append(sock)
        return sock

    def _spawn(self, target: Any, name: str) -> None:
        def run() -> None:
            try:
                target()
            except BaseException as exc:  # surfaced by check() / close()
                log.exception("%s failed", name)
                self._error = self._error or exc
                self._stop.set()

        thread = threading.Thread(target=run, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def check(self) -> None:
        """Re-raise what a server thread raised."""
        if self._error is not None:
            raise RuntimeError("simulated UR controller failed") from self._error

    def close(self, timeout: float = 5.0) -> None:
        """Stop the threads, close every socket; re-raises a server thread's failure."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout)
            if thread.is_alive():
                raise RuntimeError(f"{thread.name} did not stop within {timeout} s")
        self._threads.clear()
        with self._lock:
            for conn in list(self._conns):
                self._drop(conn, None)
        for sock in self._listeners:
            sock.close()
        self._listeners.clear()
        self.check()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_dropped(self, timeout: float) -> bool:
        """Wait until a client was dropped for not reading (True) or ``timeout`` passed."""
        return self._dropped.wait(timeout)

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._conns)

    # -------------------------------------------------------------- safety controls

    def protective_stop(self) -> None:
        """What a collision or a safety-limit violation does: stop, until unlocked."""
        with self._lock:
            self.backend.stop()
            self._forced = SafetyState.PROTECTIVE_STOP
            self._stopped_at = self.clock.now()

    def emergency_stop(self, pressed: bool = True) -> None:
        """Press (or release) the emergency-stop button."""
        with self._lock:
            if pressed:
                self.backend.stop()
                self._forced = SafetyState.EMERGENCY_STOP
            elif self._forced is SafetyState.EMERGENCY_STOP:
                self._forced = None

    def safety_state(self) -> SafetyState:
        with self._lock:
            states = [self.backend.safety_state(), self._forced or SafetyState.NORMAL]
        order = [
            SafetyState.EMERGENCY_STOP,
            SafetyState.PROTECTIVE_STOP,
            SafetyState.LINK_LOST,
            SafetyState.NORMAL,
        ]
        return min(states, key=order.index)

    # ---------------------------------------------------------------- control loop

    def _control_loop(self) -> None:
        dt = 1.0 / self.rate
        deadline = self.clock.now()
        while not self._stop.is_set():
            deadline += dt
            step = dt
            now = self.clock.now()
            if now > deadline + dt:  # missed whole cycles: count them, never burst, but
                missed = int((now - deadline) / dt)  # keep the timestamp on real time
                self.late_cycles += missed
                deadline += missed * dt
                step += missed * dt
            self.clock.sleep_until(deadline)
            with self._lock:
                self.backend.advance(step)
                safe = self.safety_state() is SafetyState.NORMAL
                if self.program_running:
                    self.program.step(self.backend, step, safe)
                self.cycles += 1
                values = self._state(dt)
                for conn in list(self._conns):
                    self._stream(conn, values)

    def _state(self, dt: float) -> dict[str, Any]:
        b = self.backend
        q = tuple(float(v) for v in b.joint_positions())
        qd = tuple(float(v) for v in b.joint_velocities())
        pose = np.asarray(b.tool_pose(), dtype=float)
        speed = (
            tuple(float(v) for v in (pose - self._last_pose) / dt)
            if self.cycles > 1
            else (0.0,) * 6
        )
        self._last_pose = pose
        self.history.append(np.concatenate([q, pose])[None, :], np.array([float(b.now())]))
        mode, bits = _SAFETY.get(self.safety_state(), _SAFETY[SafetyState.PROTECTIVE_STOP])
        pose_t = tuple(float(v) for v in pose)
        values: dict[str, Any] = {
            "timestamp": float(b.now()),
            "actual_q": q,
            "target_q": q,
            "actual_qd": qd,
            "target_qd": qd,
            "actual_TCP_pose": pose_t,
            "target_TCP_pose": pose_t,
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "robot_mode": _ROBOT_MODE_RUNNING,
            "joint_mode": (_JOINT_MODE_RUNNING,) * 6,
            "safety_mode": mode,
            "safety_status": mode,
            "safety_status_bits": bits,
            "robot_status_bits": 0b0011 if self.program_running else 0b0001,
            "runtime_state": _RUNTIME_PLAYING if self.program_running else _RUNTIME_STOPPED,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_execution_time": 0.1,
            "joint_temperatures": (32.0,) * 6,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "actual_joint_voltage": (47.8,) * 6,
            "tool_mode": 0,
        }
        values.update(self.registers)
        for name, value in self.inputs.items():
            if name.startswith(("input_int_register", "input_double_register")):
                values[name] = value
        return values

    def _stream(self, conn: _Conn, values: dict[str, Any]) -> None:
        if not conn.started:
            return
        for stream in conn.outputs.values():
            stream.credit += min(stream.frequency, self.rate) / self.rate
            if stream.credit >= 1.0 - 1e-9:
                stream.credit -= 1.0
                full = {n: values.get(n, _DEFAULTS[n]) for n in stream.recipe.names}
                self._send(conn, encode_packet(PacketType.DATA_PACKAGE, stream.recipe.pack(full)))

    # ------------------------------------------------------------------- sockets

    def _send(self, conn: _Conn, data: bytes) -> None:
        """Queue and flush without blocking; a client whose queue overflows is dropped."""
        with conn.lock:
            if conn.closed:
                return
            conn.pending += data
            try:
                while conn.pending:
                    sent = conn.sock.send(conn.pending)
                    del conn.pending[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                conn.closed = True
                log.info("client %s gone: %s", conn.peer, exc)
            overflow = len(conn.pending) > self.max_pending
        if overflow:
            with self._lock:
                self.dropped_clients.append(conn.peer)
                self._drop(conn, None)
                self._dropped.set()
                log.warning("dropped RTDE client %s: it stopped reading", conn.peer)

    def _drop(self, conn: _Conn, reason: str | None) -> None:
        if reason is not None:
            self._send(
                conn, encode_packet(PacketType.TEXT_MESSAGE, encode_text_message(reason, "RTDE", 0))
            )
        with conn.lock:
            conn.closed = True
            try:
                conn.sock.close()
            except OSError:
                pass
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
            for name in [n for n, owner in self._input_owner.items() if owner is conn]:
                del self._input_owner[name]

    def _io_loop(self) -> None:
        sel = selectors.DefaultSelector()
        rtde_listener = self._listeners[0]
        sel.register(rtde_listener, selectors.EVENT_READ, "rtde")
        if len(self._listeners) > 1:
            sel.register(self._listeners[1], selectors.EVENT_READ, "dashboard")
        dashboards: dict[socket.socket, bytearray] = {}
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.05):
                    tag = key.data
                    if tag in ("rtde", "dashboard"):
                        self._accept(key.fileobj, tag, sel, dashboards)  # type: ignore[arg-type]
                    elif isinstance(tag, _Conn):
                        self._read_rtde(tag, sel)
                    else:
                        self._read_dashboard(key.fileobj, dashboards, sel)  # type: ignore[arg-type]
                for key in list(sel.get_map().values()):  # retry queued output, forget dropped
                    conn = key.data
                    if isinstance(conn, _Conn):
                        if conn.closed:
                            _unregister(sel, key.fileobj)
                        elif conn.pending:
                            self._send(conn, b"")
        finally:
            for sock in dashboards:
                sock.close()
            sel.close()

    def _accept(self, listener: socket.socket, tag: str, sel: Any, dashboards: dict) -> None:
        try:
            sock, addr = listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = f"{addr[0]}:{addr[1]}"
        if tag == "rtde":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.max_pending)
            conn = _Conn(sock, peer)
            with self._lock:
                self._conns.append(conn)
            sel.register(sock, selectors.EVENT_READ, conn)
        else:
            try:
                sock.send(b"Connected: Universal Robots Dashboard Server\n")
            except OSError:
                sock.close()
                return
            dashboards[sock] = bytearray()
            sel.register(sock, selectors.EVENT_READ, "dash-conn")

    def _read_rtde(self, conn: _Conn, sel: Any) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            _unregister(sel, conn.sock)
            with self._lock:
                self._drop(conn, None)
            return
        try:
            for packet in conn.reader.feed(data):
                with self._lock:
                    self._handle(conn, packet)
        except RTDEProtocolError as exc:
            log.info("dropping RTDE client %s: %s", conn.peer, exc)
            _unregister(sel, conn.sock)
            with self._lock:
                self._drop(conn, f"protocol error: {exc}")
        except Exception as exc:  # one client's request must not take the controller down
            log.exception("request from RTDE client %s failed", conn.peer)
            _unregister(sel, conn.sock)
            with self._lock:
                self._drop(conn, f"internal error: {exc}")

    # ------------------------------------------------------------- RTDE requests

    def _handle(self, conn: _Conn, packet: Packet) -> None:
        t = packet.type
        if t == PacketType.REQUEST_PROTOCOL_VERSION:
            conn.version_ok = decode_protocol_request(packet) == PROTOCOL_VERSION
            self._send(conn, encode_accepted(t, conn.version_ok))
            return
        if t == PacketType.GET_URCONTROL_VERSION:
            expect_size(packet, 0)
            self._send(conn, encode_version_reply(self.version))
            return
        if t == PacketType.TEXT_MESSAGE:
            self.text_messages.append(decode_text_message(packet.payload))
            return
        if not conn.version_ok:
            raise RTDEProtocolError(
                f"{packet.type_name!r} before protocol version {PROTOCOL_VERSION} was accepted"
            )
        if t == PacketType.SETUP_OUTPUTS:
            frequency, names = decode_setup_outputs_request(packet)
            types = types_for(names, OUTPUT_VARIABLES)
            recipe_id = 0
            if "NOT_FOUND" not in types and conn.next_output_id < 256:
                recipe_id = conn.next_output_id
                conn.next_output_id += 1
                conn.outputs[recipe_id] = _OutputStream(
                    Recipe(recipe_id, tuple(names), tuple(types)), frequency
                )
            self._send(conn, encode_setup_reply(t, recipe_id, types))
        elif t == PacketType.SETUP_INPUTS:
            names = decode_setup_inputs_request(packet)
            types = types_for(names, INPUT_VARIABLES)
            types = [
                "IN_USE" if self._input_owner.get(n, conn) is not conn and k != "NOT_FOUND" else k
                for n, k in zip(names, types, strict=True)
            ]
            recipe_id = 0
            if not {"NOT_FOUND", "IN_USE"} & set(types) and conn.next_input_id < 256:
                recipe_id = conn.next_input_id
                conn.next_input_id += 1
                conn.inputs[recipe_id] = Recipe(recipe_id, tuple(names), tuple(types))
                for name in names:
                    self._input_owner[name] = conn
            self._send(conn, encode_setup_reply(t, recipe_id, types))
        elif t == PacketType.START:
            expect_size(packet, 0)
            conn.started = bool(conn.outputs or conn.inputs)
            self._send(conn, encode_accepted(t, conn.started))
        elif t == PacketType.PAUSE:
            expect_size(packet, 0)
            conn.started = False
            self._send(conn, encode_accepted(t, True))
        elif t == PacketType.DATA_PACKAGE:
            if not packet.payload or packet.payload[0] not in conn.inputs:
                rid = packet.payload[0] if packet.payload else None
                raise RTDEProtocolError(f"data package for unknown input recipe {rid}")
            # like a real controller, inputs apply whether or not outputs are started
            # (ur-rtde's RTDEIOInterface never sends a start)
            self.inputs.update(conn.inputs[packet.payload[0]].unpack(packet.payload))
        else:
            raise RTDEProtocolError(f"{packet.type_name!r} is a reply, not a request")

    # ----------------------------------------------------------------- dashboard

    def _read_dashboard(self, sock: socket.socket, buffers: dict, sel: Any) -> None:
        try:
            data = sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        buf = buffers[sock]
        buf += data
        if not data or len(buf) > 4096:
            _unregister(sel, sock)
            del buffers[sock]
            sock.close()
            return
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            reply, close = self._dashboard(line.decode("ascii", "replace").strip())
            try:
                sock.send(reply.encode() + b"\n")
            except OSError:
                close = True
            if close:
                _unregister(sel, sock)
                del buffers[sock]
                sock.close()
                return

    def _dashboard(self, command: str) -> tuple[str, bool]:
        """One dashboard command -> (reply line, close connection)."""
        cmd = command.lower()
        with self._lock:
            state = self.safety_state()
            if cmd == "unlock protective stop":
                if state is not SafetyState.PROTECTIVE_STOP:
                    return (
                        "Cannot unlock protective stop: the robot is not protective stopped",
                        False,
                    )
                if self.clock.now() - self._stopped_at < self.unlock_delay:
                    reply = (
                        f"Cannot unlock protective stop until {self.unlock_delay:g}s after "
                        "occurrence. Always inspect cause of protective stop before unlocking"
                    )
                    return reply, False
                self._forced = None
                self.backend.rearm()
                return "Protective stop releasing", False
        if cmd == "safetystatus":
            names = {
                SafetyState.NORMAL: "NORMAL",
                SafetyState.PROTECTIVE_STOP: "PROTECTIVE_STOP",
                SafetyState.EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP",
                SafetyState.LINK_LOST: "FAULT",
            }
            return f"Safetystatus: {names[state]}", False
        if cmd == "robotmode":
            return "Robotmode: RUNNING", False
        if cmd == "programstate":
            return ("PLAYING errloop_rtde.urp" if self.program_running else "STOPPED"), False
        if cmd == "quit":
            return "Disconnected", True
        return f"could not understand: '{command}'", False


_DEFAULTS = {n: _default(k) for n, k in OUTPUT_VARIABLES.items()}


def _unregister(sel: Any, sock: socket.socket) -> None:
    try:
        sel.unregister(sock)
    except (KeyError, ValueError):
        pass


def mujoco_controller(
    host: str = "127.0.0.1",
    port: int = 30004,
    *,
    series: str = "e",
    space: TaskSpace | None = None,
    **options: Any,
) -> SimURController:
    """A (not yet started) controller on the MuJoCo UR5, stepped at the series' rate."""
    from .mujoco_ur5 import MujocoUR5Backend

    if series not in SERIES_VERSIONS:
        raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
    space = space or TaskSpace()
    backend = MujocoUR5Backend(
        space=space,
        control_dt=1.0 / SERIES_VERSIONS[series][1],
        max_acceleration=max(space.max_acceleration, np.radians(800.0)),
    )
    return SimURController(backend, host, port, series=series, **options)
