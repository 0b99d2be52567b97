"""External data import (arrays, .npz, MNE Raw/Epochs), the report folder, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import mne
import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_epochs, make_stream

from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.calibration_report import table_row, write_calibration_report
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.model_io import load_model
from errloop.core.decoding.preprocessing import preprocess_offline
from errloop.core.recording.datasets import (
    DatasetError,
    from_arrays,
    from_mne_epochs,
    from_mne_raw,
    load_npz,
)


def _raw_and_events(n_trials=60, seed=4):
    data, stamps, onsets, labels = make_stream(n_trials, amplitude=2.0, seed=seed, t0=0.0)
    info = mne.create_info(list(MONTAGE), FS, "eeg")
    raw = mne.io.RawArray(data.T * 1e-6, info, verbose="error")
    samples = np.round(onsets * FS).astype(int)
    events = np.c_[samples, np.zeros_like(samples), np.where(labels == 1, 2, 1)]
    return raw, events, data, stamps, samples / FS, labels


def test_mne_raw_import_matches_our_epoching():
    raw, events, data, stamps, onsets, labels = _raw_and_events()
    ds = from_mne_raw(raw, events, error_codes=[2], correct_codes=[1])
    ours = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    assert ds.channel_names == MONTAGE and ds.sampling_rate == FS
    np.testing.assert_allclose(ds.epochs, ours.epochs, atol=1e-9)
    np.testing.assert_array_equal(ds.labels, labels)
    # an event too close to the end is reported, not dropped silently
    late = np.r_[events, [[raw.n_times - 10, 0, 2]]]
    ds = from_mne_raw(raw, late, error_codes=[2], correct_codes=[1])
    assert len(ds.rejected) == 1 and "incomplete" in ds.rejected[0].reason


def test_mne_epochs_import_uses_samples_from_the_onset(tmp_path):
    raw, events, *_ = _raw_and_events()
    epochs = mne.Epochs(raw, events, {"correct": 1, "error/move": 2}, tmin=-0.2, tmax=1.9,
                        baseline=None, preload=True, verbose="error")
    ds = from_mne_epochs(epochs, ["error"])
    assert ds.epochs.shape[2] == len(epochs.times) - int(0.2 * FS)
    np.testing.assert_array_equal(ds.labels, (events[:, 2] == 2).astype(int))
    np.testing.assert_allclose(ds.epochs[0, 0, :5], epochs.get_data(units="uV")[0, 0, 51:56])
    with pytest.raises(DatasetError, match="no event named 'oops'"):
        from_mne_epochs(epochs, ["oops"])
    late = mne.Epochs(raw, events, tmin=0.1, tmax=1.0, baseline=None, verbose="error")
    with pytest.raises(DatasetError, match="must include the onset"):
        from_mne_epochs(late, [2])


def test_arrays_and_npz_validation(tmp_path):
    with pytest.raises(DatasetError, match="labels must be 1"):
        from_arrays(np.zeros((3, 2, 10)), np.array([0, 1, 5]), FS)
    np.savez(tmp_path / "x.npz", epochs=np.zeros((3, 2, 10)))
    with pytest.raises(DatasetError, match="lacks labels, sampling_rate"):
        load_npz(tmp_path / "x.npz")
    ds = from_arrays(np.ones((2, 3, 300)), np.array([0, 1]), FS, preprocess=True)
    np.testing.assert_allclose(ds.epochs, 0, atol=1e-12)  # CAR of a common signal is zero


def test_report_folder(tmp_path):
    X, y = make_epochs(200, latency=0.4, amplitude=1.5, seed=2)
    result = calibrate(X, y, FS, delays=(0.2, 0.4, 0.6), decoder="best", channel_names=MONTAGE)
    out = write_calibration_report(result, X, y, tmp_path / "rep", subject="S01")
    report = json.loads((out / "report.json").read_text())
    assert report["table_row"] == table_row(result, "S01")
    assert report["selected"] == result.selected and set(report["decoders"]) == {"paper", "xdawn"}
    summary = (out / "summary.md").read_text()
    assert "| S01 | paper |" in summary and "| S01 | xdawn |" in summary
    for png in ("auc_per_delay.png", "grand_average.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob("*.tmp*"))


def _errloop(*args):
    return subprocess.run([sys.executable, "-m", "errloop.cli", *args], capture_output=True,
                          text=True, timeout=240, check=False)


@pytest.mark.timeout(300)
def test_cli_calibrate_npz_and_fif(tmp_path):
    X, y = make_epochs(120, latency=0.4, amplitude=2.0, seed=9)
    np.savez(tmp_path / "s.npz", epochs=X, labels=y, sampling_rate=FS,
             channel_names=np.array(MONTAGE))
    r = _errloop("calibrate", str(tmp_path / "s.npz"), "-o", str(tmp_path / "out"),
                 "--decoder", "paper", "--delays", "0.2", "0.4", "--folds", "5")
    assert r.returncode == 0, r.stderr
    assert "paper" in r.stdout and "AUC" in r.stdout
    model = load_model(tmp_path / "out" / "model.npz", channel_names=MONTAGE, sampling_rate=FS)
    assert model.delay in (0.2, 0.4)

    raw, events, *_ = _raw_and_events(40)
    epochs = mne.Epochs(raw, events, {"correct": 1, "error": 2}, tmin=0.0, tmax=1.9,
                        baseline=None, preload=True, verbose="error")
    epochs.save(tmp_path / "s-epo.fif", verbose="error")
    r = _errloop("calibrate", str(tmp_path / "s-epo.fif"), "-o", str(tmp_path / "fif"),
                 "--error-event", "error", "--decoder", "xdawn", "--delays", "0.4",
                 "--folds", "5")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "fif" / "report.json").read_text())["selected"] == "xdawn"

    r = _errloop("calibrate", str(tmp_path / "s-epo.fif"), "-o", str(tmp_path / "bad"))
    assert r.returncode == 2 and "--error-event" in r.stderr and "Traceback" not in r.stderr
    r = _errloop("calibrate", str(tmp_path / "none.npz"), "-o", str(tmp_path / "bad"))
    assert r.returncode == 2 and "no such file" in r.stderr
