"""Shared pieces of the rehearsal tests: the shipped lab configs at a quick pace."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

from errloop.core.recording.session_recording import load_recording

ROOT = Path(__file__).resolve().parents[1]
#: The timing sections a quick rehearsal changes; [devices] stays as the lab wrote it.
QUICK = {"inter_move_s = 2.5": "inter_move_s = 0.5", "move_duration_s = 1.0":
         "move_duration_s = 0.3", "vibration_s = 1.0": "vibration_s = 0.3"}


def quick_lab_config(lab: str, tmp_path: Path, *, quick: bool = True) -> Path:
    """configs/lab-LAB.toml with shorter pauses and moves (unless not ``quick``: the lab's
    own pace), a unique name, output in tmp."""
    text = (ROOT / "configs" / f"lab-{lab}.toml").read_text()
    for old, new in {**(QUICK if quick else {}),
                     f'name = "lab-{lab}"': f'name = "lab-{lab}-{uuid.uuid4().hex[:8]}"',
                     'output_dir = "runs"': f'output_dir = "{tmp_path / "runs"}"'}.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / f"lab-{lab}.toml"
    path.write_text(text)
    return path


def recorded_events(run_dir: Path) -> list[dict[str, Any]]:
    return load_recording(run_dir / "session.xdf").events


def assert_complete(run_dir: Path, trials: int) -> list[dict[str, Any]]:
    """Every trial of both phases is in the recording, each with its move and arrival."""
    events = recorded_events(run_dir)
    for phase in ("training", "testing"):
        moves = {e["trial"] for e in events if e["type"] == "MoveCommanded"
                 and e["phase"] == phase}
        assert moves == set(range(1, trials + 1)), (phase, sorted(moves))
    assert len([e for e in events if e["type"] == "ArrivalEvent"]) >= 2 * trials
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"]
    assert phases[-1] == "done"
    return events
