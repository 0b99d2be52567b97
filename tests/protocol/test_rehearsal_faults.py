"""Every ``--faults`` kind, mid-session, on the wall clock: the emulator side fails (robot
controller frozen, EEG outlet restarted, cuffs unplugged, a lossy network), the session's
fault policy pauses and recovers, the session finishes and every trial is recorded."""

from __future__ import annotations

import pytest
from rehearsal_support import fired_faults, lost_then_ok, paused_and_resumed_after, rehearse_faults

pytestmark = pytest.mark.timeout(400)
TRIALS = 16


def run(lab: str, spec: str, tmp_path, quick: bool = True) -> tuple[dict, list[dict], float]:
    return rehearse_faults(lab, spec, tmp_path, realtime=True, trials=TRIALS, quick=quick)


def test_every_fault_of_a_udp_lab_pauses_the_session_which_recovers_and_finishes(tmp_path):
    spec = "robot-stall@4s:0.8s,lsl-restart@10s:1s,cuffs-unplug@16s:2s,udp-loss:20%"
    summary, events, start = run("udp", spec, tmp_path)
    fired = fired_faults(summary)
    assert set(fired) == {"robot-stall", "lsl-restart", "cuffs-unplug", "udp-loss"}
    for kind, at in (("robot-stall", 4.0), ("lsl-restart", 10.0), ("cuffs-unplug", 16.0)):
        assert at <= fired[kind]["started_s"] < at + 1.0, fired[kind]

    stall = start + fired["robot-stall"]["started_s"]
    assert lost_then_ok(events, "ur5-udp", stall)[0] == "link_lost"
    paused_and_resumed_after(events, stall)
    restart = start + fired["lsl-restart"]["started_s"]
    assert lost_then_ok(events, "lsl:", restart)[0] == "stream_lost"
    unplug = start + fired["cuffs-unplug"]["started_s"]
    assert lost_then_ok(events, "cuffs:", unplug)[0] != "ok"
    links = summary["links"]
    assert fired["udp-loss"]["dropped"] > 0
    assert links["ur5-udp"]["retransmits"] > 0  # the lossy network, survived by retransmits
    assert links["ur5-udp"]["gaps"] >= 1 and links["ur5-udp"]["reconnects"] >= 1
    lsl = next(v for k, v in links.items() if k.startswith("lsl:"))
    assert lsl["gaps"] >= 1 and lsl["reconnects"] >= 1
    cuffs = next(v for k, v in links.items() if k.startswith("cuffs:"))
    assert cuffs["transport_reopens"] >= 1


@pytest.mark.parametrize("pace,spec", [
    ("quick", "robot-stall@4s:0.8s,cuffs-unplug@12s:2s"),
    ("lab", "robot-stall@15s:0.8s,cuffs-unplug@30s:2s"),  # configs/lab-rtde.toml as shipped
])
def test_a_stalled_ur_controller_and_unplugged_can_cuffs_are_survived(pace, spec, tmp_path):
    summary, events, start = run("rtde", spec, tmp_path, quick=pace == "quick")
    fired = {f["fault"].split("@")[0]: f for f in summary["rehearsal"]["faults"]}
    assert set(fired) == {"robot-stall", "cuffs-unplug"}
    stall = start + fired["robot-stall"]["started_s"]
    assert lost_then_ok(events, "ur5-rtde", stall)[0] in ("link_lost", "watchdog_stop")
    paused_and_resumed_after(events, stall)
    unplug = start + fired["cuffs-unplug"]["started_s"]
    assert lost_then_ok(events, "cuffs:", unplug)[0] != "ok"
