"""LSL on loopback: outlet -> errloop's LSL amplifier, mne-lsl as an independent reader."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pylsl
import pytest
from pylsl.util import LostError

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.errors import MontageMismatchError
from errloop.core.runtime.events import DeviceCondition, EventBus, EventLog, MoveCommanded
from errloop.devices.amplifiers.lsl_amplifier import LSLAmplifier
from errloop.devices.base import DeviceContext, DeviceError, StreamState
from errloop.devices.lsl.lsl_outlet import EEGOutlet, EventMarkerOutlet
from errloop.devices.registry import create_device

pytestmark = pytest.mark.timeout(120)
FS = 256.0


def _name() -> str:
    return f"errloop-test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def ctx():
    bus = EventBus()
    return DeviceContext(WallClock(), bus), EventLog(bus)


def _block(start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples whose values encode their index, and their timestamps."""
    k = start + np.arange(n)
    data = (k[:, None] * 16 + np.arange(16)).astype(np.float32) % 100_000
    return data, 5000.0 + k / FS


def _read_until(amp, n: int, timeout: float = 10.0):
    chunks, got, deadline = [], 0, time.monotonic() + timeout
    while got < n and time.monotonic() < deadline:
        chunk = amp.read(0.5)
        if len(chunk):
            chunks.append(chunk)
            got += len(chunk)
    return chunks


def test_round_trip_loses_and_duplicates_nothing_and_keeps_timestamps(ctx):
    context, _ = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS)
    amp = create_device("amplifier", f"lsl://?name={name}&type=EEG&source_id={name}", context)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        total = 0
        for size in (1, 7, 64, 256, 3, 500):
            outlet.push(*_block(total, size))
            total += size
        chunks = _read_until(amp, total)
        data = np.concatenate([c.data for c in chunks])
        stamps = np.concatenate([c.timestamps for c in chunks])
        expected, expected_t = _block(0, total)
        assert data.shape == expected.shape and np.array_equal(data, expected)
        assert np.allclose(stamps - amp.clock_offset, expected_t, atol=1e-9, rtol=0)
        assert abs(amp.clock_offset) < 0.01 and amp.clock_offsets  # same host: ~0
        assert not any(c.gap_before for c in chunks)
        assert len(amp.read(0.05)) == 0  # nothing duplicated afterwards
    finally:
        amp.close()
        outlet.close()


def test_the_clock_offset_is_refreshed_while_samples_flow(ctx):
    context, _ = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    amp = LSLAmplifier(context, stream_name=name, source_id=name)
    amp.offset_refresh_s = 0.1
    stop = threading.Event()
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        pusher = _pusher(outlet, 0, stop)
        deadline = time.monotonic() + 10.0
        while len(amp.clock_offsets) < 4 and time.monotonic() < deadline:
            amp.read(0.1)
        offsets = amp.clock_offsets
        assert len(offsets) >= 4, offsets
        assert all(b.t > a.t for a, b in zip(offsets, offsets[1:], strict=False))
        assert all(abs(o.offset) < 0.01 for o in offsets)  # same host: ~0
    finally:
        stop.set()
        amp.close()
        outlet.close()
    pusher.join(2)


def test_wrong_montage_is_a_clear_error(ctx):
    context, _ = ctx
    name = _name()
    wrong = (
        "Fz",
        "FC3",
        "FC1",
        "FCz",
        "FC2",
        "FC4",
        "C3",
        "C1",
        "Cz",
        "C2",
        "C4",
        "CP3",
        "CP1",
        "Pz",
        "CP2",
        "CP4",
    )
    outlet = EEGOutlet(name, wrong, 512.0)
    try:
        amp = LSLAmplifier(context, stream_name=name)
        with pytest.raises(MontageMismatchError) as info:
            amp.open(5.0)
        message = str(info.value)
        assert (
            "#14 'Pz' (expected 'CPz')" in message and "rate 512 Hz, configured 256 Hz" in message
        )
        assert not amp.is_open
        amp8 = LSLAmplifier(context, stream_name=name, channels=PAPER_MONTAGE[:8], rate=512.0)
        with pytest.raises(MontageMismatchError, match="16 channels, configured 8"):
            amp8.open(5.0)
    finally:
        outlet.close()


def test_missing_stream_and_virtual_clock_are_refused():
    bus = EventBus()
    amp = LSLAmplifier(DeviceContext(WallClock(), bus), stream_name=_name())
    with pytest.raises(DeviceError, match="no LSL stream matching name="):
        amp.open(0.5)
    with pytest.raises(DeviceError, match="wall clock"):
        LSLAmplifier(DeviceContext(VirtualClock(), bus), stream_name="x").open(0.5)


def _pusher(
    outlet: EEGOutlet, start: int, stop: threading.Event, step: int = 8
) -> threading.Thread:
    """Push in real time (step samples every step/FS s) until ``stop``."""

    def run():
        k = start
        while not stop.wait(step / FS):
            outlet.push(*_block(k, step))
            k += step

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_outlet_killed_and_restarted_is_reported_and_the_gap_marked(ctx):
    context, log = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    amp = LSLAmplifier(context, stream_name=name, source_id=name, stall_s=0.5)
    stop = threading.Event()
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        pusher = _pusher(outlet, 0, stop)
        assert _read_until(amp, 64)
        stop.set()
        pusher.join(2)
        killed = time.monotonic()
        outlet.close()
        del outlet
        while amp.stream_state is StreamState.OK and time.monotonic() - killed < 3:
            amp.read(0.05)
        assert amp.stream_state is StreamState.LOST
        assert time.monotonic() - killed < 1.0
        lost = [e for e in log.of_type(DeviceCondition) if e.condition == "stream_lost"]
        assert len(lost) == 1 and lost[0].device == amp.name
        while len(amp.read(0.05)):
            pass  # drain what arrived before the loss
        outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
        assert outlet.wait_for_consumers(5.0)  # the driver found the new outlet by itself
        stop.clear()
        pusher = _pusher(outlet, 10_000, stop)
        chunks = _read_until(amp, 32)
        assert chunks and chunks[0].gap_before
        assert not any(c.gap_before for c in chunks[1:])
        assert chunks[0].data[0, 0] == _block(10_000, 1)[0][0, 0]
        assert amp.stream_state is StreamState.OK
        assert log.of_type(DeviceCondition)[-1].condition == "ok"
    finally:
        stop.set()
        amp.close()
        if "outlet" in locals():
            outlet.close()


def test_nan_and_inf_samples_are_flagged(ctx):
    context, log = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS)
    amp = LSLAmplifier(context, stream_name=name)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        data, stamps = _block(0, 40)
        data[10, 3] = np.nan
        data[11, 5] = np.inf
        outlet.push(data, stamps)
        outlet.push(*_block(40, 10))
        chunks = _read_until(amp, 50)
        got = np.concatenate([c.data for c in chunks])
        assert np.isnan(got[10, 3]) and np.isnan(got[11, 5]) and np.isfinite(got[12:]).all()
        assert amp.bad_samples == 2
        conditions = [(e.condition, e.detail) for e in log.of_type(DeviceCondition)]
        assert conditions[0][0] == "bad_samples" and "['FCz', 'FC4']" in conditions[0][1]
        assert conditions[-1][0] == "ok"
    finally:
        amp.close()
        outlet.close()


def test_mne_lsl_reads_our_stream_and_markers_carry_event_times():
    from mne_lsl.stream import StreamLSL

    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    bus = EventBus()
    markers = EventMarkerOutlet(bus, name + "-markers")
    stream = StreamLSL(bufsize=4, name=name, source_id=name)
    inlet = None
    try:
        stream.connect(acquisition_delay=0.001, timeout=5)
        assert stream.ch_names == list(PAPER_MONTAGE)
        assert stream.info["sfreq"] == FS
        found = pylsl.resolve_bypred(f"name='{name}-markers'", 1, 5.0)
        inlet = pylsl.StreamInlet(found[0], recover=False)
        inlet.open_stream(5.0)
        assert markers.wait_for_consumers(5.0)
        now = pylsl.local_clock()
        data, _ = _block(0, 256)
        outlet.push(data, now - 1.0 + np.arange(256) / FS)
        event = MoveCommanded(
            t=now - 0.5,
            phase="training",
            trial=1,
            from_cell=(0, 0),
            to_cell=(1, 0),
            direction="right",
            target=(3, 0),
            is_error=False,
        )
        bus.publish(event)
        sample, t = inlet.pull_sample(timeout=5.0)
        assert sample[0] == "move/correct"
        assert t == pytest.approx(event.t, abs=1e-6)
        deadline = time.monotonic() + 5
        while stream.n_new_samples < 256 and time.monotonic() < deadline:
            time.sleep(0.02)
        got, _ = stream.get_data(winsize=1.0)
        assert got.shape == (16, 256)
        assert np.array_equal(got.T, data)
    finally:
        del inlet
        stream.disconnect()
        markers.close()
        outlet.close()


def test_stream_cli_is_a_live_amplifier_with_markers(ctx):
    context, _ = ctx
    name = _name()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errloop.cli",
            "stream",
            "--sim",
            "--name",
            name,
            "--interval",
            "0.5",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    amp = LSLAmplifier(context, stream_name=name)
    inlet = None
    try:
        amp.open(60.0)  # the process may take a while to start on a busy machine
        found = pylsl.resolve_bypred(f"name='{name}-markers'", 1, 5.0)
        inlet = pylsl.StreamInlet(found[0], recover=False)
        inlet.open_stream(5.0)
        chunks = _read_until(amp, int(1.5 * FS))
        data = np.concatenate([c.data for c in chunks])
        assert data.shape[1] == 16 and 2 < data.std() < 100
        stamps = np.concatenate([c.timestamps for c in chunks])
        assert np.allclose(np.diff(stamps), 1 / FS, atol=1e-6)
        markers, _ = inlet.pull_chunk(timeout=2.0, max_samples=100, min_samples=1)
        assert {m[0] for m in markers} & {"move/error", "move/correct"}
    finally:
        del inlet
        amp.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "pushed" in err


def test_stalled_stream_is_reported_and_the_resumed_data_marked(ctx):
    context, log = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS)
    amp = LSLAmplifier(context, stream_name=name, stall_s=0.3)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        outlet.push(*_block(0, 64))
        assert _read_until(amp, 64)
        stalled = time.monotonic()
        while amp.stream_state is StreamState.OK and time.monotonic() - stalled < 3:
            amp.read(0.05)
        assert time.monotonic() - stalled < 1.0
        outlet.push(*_block(1000, 16))  # the source skipped samples 64..999
        chunks = _read_until(amp, 16)
        assert chunks[0].gap_before and amp.stream_state is StreamState.OK
        assert [e.condition for e in log.of_type(DeviceCondition)] == ["stream_lost", "ok"]
    finally:
        amp.close()
        outlet.close()


def test_a_reader_that_falls_behind_gets_a_marked_gap(ctx):
    context, log = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS)
    amp = LSLAmplifier(context, stream_name=name, buffer_s=1.0)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        outlet.push(*_block(0, 600))
        deadline = time.monotonic() + 5
        while amp._queue.total_written < 600 and time.monotonic() < deadline:
            time.sleep(0.01)
        chunk = amp.read(1.0)
        assert chunk.gap_before and len(chunk) == 256 and amp.lost_samples == 344
        assert np.array_equal(chunk.data, _block(344, 256)[0])
        assert "overflow" in [e.condition for e in log.of_type(DeviceCondition)]
    finally:
        amp.close()
        outlet.close()


def _info(labels, unit="microvolts", fmt=pylsl.cf_float32, rate=FS):
    info = pylsl.StreamInfo("x", "EEG", len(labels), rate, fmt, "x")
    channels = info.desc().append_child("channels")
    for label in labels:
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", unit)
    return info


def test_montage_check_units_and_formats(ctx):
    context, _ = ctx
    amp = LSLAmplifier(context, stream_name="x")
    assert amp.check_montage(_info(PAPER_MONTAGE)) == 1.0
    assert amp.check_montage(_info(PAPER_MONTAGE, unit="volts")) == 1e6
    with pytest.raises(MontageMismatchError, match="format int16"):
        amp.check_montage(_info(PAPER_MONTAGE, fmt=pylsl.cf_int16))
    with pytest.raises(MontageMismatchError, match="channel units \\['furlongs'\\]"):
        amp.check_montage(_info(PAPER_MONTAGE, unit="furlongs"))
    relaxed = LSLAmplifier(context, stream_name="x", check_labels=False)
    assert relaxed.check_montage(_info([f"ch{i}" for i in range(16)])) == 1.0


def test_a_failing_pull_thread_surfaces_in_read(ctx, monkeypatch):
    context, _ = ctx
    name = _name()
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS)
    amp = LSLAmplifier(context, stream_name=name)

    def broken(data, stamps):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(amp, "_ingest", broken)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        outlet.push(*_block(0, 8))
        with pytest.raises(DeviceError, match="pull thread failed.*disk on fire"):
            for _ in range(50):
                amp.read(0.1)
    finally:
        amp.close()
        outlet.close()


def test_a_realtime_session_publishes_its_events_as_lsl_markers(tmp_path):
    import json

    from errloop.core.recording.session_recording import load_recording
    from errloop.core.runtime.config import parse_config
    from errloop.protocol.session import run_session

    session = _name()
    config = parse_config(
        f'[session]\nname = "{session}"\n[training]\ntrials = 3\n'
        "inter_move_s = 1.0\n[feedback]\nmove_duration_s = 0.3\n"
        "[testing]\ntrials = 0\n"
    )
    result: dict = {}
    thread = threading.Thread(
        target=lambda: result.update(
            run=run_session(config, realtime=True, run_dir=tmp_path / "run")
        ),
        daemon=True,
    )
    thread.start()
    found = pylsl.resolve_bypred(f"name='errloop-{session}-markers-json'", 1, 20.0)
    assert found, "no marker stream"
    inlet = pylsl.StreamInlet(found[0], recover=False)
    markers = []
    try:
        inlet.open_stream(5.0)
        deadline = time.monotonic() + 60
        while thread.is_alive() and time.monotonic() < deadline:
            try:
                sample, t = inlet.pull_sample(timeout=0.1)
            except LostError:  # the session ended and took its outlet with it
                break
            if sample is not None:
                markers.append((json.loads(sample[0]), t))
        thread.join(10)
    finally:
        del inlet
    assert "run" in result
    moves = [(m, t) for m, t in markers if m["type"] == "MoveCommanded"]
    recorded = [
        e
        for e in load_recording(tmp_path / "run" / "session.xdf").events
        if e["type"] == "MoveCommanded"
    ]
    # markers pushed before the inlet connected are not replayed by LSL
    by_trial = {e["trial"]: e["t"] for e in recorded}
    assert len(recorded) == 3 and len(moves) >= 2
    assert all(t == pytest.approx(by_trial[m["trial"]], abs=1e-9) for m, t in moves)


def test_a_rejected_stream_is_retried_once_per_period_not_in_a_busy_loop(ctx):
    context, log = ctx
    name = _name()
    period = 0.4
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    amp = create_device("amplifier", f"lsl://?name={name}&source_id={name}&stall_s=0.3"
                                     f"&retry_s={period}", context)
    try:
        amp.open(5.0)
        assert outlet.wait_for_consumers(5.0)
        outlet.close()
        del outlet
        while amp.stream_state is StreamState.OK:
            amp.read(0.05)
        # the same name, the wrong montage: refused, and asked again only once per period
        wrong = EEGOutlet(name, PAPER_MONTAGE[:8], FS, source_id=name)
        seen = threading.Event()
        log_mismatches = lambda: [e for e in log.of_type(DeviceCondition)  # noqa: E731
                                  if e.condition == "montage_mismatch"]
        assert wait_until(lambda: log_mismatches(), seen, 5.0)
        first = log_mismatches()[0].t
        seen.wait(4 * period)  # watch four periods go by
        mismatches = log_mismatches()
        span = mismatches[-1].t - first
        assert 2 <= len(mismatches) <= 1 + 4 + 1, len(mismatches)
        assert all(b.t - a.t >= 0.9 * period for a, b in zip(mismatches, mismatches[1:],
                                                              strict=False))
        assert span <= 5 * period
        wrong.close()
    finally:
        amp.close()
    with pytest.raises(ValueError, match="retry_s"):
        create_device("amplifier", f"lsl://?name={name}&retry_s=0", context)


def wait_until(condition, event: threading.Event, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        event.wait(0.01)
    return True
