"""The URScript program our RTDE client needs on the controller, and its register map.

``errloop_rtde.urscript`` (shipped next to this module) runs on the UR: it executes moves
that the client writes into input registers (a sequence-number handshake), reports progress
in output registers, and stops the arm when the client's heartbeat register stops changing.
The client (:mod:`.ur5_rtde`) uses the constants below and a test checks the script against
them; the simulated controller (:mod:`errloop.sims.emulators.ur_controller`) runs the script itself
in
its URScript interpreter, so client, script and simulator cannot drift apart.
Registers 24-47 are the range UR reserves for external RTDE clients.
"""

from __future__ import annotations

from importlib.resources import files

__all__ = [
    "CMD_KIND",
    "CMD_SEQ",
    "DURATION",
    "HEARTBEAT",
    "OUT_ACK",
    "OUT_DONE",
    "OUT_STATUS",
    "TARGET",
    "WATCHDOG_S",
    "Command",
    "Status",
    "script_text",
]

# client -> controller
CMD_SEQ = "input_int_register_24"  # bumped once per command; the script acts on a change
CMD_KIND = "input_int_register_25"
HEARTBEAT = "input_int_register_26"  # must change at least every WATCHDOG_S seconds
TARGET = tuple(f"input_double_register_{i}" for i in range(24, 30))  # joint angles, rad
DURATION = "input_double_register_30"  # seconds for the move

# controller -> client
OUT_ACK = "output_int_register_24"  # last command sequence number taken
OUT_DONE = "output_int_register_25"  # last move sequence number finished
OUT_STATUS = "output_int_register_26"

#: Heartbeat watchdog of the program: no change for this long stops the arm.
WATCHDOG_S = 0.25


class Command:
    MOVE_JOINTS = 1  # movej to TARGET in DURATION seconds
    STOP = 2


class Status:
    IDLE = 0
    MOVING = 1
    WATCHDOG_STOPPED = 2  # heartbeat lost; cleared when it resumes
    STOPPED = 3  # commanded stop
    REJECTED = 4  # unknown command, bad target, moving, watchdog- or safety-stopped


def script_text() -> str:
    """The URScript source to load on the controller (e.g. as a program or via port 30002)."""
    return files("errloop.devices.ur").joinpath("errloop_rtde.urscript").read_text("utf-8")
