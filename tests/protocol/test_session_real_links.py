"""Whole sessions through the real link drivers in virtual time: ``ur5+udp://`` to the robot
server on the MuJoCo UR5 or ``ur5+rtde://`` to the simulated UR controller, ``serial://`` or
``can://`` to the cuff firmware, all served in memory at a lab config's addresses; a
robot-server stall mid-session pauses and recovers."""

from __future__ import annotations

import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig, parse_config
from errloop.devices.transport import MemoryNetwork
from errloop.devices.ur.robot_server import RobotServer
from errloop.devices.url import DeviceURL
from errloop.protocol.session import run_session
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.devices.manipulator import SimManipulator
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import MemoryCanCuffEmulator, MemorySerialCuffEmulator
from errloop.sims.emulators.ur_controller import SimURController
from errloop.sims.rehearsal.memory_lab import memory_controller

pytestmark = pytest.mark.timeout(300)
KEY = "lab-shared-secret"
ARMS = {"udp": f"ur5+udp://192.168.1.10:30010?key={KEY}", "rtde": "ur5+rtde://192.168.1.20"}
CUFFS = {"serial": "serial:///dev/ttyUSB0", "can": "can://socketcan/can0?node=1"}
TRIALS = 24
TESTING = 12


def lab_config(cuffs: str, seed: int = 4, inter_move_s: float = 1.2,
               move_s: float = 0.5, arm: str = "udp") -> SessionConfig:
    return parse_config(f"""
[session]
seed = {seed}
condition = "VT"
[devices]
amplifier = "sim://?subject=S01&seed={seed}"
manipulator = "{ARMS[arm]}"
vibrotactile = "{CUFFS[cuffs]}"
[training]
trials = {TRIALS}
inter_move_s = {inter_move_s}
[feedback]
move_duration_s = {move_s}
[testing]
trials = {TESTING}
route_trials = 8
""")


class Lab:
    """The lab's robot server (or UR controller) and cuff board, in memory on the session's
    clock."""

    def __init__(self, config: SessionConfig, cuffs: str, stall_at: float | None = None,
                 latency_s: float = 0.0003):
        self.config, self.cuffs, self.stall_at = config, cuffs, stall_at
        self.latency_s = latency_s
        self.server: RobotServer | SimURController | None = None
        self.boards: list = []

    def network(self, clock: Clock) -> MemoryNetwork:
        net = MemoryNetwork(clock, latency_s=self.latency_s)

        def start() -> None:
            arm = DeviceURL.parse(self.config.devices.manipulator)
            if arm.scheme == "ur5+rtde":  # as the virtual rehearsal serves it
                self.server = memory_controller(arm, self.config, clock, net)
            else:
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


def run(tmp_path, cuffs: str, name: str, stall_at: float | None = None,
        latency_s: float = 0.0003, config: SessionConfig | None = None):
    config = config or lab_config(cuffs)
    lab = Lab(config, cuffs, stall_at, latency_s)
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


def protocol_events(run_dir) -> list[dict]:
    """What the protocol did and decided, when; of what follows an arrival (an iteration's
    end, the phase after a move) only what, not when: the arm's own timing is the device's."""
    timed = {"TrialStarted", "MoveCommanded", "CursorShown", "StimulusPerceived",
             "ErrPDecision", "CalibrationFinished"}
    untimed = {"IterationEnded", "PhaseChanged"}
    return [e if e["type"] in timed else {k: v for k, v in e.items() if k != "t"}
            for e in load_recording(run_dir / "session.xdf").events
            if e["type"] in timed | untimed]


@pytest.mark.parametrize("cuffs", ["serial", "can"])
def test_on_an_ideal_network_the_real_drivers_run_the_session_the_sim_devices_do(tmp_path,
                                                                                  cuffs):
    # the paper's timing: a return to the middle fits in the interval, so the schedule
    # of trials is the protocol's alone
    config = lab_config(cuffs, inter_move_s=2.5, move_s=1.0)
    real, _ = run(tmp_path, cuffs, "real", latency_s=0.0, config=config)
    sim_config = lab_config(cuffs, inter_move_s=2.5, move_s=1.0)
    sim_config.devices.manipulator = "sim://"
    sim_config.devices.vibrotactile = "sim://?latency_s=0.002"  # the board's motor spin-up
    sim = run_session(sim_config, run_dir=tmp_path / "sim")
    assert decisions(real.run_dir) == decisions(sim.run_dir)
    assert protocol_events(real.run_dir) == protocol_events(sim.run_dir)
    for key in ("training_errors", "testing_trials", "decoder_accuracy", "calibration"):
        assert real.summary[key] == sim.summary[key], key
    # on a lab network (0.3 ms each way) opening the links takes session time (the robot
    # link's handshake, the cuffs' clock-sync pings: a few ms), and every protocol instant
    # moves with it, by that one amount
    lan, _ = run(tmp_path, cuffs, "lan", config=config)

    def training_moves(run_dir) -> list[float]:  # pre-programmed: the same in both
        return [e["t"] for e in protocol_events(run_dir)
                if e["type"] == "MoveCommanded" and e["phase"] == "training"]

    shift = {round(b - a, 6) for a, b in zip(training_moves(sim.run_dir),
                                             training_moves(lan.run_dir), strict=True)}
    assert len(shift) == 1 and 0.001 < shift.pop() < 0.05


def test_a_robot_server_stall_pauses_the_session_in_virtual_time(tmp_path):
    result, lab = run(tmp_path, "serial", "stall", stall_at=12.0)
    assert result.summary["training_trials"] == TRIALS
    events = load_recording(result.run_dir / "session.xdf").events
    conditions = [(e["device"], e["condition"]) for e in events
                  if e["type"] == "DeviceCondition"]
    assert ("ur5-udp", "link_lost") in conditions and conditions[-1] == ("ur5-udp", "ok")
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"]
    assert "control.paused" in phases and phases[-1] == "done"



#: How long ``ur5+rtde://`` takes to open on an ideal network, in session time: three cycles
#: of the 125 Hz controller (its first state package, then one heartbeat held over two
#: packages before the driver counts the program as hearing it).
RTDE_OPEN_S = 3 / 125


def test_on_an_ideal_network_the_rtde_driver_runs_the_session_the_sim_devices_do(
        tmp_path, monkeypatch):
    """The ur5+rtde:// driver against the in-memory UR controller (CB-series, as the virtual
    rehearsal serves it) runs the sim:// session bit for bit, decisions, events and learner
    results, once the sim:// arm takes as long to open as the RTDE link does
    (:data:`RTDE_OPEN_S`). That opening is the whole difference: without it every protocol
    instant of the RTDE session is 24 ms later than the sim:// one's, the simulated
    person's EEG is sampled 24 ms differently around each stimulus (the amplifier opened
    first), and calibration and decisions differ from there on."""
    config = lab_config("can", inter_move_s=2.5, move_s=1.0, arm="rtde")
    real, _ = run(tmp_path, "can", "real", latency_s=0.0, config=config)
    sim_open = SimManipulator._open

    def open_as_rtde_does(arm: SimManipulator, timeout: float) -> None:
        arm.context.clock.sleep(RTDE_OPEN_S)
        sim_open(arm, timeout)

    monkeypatch.setattr(SimManipulator, "_open", open_as_rtde_does)
    sim_config = lab_config("can", inter_move_s=2.5, move_s=1.0, arm="rtde")
    sim_config.devices.manipulator = "sim://"
    sim_config.devices.vibrotactile = "sim://?latency_s=0.002"  # the board's motor spin-up
    sim = run_session(sim_config, run_dir=tmp_path / "sim")
    assert real.summary["devices"]["manipulator"] == "ur5+rtde://192.168.1.20"
    assert decisions(real.run_dir) == decisions(sim.run_dir)
    assert protocol_events(real.run_dir) == protocol_events(sim.run_dir)
    for key in ("training_errors", "testing_trials", "decoder_accuracy", "calibration",
                "final_learner"):
        assert real.summary[key] == sim.summary[key], key
