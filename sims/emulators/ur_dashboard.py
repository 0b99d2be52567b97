"""The dashboard server (port 29999) of the simulated UR controller: commands and replies.

One line in, one line out, in the reply formats of a real controller (the ones ur_rtde's
``DashboardClient`` and Universal Robots' client library parse): ``PolyscopeVersion`` ->
``URSoftware 5.11.0.108000 (...)``, ``robotmode`` -> ``Robotmode: RUNNING``,
``programState`` -> ``PLAYING errloop_rtde.urp``, ``running`` -> ``Program running: true``,
``unlock protective stop`` -> ``Protective stop releasing`` (refused within the unlock delay).
An unknown command answers ``could not understand: '...'``, as the real server does.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import PurePosixPath
from typing import TYPE_CHECKING

from errloop.devices.base import SafetyState
from errloop.sims.emulators.ur_connections import Channel, DashboardConn
from errloop.sims.emulators.ur_script_program import ProgramState

if TYPE_CHECKING:
    from errloop.sims.emulators.ur_controller import SimURController

__all__ = ["BUILD_DATES", "ROBOT_MODES", "DashboardServer", "dashboard_reply"]

log = logging.getLogger(__name__)

#: RTDE ``robot_mode`` numbers of the dashboard's robot modes.
ROBOT_MODES = {
    "NO_CONTROLLER": -1, "DISCONNECTED": 0, "CONFIRM_SAFETY": 1, "BOOTING": 2,
    "POWER_OFF": 3, "POWER_ON": 4, "IDLE": 5, "BACKDRIVE": 6, "RUNNING": 7,
}  # fmt: skip

_SAFETY_NAMES = {
    SafetyState.NORMAL: "NORMAL",
    SafetyState.PROTECTIVE_STOP: "PROTECTIVE_STOP",
    SafetyState.EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP",
    SafetyState.LINK_LOST: "FAULT",
}
BUILD_DATES = {5: "Sep 22 2021", 3: "Nov 26 2021"}
SERIAL_NUMBER = "20205500001"


def _version(ctrl: SimURController) -> str:
    return ".".join(str(v) for v in ctrl.version)


def _program_state(ctrl: SimURController) -> str:
    program = ctrl.program
    if program is None:
        return "STOPPED <unnamed>"
    return f"{program.state.value} {program.name}.urp"


def _unlock(ctrl: SimURController) -> str:
    if ctrl.safety_state() is not SafetyState.PROTECTIVE_STOP:
        return "Cannot unlock protective stop: the robot is not protective stopped"
    if ctrl.clock.now() - ctrl.stopped_at < ctrl.unlock_delay:
        return (
            f"Cannot unlock protective stop until {ctrl.unlock_delay:g}s after occurrence. "
            "Always inspect cause of protective stop before unlocking"
        )
    ctrl.release_protective_stop()
    return "Protective stop releasing"


def _play(ctrl: SimURController) -> str:
    program = ctrl.program
    if program is None or ctrl.robot_mode != "RUNNING" or not ctrl.safe():
        return "Failed to execute: play"
    if program.state is ProgramState.STOPPED:
        program = ctrl.reload_program()
    return "Starting program" if program.play() else "Failed to execute: play"


def _pause(ctrl: SimURController) -> str:
    program = ctrl.program
    if program is None or program.state is not ProgramState.PLAYING:
        return "Failed to execute: pause"
    program.pause()
    return "Pausing program"


def _stop(ctrl: SimURController) -> str:
    program = ctrl.program
    if program is None or program.state is ProgramState.STOPPED:
        return "Failed to execute: stop"
    program.stop()
    return "Stopped"


def _load(ctrl: SimURController, path: str) -> str:
    name = PurePosixPath(path).name
    try:
        ctrl.load_named_program(name)
    except FileNotFoundError:
        return f"File not found: {path}"
    except ValueError:
        return f"Error while loading program: {path}"
    return f"Loading program: {path}"


def _power(ctrl: SimURController, on: bool) -> str:
    if on:
        if ctrl.robot_mode == "POWER_OFF":
            ctrl.set_robot_mode("IDLE")
        return "Powering on"
    ctrl.set_robot_mode("POWER_OFF")
    return "Powering off"


def _brake_release(ctrl: SimURController) -> str:
    if ctrl.robot_mode in ("IDLE", "POWER_ON"):
        ctrl.set_robot_mode("RUNNING")
    return "Brake releasing"


def _loaded(ctrl: SimURController) -> str:
    program = ctrl.program
    return (
        "No program loaded" if program is None else f"Loaded program: /programs/{program.name}.urp"
    )


_COMMANDS: dict[str, Callable[[SimURController], str]] = {
    "polyscopeversion": lambda c: f"URSoftware {_version(c)} ({BUILD_DATES[c.version[0]]})",
    "version": lambda c: _version(c),
    "robotmode": lambda c: f"Robotmode: {c.robot_mode}",
    "safetymode": lambda c: f"Safetymode: {_SAFETY_NAMES[c.safety_state()]}",
    "safetystatus": lambda c: f"Safetystatus: {_SAFETY_NAMES[c.safety_state()]}",
    "programstate": _program_state,
    "running": lambda c: f"Program running: {str(c.program_running).lower()}",
    "power on": lambda c: _power(c, True),
    "power off": lambda c: _power(c, False),
    "brake release": _brake_release,
    "unlock protective stop": _unlock,
    "close safety popup": lambda c: "closing safety popup",
    "close popup": lambda c: "closing popup",
    "is in remote control": lambda c: str(c.remote_control).lower(),
    "play": _play,
    "pause": _pause,
    "stop": _stop,
    "get serial number": lambda c: SERIAL_NUMBER,
    "get robot model": lambda c: "UR5",
    "get loaded program": _loaded,
    "isprogramsaved": lambda c: f"true {'' if c.program is None else c.program.name + '.urp'}",
    "restart safety": lambda c: "Restarting safety",
    "get operational mode": lambda c: "NONE",
}
_E_SERIES_ONLY = {"is in remote control", "get serial number", "get operational mode"}


def dashboard_reply(ctrl: SimURController, line: str) -> tuple[str, bool]:
    """One command line -> (reply line, close the connection)."""
    command = line.strip()
    key = command.lower()
    log.debug("dashboard: %r", command)
    if key == "quit":
        return "Disconnected", True
    if key.startswith("load "):
        return _load(ctrl, command[5:].strip()), False
    if key.startswith("popup "):
        return "showing popup", False
    if key.startswith("addtolog "):
        return "Added log message", False
    handler = _COMMANDS.get(key)
    if handler is None or (key in _E_SERIES_ONLY and ctrl.version[0] < 5):
        return f"could not understand: '{command}'", False
    return handler(ctrl), False


class DashboardServer:
    """The dashboard connections of the simulated controller (a mixin of
    ``SimURController``): greet, read lines, answer each with :func:`dashboard_reply`."""

    # provided by the controller
    _lock: threading.RLock

    def _greet_dashboard(self, channel: Channel) -> DashboardConn | None:
        try:
            channel.send(b"Connected: Universal Robots Dashboard Server\n")
        except OSError:
            channel.close()
            return None
        return DashboardConn(channel)

    def _dashboard_received(self, conn: DashboardConn, data: bytes) -> bool:
        """Answer each complete command line (b"": the client closed); False once closed."""
        buf = conn.buffer
        buf += data
        if not data or len(buf) > 4096:
            conn.channel.close()
            return False
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            reply, close = self._dashboard(line.decode("ascii", "replace").strip())
            try:
                conn.channel.send(reply.encode() + b"\n")
            except OSError:
                close = True
            if close:
                conn.channel.close()
                return False
        return True

    def _dashboard(self, command: str) -> tuple[str, bool]:
        with self._lock:
            return dashboard_reply(self, command)
