"""A real-time VT session whose cuffs are the serial driver talking to the emulator on a pty."""

from __future__ import annotations

import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import PtyCuffEmulator


@pytest.mark.timeout(120)
def test_session_records_what_was_felt(tmp_path):
    controller = CuffController(WallClock(), drift_ppm=-80.0)
    with PtyCuffEmulator(controller, tmp_path) as emulator:
        config = parse_config(f"""
[session]
condition = "VT"
[devices]
manipulator = "sim://?move_s=0.1&latency_s=0.01"
vibrotactile = "serial://{emulator.port}?baud=115200"
[training]
trials = 6
inter_move_s = 0.3
[feedback]
vibration_s = 0.1
move_duration_s = 0.1
[testing]
trials = 0
""")
        result = run_session(config, realtime=True, run_dir=tmp_path / "run")
    events = load_recording(result.run_dir / "session.xdf").events
    moves = {e["trial"]: e for e in events if e["type"] == "MoveCommanded"}
    vibrations = [e for e in events if e["type"] == "VibrationStarted"]
    assert len(vibrations) == 6 == len(moves)
    expected = {"right": {"right_wrist"}, "left": {"left_wrist"},
                "up": {"left_wrist", "right_wrist"}, "down": {"left_ankle", "right_ankle"}}
    felt = controller.felt.entries
    for v in vibrations:
        assert set(v["sites"]) == expected[moves[v["trial"]]["direction"]]
        assert moves[v["trial"]]["t"] <= v["sent_t"] <= v["t"]
        same = [f for f in felt if f.site in v["sites"] and abs(f.t - v["t"]) < 0.002]
        assert len(same) == len(v["sites"])  # felt where and when the recording says
    assert sum(len(v["sites"]) for v in vibrations) == len(felt)
