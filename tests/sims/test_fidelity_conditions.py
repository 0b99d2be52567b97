"""Necessary conditions of the closed-loop fidelity goals, cheap enough for every test run.

The goals themselves (mean AUCs over three seeds of 24 whole sessions, per-subject delays,
the grand average, the time-frequency box) are measured by ``python -m benchmarks fidelity``
and stated in the README; a whole replication is too slow for a test. What is checked here
are the simulation's properties without which no session could meet them.
"""

from __future__ import annotations

import numpy as np
import pytest

from errloop.core.decoding.calibration import calibrate
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import (
    CursorShown,
    EventBus,
    EventLog,
    MoveCommanded,
    StimulusPerceived,
)
from errloop.devices.base import DeviceContext
from errloop.protocol.report import TF_EPOCH_S, _onset_epochs, _tf_power
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.calibrate_presets import training_epochs
from errloop.sims.subjects.eeg import simulate_training
from errloop.sims.subjects.person import PersonModel
from errloop.sims.subjects.presets import PRESETS, subject_eeg

#: The paper's means: training (10-fold CV) and online testing AUC per condition.
PAPER_AUC = {"V": (0.73, 0.60), "VT": (0.69, 0.59)}
TOLERANCE = 0.03


def _theta_box(name: str, condition: str, seed: int, trials: int = 300) -> float:
    """E - C power at FCz, 5-10 Hz, 1-1.5 s after onset, in % (the report's measure)."""
    rec = simulate_training(subject_eeg(name, seed, condition=condition), n_trials=trials,
                            seed=seed)
    car = rec.data - rec.data.mean(axis=1, keepdims=True)
    fcz = rec.channel_names.index("FCz")
    t = np.arange(len(car)) / rec.sampling_rate
    raw, ok = _onset_epochs(car[:, fcz], t, rec.onsets / rec.sampling_rate,
                            rec.sampling_rate, TF_EPOCH_S)
    times, error, correct = _tf_power(raw, rec.labels[ok].astype(bool), rec.sampling_rate)
    freqs = np.arange(2.0, 31.0)
    box = (error - correct)[(freqs >= 5) & (freqs <= 10)][:, (times >= 1.0) & (times <= 1.5)]
    return float(box.mean())


@pytest.mark.parametrize("name,seed", [("S05", 3), ("S08", 4)])
def test_the_5_10_hz_increase_is_clearly_stronger_in_vt(name, seed):
    # the same subject and EEG in both conditions: only the feedback differs
    v, vt = _theta_box(name, "V", seed), _theta_box(name, "VT", seed)
    assert 5.0 < v < 40.0  # "up to +30 %" (the box's mean is below its maximum)
    assert vt > 1.3 * v, (v, vt)  # the paper: ~50 % stronger in VT


def _attended_share(phase: str, moves: int = 600, interval_s: float = 2.5) -> float:
    """Share of error moves the default simulated person attends to in a phase of the
    paper's length, starting after a 600-move training phase."""
    clock, bus = VirtualClock(), EventBus()
    amp = SimAmplifier(DeviceContext(clock, bus), subject_eeg("S01", 2),
                       person=PersonModel(seed=7))
    log = EventLog(bus, StimulusPerceived)
    rng = np.random.default_rng(5)
    with clock.participant():
        amp.open()
        start = 0 if phase == "training" else moves
        for k in range(start, start + moves):
            t = 2.0 + k * interval_s
            error = bool(rng.random() < 0.25)
            bus.publish(MoveCommanded(t=t, phase=phase, trial=k + 1, from_cell=(0, 0),
                                      to_cell=(-1, 0) if error else (1, 0), direction="right",
                                      target=(3, 0), is_error=error))
            bus.publish(CursorShown(t=t, trial=k + 1, cell=(0, 0)))
        amp.close()
    return float(np.mean([p.attended for p in log.of_type(StimulusPerceived) if p.is_error]))


#: The share of the paper's training-to-testing drop the testing lapses carry (the rest is the
#: 1-D -> 2-D change of the ErrP, ``person.TESTING_TASK_CHANGE``): about a fifth, measured.
LAPSE_SHARE = (0.15, 0.45)


def test_testing_lapses_carry_only_part_of_the_papers_drop():
    # A frozen decoder's online AUC over errors of which a share a has an ErrP is
    # 0.5 + a * (its AUC on ErrP errors - 0.5): lapses alone carrying the share s of the
    # paper's drop make the attended share fall by 1 - s * drop / (train AUC - 0.5).
    ratio = _attended_share("route_learning") / _attended_share("training")
    for train, test in PAPER_AUC.values():
        low, high = (1 - share * (train - test) / (train - 0.5) for share in LAPSE_SHARE[::-1])
        assert low < ratio < high, (ratio, low, high)


def test_vt_subjects_respond_earlier():
    # the paper's best delays: VT 0.30 s vs V 0.53 s on average
    shifts = {c: np.mean([p.response_model().shift_s for p in PRESETS.values()
                          if p.condition == c]) for c in ("V", "VT")}
    assert shifts["VT"] < shifts["V"] - 0.1


def test_a_hard_subjects_late_windows_decode_worse_than_its_errp():
    # S04 (the hardest VT preset, paper 0.2 s): windows from 0.8 s on hold none of its ErrP,
    # only the 5-10 Hz increase. Kept whole instead of shrinking with the ErrP, that increase
    # made them decode as well as the faint ErrP (on this seed, best at 1.0 s), and the
    # sessions' best delays came out late: a best delay is an argmax over a flat curve.
    epochs, labels, fs = training_epochs("S04", seed=0)
    delays = (0.0, 0.1, 0.2, 0.3, 0.8, 0.9, 1.0)
    auc = calibrate(epochs, labels, fs, delays, window_s=0.8, decoder="paper").auc_per_delay
    assert max(auc[4:]) < max(auc[:4]), dict(zip(delays, auc.round(3), strict=True))
