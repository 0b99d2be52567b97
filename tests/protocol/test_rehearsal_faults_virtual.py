"""``--faults`` in virtual time: the in-memory lab fails as the wire emulators do on the wall
clock (the robot server or the UR controller frozen as a SIGSTOPped process, the EEG outlet
taken away and published again, the cuffs' serial line or CAN node unplugged, datagrams
lost), at exactly the scheduled session times (the rtde lab's CAN cuffs unplugged:
tests/cli/test_rehearse.py); the session's fault policy pauses and recovers, the session
finishes with every trial recorded, and a seed gives the same rehearsal, faults included."""

from __future__ import annotations

import numpy as np
import pytest
from rehearsal_support import (
    fired_faults,
    lost_then_ok,
    paused_and_resumed_after,
    quick_lab_config,
    recorded_events,
    rehearse_faults,
)

from errloop.cli.rehearsal import rehearse, with_trials
from errloop.core.runtime.config import load_config
from errloop.protocol.control import SessionAborted, SessionControl
from errloop.sims.rehearsal.fault_spec import parse_faults

pytestmark = pytest.mark.timeout(300)
TRIALS = 16
SPEC = "robot-stall@4s:0.8s,cuffs-unplug@12s:2s,lsl-restart@20s:1s,udp-loss:20%"


def decisions(events: list[dict]) -> list[tuple]:
    return [(e["t"], e["trial"], e["is_error"], e["score"]) for e in events
            if e["type"] == "ErrPDecision"]


def survived_stall(events: list[dict], start: float, fired: dict) -> None:
    stall = start + fired["started_s"]
    assert lost_then_ok(events, "ur5-udp", stall)[0] == "link_lost"
    paused_and_resumed_after(events, stall)


def test_every_fault_of_a_udp_lab_in_virtual_time_is_survived_and_a_seed_repeats_it(tmp_path):
    summary, events, start = rehearse_faults("udp", SPEC, tmp_path, realtime=False,
                                             trials=TRIALS)
    assert summary["rehearsal"]["clock"] == "virtual"
    fired = fired_faults(summary)
    assert set(fired) == {"robot-stall", "cuffs-unplug", "lsl-restart", "udp-loss"}
    # on the session clock each fault lands at its time and lasts its length, exactly
    assert (fired["robot-stall"]["started_s"], fired["robot-stall"]["ended_s"]) == (4.0, 4.8)
    assert (fired["cuffs-unplug"]["started_s"], fired["cuffs-unplug"]["ended_s"]) == (12.0, 14.0)
    assert (fired["lsl-restart"]["started_s"], fired["lsl-restart"]["ended_s"]) == (20.0, 21.0)
    assert summary["devices"]["amplifier"] == "lsl://?name=gUSBamp&type=EEG"

    survived_stall(events, start, fired["robot-stall"])
    unplug = start + fired["cuffs-unplug"]["started_s"]
    assert lost_then_ok(events, "cuffs:", unplug)[0] != "ok"
    paused_and_resumed_after(events, unplug)
    links = summary["links"]
    assert fired["udp-loss"]["dropped"] > 0  # the lossy network, survived by retransmits
    assert links["ur5-udp"]["retransmits"] > 0
    assert links["ur5-udp"]["gaps"] >= 1 and links["ur5-udp"]["reconnects"] >= 1
    cuffs = next(v for k, v in links.items() if k.startswith("cuffs:"))
    assert cuffs["transport_reopens"] >= 1 and cuffs["reconnects"] >= 1
    restart = start + fired["lsl-restart"]["started_s"]
    assert lost_then_ok(events, "lsl:", restart) == ("stream_lost",
                                                     "reconnected to name='gUSBamp' and "
                                                     "type='EEG'")
    paused_and_resumed_after(events, restart)
    assert links["lsl:gUSBamp"]["gaps"] == links["lsl:gUSBamp"]["reconnects"] == 1

    again, again_events, _ = rehearse_faults("udp", SPEC, tmp_path, realtime=False,
                                             trials=TRIALS, name="again")
    assert again["rehearsal"]["faults"] == summary["rehearsal"]["faults"]
    assert decisions(again_events) == decisions(events) and decisions(events)
    assert again["final_learner"] == summary["final_learner"]
    assert again["links"] == summary["links"]


def test_a_stalled_ur_controller_in_virtual_time_is_survived_and_a_seed_repeats_it(tmp_path):
    """The rtde lab's own ur5+rtde:// driver against the simulated UR controller in memory,
    frozen mid-training: the RTDE client hears nothing for its stall timeout (0.5 s of the
    0.8 s), the session pauses, the client reconnects once the controller runs again and
    sends its recipes again, the session resumes and finishes with every trial."""
    summary, events, start = rehearse_faults("rtde", "robot-stall@4s:0.8s", tmp_path,
                                             realtime=False, trials=TRIALS)
    assert summary["devices"]["manipulator"] == "ur5+rtde://192.168.1.20"
    [fired] = summary["rehearsal"]["faults"]
    assert (fired["started_s"], fired["ended_s"]) == (4.0, 4.8)
    stall = start + 4.0
    assert lost_then_ok(events, "ur5-rtde", stall) == ("link_lost",
                                                       "reconnected, recipes sent again (1)")
    lost = next(e["t"] for e in events if e["type"] == "DeviceCondition"
                and e["device"] == "ur5-rtde" and e["condition"] == "link_lost")
    # noticed by the client within the stall: 0.5 s after the last package before it,
    # which came at most one 125 Hz cycle before the stall
    assert stall + 0.5 - 1 / 125 <= lost < stall + 0.8
    paused_and_resumed_after(events, stall)
    assert summary["links"]["ur5-rtde"]["rtde_reconnects"] == 1

    again, again_events, _ = rehearse_faults("rtde", "robot-stall@4s:0.8s", tmp_path,
                                             realtime=False, trials=TRIALS, name="again")
    assert decisions(again_events) == decisions(events) and decisions(events)
    assert again["final_learner"] == summary["final_learner"]
    assert again["links"] == summary["links"]


@pytest.mark.parametrize(("lab", "fault", "device", "lost"), [
    ("udp", "robot-stall@{}s:0.8s", "ur5-udp", "link_lost"),
    ("rtde", "robot-stall@{}s:0.8s", "ur5-rtde", "link_lost"),
    ("rtde", "lsl-restart@{}s:1s", "lsl:", "stream_lost"),
])
def test_a_fault_at_any_session_moment_is_survived(tmp_path, lab, fault, device, lost):
    """Five seeds, each with the fault at a random moment of its fifth of the ~32 s session
    (training, calibration, testing): a robot stall of the udp lab and of the rtde lab, an
    EEG outlet restart of the rtde lab (its real ur5+rtde://, lsl:// and can:// drivers in
    memory); each time link or stream lost, pause, restored, resume, done."""
    rng = np.random.default_rng(13)
    edges = np.linspace(0.5, 29.0, 6)
    for seed in range(1, 6):
        at = round(float(rng.uniform(edges[seed - 1], edges[seed])), 2)
        summary, events, start = rehearse_faults(
            lab, fault.format(at), tmp_path, realtime=False, trials=TRIALS,
            seed=seed, name=f"{lab}-{seed}")
        [fired] = summary["rehearsal"]["faults"]
        assert fired["started_s"] == at, (seed, fired)
        assert lost_then_ok(events, device, start + at)[0] == lost
        paused_and_resumed_after(events, start + at)
        assert recorded_events(tmp_path / f"{lab}-{seed}")[-1]["type"]  # the file reads back


@pytest.mark.parametrize("lab", ["udp", "rtde"])
@pytest.mark.parametrize("abort_at", [6.0, 4.4])
def test_a_session_that_ends_during_a_fault_ends_the_schedule_with_it(tmp_path, abort_at,
                                                                       lab):
    """Aborted 2 s into a 10 s stall (or 0.4 s: the link's loss not yet noticed, the move
    still waited for), with an unplug still to come at 400 s: the session ends as aborted,
    the stall ends with it (the robot server's or the UR controller's) and the unplug never
    fires (either would fail the rehearsal's close in place of the abort)."""
    config = with_trials(load_config(quick_lab_config(lab, tmp_path)), TRIALS)

    def abort_mid_stall(control: SessionControl) -> None:
        control.clock.call_at(abort_at, lambda: control.abort("operator"))

    with pytest.raises(SessionAborted, match="operator"):
        rehearse(config, run_dir=tmp_path / "run", control_hook=abort_mid_stall,
                 faults=parse_faults("robot-stall@4s:10s,cuffs-unplug@400s:2s"))
