"""Synthetic ErrP EEG: background activity plus stimulus-locked responses.

Deterministic for a seed: background samples are drawn in fixed blocks indexed by
sample number, so any read pattern yields the same signal.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["PAPER_MONTAGE", "SyntheticEEG"]

#: The paper's 16 electrodes (§1).
PAPER_MONTAGE: tuple[str, ...] = (
    "Fz", "FC3", "FC1", "FCz", "FC2", "FC4", "C3", "C1",
    "Cz", "C2", "C4", "CP3", "CP1", "CPz", "CP2", "CP4",
)

_BLOCK = 256


class SyntheticEEG:
    """Gaussian background with an ErrP template on error stimuli, in microvolts."""

    def __init__(
        self,
        channel_names: Sequence[str] = PAPER_MONTAGE,
        sampling_rate: float = 256.0,
        subject: str = "S01",
        seed: int = 0,
        noise_uv: float = 10.0,
        errp_uv: float = 6.0,
    ) -> None:
        self.channel_names = tuple(channel_names)
        self.sampling_rate = float(sampling_rate)
        self.subject = subject
        self.seed = seed
        self.noise_uv = noise_uv
        self.errp_uv = errp_uv
        self._blocks: dict[int, np.ndarray] = {}
        self._responses: list[tuple[float, bool]] = []
        names = [c.upper() for c in self.channel_names]
        fcz = names.index("FCZ") if "FCZ" in names else 0
        self._topography = np.exp(-0.5 * ((np.arange(len(names)) - fcz) / 4.0) ** 2)

    def add_response(self, onset_index: float, is_error: bool) -> None:
        self._responses.append((onset_index, is_error))

    def _block(self, b: int) -> np.ndarray:
        block = self._blocks.get(b)
        if block is None:
            rng = np.random.default_rng([self.seed, b])
            block = rng.standard_normal((_BLOCK, len(self.channel_names))) * self.noise_uv
            self._blocks[b] = block
        return block

    def _template(self, t: np.ndarray, is_error: bool) -> np.ndarray:
        evoked = 2.0 * np.exp(-0.5 * ((t - 0.30) / 0.08) ** 2)
        if not is_error:
            return evoked
        return evoked - self.errp_uv * (
            0.5 * np.exp(-0.5 * ((t - 0.27) / 0.04) ** 2)
            + np.exp(-0.5 * ((t - 0.65) / 0.08) ** 2)
        )

    def samples(self, start: int, n: int) -> np.ndarray:
        """Samples ``start .. start + n`` as an (n, channels) float array."""
        out = np.empty((n, len(self.channel_names)))
        i = 0
        while i < n:
            index = start + i
            b, offset = divmod(index, _BLOCK)
            take = min(_BLOCK - offset, n - i)
            out[i : i + take] = self._block(b)[offset : offset + take]
            i += take
        idx = start + np.arange(n)
        horizon = start - 1.5 * self.sampling_rate  # responses older than this have ended
        self._responses = [r for r in self._responses if r[0] >= horizon]
        for onset, is_error in self._responses:
            t = (idx - onset) / self.sampling_rate
            mask = (t >= 0) & (t < 1.5)
            if mask.any():
                out[mask] += self._template(t[mask], is_error)[:, None] * self._topography
        return out
