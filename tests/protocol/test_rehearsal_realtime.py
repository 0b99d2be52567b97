"""Whole wall-clock rehearsals of the shipped lab configs: every driver of the config (lsl://,
ur5+udp:// or ur5+rtde://, serial:// or can://) against its wire-level emulator, and
summary.json says which URL each one drove and what its link went through."""

from __future__ import annotations

import json

import pytest
from rehearsal_support import assert_complete, quick_lab_config

from errloop.cli.rehearsal import rehearse, with_trials
from errloop.core.runtime.config import load_config

pytestmark = pytest.mark.timeout(400)
TRIALS = 16


@pytest.mark.parametrize(("lab", "schemes"), [
    ("udp", {"amplifier": "lsl://", "manipulator": "ur5+udp://127.0.0.1:",
             "vibrotactile": "serial:///", "camera": "sim://"}),
    ("rtde", {"amplifier": "lsl://", "manipulator": "ur5+rtde://127.0.0.1:",
              "vibrotactile": "can://virtual/"}),
])
def test_a_lab_config_rehearses_on_the_wall_clock_through_its_drivers(tmp_path, lab, schemes):
    config = with_trials(load_config(quick_lab_config(lab, tmp_path)), TRIALS)
    result = rehearse(config, realtime=True, run_dir=tmp_path / "run")
    summary = json.loads((result.run_dir / "summary.json").read_text())
    assert summary["training_trials"] == TRIALS and summary["testing_trials"] == TRIALS
    devices = summary["devices"]
    assert set(devices) == set(schemes)
    for kind, prefix in schemes.items():
        assert devices[kind].startswith(prefix), devices[kind]
    assert "source_id=rehearsal-" in devices["amplifier"]
    if lab == "udp":
        assert "key=change-this-shared-key" in devices["manipulator"]  # the lab's own key
    links = summary["links"]
    assert {"gaps", "reconnects", "down_s"} <= set(next(iter(links.values())))
    cuffs = next(stats for name, stats in links.items() if name.startswith("cuffs:"))
    assert cuffs["requests"] > 0  # the cuffs were driven over their transport
    if lab == "udp":
        rtt = links["ur5-udp"]["round_trip_ms"]
        assert rtt["n"] >= TRIALS and 0 < rtt["p50"] <= rtt["p99"]
    events = assert_complete(result.run_dir, TRIALS)
    assert any(e["type"] == "VibrationStarted" for e in events)  # condition VT, real cuffs
