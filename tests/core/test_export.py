"""``errloop export``: MNE Raw, epochs, EEG-BIDS and EDF+, judged by MNE and mne-bids."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import Counter

import mne
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.cli.main import main
from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.recording.export import MOVE_EVENT_ID, export_recording
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.event_labels import VOCABULARY, event_label
from errloop.protocol.session import run_session

CONFIG = ("[session]\nsubject = \"S03\"\nseed = {seed}\n[training]\ntrials = 40\n"
          "[testing]\ntrials = 20\nroute_trials = 10\n")
pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    return [run_session(parse_config(CONFIG.format(seed=seed)), run_dir=root / f"run{seed}"
                        ).run_dir for seed in (1, 2)]


def _labels(rec):
    inside = [e for e in rec.events if rec.eeg_t[0] <= e["t"] <= rec.eeg_t[-1]]
    return Counter(event_label(e) for e in inside)


def test_fif_has_the_eeg_and_one_annotation_per_event(runs, tmp_path):
    rec = load_recording(runs[0] / "session.xdf")
    path = export_recording(runs[0], "fif", tmp_path)
    raw = mne.io.read_raw_fif(path, preload=True, verbose="error")
    assert raw.ch_names == list(PAPER_MONTAGE) and raw.info["sfreq"] == rec.sampling_rate
    assert np.allclose(raw.get_data(units="uV"), rec.eeg.T, atol=1e-3)
    assert raw.info["meas_date"] is not None and raw.get_montage() is not None
    assert Counter(raw.annotations.description) == _labels(rec)
    assert set(raw.annotations.description) <= set(VOCABULARY)
    # each move's annotation sits on the first sample at or after the move
    moves = [e for e in rec.events if e["type"] == "MoveCommanded"]
    onsets = raw.annotations.onset[np.char.startswith(raw.annotations.description, "move/")]
    samples = np.round(onsets * rec.sampling_rate).astype(int)
    t = np.array([m["t"] for m in moves])
    assert np.all(rec.eeg_t[samples] >= t - 1e-9)
    assert np.all((samples == 0) | (rec.eeg_t[np.maximum(samples - 1, 0)] < t))
    events, event_id = mne.events_from_annotations(raw, verbose="error")
    assert len(event_id) < 30


def test_epochs_of_training_and_testing_moves(runs, tmp_path):
    rec = load_recording(runs[0] / "session.xdf")
    epochs = mne.read_epochs(export_recording(runs[0], "epochs", tmp_path), verbose="error")
    assert set(epochs.event_id) <= set(MOVE_EVENT_ID)
    assert epochs.tmin == pytest.approx(-0.2, abs=0.01) and epochs.tmax >= 1.8 - 0.01
    # every move whose window lies within the EEG (the first one, at the first sample, not)
    fits = [m for m in rec.events if m["type"] == "MoveCommanded"
            and rec.eeg_t[0] <= m["t"] + epochs.tmin and m["t"] + epochs.tmax <= rec.eeg_t[-1]]
    phases = Counter(m["phase"] for m in fits)
    assert phases["training"] >= 38 and phases["testing"] == 20
    assert len(epochs["training"]) == phases["training"]
    assert len(epochs["testing"]) == phases["testing"]
    errors = [m for m in fits if m["is_error"]]
    assert len(epochs["move/error"]) == len(errors) > 0
    first = fits[0]
    sample = int(np.searchsorted(rec.eeg_t, first["t"]) + round(epochs.tmin * 256))
    assert np.allclose(epochs.get_data(units="uV")[0, :, :10], rec.eeg[sample : sample + 10].T,
                       atol=1e-3)


def test_bids_dataset_of_two_runs_of_one_subject(runs, tmp_path):
    from mne_bids import BIDSPath, read_raw_bids

    root = tmp_path / "bids"
    written = [export_recording(run, "bids", root) for run in runs]
    assert [p.name for p in written] == ["sub-S03_task-errloop_run-1_eeg.vhdr",
                                         "sub-S03_task-errloop_run-2_eeg.vhdr"]
    with pytest.raises(FileExistsError, match="already as eeg/sub-S03_task-errloop_run-1"):
        export_recording(runs[0], "bids", root)
    participants = (root / "participants.tsv").read_text().splitlines()
    assert participants[0].startswith("participant_id") and len(participants) == 2
    assert participants[1].startswith("sub-S03")
    assert (root / "dataset_description.json").exists()
    for run, number in zip(runs, (1, 2), strict=True):
        path = BIDSPath(subject="S03", task="errloop", run=number, datatype="eeg", root=root)
        raw = read_raw_bids(path, verbose="error")
        assert raw.ch_names == list(PAPER_MONTAGE)
        rec = load_recording(run / "session.xdf")
        assert np.allclose(raw.get_data(units="uV"), rec.eeg.T, atol=1e-3)  # float32, lossless
        rows = [line.split("\t") for line in
                path.copy().update(suffix="events", extension=".tsv").fpath.read_text()
                .splitlines()]
        trial_type = rows[0].index("trial_type")
        assert Counter(r[trial_type] for r in rows[1:]) == _labels(rec)
        for sidecar in ("eeg.json", "channels.tsv", "events.tsv"):
            assert (root / "sub-S03" / "eeg" / f"sub-S03_task-errloop_run-{number}_{sidecar}"
                    ).exists()
        assert raw.get_montage() is not None
    electrodes = (root / "sub-S03" / "eeg" / "sub-S03_space-CapTrak_electrodes.tsv").read_text()
    assert len(electrodes.splitlines()) == 1 + len(PAPER_MONTAGE)


def test_edf_keeps_channels_and_labels(runs, tmp_path):
    rec = load_recording(runs[0] / "session.xdf")
    raw = mne.io.read_raw_edf(export_recording(runs[0], "edf", tmp_path), verbose="error")
    assert raw.ch_names == list(PAPER_MONTAGE)
    # EDF holds whole 1 s records: MNE pads the last one and marks the padding
    assert len(rec.eeg_t) <= raw.n_times < len(rec.eeg_t) + rec.sampling_rate
    labels = Counter(raw.annotations.description)
    assert labels.pop("BAD_ACQ_SKIP", 0) <= 1 and labels == _labels(rec)
    data = raw.get_data(units="uV", stop=len(rec.eeg_t))
    assert np.abs(data - rec.eeg.T).max() < 0.01 * np.abs(rec.eeg).max()  # 16-bit samples


def test_a_truncated_recording_exports_what_it_holds(runs, tmp_path):
    full = (runs[0] / "session.xdf").read_bytes()
    rng = np.random.default_rng(7)
    for k, fraction in enumerate(rng.uniform(0.2, 0.98, 3)):
        run = tmp_path / f"cut{k}"
        run.mkdir()
        (run / "session.xdf").write_bytes(full[: int(len(full) * fraction)])
        raw = mne.io.read_raw_fif(export_recording(run, "fif", tmp_path / "out"),
                                  verbose="error")
        moves = sum(d.startswith("move/") for d in raw.annotations.description)
        assert 0 < moves <= 60 and raw.n_times > 0


def test_cli_export_and_its_errors(runs, tmp_path, capsys):
    assert main(["export", *map(str, runs), "--to", "fif", "-o", str(tmp_path)]) == 0
    assert capsys.readouterr().out.count("exported:") == 2
    assert {p.name for p in tmp_path.glob("*_raw.fif")} == {"run1_raw.fif", "run2_raw.fif"}
    # the same again: the file exists, nothing overwritten
    assert main(["export", str(runs[0] / "session.xdf"), "--to", "fif",
                 "--output", str(tmp_path)]) == 1
    assert "exists" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["export", str(empty), "--to", "bids", "-o", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nope"), "--to", "edf", "-o", str(tmp_path)]) == 2
    assert "no such run folder" in capsys.readouterr().err
    shutil.copy(runs[0] / "config.json", empty / "session.xdf")  # not an XDF file
    assert main(["export", str(empty), "--to", "edf", "-o", str(tmp_path)]) == 2
    assert "cannot read the recording" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".export-")] == []


def test_cli_usage_error_exit_code(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "errloop.cli", "export", str(tmp_path),
                           "--to", "mat", "-o", str(tmp_path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


def test_events_stay_on_their_samples_across_a_gap_in_the_eeg():
    from errloop.core.recording.export import move_epochs, recording_raw
    from errloop.core.recording.session_recording import Recording

    fs = 256.0
    t = np.concatenate([np.arange(512), 1024 + np.arange(1536)]) / fs  # 2 s missing after 2 s
    eeg = np.repeat(np.arange(len(t), dtype=float)[:, None], 2, axis=1)
    moves = [{"type": "MoveCommanded", "t": when, "phase": "training", "is_error": err}
             for when, err in ((1.0, False), (4.5, True), (6.0, False))]
    rec = Recording(header={"subject": "S01"}, channel_names=["Cz", "Pz"], sampling_rate=fs,
                    eeg=eeg, eeg_t=t, events=moves, decisions=[], snapshots=[],
                    robot_last_t=0.0, runs=1)
    raw = recording_raw(rec)
    ann = raw.annotations
    at = sorted(zip(np.round(ann.onset * fs).astype(int), ann.description, strict=True))
    # events by their time, not by their position in the data; the gap marked where it is
    assert at == [(256, "move/correct"), (512, "BAD boundary"), (512, "EDGE boundary"),
                  (512 + 128, "move/error"), (512 + 512, "move/correct")]
    epochs = move_epochs(rec, raw)
    # the first move's epoch runs across the gap: left out, as MNE leaves such epochs out
    assert len(epochs) == 2 and epochs.drop_log[0] == ("BAD boundary",)
    assert epochs.get_data()[0, 0, 0] == pytest.approx((512 + 128 - 51) * 1e-6)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(3, 300), min_size=1, max_size=4),
       st.lists(st.floats(0, 1), min_size=0, max_size=12), st.integers(0, 2**32 - 1))
def test_annotations_are_on_the_first_sample_at_or_after_each_event(segments, where, seed):
    from errloop.core.recording.export import recording_raw
    from errloop.core.recording.session_recording import Recording

    fs = 128.0
    rng = np.random.default_rng(seed)
    starts = np.cumsum([0] + [n + rng.integers(2, 200) for n in segments[:-1]])
    t = np.concatenate([(s + np.arange(n)) / fs for s, n in zip(starts, segments, strict=True)])
    times = sorted(t[0] + w * (t[-1] - t[0]) for w in where)
    events = [{"type": "ArrivalEvent", "t": float(x), "trial": 1, "cell": [0, 0]}
              for x in times]
    rec = Recording(header={}, channel_names=["Cz"], sampling_rate=fs,
                    eeg=np.zeros((len(t), 1)), eeg_t=t, events=events, decisions=[],
                    snapshots=[], robot_last_t=0.0, runs=1)
    ann = recording_raw(rec).annotations
    samples = np.round(ann.onset * fs).astype(int)
    arrivals = samples[ann.description == "arrival"]
    assert len(arrivals) == len(times)
    for sample, when in zip(arrivals, times, strict=True):
        assert t[sample] >= when - 1e-9 and (sample == 0 or t[sample - 1] < when)
    assert list(samples[ann.description == "BAD boundary"]) == list(np.cumsum(segments)[:-1])
