"""Dejittered timestamps: even, increasing, and on the board's true sampling times."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.devices.amplifiers.dejitter import SLEW, Dejitter


@settings(max_examples=40, deadline=None)
@given(rate=st.sampled_from([125.0, 200.0, 250.0, 256.0, 500.0]),
       drift_ppm=st.floats(-100, 100), latency_s=st.floats(0.0, 0.01),
       jitter_s=st.floats(0.0001, 0.004), chunk=st.integers(1, 40),
       lost_at=st.integers(3000, 9000), lost=st.integers(0, 20), seed=st.integers(0, 2**16))
def test_times_follow_the_boards_clock_through_jitter_drift_and_lost_packets(
        rate, drift_ppm, latency_s, jitter_s, chunk, lost_at, lost, seed):
    rng = np.random.default_rng(seed)
    n = int(rate * 60)
    k = np.arange(n)
    k = k[(k < lost_at) | (k >= lost_at + lost)]  # packets lost on the way
    true = 1000.0 + k / rate * (1 + drift_ppm * 1e-6)
    arrivals = true + latency_s + rng.exponential(jitter_s, len(k))
    dejitter = Dejitter(rate)
    out = np.concatenate([dejitter(k[i:i + chunk], arrivals[i:i + chunk])
                          for i in range(0, len(k), chunk)])
    spacing = np.diff(out) / np.diff(k) * rate
    assert spacing.min() > 1 - SLEW - 1e-3 and spacing.max() < 1 + SLEW + 1e-3
    # after ten seconds: within a jitter's width of the true times plus the mean latency
    late = k >= 10 * rate
    error = out[late] - (true[late] + latency_s + jitter_s)
    assert np.abs(error).max() < max(2 * jitter_s, 1.5 / rate * SLEW) + 5e-4
    # and, once settled, not after a sample arrived by more than the slew lets it catch up
    assert (out[late] - arrivals[late]).max() < jitter_s + SLEW / rate + 1e-4
