"""A simulated UR controller: RTDE protocol v2 on TCP and a dashboard server, on the MuJoCo arm.

Real clients (ours, ``ur-rtde``) connect to it exactly as to a robot. A control loop at the
controller's rate (500 Hz e-Series, 125 Hz CB-series) paced on absolute deadlines (a thread
on the wall clock, timers of the clock in virtual time) steps the backend, runs one cycle of
the URScript program that is playing
(:mod:`errloop.sims.emulators.ur_script_program`; by default the shipped
``errloop_rtde.urscript``),
and streams each client's output recipes. Like a real controller: unknown names answer
``NOT_FOUND``, an input already taken
by another client ``IN_USE``, a name list may end with a comma, recipes are numbered from 1
in setup order, each request gets exactly one reply, input data packages apply with or
without a start, the output rate is capped by the controller series, and a client that stops
reading is dropped instead of buffered forever.

This module holds the controller itself: lifecycle, control loop, robot state and safety.
Its jobs live next to it: the RTDE sessions (:mod:`.ur_rtde_sessions`), the programs and the
scripts clients send (:mod:`.ur_programs`), the dashboard server (:mod:`.ur_dashboard`). Its
ports are a :class:`~.ur_connections.ControllerIO`: loopback sockets for ``errloop ur-sim``
(:mod:`.ur_socket_io`, the default) or the streams of an in-memory network at a lab's
address (:mod:`.ur_memory_io`, the virtual-time rehearsal); the logic is the same for both.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterable
from typing import Any, Self

import numpy as np

from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.learning.grids import Cell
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
from errloop.sims.emulators.ur_connections import (
    Channel,
    ClientConn,
    ControllerIO,
    DashboardConn,
)
from errloop.sims.emulators.ur_dashboard import BUILD_DATES, ROBOT_MODES, DashboardServer
from errloop.sims.emulators.ur_primary import (
    PRIMARY_RATE,
    RobotSnapshot,
    realtime_package,
    robot_state_package,
    version_message,
)
from errloop.sims.emulators.ur_programs import ProgramHost
from errloop.sims.emulators.ur_rtde_sessions import RTDESessions, default_value
from errloop.sims.emulators.ur_script_program import ProgramState, ScriptProgram
from errloop.sims.emulators.ur_socket_io import SocketIO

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
    queued for a client that does not read; beyond it the client is dropped. ``io`` serves
    the ports (default: loopback sockets on ``host``).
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
        io: ControllerIO | None = None,
    ) -> None:
        if series not in SERIES_VERSIONS:
            raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
        self.io = io or SocketIO(host)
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
        self._thread: threading.Thread | None = None  # the control loop on the wall clock
        self._error: BaseException | None = None
        self._stalled_until = -math.inf
        self._closing = self.clock.new_event()  # ends a stall's wait: closing wins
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
        try:
            self.port = self.io.listen(port, "rtde")
            if dash is not None:
                self.dashboard_port = self.io.listen(dash, "dashboard")
            for kind, script_port in self.script_ports.items():
                if script_port is not None:
                    self.script_ports[kind] = self.io.listen(script_port, kind)
        except BaseException:
            self.close()
            raise
        if self.clock.realtime:
            self._thread = threading.Thread(target=self._control_loop, name="ur-sim-control",
                                            daemon=True)
            self._thread.start()
        else:
            self._schedule_cycle(*self._next_cycle(self.clock.now()))
        self.io.serve(self)
        return self

    def fail(self, exc: BaseException) -> None:
        """What a loop of the controller or of its I/O died of: kept for :meth:`check`,
        and everything stops."""
        self._error = self._error or exc
        self._stop.set()

    def check(self) -> None:
        """Re-raise what a server thread raised."""
        if self._error is not None:
            raise RuntimeError("simulated UR controller failed") from self._error

    def close(self, timeout: float = 5.0) -> None:
        """Stop the loops, close every connection; re-raises a server loop's failure."""
        self._stop.set()
        self._closing.set()
        self.io.close(timeout)
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError(f"ur-sim-control did not stop within {timeout} s")
            self._thread = None
        with self._lock:
            for conn in list(self._conns):
                self._drop(conn, None)
        with self._lock:
            if self.program is not None:
                self.program.stop()
        self.check()

    def stall(self, seconds: float) -> None:
        """For ``seconds`` the controller neither cycles, reads nor sends, as its process
        would under SIGSTOP; what clients send meanwhile waits, then is read. Virtual time
        only (on the wall clock, stop the ``errloop ur-sim`` process)."""
        if self.clock.realtime:
            raise RuntimeError("stall() needs the controller on a virtual clock")
        self._stalled_until = self.clock.now() + seconds

    def wait_out_stall(self) -> None:
        """Block the calling I/O task until a stall is over or the controller closes (no
        wait without one)."""
        remaining = self._stalled_until - self.clock.now()
        if remaining > 0:
            self.clock.wait(self._closing, remaining)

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

    def _next_cycle(self, deadline: float) -> tuple[float, float]:
        """The deadline of the cycle after the one due at ``deadline``, and the arm's step
        to it: cycles missed (a late thread, a stall) are counted, never burst, and the step
        spans them, so the controller's timestamp keeps to the clock."""
        dt = 1.0 / self.rate
        deadline += dt
        step = dt
        now = self.clock.now()
        if now > deadline + dt:
            missed = int((now - deadline) / dt)
            self.late_cycles += missed
            deadline += missed * dt
            step += missed * dt
        return deadline, step

    def _control_loop(self) -> None:
        """The control loop on the wall clock: a thread paced on absolute deadlines."""
        try:
            deadline, step = self._next_cycle(self.clock.now())
            while not self._stop.is_set():
                self.clock.sleep_until(deadline)
                self._cycle(step)
                deadline, step = self._next_cycle(deadline)
        except BaseException as exc:
            log.exception("ur-sim-control failed")
            self.fail(exc)

    def _schedule_cycle(self, deadline: float, step: float) -> None:
        """The control loop in virtual time: each cycle a timer of the clock, at the very
        deadlines the thread would keep (no thread woken per cycle); a stall defers it."""

        def cycle() -> None:
            if self._stop.is_set():
                return
            if self._stalled_until > self.clock.now():
                self.clock.call_at(self._stalled_until, cycle)
                return
            try:
                self._cycle(step)
                self._schedule_cycle(*self._next_cycle(deadline))
            except BaseException as exc:
                log.exception("ur-sim-control failed")
                self.fail(exc)

        self.clock.call_at(deadline, cycle)

    def _cycle(self, step: float) -> None:
        """One control cycle: step the arm, run the program, stream to every client."""
        dt = 1.0 / self.rate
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

    # ------------------------------------------------------------------- sending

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
                    sent = conn.channel.send(conn.pending)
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
                conn.channel.close()
            except OSError:
                pass
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
            for name in [n for n, owner in self._input_owner.items() if owner is conn]:
                del self._input_owner[name]

    # ---------------------------------------------------------------- from the I/O

    def accepted(self, channel: Channel, peer: str, tag: str) -> ClientConn | DashboardConn | None:
        """A client connected on port ``tag``: its connection (None: gone already)."""
        if tag == "dashboard":
            return self._greet_dashboard(channel)
        conn = ClientConn(channel, peer, kind=tag)
        log.debug("%s client %s connected", tag, peer)
        with self._lock:
            self._conns.append(conn)
        if tag in ("primary", "secondary"):
            date = BUILD_DATES[self.version[0]]
            self._send(conn, version_message(self.version, float(self.backend.now()), date))
        return conn

    def received(self, conn: ClientConn | DashboardConn, data: bytes) -> bool:
        """Bytes from a client (b"": it closed); False once the connection is over."""
        if isinstance(conn, DashboardConn):
            return self._dashboard_received(conn, data)
        if conn.kind == "rtde":
            return self._rtde_received(conn, data)
        return self._script_received(conn, data)

    def flush(self, conn: ClientConn) -> bool:
        """Retry what is queued for ``conn``; False once it is gone (its send failed: an RTDE
        client's input registers are then free for a reconnect; a script sent on a client
        interface still runs)."""
        if conn.closed:
            if conn.kind == "rtde":
                with self._lock:
                    self._drop(conn, None)
            return False
        if conn.pending:
            self._send(conn, b"")
        return True


def mujoco_controller(
    host: str = "127.0.0.1",
    port: int = 30004,
    *,
    series: str = "e",
    space: TaskSpace | None = None,
    physics: bool = True,
    cells: Iterable[Cell] = (),
    **options: Any,
) -> SimURController:
    """A (not yet started) controller on the MuJoCo UR5, stepped at the series' rate
    (``physics=False``: the kinematic arm, which has ``cells`` as markers)."""
    if series not in SERIES_VERSIONS:
        raise ValueError(f"series {series!r}: expected one of {sorted(SERIES_VERSIONS)}")
    space = space or TaskSpace()
    backend = MujocoUR5Backend(
        space=space,
        cells=cells,
        control_dt=1.0 / SERIES_VERSIONS[series][1],
        max_acceleration=max(space.max_acceleration, np.radians(800.0)),
        physics=physics,
    )
    return SimURController(backend, host, port, series=series, **options)
