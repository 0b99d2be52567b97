"""Shared pieces of the rehearsal tests: the shipped lab configs at a quick pace, a
rehearsal under ``--faults`` and what a survived fault looks like in the recording."""

from __future__ import annotations

import dataclasses
import json
import uuid
from pathlib import Path
from typing import Any

from errloop.cli.rehearsal import rehearse, with_trials
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import load_config
from errloop.sims.rehearsal.fault_spec import parse_faults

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


def lost_then_ok(events: list[dict], device_prefix: str, after: float) -> tuple[str, str]:
    """The device's first fault after session time ``after`` and its recovery."""
    conditions = [e for e in events if e["type"] == "DeviceCondition"
                  and e["device"].startswith(device_prefix) and e["t"] >= after]
    first = next(i for i, e in enumerate(conditions) if e["condition"] != "ok")
    recovered = next(e for e in conditions[first:] if e["condition"] == "ok")
    return conditions[first]["condition"], recovered["detail"]


def paused_and_resumed_after(events: list[dict], after: float) -> None:
    phases = [(e["t"], e["phase"]) for e in events if e["type"] == "PhaseChanged"
              and e["t"] >= after]
    paused = next(i for i, (_, p) in enumerate(phases) if p == "control.paused")
    assert any(p == "control.running" for _, p in phases[paused:])


def rehearse_faults(lab: str, spec: str, tmp_path: Path, *, realtime: bool, trials: int,
                    seed: int | None = None, name: str = "run", quick: bool = True,
                    ) -> tuple[dict, list[dict], float]:
    """Rehearse the ``lab`` config (``quick``: see :func:`quick_lab_config`) under
    ``--faults spec``: its summary, its recorded events (every trial checked there) and the
    session time its training started."""
    config = with_trials(load_config(quick_lab_config(lab, tmp_path, quick=quick)), trials)
    if seed is not None:
        config = dataclasses.replace(config, session=dataclasses.replace(config.session,
                                                                          seed=seed))
    result = rehearse(config, realtime=realtime, run_dir=tmp_path / name,
                      faults=parse_faults(spec))
    summary = json.loads((result.run_dir / "summary.json").read_text())
    events = assert_complete(result.run_dir, trials)  # nothing lost
    start = next(e["t"] for e in events if e["type"] == "PhaseChanged"
                 and e["phase"] == "training")
    return summary, events, start


def fired_faults(summary: dict) -> dict[str, dict]:
    """The rehearsal's faults as fired, by kind."""
    return {f["fault"].split("@")[0].split(":")[0]: f for f in summary["rehearsal"]["faults"]}
