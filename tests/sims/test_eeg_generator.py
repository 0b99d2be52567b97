"""Synthetic EEG: determinism, lab-like background, ErrP shape, topography and options."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt, welch

from errloop.core.decoding.montage import PAPER_MONTAGE, electrode_positions
from errloop.sims.subjects.eeg import (
    BackgroundModel,
    ResponseModel,
    SyntheticEEG,
    simulate_training,
)
from errloop.sims.subjects.presets import PRESETS, preset, subject_eeg

FS = 256.0


def test_same_seed_same_signal_whatever_the_read_pattern():
    a = SyntheticEEG(seed=3)
    whole = a.samples(0, 12_000)
    b = SyntheticEEG(seed=3)
    rng = np.random.default_rng(0)
    parts, i = [], 0
    while i < 12_000:
        n = int(rng.integers(1, 700))
        parts.append(b.samples(i, min(n, 12_000 - i)))
        i += n
    assert np.array_equal(np.concatenate(parts), whole)
    assert np.array_equal(b.samples(100, 50), whole[100:150])  # re-reading the past
    assert not np.allclose(SyntheticEEG(seed=4).samples(0, 1000), whole[:1000])


def test_responses_are_deterministic_and_read_pattern_independent():
    def run(step):
        eeg = SyntheticEEG(seed=2)
        out = []
        for k in range(0, 5000, step):
            if k % 640 == 0:
                eeg.add_response(k + 3.5, is_error=(k // 640) % 2 == 0)
            out.append(eeg.samples(k, step))
        return np.concatenate(out)[:5000]

    assert np.array_equal(run(64), run(320))
    assert np.array_equal(run(1), run(64))  # a sample at a time


def test_a_response_read_again_after_it_ended_is_the_same():
    eeg = SyntheticEEG(seed=5)
    eeg.add_response(200.25, is_error=True)
    first = np.concatenate([eeg.samples(k, 5) for k in range(0, 1000, 5)])
    eeg.samples(5000, 10)  # the response is long over (its rendering is let go)
    assert np.array_equal(eeg.samples(0, 1000), first)
    assert np.abs(first - SyntheticEEG(seed=5).samples(0, 1000)).max() > 1.0  # it is there


def test_background_amplitudes_are_physiological():
    x = SyntheticEEG(seed=0, background=BackgroundModel(blink_rate_hz=0, muscle_rate_hz=0))
    data = x.samples(0, int(120 * FS))
    rms = data.std(axis=0)
    assert np.all((rms > 5) & (rms < 50)), rms
    assert np.abs(data).max() < 200


def test_spectrum_has_one_over_f_alpha_and_line_noise():
    eeg = SyntheticEEG(seed=1, background=BackgroundModel(blink_rate_hz=0, muscle_rate_hz=0))
    data = eeg.samples(0, int(240 * FS))
    cz = data[:, PAPER_MONTAGE.index("CPz")]
    f, p = welch(cz, FS, nperseg=1024)

    def power(lo, hi):
        return p[(f >= lo) & (f <= hi)].mean()

    assert power(2, 4) > 2 * power(20, 30) > 0  # falls with frequency (1/f)
    assert power(9, 11) > 2 * power(6, 7)  # alpha peak
    assert power(49.5, 50.5) > 10 * power(45, 48)  # line noise


def test_blinks_are_frontal_and_large():
    eeg = SyntheticEEG(seed=5, background=BackgroundModel(blink_rate_hz=0.5, pink_uv=1,
                                                          alpha_uv=0, drift_uv=0, line_uv=0))
    data = eeg.samples(0, int(60 * FS))
    fz, cpz = PAPER_MONTAGE.index("Fz"), PAPER_MONTAGE.index("CPz")
    assert np.abs(data[:, fz]).max() > 20
    assert np.abs(data[:, fz]).max() > 3 * np.abs(data[:, cpz]).max()


def _average(eeg: SyntheticEEG, n: int, is_error: bool, attended: bool | None = True):
    length = int(1.8 * FS)
    onsets = [int(2 * FS) + k * int(2.5 * FS) for k in range(n)]
    for onset in onsets:
        eeg.add_response(onset, is_error, attended)
    data = eeg.samples(0, onsets[-1] + length)
    return np.mean([data[o : o + length] for o in onsets], axis=0)


def _difference(condition: str = "V", **kw) -> np.ndarray:
    model = ResponseModel(condition=condition, jitter_s=0.0, amplitude_cv=0.0, **kw)
    err = _average(SyntheticEEG(seed=9, response=model), 200, True)
    cor = _average(SyntheticEEG(seed=9, response=model), 200, False)
    return err - cor


def test_errp_shape_latencies_and_topography():
    diff = _difference()
    fcz = PAPER_MONTAGE.index("FCz")
    t = np.arange(len(diff)) / FS
    wave = diff[:, fcz]
    early = (t > 0.2) & (t < 0.35)
    late = (t > 0.5) & (t < 0.8)
    t_first = t[early][np.argmin(wave[early])]
    t_second = t[late][np.argmin(wave[late])]
    assert abs(t_first - 0.27) < 0.03 and abs(t_second - 0.65) < 0.03
    assert wave[late].min() < wave[early].min() < 0  # the later negativity is larger
    assert wave[(t > 0.35) & (t < 0.5)].max() > 0  # positivity in between
    peak = np.abs(diff[late]).max(axis=0)
    assert int(np.argmax(peak)) == fcz  # fronto-central, peaking at FCz


def test_vt_shifts_the_latency():
    v = _difference("V")[:, PAPER_MONTAGE.index("FCz")]
    vt = _difference("VT", vt_shift_s=-0.1)[:, PAPER_MONTAGE.index("FCz")]
    t = np.arange(len(v)) / FS
    window = (t > 0.4) & (t < 0.9)
    assert t[window][np.argmin(v[window])] - t[window][np.argmin(vt[window])] == pytest.approx(
        0.1, abs=0.02)


def test_lapses_difficulty_and_correct_moves_give_smaller_responses():
    fcz = PAPER_MONTAGE.index("FCz")
    model = ResponseModel(jitter_s=0.0, amplitude_cv=0.0)
    err = _average(SyntheticEEG(seed=1, response=model), 150, True)[:, fcz]
    lapsed = _average(SyntheticEEG(seed=1, response=model), 150, True, attended=False)[:, fcz]
    correct = _average(SyntheticEEG(seed=1, response=model), 150, False)[:, fcz]
    hard = _average(SyntheticEEG(seed=1, response=ResponseModel(
        difficulty=1.0, jitter_s=0.0, amplitude_cv=0.0)), 150, True)[:, fcz]
    assert np.ptp(err) > 3 * np.ptp(correct) > 0
    assert np.allclose(lapsed, correct) and np.allclose(hard, correct)
    eeg = SyntheticEEG(seed=0, response=ResponseModel(lapse_rate=0.3))
    infos = [eeg.add_response(float(k), True) for k in range(2000)]
    assert np.mean([not i.attended for i in infos]) == pytest.approx(0.3, abs=0.04)
    assert all(eeg.add_response(1.0, False).attended for _ in range(50))


@functools.cache
def _theta_ratio(difficulty: float, trials: int = 400) -> float:
    """5-10 Hz power 1-1.5 s after errors over that after correct moves, at FCz after the
    common average reference (as the paper measures it); no ErrP or evoked response."""
    model = ResponseModel(errp_uv=0.0, evoked_uv=0.0, theta_gain=0.3, lapse_rate=0.0,
                          difficulty=difficulty)
    bg = BackgroundModel(blink_rate_hz=0, muscle_rate_hz=0)
    sos = butter(4, [5, 10], btype="bandpass", fs=FS, output="sos")
    fcz = PAPER_MONTAGE.index("FCz")

    def band_power(is_error):
        eeg = SyntheticEEG(seed=2, background=bg, response=model)
        onsets = [int(2 * FS) + k * int(2.5 * FS) for k in range(trials)]
        for o in onsets:
            eeg.add_response(o, is_error)
        x = eeg.samples(0, onsets[-1] + int(2 * FS))
        x = sosfiltfilt(sos, (x - x.mean(axis=1, keepdims=True))[:, fcz])
        win = slice(int(1.0 * FS), int(1.5 * FS))
        return np.mean([np.mean(x[o:][win] ** 2) for o in onsets])

    return band_power(True) / band_power(False)


def test_theta_power_rises_after_errors():
    """By the model's gain at FCz after the common average reference, as the paper measures."""
    assert 1.12 < _theta_ratio(0.0) < 1.4


@pytest.mark.parametrize("difficulty", [0.5, 0.78])
def test_theta_power_shrinks_with_the_errp(difficulty):
    # induced by the same error monitoring as the ErrP: a hard subject's increase is smaller
    # in proportion (kept whole, it outweighed a faint ErrP in windows of 1-1.8 s)
    share = (_theta_ratio(difficulty) - 1.0) / (_theta_ratio(0.0) - 1.0)
    assert share == pytest.approx(1.0 - difficulty, abs=0.08)


def test_other_montages_and_rates():
    eeg = SyntheticEEG(("Fp1", "Fz", "Cz", "Pz", "O2", "T7"), 512.0, seed=0)
    assert eeg.samples(0, 1024).shape == (1024, 6)
    with pytest.raises(ValueError, match="'XY1' is not a 10-10 name"):
        SyntheticEEG(("Fz", "XY1"))
    with pytest.raises(ValueError, match="unique"):
        SyntheticEEG(("Fz", "Fz"))
    assert electrode_positions(["FC3"])[0, 0] < 0 < electrode_positions(["FC4"])[0, 0]


def test_presets_cover_the_papers_subjects():
    assert sorted(PRESETS) == [f"S0{i}" for i in range(1, 9)]
    for name, p in PRESETS.items():
        assert p.condition == ("V" if int(name[1:]) % 2 else "VT")
        assert subject_eeg(name).response.condition == p.condition
    with pytest.raises(ValueError, match="unknown subject preset 'S09'"):
        preset("S09")


def test_simulated_training_labels_and_onsets():
    rec = simulate_training(subject_eeg("S01"), n_trials=40, seed=3)
    assert rec.data.shape[1] == 16 and len(rec.onsets) == len(rec.labels) == 40
    assert 0 < rec.labels.sum() < 40
    assert np.all(np.diff(rec.onsets) == int(2.5 * FS))


def test_sim_amplifier_follows_the_session_settings_unless_the_url_says_otherwise():
    from errloop.core.runtime.clock import VirtualClock
    from errloop.core.runtime.config import parse_config
    from errloop.core.runtime.events import EventBus
    from errloop.devices.base import DeviceContext
    from errloop.devices.registry import create_device
    from errloop.devices.settings import DeviceSettings

    config = parse_config('[session]\nsubject = "S05"\ncondition = "VT"\n')
    context = DeviceContext(clock=VirtualClock(), bus=EventBus(),
                            settings=DeviceSettings.from_config(config))
    amp = create_device("amplifier", "sim://", context)
    assert amp.generator.subject == "S05" and amp.generator.response.condition == "VT"
    amp = create_device("amplifier", "sim://?subject=S02&condition=V", context)
    assert amp.generator.subject == "S02" and amp.generator.response.condition == "V"
