"""The XDF writer judged by pyxdf: streams, sample counts, strings, torn files, append."""

import os

import numpy as np
import pytest
import pyxdf

from errloop.core.recording.xdf import StreamSpec, XdfError, XdfWriter, valid_length


def _writer(path):
    w = XdfWriter(path, {"software": "errloop test", "config": '{"a": "<&>"}'}, fsync=False)
    w.add_stream(StreamSpec("EEG", "EEG", 3, 256.0, "float32",
                            channels=[{"label": c, "unit": "uV"} for c in "abc"]), 0.0)
    w.add_stream(StreamSpec("events", "Markers", 1, 0.0, "string"), 0.0)
    return w


def test_roundtrip_with_pyxdf(tmp_path):
    path = tmp_path / "a.xdf"
    w = _writer(path)
    rng = np.random.default_rng(0)
    data = rng.standard_normal((1000, 3)).astype(np.float32)
    t = np.arange(1000) / 256
    for i in range(0, 1000, 137):
        w.push("EEG", data[i : i + 137], t[i : i + 137])
        w.push_strings("events", ['{"x": "é"}'], [t[i]])
        w.flush()
    w.clock_offset("EEG", 1.0, -0.25)
    w.close()
    streams, header = pyxdf.load_xdf(str(path), synchronize_clocks=False)
    eeg = next(s for s in streams if s["info"]["name"] == ["EEG"])
    assert np.array_equal(eeg["time_series"], data) and np.allclose(eeg["time_stamps"], t)
    assert eeg["footer"]["info"]["sample_count"] == ["1000"]
    assert eeg["clock_values"] == [-0.25]
    ev = next(s for s in streams if s["info"]["name"] == ["events"])
    assert ev["time_series"][0] == ['{"x": "é"}'] and len(ev["time_series"]) == 8
    assert header["info"]["config"] == ['{"a": "<&>"}']


def test_torn_tail_is_cut_and_append_continues(tmp_path):
    path = tmp_path / "b.xdf"
    w = _writer(path)
    w.push("EEG", np.ones((10, 3)), np.arange(10.0))
    w.flush()
    size = path.stat().st_size
    # simulate a crash: the process dies; then a torn half chunk at the end
    os.close(w._fd)
    w._closed = True
    w._stop.set()
    with open(path, "ab") as f:
        f.write(b"\x04\xff\x00\x00\x00\x03\x00\x01")
    assert valid_length(path) == size
    w2 = XdfWriter.append(path, fsync=False)
    w2.add_stream(StreamSpec("EEG", "EEG", 3, 256.0, "float32"), 0.0)
    w2.push("EEG", 2 * np.ones((5, 3)), np.arange(10.0, 15.0))
    w2.close()
    streams, _ = pyxdf.load_xdf(str(path), synchronize_clocks=False)
    eeg = next(s for s in streams if s["info"]["name"] == ["EEG"])
    assert len(eeg["time_stamps"]) == 15 and eeg["time_series"][-1, 0] == 2
    with pytest.raises(XdfError, match="closed normally"):
        XdfWriter.append(path)


def test_bad_input_named(tmp_path):
    w = _writer(tmp_path / "c.xdf")
    with pytest.raises(XdfError, match=r"expected \(n, 3\)"):
        w.push("EEG", np.ones((2, 4)), np.zeros(2))
    with pytest.raises(XdfError, match="no stream 'nope'"):
        w.push("nope", np.ones((2, 3)), np.zeros(2))
    with pytest.raises(XdfError, match="use push_strings"):
        w.push("events", np.ones((1, 1)), np.zeros(1))
    w.close()
    with pytest.raises(XdfError, match="closed"):
        w.push("EEG", np.ones((1, 3)), np.zeros(1))
