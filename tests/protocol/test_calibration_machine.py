"""The calibration phase by itself: recorded training epochs in the session's filter, a fake
amplifier on a virtual clock, no session runner and no simulator."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.decoding.model_io import load_model
from errloop.core.runtime.config import CalibrationConfig, SessionConfig
from errloop.core.runtime.events import CalibrationFinished, PhaseChanged
from errloop.core.runtime.phases import SessionPhase
from errloop.protocol.acquisition import ACQUISITION_PERIOD_S
from errloop.protocol.calibration_phase import (
    CALIBRATION_NAME,
    MAX_AUTO_RERUNS,
    MODEL_NAME,
    count_rerun,
    run_calibration,
)
from errloop.protocol.errp import FilteredSignal
from errloop.protocol.run_state import RunState
from tests.protocol.machine_fakes import IdleAmplifier, Rig

CHANNELS = ("Fz", "FCz", "Cz", "CPz", "Pz", "C3")
RATE = 128.0
INTER_MOVE_S = 2.5
#: The recorded ErrP: a negative deflection over FCz this long after an error's onset.
ERRP_AT_S = 0.35


class RecordedAmplifier(IdleAmplifier):
    """The amplifier the recorded epochs came from (its channels and rate)."""

    @property
    def channel_names(self) -> tuple[str, ...]:
        return CHANNELS

    @property
    def sampling_rate(self) -> float:
        return RATE


def _recorded_signal(labels: list[bool], seed: int = 0) -> tuple[FilteredSignal, list[float]]:
    """Training EEG as the acquisition would have fed it: noise, and an ErrP after every
    error's onset; one move every ``INTER_MOVE_S`` from 1 s on. Returns it and the onsets."""
    rng = np.random.default_rng(seed)
    onsets = [1.0 + INTER_MOVE_S * k for k in range(len(labels))]
    n = int((onsets[-1] + INTER_MOVE_S + 1.0) * RATE)
    t = np.arange(n) / RATE
    data = rng.normal(0.0, 10.0, (n, len(CHANNELS)))
    for onset, error in zip(onsets, labels, strict=True):
        if error:
            bump = -12.0 * np.exp(-0.5 * ((t - onset - ERRP_AT_S) / 0.08) ** 2)
            data[:, CHANNELS.index("FCz")] += bump
            data[:, CHANNELS.index("Cz")] += 0.6 * bump
    signal = FilteredSignal(len(CHANNELS), RATE)
    for lo in range(0, n, 32):  # in chunks, as acquired
        signal.feed(data[lo : lo + 32].astype(np.float32), t[lo : lo + 32])
    return signal, onsets


def _state(tmp_path: Path, labels: list[bool], review=None, **calibration) -> tuple[RunState, Rig]:
    rig = Rig.build()
    devices = dataclasses.replace(rig.ctx.devices,
                                  amplifier=RecordedAmplifier(rig.ctx.devices.amplifier.context,
                                                              "amp"))
    ctx = dataclasses.replace(rig.ctx, devices=devices)
    cfg = {"delays_s": [0.0, 0.2, 0.4], "folds": 5, **calibration}
    config = SessionConfig(calibration=CalibrationConfig(**cfg))
    signal, onsets = _recorded_signal(labels)
    s = RunState(config, tmp_path, rig.clock, rig.bus, devices, ctx, None, signal,
                 np.random.default_rng(0), None, review)
    s.training_moves.extend(zip(onsets, labels, strict=True))
    return s, rig


def _labels(n: int = 48, every: int = 4) -> list[bool]:
    return [k % every == every - 1 for k in range(n)]


def test_accepted_calibration_publishes_its_phase_and_writes_table_and_model(tmp_path):
    s, rig = _state(tmp_path, _labels())
    start = rig.clock.now()
    result = rig.run(lambda: run_calibration(s))
    assert result is not None
    phases = rig.log.of_type(PhaseChanged)
    assert [(p.previous, p.phase) for p in phases] == [(SessionPhase.TRAINING,
                                                       SessionPhase.CALIBRATION)]
    assert phases[0].t == start
    (finished,) = rig.log.of_type(CalibrationFinished)
    # it waits, on the session clock, until the last epoch at the last delay is complete
    assert finished.t == pytest.approx(start + 0.8 + 0.4 + 2 * ACQUISITION_PERIOD_S)
    assert finished.accepted and finished.delay == result.best_delay
    assert finished.auc == result.auc > 0.85  # the recorded ErrP is plain to see
    written = json.loads((tmp_path / CALIBRATION_NAME).read_text())
    assert written["accepted"] is True and written["n_trials"] == 48
    assert written["n_errors"] == 12
    assert [row["delay"] for row in written["table"]] == [0.0, 0.2, 0.4]
    assert written["best"] == {"delay": result.best_delay, "auc": result.auc, "c": result.c,
                               "e": result.e}
    model = load_model(tmp_path / MODEL_NAME, CHANNELS, RATE)
    assert model.delay == result.best_delay
    assert sorted(p.name for p in tmp_path.iterdir()) == [CALIBRATION_NAME, MODEL_NAME]


def test_an_operator_rejection_writes_the_table_but_no_model(tmp_path):
    seen: list[CalibrationResult] = []

    def reject(result: CalibrationResult) -> bool:
        seen.append(result)
        return False

    s, rig = _state(tmp_path, _labels(), review=reject, min_auc=0.0)
    assert rig.run(lambda: run_calibration(s)) is None
    assert len(seen) == 1 and seen[0].n_trials == 48
    (finished,) = rig.log.of_type(CalibrationFinished)
    assert not finished.accepted and finished.auc == seen[0].auc
    assert json.loads((tmp_path / CALIBRATION_NAME).read_text())["accepted"] is False
    assert not (tmp_path / MODEL_NAME).exists()


def test_the_operators_verdict_overrides_the_auc_threshold(tmp_path):
    s, rig = _state(tmp_path, _labels(), review=lambda result: True, min_auc=1.0)
    assert rig.run(lambda: run_calibration(s)) is not None
    assert (tmp_path / MODEL_NAME).exists()


def test_automatic_review_rejects_below_min_auc_and_allows_one_rerun(tmp_path):
    s, rig = _state(tmp_path, _labels(), min_auc=1.0)
    assert rig.run(lambda: run_calibration(s)) is None
    assert not (tmp_path / MODEL_NAME).exists()
    for _ in range(MAX_AUTO_RERUNS):
        count_rerun(s)
        assert s.training_moves == []  # the re-run collects its own moves
    with pytest.raises(RuntimeError, match="rejected after a re-run"):
        count_rerun(s)


@settings(max_examples=20, deadline=None)
@given(reruns=st.integers(1, 6))
def test_an_operator_may_reject_as_often_as_they_like(reruns):
    s = RunState(SessionConfig(), Path("."), None, None, None, None, None, None,  # type: ignore[arg-type]
                 np.random.default_rng(0), None, review=lambda result: False)
    for k in range(reruns):
        s.training_moves.append((float(k), True))
        count_rerun(s)
        assert s.reruns == k + 1 and s.training_moves == []


@settings(max_examples=6, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(verdicts=st.lists(st.booleans(), min_size=1, max_size=3))
def test_after_any_sequence_of_verdicts_the_folder_holds_the_last_one(tmp_path, verdicts):
    """Re-calibrations into one folder (the re-runs): the table always says the latest
    verdict; a model is there iff some verdict accepted, and it is the accepted one's."""
    for f in tmp_path.iterdir():
        f.unlink()
    answers = iter(verdicts)
    s, rig = _state(tmp_path, _labels(), review=lambda result: next(answers))
    for verdict in verdicts:
        result = rig.run(lambda: run_calibration(s))
        assert (result is not None) == verdict
        assert json.loads((tmp_path / CALIBRATION_NAME).read_text())["accepted"] is verdict
    assert (tmp_path / MODEL_NAME).exists() == any(verdicts)
    assert [e.accepted for e in rig.log.of_type(CalibrationFinished)] == verdicts


@pytest.mark.parametrize("labels", [[False] * 20, [True] * 20], ids=["no errors", "all errors"])
def test_one_class_only_is_refused(tmp_path, labels):
    s, rig = _state(tmp_path, labels)
    with pytest.raises(RuntimeError, match="both error and correct"):
        rig.run(lambda: run_calibration(s))
    assert list(tmp_path.iterdir()) == []  # nothing written
    assert rig.log.of_type(CalibrationFinished) == []


def test_a_single_error_is_too_few_for_any_fold(tmp_path):
    labels = [k == 7 for k in range(30)]
    s, rig = _state(tmp_path, labels)
    with pytest.raises(ValueError, match="at least 2 error and 2 correct trials, got 1 errors"):
        rig.run(lambda: run_calibration(s))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("errors", [2, 3, 7])
def test_fewer_errors_than_folds_lower_the_folds(tmp_path, errors):
    labels = [k < errors for k in range(40)]
    labels = labels[::2] + labels[1::2]  # errors spread over the session
    s, rig = _state(tmp_path, labels, folds=10)
    result = rig.run(lambda: run_calibration(s))
    assert result is not None and result.folds == errors
    assert json.loads((tmp_path / CALIBRATION_NAME).read_text())["n_errors"] == errors


def _half_written(fh, **arrays) -> None:
    """``np.savez`` on a full disk: half an archive, then the error."""
    fh.write(b"PK\x03\x04 half an archive")
    raise OSError("disk full")


def test_a_failing_model_write_leaves_no_partial_file(tmp_path, monkeypatch):
    """The model is written atomically: a write that fails half-way leaves no model and no
    temporary file."""
    import errloop.core.decoding.model_io as model_io

    s, rig = _state(tmp_path, _labels())
    monkeypatch.setattr(model_io.np, "savez", _half_written)
    with pytest.raises(OSError, match="disk full"):
        rig.run(lambda: run_calibration(s))
    assert sorted(p.name for p in tmp_path.iterdir()) == [CALIBRATION_NAME]


def test_a_failing_model_write_keeps_the_previous_model_whole(tmp_path, monkeypatch):
    import errloop.core.decoding.model_io as model_io

    s, rig = _state(tmp_path, _labels())
    assert rig.run(lambda: run_calibration(s)) is not None
    before = (tmp_path / MODEL_NAME).read_bytes()
    monkeypatch.setattr(model_io.np, "savez", _half_written)
    with pytest.raises(OSError, match="disk full"):
        rig.run(lambda: run_calibration(s))
    assert (tmp_path / MODEL_NAME).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [CALIBRATION_NAME, MODEL_NAME]
