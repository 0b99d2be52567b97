"""A UR5 over RTDE: the ``ur5+rtde://HOST`` manipulator and a RobotBackend on a real controller.

Both talk to the controller through :class:`URProgramLink`: the RTDE state stream, the
register handshake of the shipped URScript program (:mod:`.ur5_program`, which must be
running on the controller), a heartbeat that keeps the program's watchdog quiet, and the
dashboard server (port 29999) to unlock a protective stop, which URScript cannot do.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Self

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpace, TaskSpaceError
from errloop.core.runtime.clock import Clock, WallClock
from errloop.core.runtime.events import (
    ArrivalEvent,
    Condition,
    DeviceCondition,
    MovementOnset,
)
from errloop.devices.base import (
    DeviceContext,
    DeviceError,
    Manipulator,
    ManipulatorState,
    SafetyState,
)
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.reliable import ClockLock
from errloop.devices.transport import ByteStream, Network, RealNetwork, TransportError
from errloop.devices.ur import ur5_program as prog
from errloop.devices.ur.robot_backend import RobotBackend
from errloop.devices.ur.rtde import RTDEClient, RTDEError
from errloop.devices.ur.rtde_protocol import SafetyMode
from errloop.devices.url import DeviceURL

__all__ = [
    "UR5RTDE",
    "CommandLinkLost",
    "CommandRejected",
    "RTDERobotBackend",
    "URProgramLink",
    "safety_from_bits",
]

log = logging.getLogger(__name__)

#: The robot-state part of the output recipe (what any RTDE client of the arm reads).
STATE_OUTPUTS = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
)
OUTPUTS = (
    *STATE_OUTPUTS,
    prog.OUT_ACK,
    prog.OUT_DONE,
    prog.OUT_STATUS,
    prog.HEARTBEAT,  # the beat the controller holds: tells when the program hears this side
)
COMMAND_INPUTS = (prog.CMD_SEQ, prog.CMD_KIND, *prog.TARGET, prog.DURATION)
#: Heartbeats per second; a few per watchdog period so one late packet does not trip it.
HEARTBEAT_HZ = 50.0
#: Slowest state stream that still carries enough heartbeats (they are sent on packages).
MIN_FREQUENCY = 20.0
#: ``runtime_state`` of a paused program (a safety stop pauses it; the dashboard plays it).
RUNTIME_PAUSED = 4

_EMERGENCY_BITS = (
    (1 << SafetyMode.BIT_SYSTEM_EMERGENCY_STOPPED)
    | (1 << SafetyMode.BIT_ROBOT_EMERGENCY_STOPPED)
    | (1 << SafetyMode.BIT_EMERGENCY_STOPPED)
)
_PROTECTIVE_BITS = (
    (1 << SafetyMode.BIT_PROTECTIVE_STOPPED)
    | (1 << SafetyMode.BIT_SAFEGUARD_STOPPED)
    | (1 << SafetyMode.BIT_VIOLATION)
    | (1 << SafetyMode.BIT_FAULT)
)


class CommandRejected(DeviceError, ValueError):
    """The program on the controller refused a command (a ValueError, as backends raise)."""


class CommandLinkLost(DeviceError):
    """The link went down while a command waited to be taken: whether it was is unknown."""


def safety_from_bits(bits: int) -> SafetyState:
    """``safety_status_bits`` -> the manipulator's safety state (emergency wins)."""
    if bits & _EMERGENCY_BITS:
        return SafetyState.EMERGENCY_STOP
    if bits & _PROTECTIVE_BITS:
        return SafetyState.PROTECTIVE_STOP
    return SafetyState.NORMAL


class URProgramLink:
    """RTDE client + the program's command handshake + heartbeat + dashboard unlock."""

    def __init__(
        self,
        host: str,
        port: int = 30004,
        dashboard_port: int = 29999,
        *,
        frequency: float | None = None,
        timeout: float = 2.0,
        clock: Clock | None = None,
        on_state: Callable[[dict[str, Any], float], None] | None = None,
        on_link: Callable[[bool, str], None] | None = None,
        network: Network | None = None,
    ) -> None:
        self.host, self.dashboard_port, self.timeout = host, dashboard_port, timeout
        self.clock = clock or WallClock()
        self.network = network or RealNetwork()
        self._on_state, self._on_link = on_state, on_link
        #: Heartbeats keep the program's watchdog quiet; turning them off lets it stop the arm.
        self.heartbeat = True
        self._seq = 0
        self._losses = 0  # link losses reported so far: a command in flight across one is lost
        self._down = False  # the client's last report: the link is down
        self._beat = 0
        self._next_beat = 0.0
        self._first_beat: int | None = None  # the first beat sent on this connection
        self._beat_held = False  # the previous package held a beat of this connection
        #: the program has heard this connection's heartbeat for a whole cycle and is not
        #: watchdog-stopped: a command sent now is not refused for a stale watchdog trip
        self.heard = False
        # one command at a time; waiting for it is a clock wait, so in virtual time the
        # holder (waiting for its acknowledgement) runs meanwhile
        self._cmd_lock = ClockLock(self.clock)
        self.client = RTDEClient(
            host,
            port,
            outputs=OUTPUTS,
            inputs=[COMMAND_INPUTS, (prog.HEARTBEAT,)],
            frequency=frequency,
            timeout=timeout,
            clock=self.clock,
            on_state=self._state,
            on_link=self._link,
            network=self.network,
        )

    def open(self) -> None:
        self.client.connect()
        state = self.client.wait_for(lambda v: True, self.timeout)
        if state["runtime_state"] != 2:
            self.client.close()
            raise DeviceError(
                f"{self.host}: no program is playing (runtime_state {state['runtime_state']}); "
                "load and play errloop_rtde.urscript on the controller first"
            )
        try:
            self.client.wait_for(lambda v: self.heard, self.timeout)
        except TimeoutError:
            self.client.close()
            raise DeviceError(
                f"{self.host}: the program did not hear the heartbeat within {self.timeout} s "
                f"({prog.HEARTBEAT} = {self.client.latest()[0][prog.HEARTBEAT]}); is "
                "errloop_rtde.urscript the program playing?"
            ) from None

    def close(self) -> None:
        self.client.close()

    def _state(self, values: dict[str, Any], t: float) -> None:
        self._hears(values)
        if self.heartbeat and t >= self._next_beat and self.client.connected:
            self._next_beat = t + 1.0 / HEARTBEAT_HZ
            self._beat = (self._beat + 1) % 2**31
            if self._first_beat is None:
                self._first_beat = self._beat
            try:
                self.client.send(1, {prog.HEARTBEAT: self._beat})
            except RTDEError:
                return  # the receive loop notices the broken link and reconnects
        if self._on_state is not None:
            self._on_state(values, t)

    def _hears(self, values: dict[str, Any]) -> None:
        """Track :attr:`heard`: a beat of this connection held over two packages means the
        program's watchdog has seen it change (and cleared a trip of the silent spell)."""
        first, beat = self._first_beat, int(values[prog.HEARTBEAT])
        held = first is not None and (beat - first) % 2**31 <= (self._beat - first) % 2**31
        if held and self._beat_held and values[prog.OUT_STATUS] != prog.Status.WATCHDOG_STOPPED:
            self.heard = True
        self._beat_held = held

    def _link(self, up: bool, detail: str) -> None:
        self._next_beat = 0.0
        self._first_beat, self._beat_held, self.heard = None, False, False
        if self._on_link is not None:
            self._on_link(up, detail)
        # counted once reported: a command that fails on the loss fails after its report
        self._losses += not up
        self._down = not up

    def _send(self, values: dict[str, Any], seq: int) -> None:
        """Send a command; one the client finds its link down for raises once the loss is
        reported. The client notices a loss before it reports it (on its own thread): the
        session pauses on the report, and a move that failed before it would end the
        session instead of waiting for the link to come back."""
        try:
            self.client.send(0, values)
        except RTDEError as exc:
            if self._down:
                raise
            try:
                self.client.wait_for(lambda _: self._down, self.timeout)
            except TimeoutError:
                raise exc from None
            raise CommandLinkLost(
                f"{self.host}: the RTDE link went down before command {seq} was sent"
            ) from exc

    def state(self) -> dict[str, Any]:
        values, _ = self.client.latest()
        if not values:
            raise DeviceError(f"{self.host}: no RTDE state received yet")
        return values

    def command(
        self,
        kind: int,
        target: Sequence[float] = (0.0,) * 6,
        duration: float = 0.0,
        on_seq: Callable[[int], None] | None = None,
    ) -> int:
        """Send one command, wait until the program took it; returns its sequence number.

        ``on_seq(seq)`` runs just before sending, so a caller can watch for the command's
        effects from the very first state package that shows them. A link lost before the
        program took the command raises :class:`CommandLinkLost` at once (the link's
        ``link_lost`` condition is published first).
        """
        with self._command_slot():
            self._seq = max(self._seq, int(self.state()[prog.OUT_ACK])) + 1
            seq = self._seq
            losses = self._losses
            if on_seq is not None:
                on_seq(seq)
            values: dict[str, Any] = {prog.CMD_SEQ: seq, prog.CMD_KIND: kind}
            values.update({n: float(v) for n, v in zip(prog.TARGET, target, strict=True)})
            values[prog.DURATION] = float(duration)
            self._send(values, seq)
            try:
                state = self.client.wait_for(
                    lambda v: v[prog.OUT_ACK] == seq or self._losses != losses, self.timeout
                )
            except TimeoutError:
                raise DeviceError(
                    f"{self.host}: the program did not take command {seq} within "
                    f"{self.timeout} s (safety: {self.safety().value}; a safety stop pauses "
                    "the program; is errloop_rtde.urscript playing?)"
                ) from None
            if state[prog.OUT_ACK] != seq:
                raise CommandLinkLost(
                    f"{self.host}: the RTDE link was lost before the program took command {seq}"
                )
        if state[prog.OUT_STATUS] == prog.Status.REJECTED:
            safety = safety_from_bits(state["safety_status_bits"])
            raise CommandRejected(
                f"{self.host}: command {seq} rejected by the program (safety: {safety.value}; "
                "a move is refused while moving, safety-stopped, watchdog-stopped or unreachable)"
            )
        return seq

    def safety(self) -> SafetyState:
        if not self.client.connected:
            return SafetyState.LINK_LOST
        return safety_from_bits(self.state()["safety_status_bits"])

    def unlock_protective_stop(self) -> None:
        """Ask the dashboard server to unlock, then play the program the stop paused.

        Raises with the controller's refusal. Commands written while the program was paused
        are superseded by a stop before it plays again, so no stale move runs on resume.
        """
        reply = self.dashboard("unlock protective stop")
        if not reply.startswith("Protective stop releasing"):
            raise DeviceError(f"{self.host}: protective stop not unlocked: {reply!r}")
        try:
            state = self.client.wait_for(
                lambda v: safety_from_bits(v["safety_status_bits"]) is SafetyState.NORMAL,
                self.timeout,
            )
        except TimeoutError:
            raise DeviceError(f"{self.host}: still safety-stopped after unlocking") from None
        if state["runtime_state"] == RUNTIME_PAUSED:
            self._resume()

    @contextmanager
    def _command_slot(self) -> Iterator[None]:
        wait = 2 * self.timeout + 1.0  # the holder's wait for its acknowledgement, and more
        if not self._cmd_lock.acquire(wait):
            raise DeviceError(f"{self.host}: another command held the link for {wait:g} s")
        try:
            yield
        finally:
            self._cmd_lock.release()

    def _resume(self) -> None:
        with self._command_slot():
            self._seq = max(self._seq, int(self.state()[prog.OUT_ACK])) + 1
            seq = self._seq
            values: dict[str, Any] = {prog.CMD_SEQ: seq, prog.CMD_KIND: prog.Command.STOP}
            values.update({n: 0.0 for n in prog.TARGET})
            values[prog.DURATION] = 0.0
            self.client.send(0, values)
            reply = self.dashboard("play")
            if not reply.startswith("Starting program"):
                raise DeviceError(f"{self.host}: the paused program did not play: {reply!r}")
            try:
                self.client.wait_for(lambda v: v[prog.OUT_ACK] == seq, self.timeout)
            except TimeoutError:
                raise DeviceError(
                    f"{self.host}: the program did not resume within {self.timeout} s"
                ) from None

    def dashboard(self, command: str) -> str:
        """One dashboard server command (port 29999) and its reply line."""
        deadline = self.clock.now() + self.timeout
        try:
            stream = self.network.connect((self.host, self.dashboard_port), self.timeout)
            try:
                lines = _LineReader(stream, self.clock, deadline)
                lines.readline()  # "Connected: Universal Robots Dashboard Server"
                stream.write(command.encode("ascii") + b"\n", self.timeout)
                return lines.readline().decode("ascii", "replace").strip()
            finally:
                stream.close()
        except (TransportError, TimeoutError) as exc:
            raise DeviceError(
                f"{self.host}:{self.dashboard_port}: dashboard server unreachable: {exc}"
            ) from exc


class _LineReader:
    """Lines of a byte stream, each within what is left of one deadline."""

    def __init__(self, stream: ByteStream, clock: Clock, deadline: float) -> None:
        self.stream, self.clock, self.deadline = stream, clock, deadline
        self._buffer = b""

    def readline(self) -> bytes:
        while b"\n" not in self._buffer:
            remaining = self.deadline - self.clock.now()
            if remaining <= 0:
                raise TimeoutError("timed out")
            self._buffer += self.stream.read(4096, remaining)
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line


class UR5RTDE(Manipulator):
    """A UR5 moving its tool between grid cells through the program's registers.

    Cells map to tool poses and joint angles through a :class:`TaskSpace` (the session
    config's ``[robot]`` section, as for ``sim://`` and ``errloop robot-server``), so the
    controller receives joint targets and every cell keeps the same arm posture. Onset and
    arrival are timestamped from the controller's own ``timestamp``, mapped onto the session
    clock by the smallest observed receive delay.
    """

    scheme = "ur5+rtde"
    summary = (
        "Universal Robots arm over RTDE (ur5+rtde://HOST?move_s=1.0&frequency=500"
        "&dashboard_port=29999); needs errloop_rtde.urscript playing on the controller"
    )

    #: Joint speed (rad/s, largest joint) above which the arm counts as moving.
    ONSET_SPEED = 0.01

    def __init__(
        self,
        context: DeviceContext,
        host: str,
        port: int = 30004,
        *,
        space: TaskSpace | None = None,
        dashboard_port: int = 29999,
        move_duration: float = 1.0,
        frequency: float | None = None,
        timeout: float = 2.0,
        name: str = "ur5-rtde",
    ) -> None:
        super().__init__(context, name)
        self.space = space or context.settings.space
        self.move_duration = move_duration
        #: the controller's clock on the session clock, from its state stream's stamps
        self.clock_map = DeviceClockMap(window=250)
        self._cell: Cell | None = None
        self._pending: tuple[int, Cell | None, int] | None = None  # (seq, cell, trial)
        self._onset_seen = False
        self._safety = SafetyState.NORMAL
        self._watchdog_stopped = False  # the program reports its heartbeat watchdog tripped
        #: the link was lost: the program may still run a move this side gave up on
        self._stale_move = False
        self._restoring: str | None = None  # the link is back, the program not heard yet
        self._arrived = context.clock.new_event()
        self._arrived.set()
        self._lock = threading.Lock()
        self.link = URProgramLink(
            host,
            port,
            dashboard_port,
            frequency=frequency,
            timeout=timeout,
            clock=context.clock,
            on_state=self._on_state,
            on_link=self._on_link,
            network=context.network,
        )

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"move_s", "frequency", "dashboard_port", "timeout"})
        host, port = url.require_host(30004)
        move = cls.move_duration_param(url, context)
        frequency = url.param("frequency", float, 0.0) or None
        if frequency is not None and not MIN_FREQUENCY <= frequency <= 500:
            raise url.error(
                f"parameter 'frequency'={frequency}: expected {MIN_FREQUENCY:g}-500 Hz "
                "(the heartbeat rides on the state stream and must beat the watchdog)"
            )
        return cls(
            context,
            host,
            port,
            dashboard_port=url.param("dashboard_port", int, 29999),
            move_duration=move,
            frequency=frequency,
            timeout=url.param("timeout", float, 2.0),
        )

    def _open(self, timeout: float) -> None:
        if self.context.network.wall_clock_only and not self.context.clock.realtime:
            raise DeviceError(f"{self.name} talks to a real controller: it needs a wall clock "
                              "(in virtual time, give the context an in-memory network)")
        self.link.timeout = self.link.client.timeout = min(self.link.timeout, timeout)
        self.link.open()
        self._safety = self.link.safety()

    def _close(self) -> None:
        try:
            if self.link.client.connected:
                self.link.command(prog.Command.STOP)
        except DeviceError as exc:  # closing must not fail on a refused stop; say why
            log.warning("%s: stop on close not taken: %s", self.name, exc)
        finally:
            self.link.close()
            with self._lock:  # the STOP ended a pending move: a reopened arm may move again
                self._pending = None
            self._arrived.set()

    # ----------------------------------------------------------------- motion

    def cell_position(self, cell: Cell) -> np.ndarray:
        return self.space.cell_position(cell)

    def move_to_cell(self, cell: Cell, trial: int = 0) -> None:
        self._require_open()
        try:
            q = self.space.joints_for_cell(cell)
        except TaskSpaceError as exc:
            raise DeviceError(f"{self.name}: {exc}") from exc
        self._move(q, cell, trial)

    def move_to_pose(self, position: tuple[float, float, float], trial: int = 0) -> None:
        self._require_open()
        try:
            q = self.space.joints_for_position(position)
        except TaskSpaceError as exc:
            raise DeviceError(f"{self.name}: {exc}") from exc
        self._move(q, None, trial)

    def _move(self, q: np.ndarray, cell: Cell | None, trial: int) -> None:
        if not self._arrived.is_set():
            raise DeviceError(f"{self.name}: move commanded while still moving")
        if self._stale_move:  # a move left running across a link loss would refuse this one
            self.link.command(prog.Command.STOP)
            self._stale_move = False
        q0 = np.asarray(self.link.state()["actual_q"])
        duration = self.space.move_duration(q0, q, self.move_duration)
        if duration > self.move_duration:  # limit-bound: margin for actual vs commanded q
            duration *= 1.05

        def watch(seq: int) -> None:
            with self._lock:
                self._arrived.clear()
                self._onset_seen = False
                self._cell = None
                self._pending = (seq, cell, trial)  # cell None: a move to a pose

        try:
            self.link.command(prog.Command.MOVE_JOINTS, q, duration, on_seq=watch)
        except DeviceError:
            with self._lock:
                self._pending = None
            self._arrived.set()
            raise

    def stop(self) -> None:
        self._require_open()
        self.link.command(prog.Command.STOP)
        with self._lock:
            self._pending = None
            self._arrived.set()

    def wait_until_arrived(self, timeout: float) -> bool:
        return self.context.clock.wait(self._arrived, timeout)

    def rearm(self) -> None:
        self._require_open()
        self.link.unlock_protective_stop()

    def state(self) -> ManipulatorState:
        self._require_open()
        values = self.link.state()
        return ManipulatorState(
            t=self._session_time(values["timestamp"]),
            joint_positions=tuple(values["actual_q"]),
            tool_position=tuple(values["actual_TCP_pose"][:3]),
            moving=max(abs(v) for v in values["actual_qd"]) > self.ONSET_SPEED,
            safety=self.link.safety(),
            cell=self._cell,
        )

    # --------------------------------------------------- receive-thread callbacks

    def _session_time(self, controller_t: float) -> float:
        return controller_t - self.clock_map.offset

    def _on_state(self, values: dict[str, Any], t: float) -> None:
        self.clock_map.add_arrival(values["timestamp"], t)
        bus = self.context.bus
        if self._restoring is not None:  # the link is back once the program hears it again
            if not self.link.heard:
                return
            detail, self._restoring = self._restoring, None
            self._watchdog_stopped = False  # heard implies not watchdog-stopped
            self._publish_link(True, detail)
        safety = safety_from_bits(values["safety_status_bits"])
        if safety is not self._safety:
            self._safety = safety
            bus.publish(
                DeviceCondition(
                    t=self._session_time(values["timestamp"]),
                    device=self.name,
                    condition=safety.condition,
                )
            )
        watchdog = values[prog.OUT_STATUS] == prog.Status.WATCHDOG_STOPPED
        if watchdog is not self._watchdog_stopped:
            # published before the move ends: whoever waits for the arrival finds the
            # session paused, and moves again once the heartbeat is heard again
            self._watchdog_stopped = watchdog
            bus.publish(
                DeviceCondition(
                    t=self._session_time(values["timestamp"]),
                    device=self.name,
                    condition=Condition.WATCHDOG_STOP if watchdog else Condition.OK,
                    detail="the program's watchdog stopped the arm (heartbeat late)"
                    if watchdog else "heartbeat heard again",
                )
            )
        events: list[MovementOnset | ArrivalEvent] = []
        with self._lock:
            pending = self._pending
            if pending is None:
                return
            seq, cell, trial = pending
            if values[prog.OUT_ACK] < seq:
                return  # the program has not taken the command yet
            t_event = self._session_time(values["timestamp"])
            speed = max(abs(v) for v in values["actual_qd"])
            if not self._onset_seen and speed > self.ONSET_SPEED:
                self._onset_seen = True
                events.append(MovementOnset(t=t_event, trial=trial, cell=cell))
            status = values[prog.OUT_STATUS]
            arrived = values[prog.OUT_DONE] >= seq and status != prog.Status.MOVING
            # a safety stop pauses the program, whose status stays "moving": the move is over
            halted = (
                status in (prog.Status.STOPPED, prog.Status.WATCHDOG_STOPPED)
                or safety is not SafetyState.NORMAL
            )
            if arrived:
                self._cell = cell
                events.append(ArrivalEvent(t=t_event, trial=trial, cell=cell))
            if arrived or halted:
                self._pending = None
        for event in events:
            bus.publish(event)
        if arrived or halted:
            self._arrived.set()

    def _on_link(self, up: bool, detail: str) -> None:
        self.clock_map.reset()
        if up:  # reported restored from the first package the program has heard us by:
            self._restoring = detail  # its watchdog tripped meanwhile refuses a move before
            return
        self._restoring = None
        self._publish_link(False, detail)  # first: whoever waits for the arrival finds it paused
        with self._lock:  # the pending move's end will not be seen: it is over for this side
            if self._pending is not None:
                self._stale_move = True
            self._pending = None
            self._cell = None
        self._arrived.set()

    def _publish_link(self, up: bool, detail: str) -> None:
        self.context.bus.publish(
            DeviceCondition(
                t=self.context.clock.now(),
                device=self.name,
                condition=Condition.OK if up else Condition.LINK_LOST,
                detail=detail,
            )
        )


class RTDERobotBackend(RobotBackend):
    """A real UR controller as the backend of ``errloop robot-server`` (or anything else).

    Call :meth:`open` before use and :meth:`close` after; motion goes through the shipped
    URScript program, so it must be playing on the controller.
    """

    def __init__(
        self, host: str, port: int = 30004, dashboard_port: int = 29999, timeout: float = 2.0
    ) -> None:
        self.link = URProgramLink(host, port, dashboard_port, timeout=timeout)

    @classmethod
    def from_url(cls, url: str | DeviceURL) -> RTDERobotBackend:
        """``rtde://HOST[:PORT][?dashboard_port=29999&timeout=2]``."""
        parsed = url if isinstance(url, DeviceURL) else DeviceURL.parse(url)
        if parsed.scheme != "rtde":
            raise parsed.error("expected an 'rtde://HOST' backend URL")
        parsed.check_params({"dashboard_port", "timeout"})
        host, port = parsed.require_host(30004)
        return cls(
            host,
            port,
            parsed.param("dashboard_port", int, 29999),
            parsed.param("timeout", float, 2.0),
        )

    def open(self) -> None:
        self.link.open()

    def close(self) -> None:
        self.link.close()

    def now(self) -> float:
        return float(self.link.state()["timestamp"])

    def joint_positions(self) -> np.ndarray:
        return np.array(self.link.state()["actual_q"])

    def joint_velocities(self) -> np.ndarray:
        return np.array(self.link.state()["actual_qd"])

    def tool_pose(self) -> np.ndarray:
        return np.array(self.link.state()["actual_TCP_pose"])

    def move_joints(self, q: np.ndarray, duration: float) -> None:
        self.link.command(prog.Command.MOVE_JOINTS, np.asarray(q, dtype=float), duration)

    def stop(self) -> None:
        self.link.command(prog.Command.STOP)

    def is_moving(self) -> bool:
        return self.link.state()[prog.OUT_STATUS] == prog.Status.MOVING

    def safety_state(self) -> SafetyState:
        return self.link.safety()

    def rearm(self) -> None:
        self.link.unlock_protective_stop()
