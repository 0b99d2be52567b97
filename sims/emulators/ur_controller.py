"""A simulated UR controller: RTDE protocol v2 on TCP and a dashboard server, on the MuJoCo arm.

Real clients (ours, ``ur-rtde``) connect to it exactly as to a robot. It runs in real time: a
control loop at the controller's rate (500 Hz e-Series, 125 Hz CB-series) paced on absolute
deadlines steps the backend, runs one cycle of the URScript program that is playing
(:mod:`errloop.sims.emulators.ur_script_program`; by default the shipped ``errloop_rtde.urscript``),
and streams each client's output recipes. Like a real controller: unknown names answer
``NOT_FOUND``, an input already taken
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

from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.robot.task_space import TaskSpace
from errloop.core.runtime.clock import Clock, WallClock
from errloop.devices.base import SafetyState
from errloop.devices.ur import ur5_program as prog
from errloop.devices.ur.rtde_protocol import (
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
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.ur_dashboard import BUILD_DATES, ROBOT_MODES, dashboard_reply
from errloop.sims.emulators.ur_primary import (
    PRIMARY_RATE,
    RobotSnapshot,
    realtime_package,
    robot_state_package,
    runtime_exception_message,
    script_complete,
    version_message,
)
from errloop.sims.emulators.ur_primary import text_message as primary_text_message
from errloop.sims.emulators.ur_script_program import ProgramState, ScriptProgram
from errloop.sims.emulators.urscript import ScriptSyntaxError

__all__ = ["SERIES_VERSIONS", "SimURController", "mujoco_controller"]

log = logging.getLogger(__name__)

#: Controller series -> (version reported by ``v``, control rate in Hz).
SERIES_VERSIONS: dict[str, tuple[tuple[int, int, int, int], float]] = {
    "e": ((5, 11, 0, 108000), 500.0),
    "cb": ((3, 15, 7, 106331), 125.0),
}

_JOINT_MODE_RUNNING = 253
_RUNTIME_STATE = {ProgramState.STOPPED: 1, ProgramState.PLAYING: 2, ProgramState.PAUSED: 4}
_REQUEST_LIMIT = 8192  # no client request is longer than a full variable list
#: A program sent to a client interface runs when it is complete and no bytes came for this long.
SCRIPT_QUIET_S = 0.02
MAX_SCRIPT_BYTES = 1 << 20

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
    #: "rtde", or the client interface ("primary", "secondary", "realtime") it came in on.
    kind: str = "rtde"
    script: bytearray = field(default_factory=bytearray)  # program text being received
    script_at: float = 0.0  # clock time of its last bytes


class SimURController:
    """RTDE server (``host:port``, 30004 by default) plus dashboard server on a MuJoCo arm.

    ``program_running=True`` starts with ``errloop_rtde.urscript`` loaded and playing;
    :meth:`load_program` replaces the program, as the script ports do.

    ``series="cb"`` reports a CB3 controller (3.x, 125 Hz); ``"e"`` an e-Series (5.x, 500 Hz).
    ``port=0`` binds an ephemeral port (see :attr:`port`). ``max_pending`` bounds what is
    queued for a client that does not read; beyond it the client is dropped.
    """

    def __init__(
        self,
        backend: MujocoUR5Backend,
        host: str = "127.0.0.1",
        port: int = 30004,
        *,
        dashboard_port: int | None = 29999,
        primary_port: int | None = 30001,
        secondary_port: int | None = 30002,
        realtime_port: int | None = 30003,
        series: str = "e",
        program_running: bool = True,
        unlock_delay: float = 5.0,
        max_pending: int = 64 * 1024,
        clock: Clock | None = None,
        remote_control: bool = True,
        programs: dict[str, str] | None = None,
    ) -> None:
        if series not in SERIES_VERSIONS:
            raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
        if not host.startswith("127."):
            raise ValueError(f"the simulated controller binds loopback only, not {host!r}")
        self.backend = backend
        self.host = host
        self.series = series
        self.version, self.rate = SERIES_VERSIONS[series]
        self.unlock_delay = unlock_delay
        self.max_pending = max_pending
        self.clock = clock or WallClock()
        self._requested = (port, dashboard_port)
        self.port = port
        self.dashboard_port = dashboard_port
        #: Client interface -> port (bound ports after :meth:`start`; None: not served).
        self.script_ports: dict[str, int | None] = {
            "primary": primary_port, "secondary": secondary_port, "realtime": realtime_port
        }  # fmt: skip
        self._lock = threading.RLock()
        self._conns: list[_Conn] = []
        self._input_owner: dict[str, _Conn] = {}
        self.inputs: dict[str, Any] = {n: _default(k) for n, k in INPUT_VARIABLES.items()}
        self.registers: dict[str, Any] = {
            n: _default(k) for n, k in OUTPUT_VARIABLES.items() if n.startswith("output_")
        }
        self._written_at: dict[str, float] = {}
        self._next_primary = 0.0
        self.program: ScriptProgram | None = None
        #: Every ``textmsg``/``popup``/runtime exception of the programs: (time, source, text).
        self.program_log: list[tuple[float, str, str]] = []
        if program_running:
            self.load_program(prog.script_text(), "errloop_rtde")
        self._forced: SafetyState | None = None
        #: Clock time of the last protective stop (the dashboard refuses to unlock before
        #: ``unlock_delay`` has passed).
        self.stopped_at = 0.0
        self.robot_mode = "RUNNING"
        self.remote_control = remote_control
        #: Programs ``load`` finds by file name: the shipped one, plus ``programs``.
        self.programs: dict[str, str] = {"errloop_rtde.urp": prog.script_text()}
        self.programs.update(programs or {})
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._error: BaseException | None = None
        self._listeners: dict[socket.socket, str] = {}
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
        self.port = self._listen(port, "rtde")
        if dash is not None:
            self.dashboard_port = self._listen(dash, "dashboard")
        for kind, script_port in self.script_ports.items():
            if script_port is not None:
                self.script_ports[kind] = self._listen(script_port, kind)
        self._spawn(self._control_loop, "ur-sim-control")
        self._spawn(self._io_loop, "ur-sim-io")
        return self

    def _listen(self, port: int, tag: str) -> int:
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
        self._listeners[sock] = tag
        return sock.getsockname()[1]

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
        with self._lock:
            if self.program is not None:
                self.program.stop()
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

    # -------------------------------------------------------------------- programs

    @property
    def program_running(self) -> bool:
        program = self.program
        return program is not None and program.state is ProgramState.PLAYING

    def load_program(self, source: str, name: str) -> ScriptProgram:
        """Replace the running program and play the new one (raises on a syntax error)."""
        program = ScriptProgram(
            source,
            name,
            self.backend,
            self.inputs,
            self.registers,
            1.0 / self.rate,
            written_at=lambda n: self._written_at.get(n, 0.0),
            on_message=self._program_message,
        )
        with self._lock:
            if self.program is not None:
                self.program.stop()
            self.program = program
        return program

    def load_named_program(self, name: str) -> ScriptProgram:
        """The dashboard's ``load``: a program of :attr:`programs` (FileNotFoundError)."""
        if name not in self.programs:
            raise FileNotFoundError(name)
        program = self.load_program(self.programs[name], name.rsplit(".", 1)[0])
        program.pause()  # loaded, not yet playing
        return program

    def reload_program(self) -> ScriptProgram:
        """``play`` after a program ended starts it again from the top."""
        assert self.program is not None
        return self.load_program(self.program.source, self.program.name)

    def set_robot_mode(self, mode: str) -> None:
        """Power and brakes (``power on/off``, ``brake release``); power off stops the program."""
        with self._lock:
            self.robot_mode = mode
            if mode != "RUNNING" and self.program is not None:
                self.program.stop()

    def safe(self) -> bool:
        return self.safety_state() is SafetyState.NORMAL

    def release_protective_stop(self) -> None:
        """Unlocked (the dashboard checked the delay): the program stays paused until play."""
        with self._lock:
            self._forced = None
            self.backend.rearm()

    def _program_message(self, text: str, source: str, line: int | None = None) -> None:
        """Log a program message and send it to the primary/secondary clients."""
        t = float(self.backend.now())
        log.info("program %s: %s", source, text)
        self.program_log.append((t, source, text))
        if source == "runtime":
            if line is None:
                error = None if self.program is None else self.program.error
                line = 0 if error is None else error.line
            package = runtime_exception_message(t, line, 0, text)
        else:
            package = primary_text_message(t, text)
        for conn in self._script_conns():
            if conn.kind in ("primary", "secondary"):
                self._send(conn, package)

    # -------------------------------------------------------------- safety controls

    def protective_stop(self) -> None:
        """What a collision or a safety-limit violation does: stop, until unlocked."""
        with self._lock:
            self.backend.stop()
            self._forced = SafetyState.PROTECTIVE_STOP
            self.stopped_at = self.clock.now()
            if self.program is not None:
                self.program.pause()

    def emergency_stop(self, pressed: bool = True) -> None:
        """Press (or release) the emergency-stop button."""
        with self._lock:
            if pressed:
                self.backend.stop()
                self._forced = SafetyState.EMERGENCY_STOP
                if self.program is not None:
                    self.program.pause()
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
                if self.program is not None:
                    if self.safety_state() is not SafetyState.NORMAL:
                        self.program.pause()
                    self.program.cycle()
                self.cycles += 1
                values = self._state(dt)
                snapshot = self._snapshot(values)
                primary_due = snapshot.t >= self._next_primary - 1e-9  # 10 Hz of controller time
                if primary_due:
                    self._next_primary = (
                        np.floor(snapshot.t * PRIMARY_RATE + 1e-6) + 1
                    ) / PRIMARY_RATE
                for conn in list(self._conns):
                    if conn.kind == "rtde":
                        self._stream(conn, values)
                    elif conn.kind == "realtime":
                        self._send(conn, realtime_package(snapshot, self.version[0]))
                    elif primary_due:
                        self._send(conn, robot_state_package(snapshot))

    def _state(self, dt: float) -> dict[str, Any]:
        b = self.backend
        q = tuple(float(v) for v in b.joint_positions())
        qd = tuple(float(v) for v in b.joint_velocities())
        target_q, target_qd = (tuple(float(v) for v in x) for x in b.commanded())
        program = self.program
        state = ProgramState.STOPPED if program is None else program.state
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
            "target_q": target_q,
            "actual_qd": qd,
            "target_qd": target_qd,
            "actual_TCP_pose": pose_t,
            "target_TCP_pose": pose_t,
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "robot_mode": ROBOT_MODES[self.robot_mode],
            "joint_mode": (_JOINT_MODE_RUNNING,) * 6,
            "safety_mode": mode,
            "safety_status": mode,
            "safety_status_bits": bits,
            "robot_status_bits": 0b0011 if state is ProgramState.PLAYING else 0b0001,
            "runtime_state": _RUNTIME_STATE[state],
            "script_control_line": 0 if program is None else program.line,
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

    def _snapshot(self, values: dict[str, Any]) -> RobotSnapshot:
        program = self.program
        state = ProgramState.STOPPED if program is None else program.state
        safety = self.safety_state()
        return RobotSnapshot(
            t=values["timestamp"],
            q=np.asarray(values["actual_q"]),
            qd=np.asarray(values["actual_qd"]),
            q_target=np.asarray(values["target_q"]),
            qd_target=np.asarray(values["target_qd"]),
            tcp=np.asarray(values["actual_TCP_pose"]),
            tcp_speed=np.asarray(values["actual_TCP_speed"]),
            tcp_offset=np.zeros(6),
            robot_mode=values["robot_mode"],
            safety_mode=values["safety_mode"],
            program_running=state is ProgramState.PLAYING,
            program_paused=state is ProgramState.PAUSED,
            protective_stopped=safety is SafetyState.PROTECTIVE_STOP,
            emergency_stopped=safety is SafetyState.EMERGENCY_STOP,
        )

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
        """Queue and flush without blocking; an RTDE client whose queue overflows is dropped.

        A client interface (30001-30003) keeps its connection when it does not read (ur_rtde
        sends programs there and never reads): its state packages are skipped instead.
        """
        with conn.lock:
            if conn.closed:
                return
            if conn.kind != "rtde" and len(conn.pending) + len(data) > self.max_pending:
                data = b""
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
        for sock, tag in self._listeners.items():
            sel.register(sock, selectors.EVENT_READ, tag)
        dashboards: dict[socket.socket, bytearray] = {}
        try:
            while not self._stop.is_set():
                receiving = [c for c in self._script_conns() if c.script]
                for key, _ in sel.select(timeout=SCRIPT_QUIET_S / 2 if receiving else 0.05):
                    tag = key.data
                    if isinstance(tag, str) and tag != "dash-conn":
                        self._accept(key.fileobj, tag, sel, dashboards)  # type: ignore[arg-type]
                    elif isinstance(tag, _Conn) and tag.kind == "rtde":
                        self._read_rtde(tag, sel)
                    elif isinstance(tag, _Conn):
                        self._read_script(tag, sel)
                    else:
                        self._read_dashboard(key.fileobj, dashboards, sel)  # type: ignore[arg-type]
                for conn in receiving:
                    self._take_script(conn)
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
        if tag == "dashboard":
            try:
                sock.send(b"Connected: Universal Robots Dashboard Server\n")
            except OSError:
                sock.close()
                return
            dashboards[sock] = bytearray()
            sel.register(sock, selectors.EVENT_READ, "dash-conn")
            return
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.max_pending)
        conn = _Conn(sock, peer, kind=tag)
        log.debug("%s client %s connected", tag, peer)
        with self._lock:
            self._conns.append(conn)
        sel.register(sock, selectors.EVENT_READ, conn)
        if tag in ("primary", "secondary"):
            date = BUILD_DATES[self.version[0]]
            self._send(conn, version_message(self.version, float(self.backend.now()), date))

    def _script_conns(self) -> list[_Conn]:
        with self._lock:
            return [c for c in self._conns if c.kind != "rtde"]

    def _read_script(self, conn: _Conn, sel: Any) -> None:
        """Program text on a client interface; it runs once complete and the sender paused."""
        data = _receive(conn.sock)
        if data is None:
            return
        if not data:
            _unregister(sel, conn.sock)
            self._take_script(conn, closing=True)
            with self._lock:
                self._drop(conn, None)
            return
        conn.script += data
        conn.script_at = self.clock.now()
        if len(conn.script) > MAX_SCRIPT_BYTES:
            log.warning("script from %s longer than %d bytes: dropped", conn.peer, MAX_SCRIPT_BYTES)
            conn.script.clear()

    def _take_script(self, conn: _Conn, closing: bool = False) -> None:
        if not conn.script:
            return
        text = conn.script.decode("utf-8", "replace")
        quiet = self.clock.now() - conn.script_at >= SCRIPT_QUIET_S
        if not (closing or (quiet and script_complete(text))):
            return
        conn.script.clear()
        log.debug("%d bytes of script from %s client %s", len(text), conn.kind, conn.peer)
        self.run_script(text)

    def run_script(self, text: str) -> ScriptProgram | None:
        """Script text from a client interface replaces the running program, as on the robot.

        A program that is not URScript stops the running one and is reported as the robot
        reports it (a runtime exception message naming the line); it returns None.
        """
        with self._lock:
            try:
                program = self.load_program(text, _program_name(text))
            except ScriptSyntaxError as exc:
                if self.program is not None:
                    self.program.stop()
                self._program_message(f"syntax error: {exc}", "runtime", exc.line)
                return None
            if self.robot_mode != "RUNNING" or not self.safe():
                program.stop()
                self._program_message("the robot cannot run a program now", "runtime", 0)
            return program

    def _read_rtde(self, conn: _Conn, sel: Any) -> None:
        data = _receive(conn.sock)
        if data is None:
            return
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
            values = conn.inputs[packet.payload[0]].unpack(packet.payload)
            self.inputs.update(values)
            now = float(self.backend.now())
            for name in values:
                self._written_at[name] = now
        else:
            raise RTDEProtocolError(f"{packet.type_name!r} is a reply, not a request")

    # ----------------------------------------------------------------- dashboard

    def _read_dashboard(self, sock: socket.socket, buffers: dict, sel: Any) -> None:
        data = _receive(sock)
        if data is None:
            return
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
        with self._lock:
            return dashboard_reply(self, command)


_DEFAULTS = {n: _default(k) for n, k in OUTPUT_VARIABLES.items()}


def _receive(sock: socket.socket) -> bytes | None:
    """What arrived (b"" when the peer closed or the link broke; None: nothing yet)."""
    try:
        return sock.recv(65536)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return b""


def _program_name(text: str) -> str:
    """What ``programState`` calls a script: its first ``def``, as the controller does."""
    for line in text.splitlines():
        words = line.split()
        if len(words) > 1 and words[0] == "def":
            return words[1].split("(", 1)[0]
    return "script"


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
    if series not in SERIES_VERSIONS:
        raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
    space = space or TaskSpace()
    backend = MujocoUR5Backend(
        space=space,
        control_dt=1.0 / SERIES_VERSIONS[series][1],
        max_acceleration=max(space.max_acceleration, np.radians(800.0)),
    )
    return SimURController(backend, host, port, series=series, **options)
