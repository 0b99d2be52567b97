"""Evenly spaced timestamps for a sampled stream whose samples are stamped when they arrive.

Boards that send packets over USB serial or Bluetooth deliver samples in bursts, so their
arrival times jitter by milliseconds while the samples themselves were taken at the board's
fixed rate. As liblsl's dejitter post-processing does, the time of sample ``k`` is a line
``t0 + k * period`` fitted to the arrival times by least squares with exponential
forgetting (``half_time_s``), so the fit follows a slow drift of the board's crystal
against the host clock (its slope is fitted from ``drift_after_s`` of samples on; before,
only the offset). Like liblsl's, the times carry the link's latency, but the line is
lowered where a sample arrived before it (it was taken before it arrived), so the times
sit near the earliest arrivals rather than the mean. The times follow the line by at most
a quarter of a period per call, so a moving estimate never looks like a gap (1.5 periods,
:data:`errloop.core.decoding.epochs.GAP_TOLERANCE`) or a repeated sample. Sample indices skip
with lost packets, so timestamps stay right across a short loss; after a stall the fit
starts again (:meth:`reset`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Dejitter"]

#: Most a step between calls may differ from the nominal spacing, in periods.
SLEW = 0.25


class Dejitter:
    def __init__(self, sampling_rate: float, half_time_s: float = 90.0,
                 drift_after_s: float = 5.0) -> None:
        self.period = 1.0 / float(sampling_rate)
        #: the slope (drift) is fitted once this many samples' worth of weight is in
        self.min_weight_for_slope = drift_after_s * float(sampling_rate)
        self.forget = 0.5 ** (1.0 / (half_time_s * float(sampling_rate)))
        self.reset()

    def reset(self) -> None:
        """Forget the fit (the next sample starts a new line)."""
        self._origin: float | None = None  # arrival time of sample 0 of the current line
        self._sums = np.zeros(5)  # weighted sums of 1, k, k², r, k·r (r: residual arrival)
        self._last = -np.inf
        self._last_k: float | None = None

    def __call__(self, indices: np.ndarray, arrivals: np.ndarray) -> np.ndarray:
        """Fitted times of samples ``indices`` (increasing sample counts since :meth:`reset`)
        that arrived at ``arrivals``; strictly increasing over successive calls."""
        k = np.asarray(indices, dtype=float)
        t = np.asarray(arrivals, dtype=float)
        if self._origin is None:
            self._origin = float(t[0] - k[0] * self.period)
        r = t - (self._origin + k * self.period)  # arrival minus the nominal line
        weights = self.forget ** np.arange(len(k) - 1, -1, -1, dtype=float)
        self._sums = self._sums * self.forget ** len(k) + np.array(
            [weights.sum(), weights @ k, weights @ (k * k), weights @ r, weights @ (k * r)])
        w, sk, skk, sr, skr = self._sums
        var = w * skk - sk * sk
        slope = (w * skr - sk * sr) / var if w >= self.min_weight_for_slope else 0.0
        intercept = (sr - slope * sk) / w
        fitted = self._origin + k * self.period + intercept + slope * k
        fitted -= max(0.0, float((fitted - t).max()))  # never after a sample's arrival
        if self._last_k is not None:  # slew-limit: spacing off by at most SLEW of a period
            expected = self._last + (k[0] - self._last_k) * self.period
            fitted += np.clip(fitted[0], expected - SLEW * self.period,
                              expected + SLEW * self.period) - fitted[0]
        self._last, self._last_k = float(fitted[-1]), float(k[-1])
        return fitted
