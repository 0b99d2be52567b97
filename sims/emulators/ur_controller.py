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

This module holds the controller itself: lifecycle, control loop, robot state, safety and the
sockets. Its jobs live next to it: the RTDE sessions (:mod:`.ur_rtde_sessions`), the programs
and the scripts clients send (:mod:`.ur_programs`), the dashboard server (:mod:`.ur_dashboard`).
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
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
    PacketType,
    SafetyMode,
    encode_packet,
    encode_text_message,
)
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.ur_connections import ClientConn, unregister
from errloop.sims.emulators.ur_dashboard import BUILD_DATES, ROBOT_MODES, DashboardServer
from errloop.sims.emulators.ur_primary import (
    PRIMARY_RATE,
    RobotSnapshot,
    realtime_package,
    robot_state_package,
    version_message,
)
from errloop.sims.emulators.ur_programs import SCRIPT_QUIET_S, ProgramHost
from errloop.sims.emulators.ur_rtde_sessions import RTDESessions, default_value
from errloop.sims.emulators.ur_script_program import ProgramState, ScriptProgram

__all__ = ["SERIES_VERSIONS", "SimURController", "mujoco_controller"]

log = logging.getLogger(__name__)

#: Controller series -> (version reported by ``v``, control rate in Hz).
SERIES_VERSIONS: dict[str, tuple[tuple[int, int, int, int], float]] = {
    "e": ((5, 11, 0, 108000), 500.0),
    "cb": ((3, 15, 7, 106331), 125.0),
}

_JOINT_MODE_RUNNING = 253
_RUNTIME_STATE = {ProgramState.STOPPED: 1, ProgramState.PLAYING: 2, ProgramState.PAUSED: 4}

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


class SimURController(RTDESessions, ProgramHost, DashboardServer):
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
        self._conns: list[ClientConn] = []
        self._input_owner: dict[str, ClientConn] = {}
        self.inputs: dict[str, Any] = {n: default_value(k) for n, k in INPUT_VARIABLES.items()}
        self.registers: dict[str, Any] = {
            n: default_value(k) for n, k in OUTPUT_VARIABLES.items() if n.startswith("output_")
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

    # ---------------------------------------------------------------- robot modes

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

    # ------------------------------------------------------------------- sockets

    def _send(self, conn: ClientConn, data: bytes) -> None:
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

    def _drop(self, conn: ClientConn, reason: str | None) -> None:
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
                    elif isinstance(tag, ClientConn) and tag.kind == "rtde":
                        self._read_rtde(tag, sel)
                    elif isinstance(tag, ClientConn):
                        self._read_script(tag, sel)
                    else:
                        self._read_dashboard(key.fileobj, dashboards, sel)  # type: ignore[arg-type]
                for conn in receiving:
                    self._take_script(conn)
                for key in list(sel.get_map().values()):  # retry queued output, forget dropped
                    conn = key.data
                    if isinstance(conn, ClientConn):
                        if conn.closed:  # its send failed: the client is gone
                            unregister(sel, key.fileobj)
                            if conn.kind == "rtde":  # (a script sent there still runs)
                                with self._lock:  # its input registers free for a reconnect
                                    self._drop(conn, None)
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
            self._greet_dashboard(sock, sel, dashboards)
            return
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.max_pending)
        conn = ClientConn(sock, peer, kind=tag)
        log.debug("%s client %s connected", tag, peer)
        with self._lock:
            self._conns.append(conn)
        sel.register(sock, selectors.EVENT_READ, conn)
        if tag in ("primary", "secondary"):
            date = BUILD_DATES[self.version[0]]
            self._send(conn, version_message(self.version, float(self.backend.now()), date))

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
