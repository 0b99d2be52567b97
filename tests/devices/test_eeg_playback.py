"""Playback amplifier: exact replay of recordings, pacing, fresh timestamps, loop and seek."""

from __future__ import annotations

import math

import numpy as np
import pytest

from errloop.core.recording.session_recording import SessionRecorder
from errloop.core.recording.session_recording import load_recording as load_session
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus
from errloop.devices.amplifiers.playback import PlaybackAmplifier, Recording, load_recording
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.presets import subject_eeg

FS = 256.0


@pytest.fixture
def run_dir(tmp_path):
    """A run folder recorded from the simulated amplifier (20 s)."""
    clock, bus = VirtualClock(start=100.0), EventBus()
    amp = SimAmplifier(DeviceContext(clock, bus), subject_eeg("S01"))
    recorder = SessionRecorder(tmp_path / "run" / "session.xdf", amp.channel_names,
                               amp.sampling_rate, clock.now())
    with clock.participant():
        amp.open()
        amp.add_response(101.0, True)
        while clock.now() < 120:
            clock.sleep(0.25)
            chunk = amp.read(0.0)
            recorder.eeg(chunk.data, chunk.timestamps)
    recorder.close()
    return tmp_path / "run"


def _play(url: str, seconds: float, period: float = 0.1):
    clock = VirtualClock()
    amp = create_device("amplifier", url, DeviceContext(clock, EventBus()))
    chunks = []
    with clock.participant():
        amp.open()
        while clock.now() < seconds:
            chunk = amp.read(timeout=period)
            if len(chunk):
                chunks.append(chunk)
            else:
                clock.sleep(period)
    return amp, chunks


def test_playback_of_a_run_folder_reproduces_the_samples_exactly(run_dir):
    rec = load_session(run_dir / "session.xdf")
    recorded, stamps = rec.eeg, rec.eeg_t
    amp, chunks = _play(f"playback://{run_dir}", seconds=25)
    data = np.concatenate([c.data for c in chunks])
    assert np.array_equal(data, recorded)
    # the XDF path of playback reads with pyxdf's dejittering: equal to well below a sample
    assert np.allclose(np.concatenate([c.timestamps for c in chunks]), stamps, rtol=0, atol=1e-6)
    assert amp.channel_names == tuple(rec.channel_names) and amp.sampling_rate == FS
    assert not any(c.gap_before for c in chunks) and amp.ended


def test_pacing_speed_and_fresh_timestamps(run_dir):
    clock = VirtualClock(start=50.0)
    amp = PlaybackAmplifier(DeviceContext(clock, EventBus()), run_dir, speed=4.0,
                            fresh_timestamps=True)
    with clock.participant():
        amp.open()
        clock.sleep(1.0)
        chunk = amp.read(0.0)
    assert len(chunk) == int(4 * FS) + 1  # 4 s of recording in 1 s of session time
    assert chunk.timestamps[0] == 50.0
    assert np.allclose(np.diff(chunk.timestamps), 1 / (4 * FS))


def test_loop_and_seek_mark_the_discontinuity(tmp_path):
    n = 100
    rec = Recording(np.arange(n * 2, dtype=float).reshape(n, 2), np.arange(n) / FS, ("Fz", "Cz"),
                    FS)
    np.savez(tmp_path / "x.npz", data=rec.data, timestamps=rec.timestamps,
             channel_names=np.array(rec.channel_names), sampling_rate=FS)
    clock = VirtualClock()
    amp = create_device("amplifier", f"playback://{tmp_path}/x.npz?loop=true&speed=max",
                        DeviceContext(clock, EventBus()))
    with clock.participant():
        amp.open()
        first, second = amp.read(0.0), amp.read(0.0)
        assert np.array_equal(first.data, rec.data) and not first.gap_before
        assert np.array_equal(second.data[:n], rec.data) and second.gap_before
        assert second.timestamps[0] == pytest.approx(n / FS)  # still increasing
        amp.seek(50 / FS)
        after = amp.read(0.0)
        assert after.gap_before and after.data[0, 0] == rec.data[50, 0]


def test_mne_readable_files(tmp_path):
    import mne

    info = mne.create_info(["Fz", "Cz"], FS, "eeg")
    data = np.random.default_rng(0).standard_normal((2, 512)) * 1e-5
    mne.io.RawArray(data, info, verbose="error").save(tmp_path / "x_raw.fif", verbose="error")
    rec = load_recording(tmp_path / "x_raw.fif")
    assert rec.channel_names == ("Fz", "Cz") and rec.sampling_rate == FS
    assert np.allclose(rec.data, data.T * 1e6)


def test_bad_sources_and_urls(tmp_path):
    ctx = DeviceContext(VirtualClock(), EventBus())
    with pytest.raises(DeviceError, match="does not exist"):
        PlaybackAmplifier(ctx, tmp_path / "nope").open()
    np.savez(tmp_path / "bad.npz", data=np.zeros((3, 2)))
    with pytest.raises(DeviceError, match="missing array"):
        PlaybackAmplifier(ctx, tmp_path / "bad.npz").open()
    for url, message in [("playback://", "expected a recording path"),
                         ("playback:///x?speed=0", "expected > 0"),
                         ("playback:///x?timestamps=new", "original or fresh")]:
        with pytest.raises(DeviceURLError, match=message):
            create_device("amplifier", url, ctx)
    assert math.isinf(create_device("amplifier", "playback:///x?speed=max", ctx).speed)
