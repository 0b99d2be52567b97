"""Whole sessions through the real link drivers in virtual time: ``ur5+udp://`` to the robot
server on the MuJoCo UR5, ``serial://`` or ``can://`` to the cuff firmware, all served in
memory at a lab config's addresses; a robot-server stall mid-session pauses and recovers."""

from __future__ import annotations

import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig, parse_config
from errloop.devices.transport import MemoryNetwork
from errloop.devices.ur.robot_server import RobotServer
from errloop.protocol.session import run_session
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import MemoryCanCuffEmulator, MemorySerialCuffEmulator

pytestmark = pytest.mark.timeout(300)
KEY = "lab-shared-secret"
CUFFS = {"serial": "serial:///dev/ttyUSB0", "can": "can://socketcan/can0?node=1"}
TRIALS = 24
TESTING = 12


def lab_config(cuffs: str, seed: int = 4) -> SessionConfig:
    return parse_config(f"""
[session]
seed = {seed}
condition = "VT"
[devices]
amplifier = "sim://?subject=S01&seed={seed}"
manipulator = "ur5+udp://192.168.1.10:30010?key={KEY}"
vibrotactile = "{CUFFS[cuffs]}"
[training]
trials = {TRIALS}
inter_move_s = 1.2
[feedback]
move_duration_s = 0.5
[testing]
trials = {TESTING}
route_trials = 8
""")


class Lab:
    """The lab's robot server and cuff board, in memory on the session's clock."""

    def __init__(self, config: SessionConfig, cuffs: str, stall_at: float | None = None):
        self.config, self.cuffs, self.stall_at = config, cuffs, stall_at
        self.server: RobotServer | None = None
        self.boards: list = []

    def network(self, clock: Clock) -> MemoryNetwork:
        net = MemoryNetwork(clock, latency_s=0.0003)

        def start() -> None:
            backend = MujocoUR5Backend(seed=1)
            self.server = RobotServer(backend, backend.space, session_cells(self.config),
                                      KEY.encode(), host="192.168.1.10", port=30010,
                                      clock=clock, network=net)
            self.server.start()
            controller = CuffController(clock, start_latency_s=0.002)
            board = (MemorySerialCuffEmulator(controller, net, "/dev/ttyUSB0")
                     if self.cuffs == "serial" else
                     MemoryCanCuffEmulator(controller, net, "can0", interface="socketcan"))
            board.start()
            self.boards.append(board)
            net.on_close(self.server.close)
            net.on_close(board.close)
            if self.stall_at is not None:
                clock.call_at(self.stall_at, lambda: self.server.stall(0.8))

        net.on_first_use(start)
        return net


def run(tmp_path, cuffs: str, name: str, stall_at: float | None = None):
    config = lab_config(cuffs)
    lab = Lab(config, cuffs, stall_at)
    result = run_session(config, run_dir=tmp_path / name, network=lab.network)
    return result, lab


def decisions(run_dir):
    """Every ErrP decision of the session (one per testing trial: nothing is lost in memory)."""
    events = load_recording(run_dir / "session.xdf").events
    found = [(e["t"], e["trial"], e["is_error"], e["score"]) for e in events
             if e["type"] == "ErrPDecision"]
    assert len(found) == TESTING  # never two empty lists compared
    return found


@pytest.mark.parametrize("cuffs", ["serial", "can"])
def test_a_session_through_the_real_drivers_in_virtual_time(tmp_path, cuffs):
    result, lab = run(tmp_path, cuffs, "a")
    s = result.summary
    assert s["training_trials"] == TRIALS and s["testing_trials"] == TESTING
    events = load_recording(result.run_dir / "session.xdf").events
    arrivals = [e for e in events if e["type"] == "ArrivalEvent"]
    assert len(arrivals) >= TRIALS + TESTING
    vibrations = [e for e in events if e["type"] == "VibrationStarted"]
    assert len(vibrations) >= TRIALS
    assert lab.server.watchdog_stops == 0, lab.server.watchdog_log
    assert not [e for e in events if e["type"] == "DeviceCondition" and e["condition"] != "ok"]
    again, _ = run(tmp_path, cuffs, "b")  # the same seed: the same session
    assert again.summary["decoder_accuracy"] == s["decoder_accuracy"]
    assert decisions(again.run_dir) == decisions(result.run_dir)


def test_a_robot_server_stall_pauses_the_session_in_virtual_time(tmp_path):
    result, lab = run(tmp_path, "serial", "stall", stall_at=12.0)
    assert result.summary["training_trials"] == TRIALS
    events = load_recording(result.run_dir / "session.xdf").events
    conditions = [(e["device"], e["condition"]) for e in events
                  if e["type"] == "DeviceCondition"]
    assert ("ur5-udp", "link_lost") in conditions and conditions[-1] == ("ur5-udp", "ok")
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"]
    assert "control.paused" in phases and phases[-1] == "done"
