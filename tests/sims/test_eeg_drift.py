"""The simulated person's slow non-stationarity: ErrP amplitude and latency, sensor noise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.sims.subjects.eeg import PAPER_MONTAGE, BackgroundModel, ResponseModel, SyntheticEEG

FS = 250.0  # 0.1 s = 25 samples exactly
STEADY = ResponseModel(amplitude_cv=0.0, jitter_s=0.0, lapse_rate=0.0, theta_gain=0.0)
FCZ = PAPER_MONTAGE.index("FCz")


def _response(model: ResponseModel, onset_s: float, is_error: bool, seed: int = 3):
    gen = SyntheticEEG(PAPER_MONTAGE, FS, seed, response=model)
    onset = onset_s * FS
    gen.add_response(onset, is_error)
    start, n = int(onset), int(2.0 * FS)
    return gen.samples(start, n) - gen.background_samples(start, n)


@settings(max_examples=15, deadline=None)
@given(rate=st.floats(-0.9, 0.9), hours=st.floats(0.0, 1.0))
def test_errp_amplitude_drifts_linearly_in_session_time(rate, hours):
    drifting = dataclasses.replace(STEADY, amplitude_drift_per_h=rate)
    evoked = _response(STEADY, hours * 3600, False)
    ref = _response(STEADY, hours * 3600, True) - evoked
    got = _response(drifting, hours * 3600, True) - evoked
    np.testing.assert_allclose(got, ref * (1 + rate * hours), atol=1e-9)


def test_errp_latency_drifts_and_the_evoked_response_does_not():
    drifting = dataclasses.replace(STEADY, latency_drift_s_per_h=0.1)
    evoked = _response(STEADY, 3600, False)
    np.testing.assert_allclose(_response(drifting, 3600, False), evoked, atol=1e-9)
    ref = (_response(STEADY, 3600, True) - evoked)[:, FCZ]
    got = (_response(drifting, 3600, True) - evoked)[:, FCZ]
    np.testing.assert_allclose(got[25 + 50:400], ref[50:400 - 25], atol=1e-6)
    # at the start of the session nothing has drifted yet
    np.testing.assert_allclose(_response(drifting, 0.0, True), _response(STEADY, 0.0, True))


@pytest.mark.parametrize("rate", [0.5, 1.5])
def test_sensor_noise_grows_with_the_impedance(rate):
    plain = SyntheticEEG(PAPER_MONTAGE, FS, 7)
    drifting = SyntheticEEG(PAPER_MONTAGE, FS, 7, BackgroundModel(sensor_drift_per_h=rate))
    start, n = int(3600 * FS), int(20 * FS)  # one hour in
    extra = drifting.background_samples(start, n) - plain.background_samples(start, n)
    sensor = BackgroundModel().sensor_uv
    assert np.std(extra) == pytest.approx(sensor * rate, rel=0.05)
    early = (drifting.background_samples(0, n) - plain.background_samples(0, n))
    assert np.std(early) < sensor * rate * 0.01


def test_without_drift_the_signal_is_the_steady_one():
    a = SyntheticEEG(PAPER_MONTAGE, FS, 5, response=STEADY)
    b = SyntheticEEG(PAPER_MONTAGE, FS, 5, BackgroundModel(sensor_drift_per_h=0.0),
                     dataclasses.replace(STEADY, amplitude_drift_per_h=0.0,
                                         latency_drift_s_per_h=0.0))
    for g in (a, b):
        g.add_response(100.0, True)
    assert np.array_equal(a.samples(0, 2000), b.samples(0, 2000))
