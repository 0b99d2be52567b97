"""Simulated EEG amplifier: synthetic EEG on the session clock, behind ``Amplifier``.

Samples are generated lazily up to the clock's ``now`` in fixed blocks, so the signal
is the same for a seed whatever the read pattern. Stimulus-locked responses (ErrPs and
the evoked response every move produces) are added by the simulated person through
:meth:`SimAmplifier.add_response`.
"""

from __future__ import annotations

import math
from typing import Self

import numpy as np

from errloop.devices.base import Amplifier, DeviceContext, SampleChunk
from errloop.devices.url import DeviceURL

from .eeg import PAPER_MONTAGE, SyntheticEEG

__all__ = ["SimAmplifier"]


class SimAmplifier(Amplifier):
    scheme = "sim"
    summary = "synthetic ErrP EEG (sim://?subject=S01&rate=256&seed=0)"

    def __init__(
        self,
        context: DeviceContext,
        generator: SyntheticEEG,
        name: str = "sim-amplifier",
    ) -> None:
        super().__init__(context, name)
        self.generator = generator
        self._t0 = 0.0
        self._next_index = 0

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"subject", "rate", "seed"})
        rate = url.param("rate", float, 256.0)
        if not 32 <= rate <= 4096:
            raise url.error(f"parameter 'rate'={rate}: expected 32-4096 Hz")
        generator = SyntheticEEG(
            channel_names=PAPER_MONTAGE,
            sampling_rate=rate,
            subject=url.param("subject", str, "S01"),
            seed=url.param("seed", int, 0),
        )
        return cls(context, generator)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.generator.channel_names

    @property
    def sampling_rate(self) -> float:
        return self.generator.sampling_rate

    def _open(self, timeout: float) -> None:
        self._t0 = self.context.clock.now()
        self._next_index = 0

    def _close(self) -> None:
        pass

    def sample_time(self, index: int) -> float:
        return self._t0 + index / self.sampling_rate

    def add_response(self, onset_t: float, is_error: bool) -> None:
        """Add the brain's response to a stimulus perceived at session time ``onset_t``."""
        self._require_open()
        onset_index = (onset_t - self._t0) * self.sampling_rate
        self.generator.add_response(onset_index, is_error)

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        clock = self.context.clock
        available = math.floor((clock.now() - self._t0) * self.sampling_rate) + 1
        if available <= self._next_index:
            clock.sleep_until(min(self.sample_time(self._next_index), clock.now() + timeout))
            available = math.floor((clock.now() - self._t0) * self.sampling_rate) + 1
        n = max(0, available - self._next_index)
        data = self.generator.samples(self._next_index, n)
        timestamps = self._t0 + (self._next_index + np.arange(n)) / self.sampling_rate
        self._next_index += n
        return SampleChunk(data=data, timestamps=timestamps)
