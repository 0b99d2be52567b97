"""Whole wall-clock sessions on ``ur5+udp://`` (a real ``errloop robot-server`` process) and
``ur5+rtde://`` (a real ``errloop ur-sim`` process) whose controller freezes for 0.8 s
(SIGSTOP, then SIGCONT) at a random moment — mid-move, between moves, as a command goes
out: the session pauses, recovers and finishes every trial, and the recording shows the
fault. Several moments per link, drawn per seed, because a claim of "any moment" held at
the moments a test chose is not the claim."""

from __future__ import annotations

import contextlib
import random
import threading

import pytest
from udp_support import KEY, robot_server

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session
from errloop.sims.emulators.process_stall import stall_for
from errloop.sims.emulators.robot_server_process import closing_counts
from errloop.sims.emulators.ur_sim_process import ur_sim_process

STALL_S = 0.8
TRIALS = 8
INTER_MOVE_S = 0.3
MOVE_S = 0.2


@contextlib.contextmanager
def controller(link: str, tmp_path):
    """(the controller process, the manipulator URL that drives it)."""
    if link == "udp":
        with robot_server(tmp_path) as (server, port):
            yield server, f"ur5+udp://127.0.0.1:{port}?key={KEY.decode()}"
    else:
        with ur_sim_process() as ur:
            yield ur.process, (f"ur5+rtde://127.0.0.1:{ur.rtde_port}"
                               f"?dashboard_port={ur.dashboard_port}")


@pytest.mark.timeout(240)
@pytest.mark.parametrize("link,seed", [("udp", 0), ("udp", 1), ("rtde", 0), ("rtde", 1)])
def test_a_controller_stall_at_a_random_moment_pauses_the_session_which_finishes(
        link, seed, tmp_path):
    rng = random.Random(f"{link}-{seed}")
    at_trial = rng.randint(2, TRIALS - 2)
    delay_s = rng.uniform(0.0, INTER_MOVE_S + MOVE_S)  # anywhere in that trial's cycle
    with controller(link, tmp_path) as (process, url):
        config = parse_config(f"""
[session]
condition = "V"
[devices]
manipulator = "{url}"
[training]
trials = {TRIALS}
inter_move_s = {INTER_MOVE_S}
[feedback]
move_duration_s = {MOVE_S}
[testing]
trials = 0
""")
        started: list[threading.Thread] = []

        def on_progress(progress) -> None:
            if progress.phase == "training" and progress.done == at_trial and not started:
                started.append(stall_for(process.pid, STALL_S, after_s=delay_s))

        result = run_session(config, realtime=True, run_dir=tmp_path / "run",
                             on_progress=on_progress)
        started[0].join(5.0)
        assert not started[0].is_alive()  # the stall happened and is over
        if link == "udp":
            assert closing_counts(process).executed >= TRIALS
    assert result.summary["training_trials"] == TRIALS
    events = load_recording(result.run_dir / "session.xdf").events
    device = f"ur5-{link}"
    conditions = [e["condition"] for e in events
                  if e["type"] == "DeviceCondition" and e["device"] == device]
    assert "link_lost" in conditions or "watchdog_stop" in conditions, conditions
    assert conditions[-1] == "ok"  # and it came back
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"]
    assert "control.paused" in phases
    assert phases.index("control.paused") < len(phases) - 1 - phases[::-1].index(
        "control.running")
    assert phases[-1] == "done"
    moves = {e["trial"] for e in events if e["type"] == "MoveCommanded"}
    assert moves == set(range(1, TRIALS + 1))  # nothing lost
    arrived = {e["trial"] for e in events if e["type"] == "ArrivalEvent"}
    assert arrived >= set(range(1, TRIALS + 1))
