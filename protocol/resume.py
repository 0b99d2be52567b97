"""Resuming an interrupted session: which folder can be continued, and how a run is put
back into the state the interrupted one left.

After every trial the session snapshots the protocol state and the learners into the
recording; a resume restores the last snapshot, runs the filter over the recorded EEG,
puts the robot where it was and replays the recorded history to the devices that ask for
it (:class:`~errloop.devices.hooks.ReplaysHistory`), then continues at the snapshot's time.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.recording.session_recording import RECORDING_NAME, Recording, load_recording
from errloop.core.runtime.config import SessionConfig, parse_config, to_toml
from errloop.core.runtime.errors import SessionError
from errloop.core.runtime.events import Event, SessionResumed, event_from_dict
from errloop.core.runtime.phases import Machine
from errloop.devices.hooks import ReplaysHistory
from errloop.protocol.run_state import RunState
from errloop.protocol.steps import reposition
from errloop.protocol.training import TrainingState

__all__ = ["ResumeError", "load_resumable", "parse_config_dict", "prepare_resume"]


class ResumeError(SessionError):
    """The run folder cannot be resumed (finished, or not a session recording)."""


def parse_config_dict(data: dict[str, Any], source: str) -> SessionConfig:
    """The config stored in a recording, validated like a TOML file."""
    return parse_config(to_toml(data), source)


def load_resumable(run_dir: Path) -> tuple[Recording, SessionConfig]:
    """The recording of an unfinished session in ``run_dir`` and its config."""
    path = Path(run_dir) / RECORDING_NAME
    if not path.exists():
        raise ResumeError(f"{run_dir}: no {RECORDING_NAME} to resume")
    if (Path(run_dir) / "summary.json").exists():
        raise ResumeError(f"{run_dir}: the session finished; nothing to resume")
    rec = load_recording(path)
    return rec, parse_config_dict(rec.config, source=str(path))


def _recorded(rec: Recording, kinds: tuple[type[Event], ...], before: float) -> Iterator[Event]:
    """The recorded events of ``kinds`` before session time ``before``, in order."""
    names = {kind.__name__ for kind in kinds}
    for data in rec.events:
        if data["t"] < before and data.get("type") in names:
            yield event_from_dict({k: v for k, v in data.items() if k != "run"})


def prepare_resume(
    s: RunState, rec: Recording, snap: dict[str, Any] | None
) -> tuple[Machine, TrainingState | None, dict[str, Any] | None, SessionResumed]:
    """Restore counters, random state and EEG history; put the robot where it was.

    Returns where to continue and the :class:`SessionResumed` event to publish once the
    recording is open again.
    """
    if snap is None:
        phase, training, testing, from_t, cell = Machine.TRAINING, None, None, 0.0, (0, 0)
    else:
        s.rng.bit_generator.state = snap["rng"]
        s.reruns = snap.get("reruns", 0)
        s.decoder_hits, s.decoder_total = snap.get("decoder", (0, 0))
        phase = Machine(snap["phase"])
        training = TrainingState.from_dict(snap["training"]) if snap["training"] else None
        testing = snap["testing"]
        if testing is not None:  # an adaptive decoder replays the updates of every snapshot
            testing = {**testing, "decoder_history": [
                r["testing"]["decoder"] for r in rec.snapshots
                if r.get("testing") and r["testing"].get("decoder")]}
        if training is not None:
            from_t, cell = training.next_t, training.cell
        else:
            from_t, cell = testing["state"]["next_t"], tuple(testing["state"]["cell"])
    # the filter runs over the recorded EEG up to where the session continues; what comes
    # after arrives live, tick by tick as it did (a simulation delivers it again), so every
    # window completes at the moment it did in the interrupted run
    history = rec.eeg_t < from_t
    s.signal.feed(rec.eeg[history], rec.eeg_t[history])
    if history.any():
        s.fed_until, s.check_seam = float(rec.eeg_t[history][-1]), True
    # the training moves since the last rejected calibration (a rejection re-runs training)
    since = max((e["t"] for e in rec.events if e["type"] == "CalibrationFinished"
                 and not e["accepted"] and e["t"] < from_t), default=-np.inf)
    s.training_moves.extend((e["t"], e["is_error"]) for e in rec.events
                            if e["type"] == "MoveCommanded" and e["phase"] == Machine.TRAINING
                            and since <= e["t"] < from_t)
    robot = s.devices.manipulator.state()
    if robot.cell != cell or robot.moving:
        reposition(s.ctx, cell, s.config.training.inter_move_s + 5.0)
    # devices that depend on the history (a simulated person) re-live it, so they continue
    # as the interrupted run would
    for device in s.devices.all():
        if isinstance(device, ReplaysHistory):
            device.replay(_recorded(rec, device.replayed_events, from_t))
    s.clock.sleep_until(from_t)
    trial = (training.trials_done if training is not None
             else testing["state"]["trials_done"] if testing else 0)
    return phase, training, testing, SessionResumed(t=s.clock.now(), from_t=from_t,
                                                    phase=phase, trial=trial)
