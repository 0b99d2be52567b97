"""Small synthetic ErrP epochs with a known response latency, for the decoding tests."""

from __future__ import annotations

import numpy as np
from scipy import signal

from errloop.core.decoding.preprocessing import preprocess_offline

MONTAGE = (
    "Fz", "FC3", "FC1", "FCz", "FC2", "FC4", "C3", "C1",
    "Cz", "C2", "C4", "CP3", "CP1", "CPz", "CP2", "CP4",
)
FS = 256.0
EPOCH_SAMPLES = 461  # 1.8 s: delay 1.0 s + 0.8 s window


def errp_waveform(t: np.ndarray, latency: float) -> np.ndarray:
    """Two cycles of 2.5 Hz spanning [latency, latency + 0.8 s), zero elsewhere."""
    u = t - latency
    inside = (u >= 0) & (u < 0.8)
    return np.where(inside, np.sin(2 * np.pi * 2.5 * u), 0.0)


def make_epochs(
    n_trials: int = 300,
    latency: float = 0.4,
    amplitude: float = 3.0,
    error_rate: float = 0.25,
    seed: int = 0,
    n_channels: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """Pre-processed onset-locked epochs (n, ch, 461) and labels (1 = error)."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n_trials) < error_rate).astype(int)
    labels[:2] = (1, 0)  # both classes present whatever the seed
    pad = 256
    n = EPOCH_SAMPLES + pad
    # background: many brain sources seen by every electrode, plus sensor noise
    n_sources = 40
    mixing = rng.standard_normal((n_channels, n_sources))
    raw = rng.standard_normal((n_trials, n, n_sources)) @ mixing.T * (10.0 / np.sqrt(n_sources))
    raw += rng.standard_normal((n_trials, n, n_channels)) * 3.0
    b, a = signal.butter(1, 8.0, fs=FS)  # more low-frequency power, like EEG
    raw = signal.lfilter(b, a, raw, axis=1)
    t = (np.arange(n) - pad) / FS
    topo = np.exp(-0.5 * ((np.arange(n_channels) - 3) / 3.0) ** 2)
    topo -= topo.mean()  # common-average referenced like the background
    epochs = np.stack([preprocess_offline(trial, FS) for trial in raw])
    # added after filtering, so the latency is exact in the pre-processed signal
    epochs += labels[:, None, None] * amplitude * errp_waveform(t, latency)[None, :, None] * topo
    epochs = epochs[:, pad:, :]
    return np.ascontiguousarray(epochs.transpose(0, 2, 1)), labels


def make_stream(
    n_trials: int = 200,
    latency: float = 0.4,
    amplitude: float = 3.0,
    error_rate: float = 0.25,
    seed: int = 0,
    spacing_s: float = 2.5,
    t0: float = 100.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A continuous raw recording (n, 16) with timestamps, onset times and labels."""
    rng = np.random.default_rng(seed)
    labels = (rng.random(n_trials) < error_rate).astype(int)
    labels[:2] = (1, 0)
    n = int((n_trials * spacing_s + 4.0) * FS)
    n_ch = len(MONTAGE)
    mixing = rng.standard_normal((n_ch, 40))
    data = rng.standard_normal((n, 40)) @ mixing.T * (10.0 / np.sqrt(40))
    data += rng.standard_normal((n, n_ch)) * 3.0 + 50.0  # with a DC offset, like an amplifier
    timestamps = t0 + np.arange(n) / FS
    onsets = t0 + 1.0 + np.arange(n_trials) * spacing_s + rng.uniform(0, 0.01, n_trials)
    topo = np.exp(-0.5 * ((np.arange(n_ch) - 3) / 3.0) ** 2)
    topo -= topo.mean()
    for t, is_error in zip(onsets, labels, strict=True):
        if is_error:
            rel = timestamps - t
            sel = (rel >= latency) & (rel < latency + 0.8)
            data[sel] += amplitude * errp_waveform(rel[sel], latency)[:, None] * topo
    return data, timestamps, onsets, labels
