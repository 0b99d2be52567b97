"""Short event labels: the marker vocabulary that EEG tools select epochs by.

A marker stream whose every sample is a unique JSON string is useless to MNE, mne-lsl,
EEGLAB or BIDS tooling (one event id per marker). Each session event therefore goes out as
one label from the small, closed vocabulary :data:`VOCABULARY` (``move/error``,
``decision/correct``, ``phase/training``, ...), with the full JSON alongside in a companion
stream. Labels are ``/``-separated tags, so MNE selects ``epochs["error"]`` across moves and
decisions. Each label also has a fixed integer code, for numeric event streams (mne-lsl's
``EpochsStream``) and MNE event arrays.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from errloop.core.runtime.phases import MachineState, parse_phase

__all__ = ["CODES", "VOCABULARY", "event_label"]

#: label -> (code, meaning). Codes are stable: recordings and live consumers rely on them.
VOCABULARY: dict[str, tuple[int, str]] = {
    "trial": (1, "a trial starts"),
    "move/correct": (2, "a move commanded towards the target (ErrP epoch time zero)"),
    "move/error": (3, "a move commanded away from the target (ErrP epoch time zero)"),
    "cursor": (4, "the cursor is shown at the move's destination (command time)"),
    "cursor/display": (5, "the display reports drawing the cursor"),
    "vibration": (6, "a cuff vibration started (acknowledged start)"),
    "onset": (7, "the robot starts moving"),
    "arrival": (8, "the robot arrives at a cell"),
    "decision/correct": (9, "the decoder saw no ErrP"),
    "decision/error": (10, "the decoder saw an ErrP"),
    "decision/lost": (11, "no decision: the EEG window was incomplete"),
    "perceived": (12, "the simulated person perceived a move"),
    "iteration": (13, "a learning iteration ended"),
    "feedback/visual": (14, "feedback continues visual only"),
    "feedback/visuotactile": (15, "feedback is visual and tactile"),
    "calibration/accepted": (16, "the decoder calibration was accepted"),
    "calibration/rejected": (17, "the decoder calibration was rejected"),
    "resume": (18, "the session resumed from a checkpoint"),
    "decoder/update": (19, "the adaptive decoder learned from a decided move"),
    "phase/training": (20, "training starts"),
    "phase/calibration": (21, "calibration starts"),
    "phase/route_learning": (22, "testing: route learning starts"),
    "phase/target_learning": (23, "testing: target learning starts"),
    "phase/done": (24, "the session ends"),
    "phase/paused": (25, "the session is paused"),
    "phase/running": (26, "the session runs again after a pause"),
    "phase/aborted": (27, "the session is aborted"),
    "phase/other": (29, "any other phase"),
    "state/idle": (40, "a protocol state machine (training or testing) enters idle"),
    "state/ready": (41, "... enters ready (the next trial is due)"),
    "state/moving": (42, "... enters moving (the robot moves)"),
    "state/waiting": (43, "... enters waiting (until the next trial)"),
    "state/returning": (44, "... enters returning (back to the start cell)"),
    "state/listening": (45, "... enters listening (the EEG window after a move)"),
    "state/deciding": (46, "... enters deciding (the decoder's decision)"),
    "state/learning": (47, "... enters learning (the learner's update)"),
    "state/done": (48, "... enters done"),
    "state/other": (49, "... enters any other state"),
    "device/ok": (30, "a device is healthy again"),
    "device/stream_lost": (31, "the EEG stream stalled or vanished"),
    "device/link_lost": (32, "a device link was lost"),
    "device/protective_stop": (33, "the robot is in a protective stop"),
    "device/emergency_stop": (34, "the robot is in an emergency stop"),
    "device/fault": (35, "any other device condition"),
    "other": (99, "an event type outside this vocabulary"),
}

#: label -> integer code.
CODES: dict[str, int] = {label: code for label, (code, _) in VOCABULARY.items()}

_SIMPLE = {"TrialStarted": "trial", "VibrationStarted": "vibration", "MovementOnset": "onset",
           "ArrivalEvent": "arrival", "ErrPWindowLost": "decision/lost",
           "StimulusPerceived": "perceived", "IterationEnded": "iteration",
           "SessionResumed": "resume", "DecoderUpdated": "decoder/update"}


def _known(label: str, fallback: str) -> str:
    return label if label in VOCABULARY else fallback


def event_label(data: Mapping[str, Any]) -> str:
    """The label of an event given as its JSON dict (``Event.to_dict()`` or a recorded one)."""
    kind = data.get("type")
    if kind in _SIMPLE:
        return _SIMPLE[kind]
    if kind == "MoveCommanded":
        return "move/error" if data["is_error"] else "move/correct"
    if kind == "ErrPDecision":
        return "decision/error" if data["is_error"] else "decision/correct"
    if kind == "CursorShown":
        return "cursor/display" if data.get("source") == "display" else "cursor"
    if kind == "PhaseChanged":  # session phases, pause/resume, and the machines' states
        try:
            phase = parse_phase(data["phase"])
        except ValueError:
            return "phase/other"
        if isinstance(phase, MachineState):
            return _known(f"state/{phase.state}", "state/other")
        return _known(f"phase/{phase.value}", "phase/other")
    if kind == "DeviceCondition":
        return _known(f"device/{data['condition']}", "device/fault")
    if kind == "FeedbackModeChanged":
        return _known(f"feedback/{data['mode']}", "other")
    if kind == "CalibrationFinished":
        return "calibration/accepted" if data["accepted"] else "calibration/rejected"
    return "other"
