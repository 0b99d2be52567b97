"""The BrainFlow amplifier on BrainFlow's own synthetic and playback-file boards."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from brainflow.board_shim import BoardIds, BoardShim
from brainflow.data_filter import DataFilter

from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import DeviceCondition, EventBus, EventLog
from errloop.devices.amplifiers.dejitter import SLEW
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError

SYNTHETIC = BoardShim.get_board_descr(BoardIds.SYNTHETIC_BOARD.value)


@pytest.fixture
def ctx():
    bus = EventBus()
    return DeviceContext(WallClock(), bus), EventLog(bus, DeviceCondition)


def _read_for(amp, seconds):
    chunks = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        chunk = amp.read(timeout=0.2)
        if len(chunk):
            chunks.append((amp.context.clock.now(), chunk))
    return chunks


def test_channels_and_rate_come_from_the_board_description(ctx):
    amp = create_device("amplifier", "brainflow://?board=synthetic", ctx[0])
    assert amp.channel_names == tuple(SYNTHETIC["eeg_names"].split(","))
    assert amp.sampling_rate == SYNTHETIC["sampling_rate"] and amp.units == "microvolts"
    cyton = create_device("amplifier", "brainflow://?board=cyton&serial_port=/dev/ttyUSB0",
                          ctx[0])
    assert cyton.channel_names == ("Fp1", "Fp2", "C3", "C4", "P7", "P8", "O1", "O2")
    named = create_device("amplifier", "brainflow://?board=ganglion&channels=Fz,FCz,Cz,Pz",
                          ctx[0])
    assert named.channel_names == ("Fz", "FCz", "Cz", "Pz")


@pytest.mark.parametrize(("url", "message"), [
    ("brainflow://?board=nonesuch", "unknown BrainFlow board 'nonesuch'; known: .*cyton"),
    ("brainflow://?board=synthetic&baud=9600", "baud"),
    ("brainflow://?board=ganglion&channels=Fz,Cz", "2 channel names for the 4 EEG channels"),
    ("brainflow://?board=playback_file&file=x.csv", "needs master_board="),
    ("brainflow://?board=synthetic&stall_s=0", "stall_s"),
])
def test_bad_urls_are_clear_errors(ctx, url, message):
    with pytest.raises(DeviceURLError, match=message):
        create_device("amplifier", url, ctx[0])


def test_a_board_that_will_not_open_and_the_virtual_clock_are_refused(ctx, tmp_path):
    amp = create_device("amplifier",
                        f"brainflow://?board=cyton&serial_port={tmp_path / 'no-such-port'}",
                        ctx[0])
    with pytest.raises(DeviceError, match="BrainFlow cannot start the board: "
                                          "UNABLE_TO_OPEN_PORT_ERROR"):
        amp.open(timeout=2.0)
    assert not amp.is_open
    virtual = create_device("amplifier", "brainflow://?board=synthetic",
                            DeviceContext(VirtualClock(), EventBus()))
    with pytest.raises(DeviceError, match="real time"):
        virtual.open()


def test_synthetic_board_samples_arrive_on_the_session_clock(ctx):
    context, conditions = ctx
    amp = create_device("amplifier", "brainflow://?board=synthetic", context)
    opened = context.clock.now()
    amp.open()
    try:
        chunks = _read_for(amp, 1.5)
    finally:
        amp.close()
    stamps = np.concatenate([c.timestamps for _, c in chunks])
    data = np.concatenate([c.data for _, c in chunks])
    assert data.shape[1] == 16 and np.isfinite(data).all()
    assert 1.0 < np.abs(data).max() < 1e4  # µV, not volts
    assert np.all(np.diff(stamps) > 0)
    # the board's own pace, read through its timestamps mapped onto the session clock
    assert np.mean(np.diff(stamps)) == pytest.approx(1 / 250, rel=0.05)
    assert stamps[0] >= opened - 0.1
    # even sampling times below the arrivals: stamped before it was read, and not long before
    for read_at, chunk in chunks:
        assert read_at - 0.5 < chunk.timestamps[-1] <= read_at + SLEW / 250
    steps = np.diff(stamps) * 250
    assert steps.min() >= 1 - SLEW - 1e-6 and steps.max() <= 1 + SLEW + 1e-6  # no fake gaps
    assert not any(c.gap_before for _, c in chunks) and amp.counter_gaps == 0
    assert amp.clock_map.uncertainty < 1e-3
    assert not conditions.of_type(DeviceCondition)


def test_a_skipped_package_counter_and_the_end_of_the_data_are_marked(ctx, tmp_path):
    """BrainFlow's playback board replays a file in real time: 1 s, 10 packages lost, 1 s."""
    context, conditions = ctx
    n = 500
    rows = np.zeros((SYNTHETIC["num_rows"], n))
    rows[SYNTHETIC["package_num_channel"]] = np.r_[np.arange(250), np.arange(260, 510)] % 256
    rows[SYNTHETIC["eeg_channels"]] = 20 * np.sin(np.arange(n) / 10)
    rows[SYNTHETIC["timestamp_channel"]] = 1.7e9 + np.arange(n) / 250
    DataFilter.write_file(rows, str(tmp_path / "board.csv"), "w")
    amp = create_device("amplifier", f"brainflow://?board=playback_file&master_board=synthetic"
                        f"&file={tmp_path / 'board.csv'}&stall_s=0.3", context)
    amp.open()
    try:
        chunks = []
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not conditions.of_type(DeviceCondition):
            chunk = amp.read(timeout=0.2)
            if len(chunk):
                chunks.append(chunk)
    finally:
        amp.close()
    assert sum(len(c) for c in chunks) == n
    gaps = [i for i, c in enumerate(chunks) if c.gap_before]
    assert len(gaps) == 1 and amp.counter_gaps == 1
    assert sum(len(c) for c in chunks[:gaps[0]]) == 250
    (lost,) = conditions.of_type(DeviceCondition)
    assert lost.condition == "stream_lost" and amp.stream_state.value == "stream_lost"


def test_a_reader_that_falls_behind_loses_the_oldest_samples_marked(ctx):
    context, conditions = ctx
    amp = create_device("amplifier", "brainflow://?board=synthetic&buffer_s=1", context)
    amp.open()
    try:
        stop = threading.Event()
        stop.wait(1.6)  # the 1 s buffer (250 samples) overflows
        chunk = amp.read(timeout=1.0)
    finally:
        amp.close()
    assert chunk.gap_before and len(chunk) == 250 and amp.lost_samples > 0
    assert [c.condition for c in conditions.of_type(DeviceCondition)] == ["overflow"]


def test_a_whole_realtime_session_on_the_synthetic_board(tmp_path):
    """Training, calibration and testing with the board as the session's amplifier."""
    from errloop.core.recording.session_recording import load_recording
    from errloop.protocol.session import run_session

    config = parse_config(
        '[devices]\namplifier = "brainflow://?board=synthetic"\n'
        "[training]\ntrials = 8\ninter_move_s = 0.6\n[feedback]\nmove_duration_s = 0.3\n"
        "[calibration]\nfolds = 2\ndelays_s = [0.0, 0.2]\nwindow_s = 0.3\n"
        "[testing]\ntrials = 3\nroute_trials = 3\ninter_move_s = 0.6\n")
    result = run_session(config, realtime=True, run_dir=tmp_path / "run")
    s = result.summary
    assert s["training_trials"] == 8 and s["testing_trials"] == 3
    rec = load_recording(result.run_dir / "session.xdf")
    assert rec.channel_names == SYNTHETIC["eeg_names"].split(",")
    assert rec.sampling_rate == 250.0
    assert np.all(np.diff(rec.eeg_t) > 0)
    moves = [e["t"] for e in rec.events if e["type"] == "MoveCommanded"]
    # EEG and events share the session clock: the EEG covers every move and its window
    assert rec.eeg_t[0] <= moves[0] and rec.eeg_t[-1] >= moves[-1] + 0.5
    assert len(rec.eeg_t) == pytest.approx(250 * (rec.eeg_t[-1] - rec.eeg_t[0]), rel=0.05)
    assert len(rec.decisions) == 3
    conditions = [e for e in rec.events if e["type"] == "DeviceCondition"]
    assert not conditions, json.dumps(conditions)
