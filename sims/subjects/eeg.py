"""Synthetic ErrP EEG: lab-like background activity plus stimulus-locked responses.

Background (µV, per channel of a 10-10 montage): spatially correlated 1/f noise, an
amplitude-modulated alpha rhythm, slow electrode drifts, 50 Hz line noise, sensor noise,
occasional frontal eye blinks and lateral muscle bursts. Responses: every perceived move
evokes a small response; an attended error move adds the ErrP difference wave (first
negativity ~270 ms, larger negativity ~650 ms, the positivities around them, fronto-central
topography peaking at FCz), with trial-to-trial latency jitter and amplitude variability, a
condition latency shift (VT vs V) and a 5-10 Hz power increase 1-1.5 s after onset that
shrinks with the ErrP.

Non-stationarity over the session (all 0 by default, so the presets' numbers stay as
calibrated): ``ResponseModel.amplitude_drift_per_h`` (ErrP amplitude, share per hour),
``latency_drift_s_per_h`` (ErrP latency, s per hour) and
``BackgroundModel.sensor_drift_per_h`` (sensor noise from electrode impedance, share per
hour), each linear in session time. Realistic rates for a 40-minute session: amplitude -0.2 to
-0.4 /h, latency +0.05 to +0.15 s/h, noise +0.5 to +1.5 /h. A :class:`TaskChange`
(:meth:`SyntheticEEG.change_task`) changes the ErrP from one moment on, with drifts of its own
from then: the simulated person's testing phase (:mod:`errloop.sims.subjects.person`, whose
attention lapses drift too).

Generation is block-based and vectorised: blocks of fixed length are produced in order
from per-block seeds and carried filter state, so the signal for a seed is the same
whatever the read pattern (reading earlier samples again regenerates them identically).
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, lfilter, sosfiltfilt

from errloop.core.decoding.montage import PAPER_MONTAGE, electrode_positions

__all__ = [
    "PAPER_MONTAGE",
    "BackgroundModel",
    "ResponseInfo",
    "ResponseModel",
    "SyntheticEEG",
    "TaskChange",
    "TrainingRecording",
    "simulate_training",
]

# Paul Kellet's pink-noise filter: 1/f power within ±0.5 dB from ~2e-4 fs to fs/2.
_PINK_B = np.array([0.049922035, -0.095993537, 0.050612699, -0.004408786])
_PINK_A = np.array([1.0, -2.494956002, 2.017265875, -0.522189400])

#: Response support after the perceived onset, seconds. Nothing is added before
#: RESPONSE_START_S, so a response registered at its onset time never touches samples
#: an amplifier already handed out.
RESPONSE_START_S = 0.05
RESPONSE_END_S = 1.8

# ErrP difference wave at FCz, in units of the 650 ms negativity: (latency s, width s, gain).
_ERRP_COMPONENTS = (
    (0.27, 0.035, -0.40),
    (0.42, 0.040, +0.80),
    (0.65, 0.070, -1.00),
    (0.88, 0.060, +0.60),
    (1.13, 0.040, -0.60),
)
_MAIN_NEGATIVITY_S = 0.65
_ERRP_CENTRE, _ERRP_SIGMA = (0.0, 0.25), 0.32  # fronto-central, peaking at FCz
# VT: the sustained difference over 700-1200 ms.
_ERRP_VT_COMPONENTS = ((0.95, 0.15, +0.20),)
# Stimulus-evoked response of every move, in units of ``evoked_uv``.
_EVOKED_COMPONENTS = (
    (0.12, 0.030, -0.50),
    (0.22, 0.050, +1.00),
    (0.38, 0.090, +0.45),
)


@dataclass(frozen=True)
class BackgroundModel:
    """Amplitudes (µV RMS unless stated) of the ongoing activity."""

    pink_uv: float = 10.0  # spatially correlated 1/f activity
    spatial_length: float = 0.35  # correlation length of the 1/f activity (head-map units)
    alpha_uv: float = 5.0
    alpha_hz: float = 10.0
    drift_uv: float = 12.0  # slow electrode drift (< 0.1 Hz)
    line_uv: float = 2.0
    line_hz: float = 50.0
    sensor_uv: float = 1.5  # independent per-channel amplifier/electrode noise
    #: Electrode impedance rising as the gel dries: the sensor noise grows by this share of
    #: ``sensor_uv`` per hour of recording, linearly (e.g. 1.0: twice the noise after 1 h).
    sensor_drift_per_h: float = 0.0
    blink_rate_hz: float = 0.2
    blink_uv: float = 120.0  # peak at Fp1/Fp2; decays towards the back of the head
    muscle_rate_hz: float = 0.05
    muscle_uv: float = 12.0  # peak RMS on the lateral channels during a burst


@dataclass(frozen=True)
class ResponseModel:
    """The brain's responses to a perceived move."""

    errp_uv: float = 25.0  # ErrP amplitude at FCz (650 ms negativity) at difficulty 0
    difficulty: float = 0.0  # 0 = full ErrP ... 1 = no ErrP at all
    evoked_uv: float = 3.0  # response every perceived move evokes
    condition: str = "V"  # "V" or "VT"
    #: The subject's shift of the 650 ms negativity; the whole ErrP stretches with it (every
    #: component's latency and width scale alike), so that subjects of different latency
    #: still average into the paper's grand average (peaks at ~270 and ~650 ms).
    latency_s: float = 0.0
    vt_shift_s: float = -0.05  # additional shift in the VT condition
    jitter_s: float = 0.04  # trial-to-trial latency SD
    amplitude_cv: float = 0.3  # trial-to-trial amplitude variability (log-normal SD)
    lapse_rate: float = 0.1  # share of error trials without ErrP (when not set per trial)
    #: Relative 5-10 Hz power increase 1-1.5 s after an attended error (V) at difficulty 0,
    #: as the paper measures it: at FCz after the common average reference. Induced
    #: activity of the same error monitoring as the ErrP (midfrontal theta), so it shrinks
    #: with the ErrP: the power increase is ``theta_gain * (1 - difficulty)``. An increase
    #: kept whole for a hard subject would make windows of 1-1.8 s decode as well as the
    #: faint ErrP and pull the subject's best delay late (S04: 1.0 s instead of 0.2 s).
    theta_gain: float = 0.6
    #: The increase is this much stronger in VT. More than the paper's ~1.5: the ErrP's own
    #: late negativity adds 5-10 Hz power in the 1-1.5 s box in V, where it comes later,
    #: and the VT presets' ErrPs (and so their increases) are the fainter ones.
    theta_vt_factor: float = 2.6
    #: Slow non-stationarity of the ErrP over the session, linear in session time from the
    #: first sample: amplitude change as a share per hour (fatigue, habituation: e.g. -0.3
    #: is 30 % less after 1 h, never below 0) and latency shift in seconds per hour.
    amplitude_drift_per_h: float = 0.0
    latency_drift_s_per_h: float = 0.0

    def __post_init__(self) -> None:
        if self.condition not in ("V", "VT"):
            raise ValueError(f"condition must be 'V' or 'VT', got {self.condition!r}")
        if not 0.0 <= self.difficulty <= 1.0:
            raise ValueError(f"difficulty must be within 0-1, got {self.difficulty}")
        if not 0.0 <= self.lapse_rate <= 1.0:
            raise ValueError(f"lapse_rate must be within 0-1, got {self.lapse_rate}")

    @property
    def shift_s(self) -> float:
        return self.latency_s + (self.vt_shift_s if self.condition == "VT" else 0.0)


@dataclass(frozen=True)
class TaskChange:
    """How the ErrP differs once the task changes (:meth:`SyntheticEEG.change_task`): the
    decoder is calibrated on moves along the 1-D line and tested on the 2-D diamond, which
    the paper names as the reason of its drop from training to testing AUC.

    From the change on, every ErrP is ``latency_shift_s`` later (judging a move against a
    target in two dimensions takes longer), ``amplitude_factor`` as large, and centred
    ``topography_shift`` (head-map units, x right, y front) away from its training centre;
    then it keeps drifting, linearly in the time since the change: amplitude by
    ``amplitude_drift_per_h`` (share per hour, never below 0) and latency by
    ``latency_drift_s_per_h``. The evoked response of every move stays as it was.
    """

    latency_shift_s: float = 0.0
    amplitude_factor: float = 1.0
    topography_shift: tuple[float, float] = (0.0, 0.0)
    amplitude_drift_per_h: float = 0.0
    latency_drift_s_per_h: float = 0.0

    def __post_init__(self) -> None:
        if self.amplitude_factor < 0:
            raise ValueError(f"amplitude_factor must be >= 0, got {self.amplitude_factor}")

    def shift_and_gain(self, hours: float) -> tuple[float, float]:
        """The ErrP's extra latency (s) and amplitude factor ``hours`` after the change."""
        return (self.latency_shift_s + self.latency_drift_s_per_h * hours,
                self.amplitude_factor * max(0.0, 1.0 + self.amplitude_drift_per_h * hours))


@dataclass(frozen=True)
class ResponseInfo:
    """One response as drawn: what a test or a plot needs to know about it."""

    index: int  # order of registration
    onset: float  # fractional sample index of the perceived stimulus
    is_error: bool
    attended: bool  # False: a lapse (no ErrP)
    latency_s: float  # total shift of the ErrP (subject + condition + jitter + drift)
    gain: float  # amplitude factor of this trial
    drift_s: float = 0.0  # of ``latency_s``, the ErrP-only shift: slow drift + task change
    drift_gain: float = 1.0  # the slow drift's and the task change's amplitude factor (ErrP)
    task_changed: bool = False  # registered after :meth:`SyntheticEEG.change_task`


def _bumps(
    t: np.ndarray, components: Sequence[tuple[float, float, float]], shift: float
) -> np.ndarray:
    out = np.zeros_like(t)
    for latency, width, gain in components:
        out += gain * np.exp(-0.5 * ((t - latency - shift) / width) ** 2)
    return out


def _topography(positions: np.ndarray, centre: tuple[float, float], sigma: float) -> np.ndarray:
    d2 = ((positions - np.asarray(centre)) ** 2).sum(axis=1)
    return np.exp(-0.5 * d2 / sigma**2)


@functools.lru_cache(maxsize=32)
def _filter_rms(b: tuple[float, ...], a: tuple[float, ...], n: int = 1 << 15) -> float:
    """RMS of a filter's output for unit white noise (from its impulse response)."""
    impulse = np.zeros(n)
    impulse[0] = 1.0
    return float(np.sqrt((lfilter(b, a, impulse) ** 2).sum()))


class _BackgroundState:
    """Carried state of the block generator (filters and event tails)."""

    def __init__(self, n_channels: int, n_alpha: int, tail: int) -> None:
        self.next_block = 0
        self.pink = np.zeros((len(_PINK_A) - 1, n_channels))
        self.alpha = np.zeros((2, n_alpha))
        self.envelope = np.zeros((1, n_alpha))
        self.drift = np.zeros((1, n_channels))
        self.carry = np.zeros((tail, n_channels))


class SyntheticEEG:
    """Lab-like EEG in µV for any 10-10 montage, with ErrPs on perceived error moves.

    ``samples(start, n)`` returns samples by index (index 0 = the first sample); the
    amplifier maps indices to session time. ``add_response`` registers a perceived
    stimulus at a (fractional) sample index.
    """

    def __init__(
        self,
        channel_names: Sequence[str] = PAPER_MONTAGE,
        sampling_rate: float = 256.0,
        seed: int = 0,
        background: BackgroundModel | None = None,
        response: ResponseModel | None = None,
        block_s: float = 4.0,
        subject: str = "",
    ) -> None:
        if sampling_rate <= 0:
            raise ValueError(f"sampling_rate must be > 0, got {sampling_rate}")
        self.channel_names = tuple(channel_names)
        if len(set(self.channel_names)) != len(self.channel_names) or not self.channel_names:
            raise ValueError(f"channel names must be unique and non-empty: {self.channel_names}")
        self.sampling_rate = float(sampling_rate)
        self.seed = int(seed)
        self.subject = subject  # the preset it was built from, if any
        self.background = background or BackgroundModel()
        self.response = response or ResponseModel()
        fs = self.sampling_rate
        self._block = max(16, round(block_s * fs))
        self._positions = electrode_positions(self.channel_names)
        n = len(self.channel_names)
        # Spatial mixing of the 1/f sources: Cholesky factor of an exponential covariance.
        d = np.linalg.norm(self._positions[:, None] - self._positions[None], axis=-1)
        cov = np.exp(-d / self.background.spatial_length) + 1e-9 * np.eye(n)
        self._mix = np.linalg.cholesky(cov)
        self._pink_gain = self.background.pink_uv / _filter_rms(tuple(_PINK_B), tuple(_PINK_A))
        # Alpha: two posterior generators (left/right) through a 2nd-order resonator.
        r = float(np.exp(-np.pi * 1.5 / fs))  # ~1.5 Hz bandwidth
        w = 2 * np.pi * self.background.alpha_hz / fs
        self._alpha_a = np.array([1.0, -2 * r * np.cos(w), r * r])
        self._alpha_b = np.array([1.0 - r])
        self._alpha_gain = self.background.alpha_uv / _filter_rms(
            tuple(self._alpha_b), tuple(self._alpha_a)
        )
        self._alpha_topo = np.stack(
            [_topography(self._positions, (x, -0.6), 0.45) for x in (-0.3, 0.3)]
        )
        pole = float(np.exp(-2 * np.pi * 0.3 / fs))  # alpha waxes and wanes over seconds
        self._env_b, self._env_a = np.array([1.0 - pole]), np.array([1.0, -pole])
        self._env_gain = 0.6 / _filter_rms(tuple(self._env_b), tuple(self._env_a))
        pole = float(np.exp(-2 * np.pi * 0.05 / fs))
        self._drift_b, self._drift_a = np.array([1.0 - pole]), np.array([1.0, -pole])
        self._drift_gain = self.background.drift_uv / _filter_rms(
            tuple(self._drift_b), tuple(self._drift_a), n=1 << 17
        )
        rng = np.random.default_rng([self.seed, 7])
        self._line_amp = self.background.line_uv * np.sqrt(2) * rng.uniform(0.5, 1.5, n)
        self._line_phase = rng.uniform(0, 2 * np.pi, n)
        x, y = self._positions[:, 0], self._positions[:, 1]
        self._blink_topo = np.exp(-(0.92 - y) / 0.33) * (1 - 0.3 * np.abs(x))
        self._muscle_topo = np.clip(np.abs(x) / 0.5, 0.1, 1.5)
        self._muscle_side = np.sign(x)
        self._errp_topo = _topography(self._positions, _ERRP_CENTRE, _ERRP_SIGMA)
        self._task_change: tuple[float, TaskChange, np.ndarray] | None = None
        self._evoked_topo = _topography(self._positions, (0.0, -0.05), 0.5)
        self._theta_sos = (
            butter(4, [5.0, 10.0], btype="bandpass", fs=fs, output="sos") if (fs > 25) else None
        )
        self._state = _BackgroundState(n, 2, int(np.ceil(1.2 * fs)))
        self._cache: dict[int, np.ndarray] = {}
        self._onsets: list[float] = []
        self._responses: list[ResponseInfo] = []
        self._theta_rms: np.ndarray | None = None
        #: each response rendered once over its whole support, by index: an amplifier reads
        #: a response in many small chunks, and every sample is elementwise the same
        self._rendered: dict[int, tuple[int, np.ndarray]] = {}
        self._line_cache: np.ndarray | None = None

    # ----------------------------------------------------------------- configuration

    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    # -------------------------------------------------------------------- background

    def _reset(self) -> None:
        self._state = _BackgroundState(self.n_channels, 2, self._state.carry.shape[0])
        self._cache.clear()

    def _generate_block(self) -> np.ndarray:
        """The next background block; advances the carried state."""
        st, m, fs = self._state, self.background, self.sampling_rate
        b, n, c = st.next_block, self._block, self.n_channels
        rng = np.random.default_rng([self.seed, 0, b])
        white = rng.standard_normal((n, c))
        pink, st.pink = lfilter(_PINK_B, _PINK_A, white, axis=0, zi=st.pink)
        out = (pink @ self._mix.T) * self._pink_gain
        alpha, st.alpha = lfilter(
            self._alpha_b, self._alpha_a, rng.standard_normal((n, 2)), axis=0, zi=st.alpha
        )
        env, st.envelope = lfilter(
            self._env_b, self._env_a, rng.standard_normal((n, 2)), axis=0, zi=st.envelope
        )
        alpha *= np.clip(1.0 + env * self._env_gain, 0.0, None)
        out += (alpha * self._alpha_gain) @ self._alpha_topo
        drift, st.drift = lfilter(
            self._drift_b, self._drift_a, rng.standard_normal((n, c)), axis=0, zi=st.drift
        )
        out += drift * self._drift_gain
        hours = b * n / fs / 3600.0  # block-wise: the impedance drifts over minutes
        out += rng.standard_normal((n, c)) * (m.sensor_uv * (1.0 + m.sensor_drift_per_h * hours))
        if 0 < m.line_hz < fs / 2:
            out += self._line_block(b)
        # Blinks and muscle bursts land in a buffer that spills into the next block.
        events = np.zeros((n + st.carry.shape[0], c))
        events[: st.carry.shape[0]] += st.carry
        for _ in range(rng.poisson(m.blink_rate_hz * n / fs)):
            start = int(rng.integers(n))
            length = int(rng.uniform(0.25, 0.45) * fs)
            shape = np.sin(np.pi * np.arange(length) / length) ** 2
            amp = m.blink_uv * rng.uniform(0.6, 1.2)
            events[start : start + length] += shape[:, None] * (amp * self._blink_topo)
        for _ in range(rng.poisson(m.muscle_rate_hz * n / fs)):
            start = int(rng.integers(n))
            length = int(rng.uniform(0.3, 1.0) * fs)
            burst = np.diff(rng.standard_normal((length + 1, c)), axis=0) / np.sqrt(2)
            side = 1.0 if rng.random() < 0.5 else -1.0
            topo = self._muscle_topo * np.where(self._muscle_side == side, 1.0, 0.3)
            window = np.hanning(length)[:, None]
            events[start : start + length] += burst * window * (m.muscle_uv * topo)
        out += events[:n]
        st.carry = events[n:].copy()
        st.next_block += 1
        return out

    def _line_block(self, b: int) -> np.ndarray:
        """Line noise of block ``b``; the same for every block when the block holds whole
        cycles (50 Hz at 256 Hz: 25 cycles per 128 samples), so it is computed once."""
        n, fs, hz = self._block, self.sampling_rate, self.background.line_hz
        periodic = abs(n * hz / fs - round(n * hz / fs)) < 1e-9
        if periodic and self._line_cache is not None:
            return self._line_cache
        k = ((0 if periodic else b * n) + np.arange(n))[:, None]
        block = self._line_amp * np.sin(2 * np.pi * hz * k / fs + self._line_phase)
        if periodic:
            self._line_cache = block
        return block

    def _background_block(self, b: int) -> np.ndarray:
        block = self._cache.get(b)
        if block is not None:
            return block
        if b < self._state.next_block:
            self._reset()  # re-reading the past: regenerate from the start, identically
        while self._state.next_block <= b:
            k = self._state.next_block
            self._cache[k] = self._generate_block()
            for old in [key for key in self._cache if key < k - 3]:
                del self._cache[old]
        return self._cache[b]

    def background_samples(self, start: int, n: int) -> np.ndarray:
        """Ongoing activity only, samples ``start .. start + n`` as (n, channels) µV."""
        if start < 0 or n < 0:
            raise ValueError(f"need start >= 0 and n >= 0, got start={start}, n={n}")
        out = np.empty((n, self.n_channels))
        i = 0
        while i < n:
            b, offset = divmod(start + i, self._block)
            take = min(self._block - offset, n - i)
            out[i : i + take] = self._background_block(b)[offset : offset + take]
            i += take
        return out

    # --------------------------------------------------------------------- responses

    def add_response(
        self, onset_index: float, is_error: bool, attended: bool | None = None
    ) -> ResponseInfo:
        """Register a perceived stimulus at fractional sample ``onset_index``.

        ``attended=None`` draws a lapse with the model's ``lapse_rate`` (error trials only);
        pass it explicitly when the caller (the simulated person) decides attention.
        """
        m = self.response
        rng = np.random.default_rng([self.seed, 1, len(self._responses)])
        jitter = float(rng.normal(0.0, m.jitter_s))
        gain = float(np.exp(rng.normal(-0.5 * m.amplitude_cv**2, m.amplitude_cv)))
        lapse_draw = rng.random()
        if attended is None:
            attended = not (is_error and lapse_draw < m.lapse_rate)
        hours = float(onset_index) / self.sampling_rate / 3600.0
        drift_s = m.latency_drift_s_per_h * hours
        drift_gain = max(0.0, 1.0 + m.amplitude_drift_per_h * hours)
        changed = self._task_change is not None and onset_index >= self._task_change[0]
        if changed:
            assert self._task_change is not None
            since_h = (onset_index - self._task_change[0]) / self.sampling_rate / 3600.0
            shift, factor = self._task_change[1].shift_and_gain(since_h)
            drift_s, drift_gain = drift_s + shift, drift_gain * factor
        info = ResponseInfo(
            index=len(self._responses),
            onset=float(onset_index),
            is_error=bool(is_error),
            attended=bool(attended),
            latency_s=m.shift_s + jitter + drift_s,
            gain=gain,
            drift_s=drift_s,
            drift_gain=drift_gain,
            task_changed=changed,
        )
        at = bisect.bisect_right(self._onsets, info.onset)
        self._onsets.insert(at, info.onset)
        self._responses.insert(at, info)
        return info

    def change_task(self, onset_index: float, change: TaskChange) -> None:
        """From sample ``onset_index`` on, the ErrPs of responses registered are those of the
        new task (:class:`TaskChange`); responses registered before keep theirs. Once only:
        a session changes from the training task to the testing task once."""
        if self._task_change is not None:
            raise ValueError("the task already changed at sample "
                             f"{self._task_change[0]:.1f}")
        centre = np.add(_ERRP_CENTRE, change.topography_shift)
        topo = _topography(self._positions, (float(centre[0]), float(centre[1])), _ERRP_SIGMA)
        self._task_change = (float(onset_index), change, topo)

    @property
    def task_change(self) -> tuple[float, TaskChange] | None:
        """The sample index the task changed at and how, or None (still the training task)."""
        return None if self._task_change is None else self._task_change[:2]

    @property
    def responses(self) -> list[ResponseInfo]:
        """Every registered response, by onset."""
        return list(self._responses)

    def _theta_pattern(self) -> np.ndarray:
        """Per channel, the amplitude of a unit-RMS 5-10 Hz burst that raises the band's
        power by 100 % at the ErrP's peak channel after the common average reference (what
        the paper's +30 % refers to): the background's CAR'd 5-10 Hz RMS times the ErrP
        topography, scaled up for what the reference removes of a broad topography."""
        if self._theta_rms is None:
            ref = SyntheticEEG(
                self.channel_names,
                self.sampling_rate,
                self.seed + 104729,
                dataclasses.replace(self.background, blink_rate_hz=0.0, muscle_rate_hz=0.0),
            )
            x = ref.background_samples(0, int(30 * self.sampling_rate))
            x = x - x.mean(axis=1, keepdims=True)
            assert self._theta_sos is not None
            rms = np.sqrt((sosfiltfilt(self._theta_sos, x, axis=0) ** 2).mean(0))
            u = rms * self._errp_topo
            peak = int(np.argmax(self._errp_topo))
            kept = (u[peak] - u.mean()) / u[peak] if self.n_channels > 1 else 1.0
            self._theta_rms = u / max(kept, 0.1)
        return self._theta_rms

    def _render(self, info: ResponseInfo, first: int, n: int) -> np.ndarray:
        """The response's samples ``first .. first + n`` as (n, channels)."""
        m, fs = self.response, self.sampling_rate
        t = (first + np.arange(n) - info.onset) / fs
        ramp = np.clip((t - RESPONSE_START_S) / 0.05, 0.0, 1.0) * (t < RESPONSE_END_S)
        jitter = info.latency_s - m.shift_s - info.drift_s
        evoked = m.evoked_uv * _bumps(t, _EVOKED_COMPONENTS, jitter) * info.gain
        out = np.outer(evoked * ramp, self._evoked_topo)
        if not (info.is_error and info.attended):
            return out
        amp = m.errp_uv * (1.0 - m.difficulty) * info.gain * info.drift_gain
        components = _ERRP_COMPONENTS + (_ERRP_VT_COMPONENTS if m.condition == "VT" else ())
        stretch = (_MAIN_NEGATIVITY_S + m.shift_s) / _MAIN_NEGATIVITY_S
        # the slow latency drift moves the whole ErrP later (the evoked response stays)
        errp = amp * _bumps(t, [(lat * stretch, width * stretch, g)
                                for lat, width, g in components], jitter + info.drift_s)
        topo = self._errp_topo
        if info.task_changed and self._task_change is not None:
            topo = self._task_change[2]
        out += np.outer(errp * ramp, topo)
        gain = m.theta_gain * (1.0 - m.difficulty) * (
            m.theta_vt_factor if m.condition == "VT" else 1.0)
        if gain > 0 and self._theta_sos is not None:
            length = int(RESPONSE_END_S * fs) + 1
            k0 = int(np.floor(info.onset))
            # its own random stream: a response rendered again is the same
            rng = np.random.default_rng([self.seed, 2, info.index])
            burst = sosfiltfilt(self._theta_sos, rng.standard_normal(length))
            burst /= np.sqrt((burst**2).mean())
            tb = (k0 + np.arange(length) - info.onset) / fs
            window = np.clip(1 - ((tb - 1.25) / 0.45) ** 2, 0, None)  # peaks 1-1.5 s
            burst *= np.sqrt(gain) * window
            k = first + np.arange(n) - k0
            ok = (k >= 0) & (k < length)
            theta = np.zeros(n)
            theta[ok] = burst[k[ok]]
            out += np.outer(theta, self._theta_pattern())
        return out

    def samples(self, start: int, n: int) -> np.ndarray:
        """Samples ``start .. start + n`` (background + responses), (n, channels) µV."""
        out = self.background_samples(start, n)
        fs = self.sampling_rate
        lo = bisect.bisect_left(self._onsets, start - RESPONSE_END_S * fs)
        hi = bisect.bisect_right(self._onsets, start + n)
        for info in self._responses[lo:hi]:
            k0, response = self._whole_response(info)
            first = max(start, k0)
            last = min(start + n, k0 + len(response))
            if last > first:
                out[first - start : last - start] += response[first - k0 : last - k0]
        for index in [i for i, (k0, r) in self._rendered.items() if k0 + len(r) <= start]:
            del self._rendered[index]  # over: a re-read of the past renders it again
        return out

    def _whole_response(self, info: ResponseInfo) -> tuple[int, np.ndarray]:
        """The response's first sample index and all its samples, rendered once."""
        rendered = self._rendered.get(info.index)
        if rendered is None:
            fs = self.sampling_rate
            first = int(np.floor(info.onset + RESPONSE_START_S * fs))
            last = int(np.ceil(info.onset + RESPONSE_END_S * fs))
            rendered = (first, self._render(info, first, max(0, last - first)))
            self._rendered[info.index] = rendered
        return rendered


@dataclass(frozen=True)
class TrainingRecording:
    """Continuous synthetic EEG of a training run with its stimulus onsets and labels."""

    data: np.ndarray  # (n_samples, n_channels) µV
    sampling_rate: float
    channel_names: tuple[str, ...]
    onsets: np.ndarray  # sample index of each stimulus (int)
    labels: np.ndarray  # 1 = error move, 0 = correct


def simulate_training(
    eeg: SyntheticEEG,
    n_trials: int = 600,
    error_rate: float = 0.25,
    interval_s: float = 2.5,
    lead_s: float = 2.0,
    seed: int = 0,
) -> TrainingRecording:
    """A training phase without the task machinery: moves every ``interval_s``, errors
    drawn i.i.d. with ``error_rate`` (what a decoder is calibrated on)."""
    rng = np.random.default_rng([seed, 3])
    labels = (rng.random(n_trials) < error_rate).astype(int)
    fs = eeg.sampling_rate
    onsets = np.round((lead_s + interval_s * np.arange(n_trials)) * fs).astype(int)
    for onset, label in zip(onsets, labels, strict=True):
        eeg.add_response(float(onset), bool(label))
    total = int(onsets[-1] + (RESPONSE_END_S + 1.0) * fs) if n_trials else int(lead_s * fs)
    return TrainingRecording(eeg.samples(0, total), fs, eeg.channel_names, onsets, labels)
