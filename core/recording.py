"""The session recording: one XDF file with every stream of the experiment.

Streams: ``EEG`` (the amplifier's samples), ``events`` (every session event as JSON, the
marker stream), ``robot`` (tool position, moving flag, cell, safety state at 10 Hz),
``cuffs`` (vibration commands and the controller's acknowledged start), ``decoder`` (one
ErrP decision per testing step) and ``learner`` (a JSON snapshot after every trial, from
which a session resumes). The header holds the software version and the full config.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .events import ErrPDecision, Event, VibrationStarted
from .xdf import StreamSpec, XdfWriter

__all__ = ["RECORDING_NAME", "Recording", "SessionRecorder", "load_recording", "write_json_atomic"]

RECORDING_NAME = "session.xdf"
ROBOT_CHANNELS = ("x", "y", "z", "moving", "cell_x", "cell_y", "safety")
SAFETY_CODES = {"normal": 0, "protective_stop": 1, "emergency_stop": 2, "link_lost": 3}
DECODER_CHANNELS = ("trial", "is_error", "score", "delay", "latency", "run")


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename: never a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _specs(channel_names: Sequence[str], rate: float, units: str) -> list[StreamSpec]:
    return [
        StreamSpec("EEG", "EEG", len(channel_names), rate, "float32",
                   channels=[{"label": c, "unit": units, "type": "EEG"} for c in channel_names]),
        StreamSpec("events", "Markers", 1, 0.0, "string", desc={"encoding": "JSON per event"}),
        StreamSpec("robot", "Mocap", len(ROBOT_CHANNELS), 0.0, "float32",
                   channels=[{"label": c} for c in ROBOT_CHANNELS],
                   desc={"safety_codes": json.dumps(SAFETY_CODES)}),
        StreamSpec("cuffs", "Markers", 1, 0.0, "string",
                   desc={"encoding": "JSON: command at send time, started at acknowledged start"}),
        StreamSpec("decoder", "ErrP", len(DECODER_CHANNELS), 0.0, "double64",
                   channels=[{"label": c} for c in DECODER_CHANNELS]),
        StreamSpec("learner", "Snapshots", 1, 0.0, "string",
                   desc={"encoding": "JSON: protocol state and learner state after each trial"}),
    ]


class SessionRecorder:
    """Feeds the session's streams into an :class:`XdfWriter` (new, or continuing the
    interrupted recording ``resume`` read from the same file)."""

    def __init__(self, path: Path, channel_names: Sequence[str], sampling_rate: float,
                 created_at: float, header: dict[str, Any] | None = None, *,
                 units: str = "uV", resume: Recording | None = None) -> None:
        self.path = Path(path)
        self.run = 0
        #: EEG samples in the file, over every run of the session.
        self.n_samples = 0
        if resume is not None:
            self.run = resume.runs
            self.n_samples = len(resume.eeg_t)
            self._eeg_after = float(resume.eeg_t[-1]) if len(resume.eeg_t) else -np.inf
            self._robot_after = resume.robot_last_t
            self.writer = XdfWriter.append(self.path)
        else:
            self._eeg_after = self._robot_after = -np.inf
            self.writer = XdfWriter(self.path, header)
        for spec in _specs(channel_names, sampling_rate, units):
            self.writer.add_stream(spec, created_at)
        self._last_flush_t = -np.inf

    def eeg(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        keep = timestamps > self._eeg_after  # a resumed run does not record samples twice
        if not keep.all():
            data, timestamps = data[keep], timestamps[keep]
        self.writer.push("EEG", data, timestamps)
        self.n_samples += len(timestamps)

    def robot(self, t: float, position: Sequence[float], moving: bool,
              cell: tuple[int, int] | None, safety: str) -> None:
        if t <= self._robot_after:
            return
        cx, cy = cell if cell is not None else (np.nan, np.nan)
        row = [*position, float(moving), cx, cy, SAFETY_CODES.get(safety, -1)]
        self.writer.push("robot", np.array([row], dtype=np.float32), np.array([t]))

    def event(self, event: Event) -> None:
        self.writer.push_strings("events", [json.dumps({**event.to_dict(), "run": self.run})],
                                 [event.t])
        if isinstance(event, VibrationStarted):
            base = {"trial": event.trial, "sites": list(event.sites), "duration": event.duration}
            self.writer.push_strings(
                "cuffs", [json.dumps({"kind": "command", **base}),
                          json.dumps({"kind": "started", **base})], [event.sent_t, event.t])
        elif isinstance(event, ErrPDecision):
            row = [event.trial, float(event.is_error), event.score, event.delay, event.latency,
                   self.run]
            self.writer.push("decoder", np.array([row]), np.array([event.t]))

    def snapshot(self, t: float, data: dict[str, Any]) -> None:
        self.writer.push_strings("learner", [json.dumps({**data, "run": self.run})], [t])

    def clock_offsets(self, t: float, offsets: dict[str, float]) -> None:
        for name, value in offsets.items():
            self.writer.clock_offset(name, t, value)

    def flush_due(self, session_t: float, every_s: float = 1.0) -> None:
        """Also flush each second of *session* time (virtual sessions outrun the wall clock)."""
        if session_t - self._last_flush_t >= every_s:
            self.writer.flush(sync=False)
            self._last_flush_t = session_t

    def close(self, finished: bool = True) -> None:
        """``finished=False``: the session stopped early; no footers, so it can resume."""
        self.writer.close(footers=finished)


@dataclass
class Recording:
    """A session recording read back with pyxdf (superseded records after a resume dropped)."""

    header: dict[str, Any]
    channel_names: list[str]
    sampling_rate: float
    eeg: np.ndarray  # (n, channels)
    eeg_t: np.ndarray
    events: list[dict[str, Any]]
    decisions: list[dict[str, float]]
    snapshots: list[dict[str, Any]]
    robot_last_t: float
    runs: int  # 1 + the number of resumes

    @property
    def config(self) -> dict[str, Any]:
        return json.loads(self.header["config"])


def _header_dict(raw: dict[str, Any]) -> dict[str, Any]:
    info = raw["info"]
    return {k: (v[0] if isinstance(v, list) and v else v) for k, v in info.items()}


def _supersede(rows: list[tuple[float, dict[str, Any]]],
               resumes: list[tuple[int, float]]) -> list[dict[str, Any]]:
    """Drop what a resume re-did: records of earlier runs stamped at or after its ``from_t``."""
    return [r for t, r in rows
            if not any(run > r["run"] and t >= from_t for run, from_t in resumes)]


def load_recording(path: Path) -> Recording:
    """Read a session file (complete, or cut short by a crash)."""
    import pyxdf

    streams, header = pyxdf.load_xdf(str(path), synchronize_clocks=False,
                                     dejitter_timestamps=False)
    by_name = {s["info"]["name"][0]: s for s in streams}
    eeg = by_name["EEG"]
    channels = [c["label"][0] for c in eeg["info"]["desc"][0]["channels"][0]["channel"]]

    def rows(name: str, parse: Any) -> list[tuple[float, dict[str, Any]]]:
        s = by_name[name]
        return [(float(t), parse(v)) for t, v in zip(s["time_stamps"], s["time_series"],
                                                       strict=True)]

    events = rows("events", lambda v: json.loads(v[0]))
    resumes = [(int(e["run"]), float(e["from_t"])) for _, e in events
               if e["type"] == "SessionResumed"]
    decisions = rows("decoder", lambda v: dict(zip(DECODER_CHANNELS, map(float, v), strict=True)))
    for _, d in decisions:
        d["run"] = int(d["run"])
    snapshots = rows("learner", lambda v: json.loads(v[0]))
    robot_t = by_name["robot"]["time_stamps"]
    return Recording(
        header=_header_dict(header), channel_names=channels,
        sampling_rate=float(eeg["info"]["nominal_srate"][0]),
        eeg=np.asarray(eeg["time_series"]), eeg_t=np.asarray(eeg["time_stamps"]),
        events=_supersede(events, resumes), decisions=_supersede(decisions, resumes),
        snapshots=_supersede(snapshots, resumes),
        robot_last_t=float(robot_t[-1]) if len(robot_t) else -np.inf,
        runs=1 + max((r for r, _ in resumes), default=0),
    )
