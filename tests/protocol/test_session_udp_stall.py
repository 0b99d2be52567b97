"""A whole wall-clock session on ``ur5+udp://`` against a real ``errloop robot-server``
process that stalls for 0.8 s (SIGSTOP, then SIGCONT) mid-session: the session pauses,
recovers and finishes, and the recording shows the fault."""

from __future__ import annotations

import os
import signal
import threading

import pytest
from udp_support import KEY, robot_server

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session
from errloop.sims.emulators.robot_server_process import closing_counts

STALL_S = 0.8
TRIALS = 8


def stall(pid: int, done: threading.Event) -> None:
    """Freeze the robot server for STALL_S of wall time, as a hung robot PC would."""
    try:
        os.kill(pid, signal.SIGSTOP)
        threading.Event().wait(STALL_S)  # the fault's length: nothing to wait for but time
    finally:
        os.kill(pid, signal.SIGCONT)
        done.set()


@pytest.mark.timeout(180)
def test_a_robot_server_stall_pauses_the_session_which_recovers_and_finishes(tmp_path):
    with robot_server(tmp_path) as (server, port):
        config = parse_config(f"""
[session]
condition = "V"
[devices]
manipulator = "ur5+udp://127.0.0.1:{port}?key={KEY.decode()}"
[training]
trials = {TRIALS}
inter_move_s = 0.3
[feedback]
move_duration_s = 0.2
[testing]
trials = 0
""")
        stalled = threading.Event()
        started: list[threading.Thread] = []

        def on_progress(progress) -> None:
            if progress.phase == "training" and progress.done == 3 and not started:
                started.append(threading.Thread(target=stall, args=(server.pid, stalled)))
                started[0].start()

        result = run_session(config, realtime=True, run_dir=tmp_path / "run",
                             on_progress=on_progress)
        assert stalled.is_set()
        started[0].join(5.0)
        counts = closing_counts(server)
    assert result.summary["training_trials"] == TRIALS
    events = load_recording(result.run_dir / "session.xdf").events
    conditions = [(e["device"], e["condition"]) for e in events
                  if e["type"] == "DeviceCondition"]
    assert ("ur5-udp", "link_lost") in conditions
    assert conditions[-1] == ("ur5-udp", "ok")  # and it came back
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"]
    assert "control.paused" in phases and "control.running" in phases
    assert phases.index("control.paused") < len(phases) - 1 - phases[::-1].index(
        "control.running")
    assert phases[-1] == "done"
    arrivals = [e for e in events if e["type"] == "ArrivalEvent"]
    assert len({e["trial"] for e in arrivals}) >= TRIALS
    assert counts.executed >= TRIALS
