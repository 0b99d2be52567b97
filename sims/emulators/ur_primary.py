"""Packages of the UR client interfaces: primary/secondary (30001/30002), real-time (30003).

All big endian. Primary and secondary stream a ``ROBOT_STATE`` package (type 16) at 10 Hz:
an ``int32`` length and a type byte, then sub-packages (each ``int32`` length + type byte):
robot mode data (0), joint data (1), cartesian info (4). On connect they send a version
message (``ROBOT_MESSAGE`` 20, message type 3); a program's runtime exception goes out as
message type 10 with its line. The real-time interface sends one ``int32`` length plus
doubles per control cycle (1220 bytes e-Series, 1116 bytes CB3). Which sub-packages are sent
and their layouts follow the e-Series/CB3 client interface guide closely enough for UR's
client library and ur_rtde, which read them by length and type.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PRIMARY_RATE",
    "RobotSnapshot",
    "realtime_package",
    "robot_state_package",
    "runtime_exception_message",
    "script_complete",
    "text_message",
    "version_message",
]

#: Robot-state packages per second on 30001/30002.
PRIMARY_RATE = 10.0
ROBOT_STATE, ROBOT_MESSAGE = 16, 20
_VERSION, _RUNTIME_EXCEPTION, _TEXT = 3, 10, 0
_SOURCE_CONTROLLER = -2
_REALTIME_DOUBLES = {5: 152, 3: 139}


@dataclass(frozen=True)
class RobotSnapshot:
    """One control cycle's state, as every interface reports it."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    q_target: np.ndarray
    qd_target: np.ndarray
    tcp: np.ndarray
    tcp_speed: np.ndarray
    tcp_offset: np.ndarray
    robot_mode: int
    safety_mode: int
    program_running: bool
    program_paused: bool
    protective_stopped: bool
    emergency_stopped: bool
    speed_scaling: float = 1.0


def _package(kind: int, body: bytes) -> bytes:
    return struct.pack(">iB", len(body) + 5, kind) + body


def version_message(version: tuple[int, int, int, int], t: float, date: str) -> bytes:
    major, minor, bugfix, build = version
    name = b"URControl"
    body = struct.pack(">QbB", int(t * 1e6), _SOURCE_CONTROLLER, _VERSION)
    body += struct.pack(">B", len(name)) + name
    body += struct.pack(">BBii", major, minor, bugfix, build) + date.encode("ascii")
    return _package(ROBOT_MESSAGE, body)


def runtime_exception_message(t: float, line: int, column: int, text: str) -> bytes:
    body = struct.pack(">QbBii", int(t * 1e6), _SOURCE_CONTROLLER, _RUNTIME_EXCEPTION, line, column)
    return _package(ROBOT_MESSAGE, body + text.encode("utf-8", "replace"))


def text_message(t: float, text: str) -> bytes:
    body = struct.pack(">QbB", int(t * 1e6), _SOURCE_CONTROLLER, _TEXT)
    return _package(ROBOT_MESSAGE, body + text.encode("utf-8", "replace"))


def robot_state_package(s: RobotSnapshot) -> bytes:
    mode = struct.pack(
        ">Q???????BBdddB",
        int(s.t * 1e6),
        True,  # real robot connected
        True,  # real robot enabled
        s.robot_mode >= 4,  # power on
        s.emergency_stopped,
        s.protective_stopped,
        s.program_running,
        s.program_paused,
        s.robot_mode,
        0,  # control mode: position
        1.0,  # target speed fraction
        s.speed_scaling,
        1.0,  # target speed fraction limit
        0,
    )
    joints = b"".join(
        struct.pack(">dddffffB", q, qt, qd, 0.0, 48.0, 32.0, 0.0, 253)
        for q, qt, qd in zip(s.q, s.q_target, s.qd, strict=True)
    )
    cartesian = struct.pack(">12d", *s.tcp, *s.tcp_offset)
    body = _package(0, mode) + _package(1, joints) + _package(4, cartesian)
    return _package(ROBOT_STATE, body)


def realtime_package(s: RobotSnapshot, major: int) -> bytes:
    zeros6 = np.zeros(6)
    values = np.concatenate(
        [
            [s.t], s.q_target, s.qd_target, zeros6, zeros6, zeros6, s.q, s.qd, zeros6, zeros6,
            s.tcp, s.tcp_speed, zeros6, s.tcp, s.tcp_speed, [0.0], np.full(6, 32.0),
            [s.t, 0.0, float(s.robot_mode)], np.full(6, 253.0), [float(s.safety_mode)], zeros6,
            np.zeros(3), zeros6, [s.speed_scaling, 0.0, 0.0, 0.0, 48.0, 48.0, 0.0],
            np.full(6, 47.8), [0.0, 2.0 if s.program_running else 1.0],
        ]
    )  # fmt: skip
    n = _REALTIME_DOUBLES[5 if major >= 5 else 3]
    values = np.concatenate([values, np.zeros(n - len(values))])
    return struct.pack(">i", 4 + 8 * n) + values.astype(">f8").tobytes()


def script_complete(text: str) -> bool:
    """Every ``def``/``thread``/``if``/``while`` of ``text`` has its ``end`` (and a newline)."""
    depth = 0
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        first = words[0].rstrip(":(")
        if first in ("def", "thread", "sec", "if", "while"):
            depth += 1
        elif first == "end":
            depth -= 1
    return depth <= 0 and text.endswith("\n")
