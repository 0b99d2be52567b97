"""The session recording: one XDF file with every stream of the experiment.

Streams: ``EEG`` (the amplifier's samples), ``events`` (the marker stream: one short label
per session event, from :data:`errloop.core.runtime.event_labels.VOCABULARY`), ``events-json`` (the
full JSON of each of those events, with the same timestamps), ``robot`` (tool position,
moving flag, cell, safety state at 10 Hz),
``cuffs`` (vibration commands and the controller's acknowledged start), ``decoder`` (one
ErrP decision per testing step), ``decoder-updates`` (one row per update of an adaptive
decoder; the inputs are in the learner snapshots) and ``learner`` (a JSON snapshot after
every trial, from which a session resumes). The header holds the software version and the
full config.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.recording.eeg_header import eeg_stream_spec
from errloop.core.recording.xdf import StreamSpec, XdfError, XdfWriter, load_xdf
from errloop.core.runtime.event_labels import event_label
from errloop.core.runtime.events import DecoderUpdated, ErrPDecision, Event, VibrationStarted

__all__ = ["EEG_STREAM_KEY", "EVENTS_JSON", "RECORDING_NAME", "Recording", "SessionRecorder",
           "eeg_stream", "load_recording", "write_json_atomic"]

RECORDING_NAME = "session.xdf"
#: The companion of the ``events`` label stream: each event's full JSON, same timestamps.
EVENTS_JSON = "events-json"
#: File-header key naming the EEG stream (it carries its source's name).
EEG_STREAM_KEY = "eeg_stream"
ROBOT_CHANNELS = ("x", "y", "z", "moving", "cell_x", "cell_y", "safety")
SAFETY_CODES = {"normal": 0, "protective_stop": 1, "emergency_stop": 2, "link_lost": 3}
DECODER_CHANNELS = ("trial", "is_error", "score", "delay", "latency", "run")
#: An adaptive decoder's update: kind 0 = supervised, 1 = unsupervised; label 1 error,
#: 0 correct, NaN none; size the hinge loss or the re-centring shift; updates the count so far.
UPDATE_CHANNELS = ("trial", "kind", "label", "size", "updates", "run")
UPDATE_KINDS = ("supervised", "unsupervised")


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename: never a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _specs(eeg: StreamSpec) -> list[StreamSpec]:
    return [
        eeg,
        StreamSpec("events", "Markers", 1, 0.0, "string",
                   desc={"encoding": "one label per event (errloop.core.runtime.event_labels)",
                         "details": EVENTS_JSON}),
        StreamSpec(EVENTS_JSON, "EventJSON", 1, 0.0, "string",
                   desc={"encoding": "JSON per event, stamped as its label in 'events'"}),
        StreamSpec("robot", "Mocap", len(ROBOT_CHANNELS), 0.0, "float32",
                   channels=[{"label": c} for c in ROBOT_CHANNELS],
                   desc={"safety_codes": json.dumps(SAFETY_CODES)}),
        StreamSpec("cuffs", "Markers", 1, 0.0, "string",
                   desc={"encoding": "JSON: command at send time, started at acknowledged start"}),
        StreamSpec("decoder", "ErrP", len(DECODER_CHANNELS), 0.0, "double64",
                   channels=[{"label": c} for c in DECODER_CHANNELS]),
        StreamSpec("decoder-updates", "ErrP", len(UPDATE_CHANNELS), 0.0, "double64",
                   channels=[{"label": c} for c in UPDATE_CHANNELS],
                   desc={"kinds": json.dumps(UPDATE_KINDS),
                         "inputs": "each update's window features: the learner snapshot "
                                   "after its trial (testing.decoder.inputs)"}),
        StreamSpec("learner", "Snapshots", 1, 0.0, "string",
                   desc={"encoding": "JSON: protocol state and learner state after each trial"}),
    ]


class SessionRecorder:
    """Feeds the session's streams into an :class:`XdfWriter` (new, or continuing the
    interrupted recording ``resume`` read from the same file).

    ``source_xml`` is the LSL header of the stream the amplifier reads (if it reads one):
    the EEG stream keeps its name, type, source_id, hostname and desc, as LabRecorder does.
    Every stream is on the session clock: each gets a zero ClockOffset with its header.
    """

    def __init__(self, path: Path, channel_names: Sequence[str], sampling_rate: float,
                 created_at: float, header: dict[str, Any] | None = None, *,
                 source_xml: str | None = None, resume: Recording | None = None) -> None:
        self.path = Path(path)
        eeg = eeg_stream_spec(channel_names, sampling_rate, source_xml)
        self.eeg_stream = eeg.name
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
            # the EEG is named after its source: the header says which stream it is
            self.writer = XdfWriter(self.path, {**(header or {}), EEG_STREAM_KEY: eeg.name})
        for spec in _specs(eeg):
            if self.writer.add_stream(spec, created_at):
                self.writer.clock_offset(spec.name, created_at, 0.0)
        self._last_flush_t = -np.inf

    def eeg(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        keep = timestamps > self._eeg_after  # a resumed run does not record samples twice
        if not keep.all():
            data, timestamps = data[keep], timestamps[keep]
        self.writer.push(self.eeg_stream, data, timestamps)
        self.n_samples += len(timestamps)

    def robot(self, t: float, position: Sequence[float], moving: bool,
              cell: tuple[int, int] | None, safety: str) -> None:
        if t <= self._robot_after:
            return
        cx, cy = cell if cell is not None else (np.nan, np.nan)
        row = [*position, float(moving), cx, cy, SAFETY_CODES.get(safety, -1)]
        self.writer.push("robot", np.array([row], dtype=np.float32), np.array([t]))

    def event(self, event: Event) -> None:
        record = {**event.to_dict(), "run": self.run}
        self.writer.push_strings("events", [event_label(record)], [event.t])
        self.writer.push_strings(EVENTS_JSON, [json.dumps(record)], [event.t])
        if isinstance(event, VibrationStarted):
            base = {"trial": event.trial, "sites": list(event.sites), "duration": event.duration}
            self.writer.push_strings(
                "cuffs", [json.dumps({"kind": "command", **base}),
                          json.dumps({"kind": "started", **base})], [event.sent_t, event.t])
        elif isinstance(event, ErrPDecision):
            row = [event.trial, float(event.is_error), event.score, event.delay, event.latency,
                   self.run]
            self.writer.push("decoder", np.array([row]), np.array([event.t]))
        elif isinstance(event, DecoderUpdated):
            label = np.nan if event.label is None else float(event.label)
            row = [event.trial, UPDATE_KINDS.index(event.kind), label, event.size,
                   event.updates, self.run]
            self.writer.push("decoder-updates", np.array([row]), np.array([event.t]))

    def snapshot(self, t: float, data: dict[str, Any]) -> None:
        self.writer.push_strings("learner", [json.dumps({**data, "run": self.run})], [t])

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
    #: an adaptive decoder's updates (UPDATE_CHANNELS; empty without adaptation, or in
    #: recordings from before the stream)
    decoder_updates: list[dict[str, float]] = field(default_factory=list)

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


def eeg_stream(streams: Sequence[dict[str, Any]], header: dict[str, Any]) -> dict[str, Any]:
    """The EEG stream of a recording read by pyxdf: the one the header names, else (files
    from before the source's name was kept) the first numeric stream of type EEG."""
    named = header["info"].get(EEG_STREAM_KEY, [None])[0]
    for s in streams:
        info = s["info"]
        if (info["name"][0] == named if named else
                info["type"][0].lower() == "eeg" and info["channel_format"][0] != "string"):
            return s
    raise ValueError(f"the recording has no EEG stream{f' {named!r}' if named else ''}")


def load_recording(path: Path) -> Recording:
    """Read a session file (complete, or cut short by a crash); XdfError when damaged."""
    streams, header, _ = load_xdf(path, synchronize_clocks=False, dejitter_timestamps=False)
    try:
        return _recording(streams, header)
    except (KeyError, IndexError, TypeError, ValueError) as exc:  # JSON, missing streams
        raise XdfError(f"{path}: not a readable session recording "
                       f"({type(exc).__name__}: {exc})") from exc


def _recording(streams: list[dict[str, Any]], header: dict[str, Any]) -> Recording:
    by_name = {s["info"]["name"][0]: s for s in streams}
    eeg = eeg_stream(streams, header)
    channels = [c["label"][0] for c in eeg["info"]["desc"][0]["channels"][0]["channel"]]

    def rows(name: str, parse: Any) -> list[tuple[float, dict[str, Any]]]:
        s = by_name[name]
        return [(float(t), parse(v)) for t, v in zip(s["time_stamps"], s["time_series"],
                                                       strict=True)]

    # recordings before the label vocabulary held the JSON in the marker stream itself (and
    # a run resumed from such a file continues it with labels)
    events = [(t, json.loads(v)) for t, v in rows("events", lambda v: v[0]) if v[:1] == "{"]
    if EVENTS_JSON in by_name:
        events += rows(EVENTS_JSON, lambda v: json.loads(v[0]))
    resumes = [(int(e["run"]), float(e["from_t"])) for _, e in events
               if e["type"] == "SessionResumed"]
    decisions = rows("decoder", lambda v: dict(zip(DECODER_CHANNELS, map(float, v), strict=True)))
    updates = (rows("decoder-updates",
                    lambda v: dict(zip(UPDATE_CHANNELS, map(float, v), strict=True)))
               if "decoder-updates" in by_name else [])
    for _, d in decisions + updates:
        d["run"] = int(d["run"])
    snapshots = rows("learner", lambda v: json.loads(v[0]))
    robot_t = by_name["robot"]["time_stamps"]
    return Recording(
        header=_header_dict(header), channel_names=channels,
        sampling_rate=float(eeg["info"]["nominal_srate"][0]),
        eeg=np.asarray(eeg["time_series"]), eeg_t=np.asarray(eeg["time_stamps"]),
        events=_supersede(events, resumes), decisions=_supersede(decisions, resumes),
        decoder_updates=_supersede(updates, resumes),
        snapshots=_supersede(snapshots, resumes),
        robot_last_t=float(robot_t[-1]) if len(robot_t) else -np.inf,
        runs=1 + max((r for r, _ in resumes), default=0),
    )
