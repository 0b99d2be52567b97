"""The session file as other tools read it: pyxdf without a warning, mne-xdf annotations and
meas_date, the source's LSL identity and 10-10 positions in the EEG header."""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import socket
import uuid
import warnings

import numpy as np
import pylsl
import pytest
import pyxdf

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.recording.eeg_header import EEG_UNIT, eeg_stream_spec, standard_position_mm
from errloop.core.recording.session_recording import SessionRecorder, load_recording
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.event_labels import VOCABULARY, event_label
from errloop.core.runtime.events import EventBus
from errloop.devices.amplifiers.lsl_amplifier import LSLAmplifier
from errloop.devices.base import DeviceContext
from errloop.devices.lsl.lsl_outlet import EEGOutlet
from errloop.protocol.session import run_session

CONFIG = "[session]\nseed = 4\n[training]\ntrials = 40\n[testing]\ntrials = 20\nroute_trials = 10\n"


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    run = tmp_path_factory.mktemp("fidelity") / "run"
    run_session(parse_config(CONFIG), run_dir=run)
    return run / "session.xdf"


def _streams(path):
    streams, header = pyxdf.load_xdf(str(path))
    return {s["info"]["name"][0]: s for s in streams}, header


def test_pyxdf_loads_with_no_warning(session_file, caplog):
    caplog.set_level(logging.WARNING)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        streams, _ = _streams(session_file)  # clock sync and dejittering on, as by default
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text
    assert all(s["clock_times"] for s in streams.values())  # a ClockOffset for every stream


def test_events_are_labels_with_the_json_alongside(session_file):
    streams, _ = _streams(session_file)
    labels, details = streams["events"], streams["events-json"]
    records = [json.loads(v[0]) for v in details["time_series"]]
    assert [v[0] for v in labels["time_series"]] == [event_label(r) for r in records]
    assert np.array_equal(labels["time_stamps"], details["time_stamps"])
    assert {v[0] for v in labels["time_series"]} <= set(VOCABULARY)
    moves = [v[0] for v in labels["time_series"] if v[0].startswith("move/")]
    assert len(moves) == 60 and "move/error" in moves and "move/correct" in moves
    # the reader sees the events as before
    assert load_recording(session_file).events == records


def test_header_has_datetime_units_and_positions(session_file):
    streams, header = _streams(session_file)
    start = dt.datetime.strptime(header["info"]["datetime"][0], "%Y-%m-%dT%H:%M:%S%z")
    assert abs((dt.datetime.now(dt.UTC) - start).total_seconds()) < 3600
    eeg = streams["EEG"]["info"]
    assert eeg["hostname"] == [socket.gethostname()]
    channels = eeg["desc"][0]["channels"][0]["channel"]
    assert [c["label"][0] for c in channels] == list(PAPER_MONTAGE)
    assert {c["unit"][0] for c in channels} == {EEG_UNIT}
    for c in channels:
        xyz = [float(c["location"][0][axis][0]) for axis in "XYZ"]
        assert xyz == pytest.approx(standard_position_mm(c["label"][0]), abs=0.01)
    fz, oz = (standard_position_mm(n) for n in ("Fz", "Oz"))
    assert fz[1] > 50 > -50 > oz[1] and standard_position_mm("C4")[0] > 40  # front, right


def test_mne_xdf_reads_labels_as_a_few_annotations_and_a_meas_date(session_file):
    import mne
    from mne_xdf import read_raw_xdf

    streams, _ = _streams(session_file)
    ids = {name: s["info"]["stream_id"] for name, s in streams.items()}
    raw = read_raw_xdf(str(session_file), stream_ids=[ids["EEG"]], marker_ids=[ids["events"]])
    assert raw.info["meas_date"] is not None
    assert raw.ch_names == list(PAPER_MONTAGE)
    events, event_id = mne.events_from_annotations(raw, verbose="error")
    assert set(event_id) <= set(VOCABULARY) and len(event_id) < 30
    assert {"move/error", "move/correct", "decision/error", "decision/correct"} <= set(event_id)
    tags = {k: v for k, v in event_id.items() if k.startswith(("move/", "decision/"))}
    epochs = mne.Epochs(raw, events, tags, tmin=-0.2, tmax=0.8, baseline=None,
                        verbose="error")
    assert len(epochs["move"].events) == 60
    assert len(epochs["error"].events) > len(epochs["move/error"].events)


def test_the_lsl_source_identity_is_kept(tmp_path):
    name = f"errloop-test-{uuid.uuid4().hex[:10]}"
    outlet = EEGOutlet(name, PAPER_MONTAGE, 256.0, source_id=f"{name}-sid",
                       stream_type="ExG", manufacturer="ACME amplifiers")
    amp = LSLAmplifier(DeviceContext(WallClock(), EventBus()), stream_name=name,
                       stream_type="")
    try:
        amp.open(10.0)
        recorder = SessionRecorder(tmp_path / "s.xdf", amp.channel_names, amp.sampling_rate,
                                   pylsl.local_clock(), {"config": "{}"},
                                   source_xml=amp.source_header_xml)
        recorder.eeg(np.zeros((4, 16), dtype=np.float32), pylsl.local_clock() + np.arange(4.0))
        recorder.close()
    finally:
        amp.close()
        outlet.close()
    streams, _ = _streams(tmp_path / "s.xdf")
    info = streams[name]["info"]
    assert info["type"] == ["ExG"] and info["source_id"] == [f"{name}-sid"]
    assert info["hostname"] == [socket.gethostname()]
    assert info["desc"][0]["manufacturer"] == ["ACME amplifiers"]
    # the readers find the EEG by the name the file header gives, whatever its type
    assert load_recording(tmp_path / "s.xdf").channel_names == list(PAPER_MONTAGE)
    from errloop.devices.amplifiers.playback import load_recording as load_playback

    assert load_playback(tmp_path / "s.xdf").channel_names == tuple(PAPER_MONTAGE)


def test_a_source_header_is_kept_and_completed():
    info = pylsl.StreamInfo("gUSBamp", "EEG", 2, 256.0, pylsl.cf_float32, "UB-2016")
    channels = info.desc().append_child("channels")
    for label in ("Cz", "EOG1"):
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", "uV")
        ch.append_child_value("impedance", "5")
    info.desc().append_child("acquisition").append_child_value("manufacturer", "g.tec")
    spec = eeg_stream_spec(["Cz", "EOG1"], 256.0, info.as_xml())
    assert (spec.name, spec.type, spec.source_id) == ("gUSBamp", "EEG", "UB-2016")
    xml = spec.header_xml(0.0)
    assert xml.count("<impedance>5</impedance>") == 2 and "<manufacturer>g.tec" in xml
    assert xml.count(f"<unit>{EEG_UNIT}</unit>") == 2 and "<unit>uV" not in xml
    assert xml.count("<location>") == 1  # Cz is a 10-10 label, EOG1 is not


def test_a_recording_of_the_earlier_layout_is_read_and_continued(tmp_path):
    """Before the labels, ``events`` held the JSON and the EEG stream was named ``EEG``."""
    from errloop.core.recording.xdf import StreamSpec, XdfWriter
    from errloop.core.runtime.events import MoveCommanded

    path = tmp_path / "old.xdf"
    writer = XdfWriter(path, {"config": "{}"}, fsync=False)
    for spec in (StreamSpec("EEG", "EEG", 2, 256.0, "float32",
                            channels=[{"label": c, "unit": "uV"} for c in ("Cz", "Pz")]),
                 StreamSpec("events", "Markers", 1, 0.0, "string"),
                 StreamSpec("robot", "Mocap", 7, 0.0, "float32"),
                 StreamSpec("cuffs", "Markers", 1, 0.0, "string"),
                 StreamSpec("decoder", "ErrP", 6, 0.0, "double64"),
                 StreamSpec("learner", "Snapshots", 1, 0.0, "string")):
        writer.add_stream(spec, 0.0)
    writer.push("EEG", np.ones((256, 2)), np.arange(256) / 256)
    old = {"type": "PhaseChanged", "t": 0.5, "phase": "training", "previous": None, "run": 0}
    writer.push_strings("events", [json.dumps(old)], [0.5])
    writer.flush()
    writer._stop.set()  # killed: no footers
    writer._flusher.join()
    os.close(writer._fd)
    assert load_recording(path).events == [old]
    recorder = SessionRecorder(path, ["Cz", "Pz"], 256.0, 1.0, resume=load_recording(path))
    move = MoveCommanded(t=1.5, phase="training", trial=1, from_cell=(0, 0), to_cell=(1, 0),
                         direction="right", target=(3, 0), is_error=False)
    recorder.eeg(np.ones((256, 2), dtype=np.float32), 1 + np.arange(256) / 256)
    recorder.event(move)
    recorder.close()
    rec = load_recording(path)
    assert rec.events == [old, {**move.to_dict(), "run": 1}] and len(rec.eeg_t) == 512
    streams, _ = _streams(path)
    assert [v[0] for v in streams["events"]["time_series"]] == [json.dumps(old), "move/correct"]
